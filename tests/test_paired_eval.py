"""`thrifty-study table --paired`: McNemar's exact test on the shared evaluation episodes."""

from __future__ import annotations

import json
from dataclasses import asdict
from math import comb
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.cli import main
from study.paired_eval import compare, load_outcomes, paired_report
from thrifty_core.errors import ThriftyError
from thrifty_core.experiment import ExperimentConfig, RunState, summarize
from thrifty_core.tables import load_summaries

PROTOCOL = Path(__file__).resolve().parents[1] / "bench" / "results" / "protocol"


def _run(
    root: Path, algo: str, seed: int, wins: list[bool], name: str | None = None, cfg=None, **state
) -> Path:
    """A finished run folder whose evaluation episode i (seed i) succeeded when wins[i]."""
    folder = root / (name or f"peg-{algo}-seed{seed}")
    folder.mkdir(parents=True)
    config = ExperimentConfig(algo=algo, seed=seed, **(cfg or {}))
    (folder / "config.json").write_text(json.dumps(asdict(config)))
    outcomes = [{"seed": i, "success": w, "steps": 60 if w else 175} for i, w in enumerate(wins)]
    rs = RunState(
        phase="complete",
        auto_success=sum(wins),
        auto_episodes=len(wins),
        eval_done=len(wins),
        eval_success=sum(wins),
        eval_outcomes=outcomes,
    )
    for k, v in state.items():
        setattr(rs, k, v)
    (folder / "summary.json").write_text(json.dumps(summarize(config, rs)))
    (folder / "state.json").write_text(json.dumps(asdict(rs)))
    return folder


def _exact(k: int, n: int) -> float:
    """Two-sided exact binomial p at 1/2 by hand (symmetric: twice the smaller tail)."""
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(min(k, n - k) + 1)) / 2**n
    return min(1.0, 2 * tail)


def test_one_seed_counts_the_discordant_episodes_and_tests_them_exactly(tmp_path):
    a = _run(tmp_path, "thrifty", 1, [True] * 8 + [False] * 2)
    b = _run(tmp_path, "bc", 1, [False] * 6 + [True] * 2 + [False] * 2)
    runs, unpaired = load_outcomes(load_summaries([a, b]))
    assert unpaired == []
    (c,) = compare(runs)
    # appendix order: BC's row comes before ThriftyDAgger's
    assert (c.a, c.b) == ("Behavior Cloning", "Ours: ThriftyDAgger")
    assert (c.pairs, c.a_success, c.b_success, c.only_a, c.only_b) == (10, 2, 8, 0, 6)
    assert c.p == pytest.approx(2 * 0.5**6)  # 0.03125
    assert c.p_holm == pytest.approx(c.p)


def test_seeds_pool_their_discordant_pairs_and_holm_runs_over_all_comparisons(tmp_path):
    dirs = [
        # seed 1: thrifty only 3, bc only 0; seed 2: thrifty only 2, bc only 1
        _run(tmp_path, "thrifty", 1, [True, True, True, True, False, False]),
        _run(tmp_path, "bc", 1, [False, False, False, True, False, False]),
        _run(tmp_path, "thrifty", 2, [True, True, False, False, True, False]),
        _run(tmp_path, "bc", 2, [False, False, True, False, True, False]),
        # hgdagger has seed 1 only, and fails everything
        _run(tmp_path, "hgdagger", 1, [False] * 6),
    ]
    runs, _ = load_outcomes(load_summaries(dirs))
    got = {(c.a, c.b): c for c in compare(runs)}
    assert set(got) == {
        ("Behavior Cloning", "HG-DAgger"),
        ("HG-DAgger", "Ours: ThriftyDAgger"),
        ("Behavior Cloning", "Ours: ThriftyDAgger"),
    }
    bt = got[("Behavior Cloning", "Ours: ThriftyDAgger")]
    assert bt.seeds == (1, 2) and bt.pairs == 12
    assert (bt.only_a, bt.only_b) == (1, 5)
    assert bt.p == pytest.approx(2 * (1 + 6) / 64)  # 0.21875
    ht = got[("HG-DAgger", "Ours: ThriftyDAgger")]
    assert ht.seeds == (1,) and (ht.only_a, ht.only_b) == (0, 4)
    assert ht.p == pytest.approx(2 / 16)
    hb = got[("Behavior Cloning", "HG-DAgger")]
    assert hb.seeds == (1,) and (hb.only_a, hb.only_b) == (1, 0) and hb.p == 1.0
    # Holm over 3: 0.125 * 3, max(0.375, 0.21875 * 2), max(., 1.0 * 1)
    assert ht.p_holm == pytest.approx(0.375)
    assert bt.p_holm == pytest.approx(0.4375)
    assert hb.p_holm == pytest.approx(1.0)


def test_only_shared_evaluation_seeds_are_paired_and_a_short_run_is_said(tmp_path):
    a = _run(tmp_path, "thrifty", 0, [True] * 10)
    b = _run(tmp_path, "bc", 0, [False] * 10)
    # b's outcomes cover episodes 4..9 only (a resume from a tree that did not record them)
    st = json.loads((b / "state.json").read_text())
    st["eval_outcomes"] = st["eval_outcomes"][4:]
    (b / "state.json").write_text(json.dumps(st))
    text = paired_report(load_summaries([a, b]))
    assert "| peg | Behavior Cloning | Ours: ThriftyDAgger | 0 | 6 | 0 | 6 | 0 | 6 | 0.031 | 0.031 |" in text
    assert f"{b}: outcomes of 6 of its 10 evaluation episodes only" in text


def test_runs_without_outcomes_are_listed_and_never_paired_silently(tmp_path):
    a = _run(tmp_path, "thrifty", 0, [True, False])
    b = _run(tmp_path, "bc", 0, [False, True])
    old = _run(tmp_path, "hgdagger", 0, [True, True], eval_outcomes=[])
    text = paired_report(load_summaries([a, b, old]))
    assert f"not paired: {old} (no per-episode outcomes in state.json (run predates them))" in text
    assert "HG-DAgger" not in text.split("not paired")[0]


def test_the_committed_seed0_runs_cannot_be_paired_one_line(capsys):
    folders = sorted(
        str(p)
        for p in PROTOCOL.glob("peg-*-seed0")
        if not (p / "state.json").exists()
        or not json.loads((p / "state.json").read_text()).get("eval_outcomes")
    )
    assert len(folders) >= 2
    assert main(["table", *folders, "--paired"]) == 2
    out, err = capsys.readouterr()
    assert out == ""  # validated before the main table was printed
    assert len(err.strip().splitlines()) == 1 and "--paired: no two runs can be paired" in err


@pytest.mark.parametrize(
    "mend, message",
    [
        (
            lambda st: st.update(eval_outcomes=[{"seed": 0, "success": "yes"}]),
            "is not {seed: int, success: bool}",
        ),
        (lambda st: st.update(eval_outcomes={"0": True}), "eval_outcomes is not a list"),
        (lambda st: st["eval_outcomes"].append(dict(st["eval_outcomes"][0])), "has evaluation seed 0 twice"),
        (lambda st: st["eval_outcomes"][2].update(success=True), "count 2 successes, summary.json says 1"),
    ],
)
def test_bad_outcomes_are_one_error_naming_the_file(tmp_path, capsys, mend, message):
    a = _run(tmp_path, "thrifty", 0, [True, False, False])
    b = _run(tmp_path, "bc", 0, [False, True, False])
    st = json.loads((b / "state.json").read_text())
    mend(st)
    (b / "state.json").write_text(json.dumps(st))
    with pytest.raises(ThriftyError, match="state.json"):
        paired_report(load_summaries([a, b]))
    assert main(["table", str(a), str(b), "--paired"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and message in err and len(err.strip().splitlines()) == 1


def test_two_runs_of_one_condition_and_seed_are_refused(tmp_path, capsys):
    a = _run(tmp_path / "x", "thrifty", 0, [True])
    b = _run(tmp_path / "y", "thrifty", 0, [False])
    with pytest.raises(ThriftyError, match="are both thrifty on peg with seed 0 and the same settings"):
        load_outcomes(load_summaries([a, b]))
    assert main(["table", str(a), str(a), "--paired"]) == 2
    assert "is given twice" in capsys.readouterr().err


def test_an_ablation_is_a_condition_of_its_own_in_both_tables(tmp_path, capsys):
    a = _run(tmp_path, "thrifty", 0, [True, False, True])
    g = _run(tmp_path, "thrifty", 0, [True, True, True], name="anything", cfg={"refit_schedule": "growing"})
    assert main(["table", str(a), str(g), "--paired"]) == 0
    out = capsys.readouterr().out
    assert "| Ours: ThriftyDAgger | N/A | N/A | N/A | 2/3 [" in out
    assert "| Ours: ThriftyDAgger (refit_schedule=growing) | N/A | N/A | N/A | 3/3 [" in out
    assert (
        "| peg | Ours: ThriftyDAgger | Ours: ThriftyDAgger (refit_schedule=growing) | 0 | 3 | 2 | 3 | 0 | 1 "
        "| 1.000 | 1.000 |" in out
    )


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=40), st.integers(0, 5))
def test_counts_and_p_match_a_brute_force_count_and_are_symmetric(tmp_path_factory, pairs, seed):
    root = tmp_path_factory.mktemp("p")
    xa, xb = [p[0] for p in pairs], [p[1] for p in pairs]
    dirs = [_run(root, "thrifty", seed, xa), _run(root, "lazydagger", seed, xb)]
    (c,) = compare(load_outcomes(load_summaries(dirs))[0])
    assert (c.a, c.b) == ("LazyDAgger", "Ours: ThriftyDAgger")
    only_t = sum(x and not y for x, y in pairs)
    only_l = sum(y and not x for x, y in pairs)
    assert (c.pairs, c.only_a, c.only_b) == (len(pairs), only_l, only_t)
    assert (c.a_success, c.b_success) == (sum(xb), sum(xa))
    assert c.p == pytest.approx(_exact(only_l, only_l + only_t))
    assert 0 < c.p <= 1


def test_runs_of_different_seeds_are_not_paired_one_line(tmp_path, capsys):
    a = _run(tmp_path, "thrifty", 0, [True, False])
    b = _run(tmp_path, "bc", 1, [False, True])
    assert main(["table", str(a), str(b), "--paired"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert "of the 2 run(s) with outcomes no two are of one task and run seed" in err


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("seed", None, "summary.json has no run seed or task"),
        ("task", 3, "summary.json: task is not a name"),
        ("auto_episodes", "100", "summary.json: auto_episodes is not a count"),
    ],
)
def test_a_summary_without_its_seed_task_or_count_is_one_error(tmp_path, capsys, key, value, message):
    a = _run(tmp_path, "thrifty", 0, [True, False])
    b = _run(tmp_path, "bc", 0, [False, True])
    s = json.loads((b / "summary.json").read_text())
    s[key] = value
    (b / "summary.json").write_text(json.dumps(s))
    assert main(["table", str(a), str(b), "--paired"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and message in err and len(err.strip().splitlines()) == 1
