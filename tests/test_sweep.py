"""`thrifty-study sweep`: a grid of resumable experiments on a local Ray, and its bad input."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from thrifty_core.sweep import OVERRIDE_KEYS, load_sweep

TINY = {
    "online_steps": 50,
    "iteration_steps": 25,
    "demos": 2,
    "eval_episodes": 2,
    "q_rollouts": 1,
    "policy_steps": 20,
    "q_steps": 20,
    "horizon": 30,
    "exec_episodes": 1,
}


def write_config(
    path: Path, *, tasks=("peg",), algorithms=("thrifty",), seeds=(0,), out="grid", overrides=None, extra=""
) -> Path:
    ov = TINY if overrides is None else overrides
    lines = [
        "[sweep]",
        f"tasks = {json.dumps(list(tasks))}",
        f"algorithms = {json.dumps(list(algorithms))}",
        f"seeds = {json.dumps(list(seeds))}",
        f"out = {json.dumps(out)}",
        "",
        "[overrides]",
    ]
    lines += [f"{k} = {json.dumps(v)}" for k, v in ov.items()]
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


def snapshot(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def refused(capsys, args: list[str]) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("thrifty-study: error: "), err
    return lines[0]


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        ({"algorithms": ["thrifty", "thrify"]}, "unknown algorithm 'thrify'"),
        ({"tasks": ["peg", "nut"]}, "unknown task 'nut'"),
        ({"overrides": {"online_step": 10}}, "unknown key 'online_step'"),
        ({"overrides": {"online-steps": 10}}, "did you mean 'online_steps'"),
        ({"overrides": {"eval_episodes": "ten"}}, "eval_episodes must be int"),
        ({"overrides": {"eval_episodes": 0}}, "eval_episodes must be >= 1"),
        ({"seeds": []}, "seeds is empty"),
        ({"seeds": [0, 0]}, "lists a seed twice"),
        ({"algorithms": []}, "algorithms is empty"),
        ({"extra": "[sweeps]\nx = 1\n"}, "unknown table or key 'sweeps'"),
    ],
)
def test_bad_configs_are_refused_with_one_line_and_nothing_made(tmp_path, capsys, kwargs, expected):
    cfg = write_config(tmp_path / "sweep.toml", **kwargs)
    before = snapshot(tmp_path)
    line = refused(capsys, ["sweep", str(cfg)])
    assert expected in line and "sweep.toml" in line
    assert snapshot(tmp_path) == before  # no out folder, no Ray


def test_an_unreachable_address_fails_fast_before_anything_is_made(tmp_path, capsys):
    cfg = write_config(tmp_path / "sweep.toml")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    line = refused(capsys, ["sweep", str(cfg), "--address", f"127.0.0.1:{port}"])
    assert f"--address 127.0.0.1:{port}: cannot reach a Ray cluster there" in line
    line = refused(capsys, ["sweep", str(cfg), "--address", "nohostport"])
    assert "give HOST:PORT" in line
    assert snapshot(tmp_path) == ["sweep.toml"]


def test_an_out_folder_with_runs_of_another_config_is_refused(tmp_path, capsys):
    cfg = write_config(tmp_path / "sweep.toml")
    run = tmp_path / "grid" / "peg-thrifty-seed0"
    run.mkdir(parents=True)
    from dataclasses import asdict

    from thrifty_core.experiment import ExperimentConfig

    (run / "config.json").write_text(
        json.dumps(asdict(ExperimentConfig(algo="thrifty", **{**TINY, "demos": 3})))
    )
    before = snapshot(tmp_path)
    line = refused(capsys, ["sweep", str(cfg)])
    assert snapshot(tmp_path) == before
    assert "holds runs of another config: peg-thrifty-seed0 differs in demos" in line
    # a run folder that is no cell of this grid, and a stray file, are refused too
    (run / "config.json").unlink()
    run.rmdir()
    other = tmp_path / "grid" / "peg-bc-seed7"
    other.mkdir()
    (other / "config.json").write_text("{}")
    assert "not part of this sweep (peg-bc-seed7)" in refused(capsys, ["sweep", str(cfg)])
    assert snapshot(tmp_path / "grid") == ["peg-bc-seed7", "peg-bc-seed7/config.json"]  # nothing added


def test_paths_are_relative_to_the_config_and_overrides_are_experiment_options(tmp_path):
    (tmp_path / "demos.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n")
    cfg = load_sweep(
        write_config(
            tmp_path / "sweep.toml",
            algorithms=["thrifty", "bc"],
            seeds=[3, 4],
            overrides={"demos_file": "demos.hdf5", "alpha_h": 0.02},
        )
    )
    assert cfg.out == tmp_path / "grid"
    names = [c.name for c in cfg.cells()]
    assert names == ["peg-thrifty-seed3", "peg-thrifty-seed4", "peg-bc-seed3", "peg-bc-seed4"]
    c = cfg.cells()[1].config
    assert (c.algo, c.seed, c.alpha_h, c.demos_file) == ("thrifty", 4, 0.02, str(tmp_path / "demos.hdf5"))
    assert {"online_steps", "eval_episodes", "q_rollouts", "horizon", "demos_file"} <= set(OVERRIDE_KEYS)
    assert not {"algo", "task", "seed"} & set(OVERRIDE_KEYS)


QUICK = {
    "online_steps": 20,
    "iteration_steps": 20,
    "demos": 2,
    "eval_episodes": 1,
    "q_rollouts": 1,
    "policy_steps": 5,
    "q_steps": 5,
    "horizon": 20,
    "exec_episodes": 1,
}


def run_sweep_cli(cfg: Path, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "sweep", str(cfg)],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        cwd=cwd,
        timeout=600,
    )


def test_a_tiny_grid_on_local_ray_reports_a_failed_run_and_skips_finished_ones(tmp_path):
    """Two runs on a local Ray: BC needs 1.5x the demos file's 2 demos and fails, ThriftyDAgger
    finishes; the failure does not stop it. Without the failed run, a re-run skips the finished
    one (no Ray) and prints the table."""
    pytest.importorskip("ray")
    from thrifty_core.demos import write_demos

    write_demos(tmp_path / "demos.hdf5", "peg", 2, mode="continuous")
    cfg = write_config(
        tmp_path / "sweep.toml", algorithms=["thrifty", "bc"], overrides={**QUICK, "demos_file": "demos.hdf5"}
    )
    first = run_sweep_cli(cfg, tmp_path)
    grid = tmp_path / "grid"
    assert first.returncode == 1, first.stderr
    assert f"FAILED {grid / 'peg-bc-seed0'}: ThriftyError:" in first.stderr
    assert "has 2 successful demos; 3 needed" in first.stderr
    assert "thrifty-study: 1 run(s) failed; first: " in first.stderr
    summary = json.loads((grid / "peg-thrifty-seed0" / "summary.json").read_text())
    assert summary["phase"] == "complete" and summary["auto_episodes"] == 1 and summary["online_steps"] >= 20
    assert "| Ours: ThriftyDAgger (" in first.stdout and "Behavior Cloning" not in first.stdout
    assert "1 of 2 runs finished (0 before this sweep), 1 failed" in first.stdout
    assert "has 2 successful demos" in (grid / "logs" / "peg-bc-seed0.log").read_text()
    assert "| Ours: ThriftyDAgger (" in (grid / "table.md").read_text()
    state = (grid / "peg-thrifty-seed0" / "state.json").read_text()

    shutil.rmtree(grid / "peg-bc-seed0")
    write_config(
        tmp_path / "sweep.toml", algorithms=["thrifty"], overrides={**QUICK, "demos_file": "demos.hdf5"}
    )
    second = run_sweep_cli(cfg, tmp_path)
    assert second.returncode == 0, second.stderr
    assert f"skip {grid / 'peg-thrifty-seed0'} (finished)" in second.stderr and "on Ray" not in second.stderr
    assert (grid / "peg-thrifty-seed0" / "state.json").read_text() == state  # not run again
    assert "1 of 1 runs finished (1 before this sweep), 0 failed" in second.stdout
    assert "| Ours: ThriftyDAgger (" in second.stdout


@pytest.mark.slow
def test_a_failed_run_succeeds_on_a_re_run_while_the_finished_one_is_skipped(tmp_path):
    """As above on a local Ray, then with 3 demos in the file the re-run finishes BC and skips
    ThriftyDAgger; the table holds both."""
    pytest.importorskip("ray")
    from thrifty_core.demos import write_demos

    demos = tmp_path / "demos.hdf5"
    write_demos(demos, "peg", 2, mode="continuous")
    cfg = write_config(
        tmp_path / "sweep.toml", algorithms=["thrifty", "bc"], overrides={**TINY, "demos_file": "demos.hdf5"}
    )
    first = run_sweep_cli(cfg, tmp_path)
    grid = tmp_path / "grid"
    assert first.returncode == 1, first.stderr
    assert f"FAILED {grid / 'peg-bc-seed0'}: ThriftyError:" in first.stderr
    thrifty_state = (grid / "peg-thrifty-seed0" / "state.json").read_text()

    write_demos(demos, "peg", 3, mode="continuous", overwrite=True)
    second = run_sweep_cli(cfg, tmp_path)
    assert second.returncode == 0, second.stderr
    assert f"skip {grid / 'peg-thrifty-seed0'} (finished)" in second.stderr
    assert (grid / "peg-thrifty-seed0" / "state.json").read_text() == thrifty_state  # not run again
    bc = json.loads((grid / "peg-bc-seed0" / "summary.json").read_text())
    assert bc["algo"] == "bc" and bc["auto_episodes"] == 2
    table = (grid / "table.md").read_text()
    assert "| Behavior Cloning (" in table and "| Ours: ThriftyDAgger (" in table
    assert (grid / "table.csv").read_text().count("\n") == 3  # header + 2 rows
    assert "2 of 2 runs finished (1 before this sweep), 0 failed" in second.stdout


HEAD = """
import sys, time, ray
ctx = ray.init(num_cpus=2, include_dashboard=False)
print(ctx.address_info["gcs_address"], flush=True)
time.sleep(600)
"""


@pytest.mark.slow
def test_a_grid_runs_on_an_existing_ray_cluster(tmp_path):
    """--address: the runs go to a Ray cluster that another process started (and keeps)."""
    pytest.importorskip("ray")
    from thrifty_core.demos import write_demos

    write_demos(tmp_path / "demos.hdf5", "peg", 3, mode="continuous")
    cfg = write_config(
        tmp_path / "sweep.toml",
        algorithms=["bc"],
        seeds=[0, 1],
        overrides={**QUICK, "demos_file": "demos.hdf5"},
    )
    head = subprocess.Popen(
        [sys.executable, "-c", HEAD], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        address = head.stdout.readline().strip()
        assert ":" in address, address
        res = subprocess.run(
            [sys.executable, "-m", "app.cli", "sweep", str(cfg), "--address", address],
            capture_output=True,
            text=True,
            cwd=tmp_path,
            timeout=600,
        )
        assert res.returncode == 0, res.stderr
        assert "2 of 2 runs finished (0 before this sweep), 0 failed" in res.stdout
        for seed in (0, 1):
            s = json.loads((tmp_path / "grid" / f"peg-bc-seed{seed}" / "summary.json").read_text())
            assert (s["algo"], s["seed"], s["auto_episodes"]) == ("bc", seed, 1)
        assert head.poll() is None  # the cluster is still up: the sweep did not stop it
    finally:
        head.terminate()
        head.wait(timeout=60)


# ---------------------------------------------------------------------------- [fleet] grids


def write_fleet_config(
    path: Path,
    *,
    task="fake",
    robots=(2, 3),
    operators=(1, 2),
    policies=("fifo", "cur"),
    steps=20,
    out="fgrid",
    extra="",
) -> Path:
    lines = [
        "[fleet]",
        f"task = {json.dumps(task)}",
        f"robots = {json.dumps(list(robots))}",
        f"operators = {json.dumps(list(operators))}",
        f"policies = {json.dumps(list(policies))}",
        f"steps = {json.dumps(steps)}",
        f"out = {json.dumps(out)}",
    ]
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        ({"robots": [2], "operators": [1, 3]}, "run fake-n2-m3-seed0: operators = 3 is more than robots = 2"),
        ({"operators": [0, 1]}, "[fleet] operators must be >= 1, got 0"),
        ({"robots": [33]}, "run fake-n33-m1-seed0: robots = 33 is above the configured maximum of 32"),
        ({"policies": ["fifo", "lifo"]}, "unknown allocation 'lifo'"),
        ({"policies": ["cur", "cur"]}, "[fleet] policies lists a name twice"),
        ({"policies": []}, "[fleet] policies is empty"),
        ({"robots": [2, 2]}, "[fleet] robots lists a value twice"),
        ({"robots": "4"}, "[fleet] robots must be a list of integers"),
        ({"task": "cube"}, "[fleet] task: 'cube'; choose one of peg, stack, fake"),
        ({"steps": 0}, "[fleet] steps must be an integer >= 1, got 0"),
        ({"extra": "reaction_s = -1\n"}, "[fleet] reaction_s must be a number of seconds >= 0"),
        ({"extra": "hard_reset_steps = -2\n"}, "[fleet] hard_reset_steps must be an integer >= 0"),
        ({"extra": "robot = 3\n"}, "[fleet] unknown key 'robot'"),
        ({"extra": 'checkpoint = "ckpt"\n'}, "the fake task has its own scripted policy"),
        ({"task": "peg", "extra": 'checkpoint = "ckpt"\n'}, "ckpt: no such folder"),
        ({"extra": "[sweep]\nseeds = [0]\n"}, "unknown table or key 'sweep' next to [fleet]"),
    ],
)
def test_bad_fleet_configs_are_refused_with_one_line_and_nothing_made(tmp_path, capsys, kwargs, expected):
    cfg = write_fleet_config(tmp_path / "fleet.toml", **kwargs)
    before = snapshot(tmp_path)
    line = refused(capsys, ["sweep", str(cfg)])
    assert expected in line and "fleet.toml" in line
    assert snapshot(tmp_path) == before  # no out folder, no Ray, no policy prepared


def test_a_fleet_grid_has_a_cell_per_robots_operators_and_seed(tmp_path):
    cfg = load_sweep(write_fleet_config(tmp_path / "fleet.toml", extra="seeds = [1, 2]\nreaction_s = 0.5\n"))
    names = [c.name for c in cfg.cells()]
    assert names == [f"fake-n{n}-m{m}-seed{s}" for n in (2, 3) for m in (1, 2) for s in (1, 2)]
    c = cfg.cells()[-1]
    assert c.folder == tmp_path / "fgrid" / "fake-n3-m2-seed2"
    assert (c.config.robots, c.config.operators, c.config.seed, c.config.policies) == (
        3,
        2,
        2,
        ("fifo", "cur"),
    )
    assert (c.config.reaction_s, c.config.min_intervention_steps, c.config.hard_reset_steps) == (0.5, 3, 5)


def test_a_fleet_out_folder_with_other_runs_is_refused_and_leftovers_are_allowed(tmp_path, capsys):
    from thrifty_core.sweep import check_fleet_out

    cfg_path = write_fleet_config(tmp_path / "fleet.toml")
    grid = tmp_path / "fgrid"
    cell = grid / "fake-n2-m1-seed0"
    cell.mkdir(parents=True)
    (grid / ".fake-n2-m1-seed0.tmp-abc123").mkdir()  # an interrupted cell's temp folder
    (cell / "config.json").write_text(
        json.dumps({**load_sweep(cfg_path).cells()[0].settings(), "fleet_steps_per_s": {}})
    )
    finished, todo = check_fleet_out(load_sweep(cfg_path))
    assert not finished and len(todo) == 4  # no metrics.csv: not finished
    (cell / "config.json").write_text(json.dumps({**load_sweep(cfg_path).cells()[0].settings(), "steps": 21}))
    before = snapshot(tmp_path)
    line = refused(capsys, ["sweep", str(cfg_path)])
    assert "holds runs of another config: fake-n2-m1-seed0 differs in steps" in line
    (cell / "config.json").unlink()
    (grid / "notes.txt").write_text("mine")
    assert "not part of this sweep (notes.txt)" in refused(capsys, ["sweep", str(cfg_path)])
    assert snapshot(tmp_path) == sorted(
        [p for p in before if not p.endswith("config.json")] + ["fgrid/notes.txt"]
    )


def test_a_fleet_grid_on_local_ray_writes_a_folder_per_cell_and_one_table(tmp_path):
    """Two fake-task fleet-bench runs (N = 3, M in {1, 2}) as Ray tasks: each cell's folder is a
    fleet-bench folder, the combined table has its rows; a re-run skips them (no Ray). The grid's
    product over N, M and seeds is tested above without Ray."""
    pytest.importorskip("ray")
    import csv

    cfg = write_fleet_config(tmp_path / "fleet.toml", robots=[3])
    first = run_sweep_cli(cfg, tmp_path)
    assert first.returncode == 0, first.stderr
    assert "sweep: 2 fleet-bench run(s) on Ray (0 finished before)" in first.stderr
    assert "2 of 2 fleet-bench runs finished (0 before this sweep), 0 failed" in first.stdout
    grid = tmp_path / "fgrid"
    table = list(csv.DictReader((grid / "table.csv").open(encoding="utf-8")))
    assert [(r["robots"], r["operators"], r["policy"]) for r in table] == [
        (str(n), str(m), p) for n in (3,) for m in (1, 2) for p in ("fifo", "cur")
    ]
    for n in (3,):
        for m in (1, 2):
            folder = grid / f"fake-n{n}-m{m}-seed0"
            meta = json.loads((folder / "config.json").read_text())
            assert (meta["robots"], meta["operators"], meta["steps"], meta["task"]) == (n, m, 20, "fake")
            rows = list(csv.DictReader((folder / "metrics.csv").open(encoding="utf-8")))
            assert [r["policy"] for r in rows] == ["fifo", "cur"]
            assert (folder / "metrics.png").is_file() and (folder / "events-cur.jsonl.gz").is_file()
            mine = [
                {k: v for k, v in r.items() if k not in ("cell", "task", "robots", "operators", "seed")}
                for r in table
                if r["cell"] == folder.name
            ]
            assert [{k: v for k, v in r.items() if k != "fleet_steps_per_s"} for r in mine] == rows
            assert [float(r["fleet_steps_per_s"]) for r in mine] == [
                meta["fleet_steps_per_s"][p] for p in ("fifo", "cur")
            ]
            assert all(0 <= float(r["operator_busy"]) <= 1 for r in rows)
            assert sum(int(r["human_actions"]) for r in rows) > 0
    assert "| fake | 3 | 2 | 0 | cur |" in first.stdout
    assert (grid / "logs" / "fake-n3-m2-seed0.log").read_text().count("done fake-n3-m2-seed0") == 1

    second = run_sweep_cli(cfg, tmp_path)
    assert second.returncode == 0, second.stderr
    assert f"skip {grid / 'fake-n3-m1-seed0'} (finished)" in second.stderr and "on Ray" not in second.stderr
    assert "2 of 2 fleet-bench runs finished (2 before this sweep), 0 failed" in second.stdout
    assert list(csv.DictReader((grid / "table.csv").open(encoding="utf-8"))) == table


NICENESS = """
import os, sys
sys.path.insert(0, sys.argv[1])
import ray
from thrifty_core.sweep import _init_ray
_init_ray(None, 1)

@ray.remote
def niceness():
    return os.nice(0)

print(os.nice(0), ray.get(niceness.remote()), flush=True)
ray.shutdown()
"""


def test_the_local_ray_runs_its_workers_at_the_sweeps_own_priority(tmp_path):
    """Ray's default starts workers 15 niceness levels below the driver: a sweep's runs beside a
    test run or another run got ~17 % of a core each (2026-12-17). The sweep's local Ray now
    runs them at the sweep's own niceness (here `nice -n 3`: 3, not 18)."""
    pytest.importorskip("ray")
    script = tmp_path / "niceness.py"
    script.write_text(NICENESS)
    out = subprocess.run(
        ["nice", "-n", "3", sys.executable, str(script), str(Path(__file__).resolve().parents[1])],
        capture_output=True,
        text=True,
        timeout=180,
        env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0"),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    driver, worker = (int(v) for v in out.stdout.split()[-2:])
    assert driver == min(19, os.nice(0) + 3) and worker == driver, out.stdout
