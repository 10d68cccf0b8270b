"""thrifty-study fleet-bench on the fake (line) task: real worker processes, the four
allocation policies, metrics checked against the recorded events; bad input refused."""

from __future__ import annotations

import csv
import gzip
import json
from pathlib import Path

import pytest

from app.cli import main
from thrifty_core.fleet.fleet_metrics import rohe

N, M, STEPS = 4, 2, 30
POLICIES = ("fifo", "fleet-thrifty", "cur", "random")


def _events(folder: Path, policy: str) -> list[dict]:
    with gzip.open(folder / f"events-{policy}.jsonl.gz", "rt", encoding="utf-8") as fh:
        return [json.loads(line) for line in fh]


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "out"
    args = ["fleet-bench", "--robots", str(N), "--operators", str(M), "--steps", str(STEPS)]
    rc = main([*args, "--task", "fake", "--policies", ",".join(POLICIES), "--out", str(out), "--seed", "3"])
    assert rc == 0
    return out


def test_fleet_bench_writes_one_row_per_policy_and_a_plot(bench, capsys):
    rows = list(csv.DictReader((bench / "metrics.csv").open(encoding="utf-8")))
    assert [r["policy"] for r in rows] == list(POLICIES)
    assert list(rows[0]) == [
        "policy",
        "successes",
        "violations",
        "human_actions",
        "idle_s",
        "operator_busy",
        "rohe",
    ]
    assert (bench / "metrics.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cfg = json.loads((bench / "config.json").read_text())
    assert cfg["robots"] == N and cfg["operators"] == M and set(cfg["fleet_steps_per_s"]) == set(POLICIES)


@pytest.mark.parametrize("policy", POLICIES)
def test_the_metrics_agree_with_the_recorded_events(bench, policy):
    (row,) = [
        r for r in csv.DictReader((bench / "metrics.csv").open(encoding="utf-8")) if r["policy"] == policy
    ]
    events = _events(bench, policy)
    of = lambda t: [e for e in events if e["type"] == t]  # noqa: E731 - a local shorthand
    human, successes, violations = int(row["human_actions"]), int(row["successes"]), int(row["violations"])
    assert human == len(of("human_action")) > 0
    assert successes == len(of("success"))
    assert violations == len(of("constraint_violation"))
    assert of("condition_end")[0]["steps"] == STEPS
    busy = float(row["operator_busy"])
    assert 0.0 <= busy <= 1.0
    pairs = round(busy * M * STEPS)  # (operator, robot) pairs summed over the fleet steps
    assert abs(pairs - busy * M * STEPS) < 1e-2
    assert float(row["rohe"]) == pytest.approx(rohe(successes, pairs, robots=N, operators=M), abs=1e-6)
    assert float(row["rohe"]) == pytest.approx((M / N) * successes / (1 + pairs), abs=1e-6)
    # an operator gives at most one action per fleet step, only to the robot they hold
    assert human <= pairs <= M * STEPS
    assert len({(e["robot"], e["fleet_step"]) for e in of("human_action")}) == human
    # every served robot had its operator for at least one counted step (but the last step's)
    assert pairs >= len([e for e in of("help_served") if e["fleet_step"] < STEPS])
    assert {e["operator"] for e in of("help_served")} <= set(range(M))
    idle_steps = float(row["idle_s"]) / 0.55
    assert idle_steps == pytest.approx(round(idle_steps)) and 0 <= idle_steps <= N * STEPS


def test_the_policies_differ_and_fifo_never_preempts(bench):
    assert not [e for e in _events(bench, "fifo") if e["type"] == "help_ended" and e["how"] == "preempted"]
    preempted = sum(
        1
        for p in POLICIES[1:]
        for e in _events(bench, p)
        if e["type"] == "help_ended" and e["how"] == "preempted"
    )
    allocated = sum(
        1 for p in POLICIES[1:] for e in _events(bench, p) if e["type"] == "help_served" and e["reason"] == p
    )
    assert preempted + allocated > 0  # the preemptive policies move operators / pick robots themselves
    rows = list(csv.DictReader((bench / "metrics.csv").open(encoding="utf-8")))
    assert sum(int(r["violations"]) for r in rows) > 0  # the constraint path ran (fake task noise)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--robots", "3", "--operators", "4"], "more than robots"),
        (["--robots", "3", "--operators", "0"], "operators must be >= 1"),
        (["--robots", "33", "--operators", "2"], "configured maximum of 32"),
        (["--robots", "3", "--operators", "1", "--policies", "fifo,lifo"], "unknown allocation 'lifo'"),
        (["--robots", "3", "--operators", "1", "--policies", "cur,cur"], "twice"),
        (["--robots", "3", "--operators", "1", "--policies", ","], "at least one"),
        (["--robots", "3", "--operators", "1", "--steps", "0"], "--steps"),
        (["--robots", "3", "--operators", "1", "--reaction-s", "-1"], "--reaction-s"),
        (["--robots", "3", "--operators", "1", "--task", "cube"], "--task"),
        (["--robots", "3", "--operators", "1", "--checkpoint", "/nonexistent/ckpt"], "no such folder"),
        (["--robots", "3", "--operators", "1", "--checkpoint", __file__], "not a folder"),
        # the cache the peg policy would be prepared into: checked before the preparation
        (["--robots", "3", "--operators", "1", "--task", "peg", "--cache", "/proc/thrifty-c"], "--cache"),
        (["--robots", "3", "--operators", "1", "--task", "peg", "--cache", __file__], "--cache"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_is_created(tmp_path, capsys, args, match):
    out = tmp_path / "new" / "out"
    rc = main(
        ["fleet-bench", *args, "--task", "fake", "--out", str(out)]
        if "--task" not in args
        else ["fleet-bench", *args, "--out", str(out)]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and match in err and "\n" not in err
    assert not (tmp_path / "new").exists()


def test_an_out_folder_that_holds_something_else_is_refused(tmp_path, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc = main(
        [
            "fleet-bench",
            "--robots",
            "2",
            "--operators",
            "1",
            "--task",
            "fake",
            "--steps",
            "3",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and str(out.name) in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_a_seeded_run_is_reproducible(bench, tmp_path):
    """The workers answer in any order; the backend hands the replies over in robot order."""
    out = tmp_path / "again"
    args = ["fleet-bench", "--robots", str(N), "--operators", str(M), "--steps", str(STEPS), "--task", "fake"]
    assert main([*args, "--policies", "cur,fifo", "--out", str(out), "--seed", "3"]) == 0
    before = {r["policy"]: r for r in csv.DictReader((bench / "metrics.csv").open(encoding="utf-8"))}
    after = {r["policy"]: r for r in csv.DictReader((out / "metrics.csv").open(encoding="utf-8"))}
    assert after == {p: before[p] for p in ("cur", "fifo")}
    clock = {"t_mono", "wait_s", "duration_s", "first_action_delay_s"}  # wall-clock durations differ
    strip = lambda evs: [{k: v for k, v in e.items() if k not in clock} for e in evs]  # noqa: E731 - local
    assert strip(_events(out, "fifo")) == strip(_events(bench, "fifo"))
