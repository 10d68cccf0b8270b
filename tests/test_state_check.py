"""Resuming from a damaged state.json: one line naming file and field, exit 2, nothing changed."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.cli import main
from thrifty_core.errors import ThriftyError
from thrifty_core.experiment import EpisodeRecord, ExperimentConfig, RunState
from thrifty_core.state_check import check_state, dataclass_fields

PROTOCOL = Path(__file__).resolve().parents[1] / "bench" / "results" / "protocol"
DEMOS = PROTOCOL / "peg_demos45_keys.hdf5"
GOOD = json.loads((PROTOCOL / "peg-thrifty-seed0" / "state.json").read_text())


def _check(raw: object) -> None:
    check_state(
        Path("state.json"),
        raw,
        state_fields=dataclass_fields(RunState),
        episode_fields=dataclass_fields(EpisodeRecord),
        eval_episodes=100,
        iterations=5,
    )


def test_every_committed_state_passes_and_so_does_one_from_before_eval_outcomes():
    for p in PROTOCOL.glob("*/state.json"):
        cfg = json.loads((p.parent / "config.json").read_text())
        check_state(
            p,
            json.loads(p.read_text()),
            state_fields=dataclass_fields(RunState),
            episode_fields=dataclass_fields(EpisodeRecord),
            eval_episodes=cfg["eval_episodes"],
            iterations=-(-cfg["online_steps"] // cfg["iteration_steps"]),
        )
    old = {k: v for k, v in GOOD.items() if k not in ("eval_done", "eval_success", "eval_outcomes")}
    _check(old)
    _check(asdict(RunState()))  # a fresh run's


@pytest.mark.parametrize(
    "mend, message",
    [
        (lambda s: s.pop("episodes"), "field 'episodes' is missing"),
        (lambda s: s.update(bogus=1), "unknown field 'bogus'"),
        (lambda s: s.update(phase="done"), "phase 'done' is not one of"),
        (lambda s: s.update(iteration=6), "iteration 6 is past this run's 5 iterations"),
        (lambda s: s.update(env_steps=-1), "env_steps is not a count"),
        (lambda s: s.update(auto_success=True), "auto_success is not a count"),
        (lambda s: s.update(auto_success=101), "auto_success 101 exceeds auto_episodes 100"),
        (lambda s: s["episodes"][3].update(success=1), "episodes[3].success is 1"),
        (lambda s: s["episodes"][0].pop("steps"), "episodes[0] is not an episode record"),
        (lambda s: s.update(exec_episodes={}), "exec_episodes is not a list"),
        (lambda s: s["timings"].update(eval_s="long"), "timings is not a table of seconds"),
        (lambda s: s.update(classifier_fits=[{"rows": 3}]), "classifier_fits is not a list of fits"),
        (lambda s: s.update(eval_done=101), "do not fit 100 evaluation episodes"),
        (lambda s: s.update(eval_done=3, eval_success=4), "eval_success 4 / eval_done 3"),
        (
            lambda s: s.update(eval_done=1, eval_outcomes=[{"seed": 0, "success": True, "steps": 9}] * 2),
            "2 eval_outcomes for 1 finished",
        ),
        (
            lambda s: s.update(eval_done=1, eval_outcomes=[{"seed": 0, "success": "y", "steps": 9}]),
            "eval_outcomes[0] is not",
        ),
    ],
)
def test_each_damage_is_named(mend, message):
    raw = json.loads(json.dumps(GOOD))
    mend(raw)
    with pytest.raises(ThriftyError, match="state.json: ") as exc:
        _check(raw)
    assert message in str(exc.value) and "\n" not in str(exc.value)


JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 200) | st.floats(allow_nan=False) | st.text(max_size=3),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6,
)


@settings(max_examples=150, deadline=None)
@given(key=st.sampled_from(sorted(GOOD)), value=JSONISH)
def test_any_value_in_any_field_is_accepted_only_if_resumable(key, value):
    """Whatever lands in a field, the check either refuses it with a ThriftyError or the state
    builds a RunState whose episodes summarise (no other exception)."""
    raw = json.loads(json.dumps(GOOD))
    raw[key] = value
    try:
        _check(raw)
    except ThriftyError:
        return
    from thrifty_core.experiment import summarize

    summarize(ExperimentConfig(algo="thrifty"), RunState(**raw))


def _run_folder(tmp_path: Path, state_text: str) -> Path:
    out = tmp_path / "run"
    out.mkdir()
    cfg = ExperimentConfig(algo="thrifty", demos_file=str(DEMOS))
    (out / "config.json").write_text(json.dumps(asdict(cfg)))
    (out / "state.json").write_text(state_text)
    return out


@pytest.mark.parametrize(
    "text, message",
    [
        ("{", "is not valid JSON"),
        ("[]", "not a JSON object"),
        (json.dumps({**GOOD, "phase": "bogus"}), "phase 'bogus'"),
        (json.dumps({k: v for k, v in GOOD.items() if k != "episodes"}), "field 'episodes' is missing"),
        (json.dumps({**GOOD, "version": 7}), "has state version 7"),
    ],
)
def test_the_cli_refuses_before_building_the_task_and_changes_nothing(tmp_path, capsys, text, message):
    out = _run_folder(tmp_path, text)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["experiment", "--algo", "thrifty", "--demos-file", str(DEMOS), "--out", str(out)]) == 2
    o, err = capsys.readouterr()
    assert message in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != ".lock"} == before
    assert not (out / "summary.json").exists()


def _npz(path: Path, **arrays) -> Path:
    import numpy as np

    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p, "missing"),
        (lambda p: (p.write_text("hello"), p)[1], "not a readable .npz"),
        (lambda p: (p.write_bytes(b"PK\x03\x04" + b"\0" * 40), p)[1], "not a readable .npz"),
        (lambda p: _npz(p, obs=[[1.0]], act=[[0.0]]), "not the transitions"),
        (
            lambda p: _npz(p, obs=[[1.0], [2.0]], act=[[0.0]], next_obs=[[1.0]], goal=[False], done=[True]),
            "different or zero lengths",
        ),
    ],
)
def test_a_damaged_dataset_is_one_error_naming_it(tmp_path, make, message):
    from thrifty_core.experiment import _load_transitions

    path = make(tmp_path / "D_h.npz")
    with pytest.raises(ThriftyError, match="D_h.npz: ") as exc:
        _load_transitions(path, empty_ok=False)
    assert message in str(exc.value)


def test_an_empty_d_r_loads_and_a_whole_one_round_trips(tmp_path):
    import numpy as np

    from thrifty_core.experiment import _load_transitions

    assert _load_transitions(_npz(tmp_path / "D_r.npz"), empty_ok=True) == {}
    with pytest.raises(ThriftyError, match="not the transitions"):
        _load_transitions(_npz(tmp_path / "D_h.npz"), empty_ok=False)
    whole = {
        "obs": np.ones((3, 2)),
        "act": np.zeros((3, 5)),
        "next_obs": np.ones((3, 2)),
        "goal": np.array([0, 0, 1], bool),
        "done": np.array([0, 0, 1], bool),
    }
    got = _load_transitions(_npz(tmp_path / "D_x.npz", **whole), empty_ok=False)
    assert set(got) == set(whole) and all(np.array_equal(got[k], whole[k]) for k in whole)
