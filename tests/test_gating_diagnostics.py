"""bench/gating_diagnostics.py on a hand-made gate log: every number checked by hand."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIELDS = "iteration,episode,t,mode,ask_or_cede,reason,novelty,risk,delta_h,beta_h,delta_r,beta_r"


def _load():
    spec = importlib.util.spec_from_file_location(
        "gating_diagnostics", ROOT / "bench" / "gating_diagnostics.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(it, ep, t, mode, flag, reason, nov, risk, dh=0.1, bh=0.5):
    return f"{it},{ep},{t},{mode},{flag},{reason},{nov},{risk},{dh},{bh},0.2,0.4"


def _run(tmp_path: Path) -> Path:
    """Iteration 1: episode 0 asks at t=1 (early, novelty) and the supervisor drives to the end;
    episode 1 runs 6 robot steps, asks at t=6 (risk), then one human step cedes back.
    Execution: one episode, no ask."""
    run = tmp_path / "peg-thrifty-seed0"
    (run / "steps").mkdir(parents=True)
    it1 = [FIELDS]
    it1 += [_row(1, 0, 0, "robot", 0, "ok", 0.05, 0.3), _row(1, 0, 1, "robot", 1, "novelty", 0.2, 0.3)]
    it1 += [_row(1, 0, t, "human", 0, "hold", 0.1, 0.3) for t in range(2, 10)]
    it1 += [_row(1, 1, t, "robot", 0, "ok", 0.01, 0.6 if t == 3 else 0.2) for t in range(6)]
    it1 += [_row(1, 1, 6, "robot", 1, "risk", 0.01, 0.9), _row(1, 1, 7, "human", 1, "cede", 0.01, 0.2)]
    it1 += [_row(1, 1, t, "robot", 0, "ok", 0.01, 0.2) for t in range(8, 10)]
    (run / "steps" / "iter_1.csv").write_text("\n".join(it1) + "\n")
    ex = [FIELDS] + [_row(0, 0, t, "robot", 0, "ok", "", "nan") for t in range(4)]
    (run / "steps" / "exec.csv").write_text("\n".join(ex) + "\n")
    (run / "config.json").write_text(json.dumps({"algo": "thrifty"}))
    (run / "episodes.csv").write_text(
        "episode,human_actions,interventions,iteration,robot_actions,seed,steps,success,stage\n"
        "0,9,1,1,1,0,10,True,train\n1,2,1,1,8,1,10,True,train\n0,0,0,0,4,0,4,True,exec\n"
    )
    return run


def test_counts_rates_and_early_asks(tmp_path):
    gd = _load()
    d = gd.run_diagnostics(_run(tmp_path))
    t = d["train"]
    assert d["iter_1"] == t
    assert t["episodes"] == 2 and t["asks"] == 2 and t["asks_by_reason"] == {"novelty": 1, "risk": 1}
    assert t["robot_decisions"] == 2 + 9 and t["robot_actions"] == 9  # the asking rows are not robot actions
    assert t["asks_per_robot_action"] == pytest.approx(2 / 9)
    assert t["robot_decisions_over_delta_h"] == pytest.approx(1 / 11)  # the 0.2 at t=1
    assert t["robot_decisions_over_beta_h"] == pytest.approx(2 / 11)  # 0.6 at t=3 and 0.9 at t=6
    assert t["early_ask_episodes"] == 1 and t["early_ask_share"] == 0.5
    assert t["early_ask_episodes_human_share"] == pytest.approx(9 / 10)  # from episodes.csv
    assert t["asks_per_robot_action_without_early"] == pytest.approx(1 / 8)
    # first states: risk 0.3 (episode 0) and 0.2 (episode 1); robot-mode risks: 0.3 x2, 0.2 x7,
    # 0.6, 0.9 -> ranks 9/11 and 7/11
    assert t["start_risk_median"] == pytest.approx(0.25)
    assert t["start_risk_rank_median"] == pytest.approx(8 / 11)
    e = d["exec"]
    assert e["asks"] == 0 and e["robot_actions"] == 4 and e["robot_decisions_over_beta_h"] is None


def test_without_episodes_csv_the_rows_stand_in_and_the_tarball_reads_the_same(tmp_path):
    gd = _load()
    run = _run(tmp_path)
    (run / "episodes.csv").unlink()
    d = gd.run_diagnostics(run)
    assert d["train"]["early_ask_episodes_human_share"] == pytest.approx(8 / 10)  # 8 human rows
    with tarfile.open(run / "steps.tar.gz", "w:gz") as tar:
        tar.add(run / "steps", arcname="steps")
    for f in (run / "steps").iterdir():
        f.unlink()
    (run / "steps").rmdir()
    assert gd.run_diagnostics(run) == d
    early = gd.run_diagnostics(run, early=7)["train"]
    assert early["early_ask_episodes"] == 2 and early["asks_per_robot_action_without_early"] is None


def test_human_gated_runs_are_refused_in_one_line(tmp_path):
    run = _run(tmp_path)
    (run / "config.json").write_text(json.dumps({"algo": "hgdagger"}))
    p = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "gating_diagnostics.py"), str(run)],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 1 and p.stdout == "" and len(p.stderr.strip().splitlines()) == 1
    assert "hgdagger" in p.stderr and "episodes.csv" in p.stderr
