"""``thrifty-study fleet-bench``: the headless N-robot, M-operator benchmark (thrifty_core/fleet/bench.py)
with a robot policy, the scripted supervisor as the operators, and an output folder.

The robot policy: ``--checkpoint DIR`` (a saved robot-gated agent, e.g. a prepared ThriftyDAgger
checkpoint), or for ``peg``/``stack`` a small ThriftyDAgger agent prepared from scripted key-press
demos by ``app/prepare.py`` and cached in ``--cache`` (the same cache as ``serve``), or for the
``fake`` task its scripted gated policy (no learning, no simulator; tests and machinery
benchmarks).

Everything is checked before anything runs or is written; the folder is written under a temp
name and renamed at the end (``study/outdir.py``): ``metrics.csv``, ``metrics.png``,
``config.json`` and, per policy, ``events-<policy>.jsonl.gz`` (every event without its arrays).
"""

from __future__ import annotations

import gzip
import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from thrifty_core.errors import ThriftyError
from thrifty_core.fleet.bench import (
    METRIC_COLUMNS,
    BenchConfig,
    PolicyResult,
    metrics_csv,
    plot_metrics,
    reaction_steps,
)

STUDY_TASK_OPTIONS = {"action_scale": 2.0, "noise_std": 0.1414}  # the user study's settings
FAKE_TASK_OPTIONS = {"noise_std": 1.5, "horizon": 40}


def parse_policies(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def check_out(out: Path, overwrite: bool) -> None:
    from study.outdir import check_output_folder

    check_output_folder(out, overwrite=overwrite, kind="fleet-bench")


def _robot_policy(task: str, checkpoint: Path | None, cache: Path | None, seed: int, log: Any):
    """(controller, task options) for the run."""
    if task == "fake":
        if checkpoint is not None:
            raise ThriftyError("--checkpoint: the fake task has its own scripted policy")
        from thrifty_core.tasks.line import LineController

        return LineController(), dict(FAKE_TASK_OPTIONS)
    from thrifty_core.agent_controller import AgentController

    if checkpoint is not None:
        from thrifty_core.learning.checkpoint import load_agent

        agent = load_agent(checkpoint)
        opts = dict(STUDY_TASK_OPTIONS)
    else:
        from app.prepare import prepare

        cfg = small_agent_config(task, seed)
        log(f"preparing a small ThriftyDAgger policy for {task} (cached under {cache or 'cache/'}) ...")
        agent = prepare(cfg, cache_dir=cache).load_agent("thrifty")
        opts = cfg.task_options()
    if not agent.spec.robot_gated:
        raise ThriftyError(
            f"--checkpoint {checkpoint}: {agent.spec.name} is human-gated; fleet-bench needs a robot-gated agent"
        )
    return AgentController(agent, learn=False), opts


def _supervisor_and_constraints(task: str, action_scale: float):
    if task == "fake":
        from thrifty_core.tasks.line import LineSupervisor, line_violation

        return LineSupervisor, line_violation
    from thrifty_core.supervisors import default_spec, make_supervisor
    from thrifty_core.tasks.constraints import CONSTRAINTS

    spec = default_spec(task, action_scale=action_scale)
    slices = spec.obs_slices()
    c = CONSTRAINTS[task]

    def constraints(obs: np.ndarray) -> str | None:
        return c.violation(obs, slices)

    return (lambda: make_supervisor(spec)), constraints


def _event_line(e: Any) -> str:
    def plain(v: Any) -> Any:
        if isinstance(v, (np.floating, np.integer, np.bool_)):
            return v.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    row = {"type": e.type, "robot": e.robot, "fleet_step": e.fleet_step, "t_mono": e.t_mono}
    row.update({k: plain(v) for k, v in e.data.items() if not isinstance(v, (dict, list, np.ndarray))})
    return json.dumps(row, sort_keys=True)


def write_results(out: Path, overwrite: bool, config: BenchConfig, results: list[PolicyResult]) -> None:
    from study.outdir import atomic_folder

    with atomic_folder(out, overwrite, kind="fleet-bench") as tmp:
        (tmp / "metrics.csv").write_text(metrics_csv(results), encoding="utf-8")
        meta = asdict(config)
        meta["policies"] = list(config.policies)
        meta["fleet_steps_per_s"] = {r.policy: round(r.steps_per_s, 2) for r in results}
        (tmp / "config.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        for r in results:
            with gzip.open(tmp / f"events-{r.policy}.jsonl.gz", "wt", encoding="utf-8") as fh:
                for e in r.events:
                    fh.write(_event_line(e) + "\n")
        title = f"{config.task}: N = {config.robots} robots, M = {config.operators} operators, {config.steps} fleet steps"
        plot_metrics(results, tmp / "metrics.png", title)


def fleet_bench(
    *,
    robots: int,
    operators: int,
    policies: str,
    steps: int,
    out: Path,
    task: str = "peg",
    seed: int = 0,
    reaction_s: float = 1.1,
    min_intervention_steps: int = 3,
    hard_reset_steps: int = 5,
    checkpoint: Path | None = None,
    cache: Path | None = None,
    overwrite: bool = False,
    log: Any = print,
) -> list[PolicyResult]:
    from thrifty_core.fleet.bench import run_bench

    config = BenchConfig(
        robots=robots,
        operators=operators,
        policies=parse_policies(policies),
        steps=steps,
        task=task,
        seed=seed,
        reaction_s=reaction_s,
        min_intervention_steps=min_intervention_steps,
        hard_reset_steps=hard_reset_steps,
    )
    config.validate()  # every flag and the out folder before any work
    if seed < 0:
        raise ThriftyError(f"--seed must be >= 0, got {seed}")
    if checkpoint is not None and not checkpoint.is_dir():
        what = "not a folder (a checkpoint is a folder)" if checkpoint.exists() else "no such folder"
        raise ThriftyError(f"--checkpoint {checkpoint}: {what}")
    check_out(out, overwrite)
    if checkpoint is None and task != "fake":  # the policy is prepared into the cache
        from app.prepare import default_cache_dir
        from thrifty_core.outpaths import check_output_dir

        check_output_dir(cache if cache is not None else default_cache_dir(), flag="--cache")
    controller, opts = _robot_policy(task, checkpoint, cache, seed, log)
    config = BenchConfig(**{**asdict(config), "policies": config.policies, "task_options": opts})
    make_sup, constraints = _supervisor_and_constraints(task, float(opts.get("action_scale", 1.0)))
    results = run_bench(config, controller, make_sup, constraints, log=log)
    write_results(out, overwrite, config, results)
    return results


def print_table(results: list[PolicyResult], reaction: float) -> str:
    step_s = results[0].step_s
    cols = ("policy", "successes", "violations", "human_actions", "idle_s", "operator_busy", "rohe")
    lines = ["| " + " | ".join(cols) + " | fleet steps/s |", "|" + "---|" * (len(cols) + 1)]
    for r in results:
        row = r.row()
        lines.append("| " + " | ".join(str(row[c]) for c in cols) + f" | {r.steps_per_s:.1f} |")
    lines.append(
        f"(reaction time {reaction} s = {reaction_steps(reaction, step_s)} fleet steps of {step_s:.2f} s)"
    )
    return "\n".join(lines)


# ---------------------------------------------------------------------------- sweeps of N x M

SWEEP_COLUMNS = ("cell", "task", "robots", "operators", "seed", *METRIC_COLUMNS, "fleet_steps_per_s")


def small_agent_config(task: str, seed: int) -> Any:
    """The small ThriftyDAgger agent fleet-bench prepares when no --checkpoint is given: 6
    scripted key-press demos, 400 gradient steps per network, 2 Q-risk rollouts (app.prepare)."""
    from app.prepare import PrepareConfig

    return PrepareConfig(
        task=task,
        seed=seed,
        algorithms=("thrifty",),
        workers=2,
        demos=6,
        q_rollouts=2,
        policy_steps=400,
        q_steps=400,
    )


def prepare_small_agent(task: str, seed: int, cache: Path | None, log: Any) -> Path:
    """The small agent for ``task`` prepared (or found in the cache); its checkpoint folder."""
    from app.prepare import prepare

    log(f"preparing a small ThriftyDAgger policy for {task} (cached under {cache or 'cache/'}) ...")
    return prepare(small_agent_config(task, seed), cache_dir=cache).agents["thrifty"]


def run_fleet_cell(
    name: str, folder: str, settings: dict[str, Any], log_path: str, checkpoint: str | None
) -> dict[str, Any]:
    """One cell of a fleet grid (in a Ray worker): a fleet-bench run into ``folder``, its log in
    ``log_path``; never raises (a failure is returned)."""
    import shutil
    import time

    t0 = time.time()
    result: dict[str, Any] = {"name": name, "folder": folder, "ok": False, "error": None}
    try:
        if (
            checkpoint is not None
        ):  # a learned policy: one torch thread per cell, as the workers use the cores
            import torch

            torch.set_num_threads(1)
        out = Path(folder)
        for stale in out.parent.glob(f".{name}.tmp-*"):  # left by an interrupted run of this cell
            shutil.rmtree(stale, ignore_errors=True)
        with open(log_path, "a", encoding="utf-8") as logf:

            def log(msg: str) -> None:
                logf.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
                logf.flush()

            log(f"start {name} in {folder}")
            try:
                fleet_bench(
                    robots=settings["robots"],
                    operators=settings["operators"],
                    policies=",".join(settings["policies"]),
                    steps=settings["steps"],
                    out=out,
                    task=settings["task"],
                    seed=settings["seed"],
                    reaction_s=settings["reaction_s"],
                    min_intervention_steps=settings["min_intervention_steps"],
                    hard_reset_steps=settings["hard_reset_steps"],
                    checkpoint=None if checkpoint is None else Path(checkpoint),
                    log=log,
                )
            except BaseException:
                import traceback

                logf.write(traceback.format_exc())
                raise
            log(f"done {name}")
        result["ok"] = True
    except BaseException as e:  # noqa: BLE001 - a failed cell is reported, the grid goes on
        result["error"] = " ".join(f"{type(e).__name__}: {e}".split())[:500]
    result["seconds"] = time.time() - t0
    return result


def fleet_table_rows(cells: list[Any]) -> list[dict[str, Any]]:
    """One row per (finished cell, policy), in grid order: the cell's metrics.csv and its fleet steps/s."""
    import csv

    rows = []
    for c in cells:
        meta = json.loads((c.folder / "config.json").read_text(encoding="utf-8"))
        speed = meta.get("fleet_steps_per_s", {})
        with (c.folder / "metrics.csv").open(encoding="utf-8", newline="") as fh:
            for r in csv.DictReader(fh):
                rows.append(
                    {
                        "cell": c.name,
                        "task": meta["task"],
                        "robots": meta["robots"],
                        "operators": meta["operators"],
                        "seed": meta["seed"],
                        **{k: r[k] for k in METRIC_COLUMNS},
                        "fleet_steps_per_s": speed.get(r["policy"], ""),
                    }
                )
    return rows


def fleet_table_markdown(rows: list[dict[str, Any]]) -> str:
    cols = SWEEP_COLUMNS[1:]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def fleet_table_csv(rows: list[dict[str, Any]]) -> str:
    lines = [",".join(SWEEP_COLUMNS)] + [",".join(str(r[c]) for c in SWEEP_COLUMNS) for r in rows]
    return "\n".join(lines) + "\n"


def run_fleet_sweep(
    cfg: Any,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    log: Any = print,
    bar: Any = None,
) -> Any:
    """Run a ``[fleet]`` grid's unfinished cells (thrifty_core.sweep.FleetSweepConfig) as Ray tasks.

    Before Ray starts: the out folder is checked, and for peg/stack without a ``checkpoint``
    the small policy is prepared once per seed (cached), so the cells only load it. Each cell
    asks Ray for min(N, the largest node's CPUs) CPUs, as its N simulator workers use them."""
    import time

    from thrifty_core.sweep import (
        SweepResult,
        _init_ray,
        begin_grid,
        check_fleet_out,
        collect_ready,
        ray_cpus_per_node,
        stop_ray,
    )

    t0 = time.time()
    finished, todo = begin_grid(cfg, check_fleet_out, address, log, bar)
    cells = cfg.cells()
    done_names = {c.name for c in finished}
    failed: list[tuple[str, str]] = []
    if todo:
        checkpoints: dict[int, str | None] = {}
        for seed in sorted({c.config.seed for c in todo}):
            if cfg.checkpoint is not None:
                checkpoints[seed] = str(cfg.checkpoint)
            elif cfg.task == "fake":
                checkpoints[seed] = None
            else:
                checkpoints[seed] = str(prepare_small_agent(cfg.task, seed, cfg.cache, log))
        cfg.out.mkdir(parents=True, exist_ok=True)
        (cfg.out / "logs").mkdir(exist_ok=True)
        (cfg.out / "sweep.json").write_text(json.dumps(cfg.record(), indent=2, sort_keys=True))
        _init_ray(address, num_cpus)
        import ray

        pending: dict[Any, Any] = {}
        try:
            per_node = ray_cpus_per_node()
            remote = ray.remote(max_calls=1, max_retries=0)(run_fleet_cell)
            for c in todo:
                ref = remote.options(num_cpus=max(1, min(c.config.robots, per_node))).remote(
                    c.name,
                    str(c.folder),
                    c.settings(),
                    str(cfg.out / "logs" / f"{c.name}.log"),
                    checkpoints[c.config.seed],
                )
                pending[ref] = c
            log(
                f"sweep: {len(todo)} fleet-bench run(s) on Ray ({len(finished)} finished before), "
                f"{int(ray.cluster_resources().get('CPU', 0))} CPU(s)"
            )
            while pending:
                collect_ready(ray, pending, done_names, failed, cfg.out / "logs", log, bar)
        finally:  # interrupted: stop what still runs (the next sweep runs those cells again)
            stop_ray(ray, pending)
    ok = [c for c in cells if c.name in done_names]
    table = ""
    if ok:
        rows = fleet_table_rows(ok)
        table = fleet_table_markdown(rows)
        (cfg.out / "table.md").write_text(table, encoding="utf-8")
        (cfg.out / "table.csv").write_text(fleet_table_csv(rows), encoding="utf-8")
    return SweepResult(
        [str(c.folder) for c in ok], [str(c.folder) for c in finished], failed, table, time.time() - t0
    )
