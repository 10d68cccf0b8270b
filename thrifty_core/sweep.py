"""A grid of experiments (algorithms x seeds x tasks, with shared overrides) run as Ray tasks.

The config is TOML (``thrifty-study sweep CONFIG.toml``)::

    [sweep]
    tasks = ["peg"]
    algorithms = ["thrifty", "hgdagger", "bc"]
    seeds = [0, 1, 2]
    out = "runs/sweep"            # relative paths are relative to this file's folder

    [overrides]                   # optional: `thrifty-study experiment` options, with underscores
    online_steps = 2000
    eval_episodes = 10
    demos_file = "runs/peg_demos45.hdf5"

Every cell is one resumable experiment folder (:class:`thrifty_core.experiment.Experiment`),
``OUT/<task>-<algo>-seed<seed>/``, with its log in ``OUT/logs/``. A re-run of the same config
skips finished runs and resumes interrupted ones; an ``OUT`` that holds anything else (a run
of another configuration, a foreign file) is refused before anything starts. A run that fails
is reported with its folder and error; the others go on. At the end the table of every
finished run is printed and written to ``OUT/table.md`` and ``OUT/table.csv``.

Everything up to :func:`run_sweep` is pure (no Ray): the config is read and checked, and
every cell's configuration validated, before Ray is imported or a folder is made.

A config with a ``[fleet]`` table instead is a grid of ``thrifty-study fleet-bench`` runs::

    [fleet]
    task = "peg"                  # peg, stack, fake
    robots = [10, 20]             # N
    operators = [2, 4]            # M (every M <= every N, else refused)
    policies = ["fifo", "fleet-thrifty", "cur", "random"]
    steps = 200
    out = "runs/fleet-sweep"      # one fleet-bench folder per cell: OUT/<task>-n<N>-m<M>-seed<S>/
    # optional: seeds = [0], reaction_s = 1.1, min_intervention_steps = 3, hard_reset_steps = 5,
    #           checkpoint = "DIR" (a robot-gated agent), cache = "DIR" (the prepared policy's cache)

Its cells (:class:`FleetCell`) are run by ``app/fleet_bench.py`` (:func:`app.fleet_bench.run_fleet_sweep`),
each a Ray task that asks for min(N, a node's CPUs) CPUs; a finished cell (its folder has
``metrics.csv`` and a ``config.json`` with the grid's settings) is skipped on a re-run, and one
combined table (a row per cell and policy) goes to ``OUT/table.md`` and ``OUT/table.csv``.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import sys
import time
import tomllib
import typing
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from thrifty_core.errors import ThriftyError
from thrifty_core.experiment import ExperimentConfig, stored_config_diff
from thrifty_core.outpaths import check_input_file

SWEEP_KEYS = ("tasks", "algorithms", "seeds", "out")
NOT_OPTIONS = {"algo", "task", "seed", "bc_demo_factor", "demo_mode"}
"""ExperimentConfig fields that are not overrides: the grid's axes, and settings `experiment` does not expose."""
OVERRIDE_KEYS = tuple(f.name for f in fields(ExperimentConfig) if f.name not in NOT_OPTIONS)
OWN_FILES = {"sweep.json", "table.md", "table.csv", "logs"}
"""What the sweep itself keeps in OUT next to the run folders."""
ADDRESS_TIMEOUT_S = 5.0


@dataclass
class Cell:
    """One run of the grid."""

    name: str
    folder: Path
    config: ExperimentConfig

    @property
    def finished(self) -> bool:
        try:
            state = json.loads((self.folder / "state.json").read_text())
        except (OSError, ValueError):
            return False
        return state.get("phase") == "complete" and (self.folder / "summary.json").is_file()


@dataclass
class SweepConfig:
    tasks: list[str]
    algorithms: list[str]
    seeds: list[int]
    out: Path
    overrides: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    def cells(self) -> list[Cell]:
        out = []
        for task in self.tasks:
            for algo in self.algorithms:
                for seed in self.seeds:
                    name = f"{task}-{algo}-seed{seed}"
                    cfg = ExperimentConfig(algo=algo, task=task, seed=seed, **self.overrides)
                    out.append(Cell(name, self.out / name, cfg))
        return out

    def record(self) -> dict[str, Any]:
        return {
            "tasks": self.tasks,
            "algorithms": self.algorithms,
            "seeds": self.seeds,
            "overrides": self.overrides,
        }


def _where(path: Path, key: str) -> str:
    return f"{path}: {key}"


def _string_list(raw: dict, key: str, path: Path, table: str = "sweep") -> list[str]:
    v = raw[key]
    where = _where(path, f"[{table}] {key}")
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise ThriftyError(f"{where} must be a list of names, got {v!r}")
    if not v:
        raise ThriftyError(f"{where} is empty; give at least one")
    if len(set(v)) != len(v):
        raise ThriftyError(f"{where} lists a name twice: {v!r}")
    return list(v)


def _check_override(path: Path, key: str, value: Any, hint: Any) -> Any:
    """``value`` has the type of ExperimentConfig's field ``key`` (``hint``)."""
    allowed = set(typing.get_args(hint)) or {hint}
    ok = False
    if int in allowed and isinstance(value, int) and not isinstance(value, bool):
        ok = True
    elif float in allowed and isinstance(value, (int, float)) and not isinstance(value, bool):
        ok = math.isfinite(value)
        value = float(value)
    elif str in allowed and isinstance(value, str):
        ok = True
    if not ok:
        want = " or ".join(sorted(t.__name__ for t in allowed if t is not type(None)))
        raise ThriftyError(f"{_where(path, '[overrides] ' + key)} must be {want}, got {value!r}")
    return value


def load_sweep(path: str | os.PathLike[str]) -> SweepConfig | FleetSweepConfig:
    """Read and check a sweep config; every cell's ExperimentConfig (or, for a ``[fleet]``
    config, every cell's fleet-bench configuration) is validated too."""
    path = check_input_file(path, str(path))
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ThriftyError(f"{path}: not valid TOML ({e})") from None
    except UnicodeDecodeError:
        raise ThriftyError(f"{path}: not a text (UTF-8) file") from None
    if "fleet" in raw:  # a grid of fleet-bench runs (N x M x seeds), not of experiments
        others = sorted(set(raw) - {"fleet"})
        if others:
            raise ThriftyError(
                f"{path}: unknown table or key {others[0]!r} next to [fleet]; "
                "a fleet sweep config has only the [fleet] table"
            )
        return load_fleet_sweep(path, raw["fleet"])
    extra = sorted(set(raw) - {"sweep", "overrides"})
    if extra:
        raise ThriftyError(
            f"{path}: unknown table or key {extra[0]!r}; a sweep config has [sweep] and [overrides]"
        )
    sw = raw.get("sweep")
    if not isinstance(sw, dict):
        raise ThriftyError(f"{path}: no [sweep] table (with {', '.join(SWEEP_KEYS)})")
    unknown = sorted(set(sw) - set(SWEEP_KEYS))
    if unknown:
        raise ThriftyError(
            f"{_where(path, '[sweep]')} unknown key {unknown[0]!r}; the keys are {', '.join(SWEEP_KEYS)}"
        )
    missing = [k for k in SWEEP_KEYS if k not in sw]
    if missing:
        raise ThriftyError(f"{_where(path, '[sweep]')} needs {', '.join(missing)}")
    from thrifty_core.learning.gating import ALGORITHM_NAMES
    from thrifty_core.tasks import TASK_NAMES

    tasks = _string_list(sw, "tasks", path)
    for t in tasks:
        if t not in TASK_NAMES:
            raise ThriftyError(
                f"{_where(path, '[sweep] tasks')}: unknown task {t!r}; choose from {', '.join(TASK_NAMES)}"
            )
    algos = _string_list(sw, "algorithms", path)
    for a in algos:
        if a not in ALGORITHM_NAMES:
            raise ThriftyError(
                f"{_where(path, '[sweep] algorithms')}: unknown algorithm {a!r}; "
                f"choose from {', '.join(ALGORITHM_NAMES)}"
            )
    seeds = sw["seeds"]
    if not isinstance(seeds, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise ThriftyError(f"{_where(path, '[sweep] seeds')} must be a list of integers, got {seeds!r}")
    if not seeds:
        raise ThriftyError(f"{_where(path, '[sweep] seeds')} is empty; give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ThriftyError(f"{_where(path, '[sweep] seeds')} lists a seed twice: {seeds!r}")
    if not isinstance(sw["out"], str) or not sw["out"].strip():
        raise ThriftyError(f"{_where(path, '[sweep] out')} must be a folder name, got {sw['out']!r}")
    base = path.resolve().parent
    out = Path(os.path.normpath(base / sw["out"]))
    ov = raw.get("overrides", {})
    if not isinstance(ov, dict):
        raise ThriftyError(f"{path}: overrides must be a table ([overrides])")
    hints = typing.get_type_hints(ExperimentConfig)
    overrides: dict[str, Any] = {}
    for key, value in ov.items():
        if key not in OVERRIDE_KEYS:
            near = (
                f" (did you mean {key.replace('-', '_')!r}?)"
                if key.replace("-", "_") in OVERRIDE_KEYS
                else ""
            )
            raise ThriftyError(
                f"{_where(path, '[overrides]')} unknown key {key!r}{near}; "
                f"the keys are {', '.join(OVERRIDE_KEYS)}"
            )
        overrides[key] = _check_override(path, key, value, hints[key])
    if "demos_file" in overrides:
        overrides["demos_file"] = os.path.normpath(base / overrides["demos_file"])
    cfg = SweepConfig(tasks, algos, list(seeds), out, overrides, source=path)
    for cell in cfg.cells():
        try:
            cell.config.validate()
        except ThriftyError as e:  # the flag names of `experiment`, as keys of this file
            msg = re.sub(r"--([a-z][a-z-]*)", lambda m: m.group(1).replace("-", "_"), str(e))
            raise ThriftyError(f"{path}: run {cell.name}: {msg}") from None
    return cfg


def _check_entries(
    out: Path,
    cells: dict[str, Any],
    diff: Callable[[Path, Any], list[str]],
    kind: str,
    skip: Callable[[str], bool] = lambda name: False,
) -> None:
    """Refuse an OUT holding anything but the sweep's own files, the grid's ``cells`` (by
    folder name) whose stored ``config.json`` has no ``diff`` to theirs (or that are still
    empty), and the entries ``skip`` allows. ``kind``: what a run folder is, for the message."""
    if not out.is_dir():
        return
    for entry in sorted(out.iterdir()):
        if entry.name in OWN_FILES or entry.name.startswith(".thrifty-probe-") or skip(entry.name):
            continue
        cell = cells.get(entry.name)
        if cell is None:
            what = "a run folder" if (entry / "config.json").exists() else "something"
            raise ThriftyError(
                f"{out} holds {what} that is not part of this sweep ({entry.name}); "
                "use another out folder, or the config that made it"
            )
        if not entry.is_dir():
            raise ThriftyError(f"{out}: {entry.name} is not a run folder; move it away")
        if (entry / "config.json").exists():
            differs = diff(entry, cell)
            if differs:
                raise ThriftyError(
                    f"{out} holds runs of another config: {entry.name} differs in "
                    f"{', '.join(differs)}; use another out folder or that config"
                )
        elif any(entry.iterdir()):
            raise ThriftyError(f"{entry} is not {kind}; move it away")


def check_out(cfg: SweepConfig) -> tuple[list[Cell], list[Cell]]:
    """The grid's cells, split into (finished, to run); refuses an OUT holding anything else.

    Allowed in OUT: the sweep's own files (``sweep.json``, ``table.md``, ``table.csv``,
    ``logs/``), and run folders of this grid whose ``config.json`` is the cell's configuration
    (or that are still empty)."""
    from thrifty_core.outpaths import check_output_dir

    check_output_dir(cfg.out, flag="[sweep] out")
    cells = cfg.cells()
    _check_entries(
        cfg.out,
        {c.name: c for c in cells},
        lambda entry, cell: stored_config_diff(entry, cell.config),
        "an experiment folder",
    )
    finished = [c for c in cells if c.finished]
    return finished, [c for c in cells if not c.finished]


# ---------------------------------------------------------------------------- fleet grids

FLEET_KEYS = ("task", "robots", "operators", "policies", "steps", "out")
"""The [fleet] table's required keys."""
FLEET_OPTIONAL = ("seeds", "reaction_s", "min_intervention_steps", "hard_reset_steps", "checkpoint", "cache")
FLEET_COMPARED = (
    "robots",
    "operators",
    "policies",
    "steps",
    "task",
    "seed",
    "reaction_s",
    "min_intervention_steps",
    "hard_reset_steps",
)
"""The fields of a cell's ``config.json`` that must match the grid for the cell to count as done."""


@dataclass
class FleetCell:
    """One fleet-bench run of a fleet grid: N robots x M operators, one seed, every policy."""

    name: str
    folder: Path
    config: Any  # thrifty_core.fleet.bench.BenchConfig (its task options are the run's own)

    @property
    def finished(self) -> bool:
        """fleet-bench writes its folder whole (temp name, then a rename): a folder with its
        metrics and config is a finished run."""
        return (self.folder / "metrics.csv").is_file() and (self.folder / "config.json").is_file()

    def settings(self) -> dict[str, Any]:
        c = self.config
        return {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(c).items() if k in FLEET_COMPARED
        }


@dataclass
class FleetSweepConfig:
    """A ``[fleet]`` sweep: fleet-bench runs for every (robots, operators, seed), each a Ray task."""

    task: str
    robots: list[int]
    operators: list[int]
    policies: list[str]
    steps: int
    out: Path
    seeds: list[int] = field(default_factory=lambda: [0])
    reaction_s: float = 1.1
    min_intervention_steps: int = 3
    hard_reset_steps: int = 5
    checkpoint: Path | None = None
    cache: Path | None = None
    source: Path | None = None

    def cells(self) -> list[FleetCell]:
        from thrifty_core.fleet.bench import BenchConfig

        out = []
        for n in self.robots:
            for m in self.operators:
                for seed in self.seeds:
                    name = f"{self.task}-n{n}-m{m}-seed{seed}"
                    cfg = BenchConfig(
                        robots=n,
                        operators=m,
                        policies=tuple(self.policies),
                        steps=self.steps,
                        task=self.task,
                        seed=seed,
                        reaction_s=self.reaction_s,
                        min_intervention_steps=self.min_intervention_steps,
                        hard_reset_steps=self.hard_reset_steps,
                    )
                    out.append(FleetCell(name, self.out / name, cfg))
        return out

    def record(self) -> dict[str, Any]:
        return {
            "fleet": {
                "task": self.task,
                "robots": self.robots,
                "operators": self.operators,
                "policies": self.policies,
                "steps": self.steps,
                "seeds": self.seeds,
                "reaction_s": self.reaction_s,
                "min_intervention_steps": self.min_intervention_steps,
                "hard_reset_steps": self.hard_reset_steps,
                "checkpoint": None if self.checkpoint is None else str(self.checkpoint),
            }
        }


def _int_list(raw: dict, key: str, path: Path, *, minimum: int) -> list[int]:
    where = _where(path, "[fleet] " + key)
    v = raw[key]
    if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
        raise ThriftyError(f"{where} must be a list of integers, got {v!r}")
    if not v:
        raise ThriftyError(f"{where} is empty; give at least one")
    if len(set(v)) != len(v):
        raise ThriftyError(f"{where} lists a value twice: {v!r}")
    low = [x for x in v if x < minimum]
    if low:
        raise ThriftyError(f"{where} must be >= {minimum}, got {low[0]}")
    return list(v)


def _int_value(raw: dict, key: str, path: Path, *, minimum: int) -> int:
    v = raw[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < minimum:
        raise ThriftyError(f"{_where(path, '[fleet] ' + key)} must be an integer >= {minimum}, got {v!r}")
    return v


def load_fleet_sweep(path: Path, fl: Any) -> FleetSweepConfig:
    """The ``[fleet]`` table of ``path``, checked; every cell's fleet-bench settings validated."""
    from thrifty_core.fleet.bench import BENCH_TASKS

    if not isinstance(fl, dict):
        raise ThriftyError(f"{path}: fleet must be a table ([fleet])")
    unknown = sorted(set(fl) - set(FLEET_KEYS) - set(FLEET_OPTIONAL))
    if unknown:
        raise ThriftyError(
            f"{_where(path, '[fleet]')} unknown key {unknown[0]!r}; "
            f"the keys are {', '.join(FLEET_KEYS + FLEET_OPTIONAL)}"
        )
    missing = [k for k in FLEET_KEYS if k not in fl]
    if missing:
        raise ThriftyError(f"{_where(path, '[fleet]')} needs {', '.join(missing)}")
    task = fl["task"]
    if task not in BENCH_TASKS:
        raise ThriftyError(
            f"{_where(path, '[fleet] task')}: {task!r}; choose one of {', '.join(BENCH_TASKS)}"
        )
    robots = _int_list(fl, "robots", path, minimum=1)
    operators = _int_list(fl, "operators", path, minimum=1)
    policies = _string_list(fl, "policies", path, "fleet")
    steps = _int_value(fl, "steps", path, minimum=1)
    seeds = _int_list(fl, "seeds", path, minimum=0) if "seeds" in fl else [0]
    reaction = fl.get("reaction_s", 1.1)
    if (
        not isinstance(reaction, (int, float))
        or isinstance(reaction, bool)
        or not math.isfinite(reaction)
        or reaction < 0
    ):
        raise ThriftyError(
            f"{_where(path, '[fleet] reaction_s')} must be a number of seconds >= 0, got {reaction!r}"
        )
    t_t = _int_value(fl, "min_intervention_steps", path, minimum=0) if "min_intervention_steps" in fl else 3
    t_r = _int_value(fl, "hard_reset_steps", path, minimum=0) if "hard_reset_steps" in fl else 5
    if not isinstance(fl["out"], str) or not fl["out"].strip():
        raise ThriftyError(f"{_where(path, '[fleet] out')} must be a folder name, got {fl['out']!r}")
    base = path.resolve().parent
    folders: dict[str, Path | None] = {"checkpoint": None, "cache": None}
    for key in folders:
        if key in fl:
            v = fl[key]
            if not isinstance(v, str) or not v.strip():
                raise ThriftyError(f"{_where(path, '[fleet] ' + key)} must be a folder name, got {v!r}")
            folders[key] = Path(os.path.normpath(base / v))
    checkpoint = folders["checkpoint"]
    if checkpoint is not None:
        if task == "fake":
            raise ThriftyError(
                f"{_where(path, '[fleet] checkpoint')}: the fake task has its own scripted policy"
            )
        if not checkpoint.is_dir():
            raise ThriftyError(f"{_where(path, '[fleet] checkpoint')} {checkpoint}: no such folder")
    cfg = FleetSweepConfig(
        task=task,
        robots=robots,
        operators=operators,
        policies=policies,
        steps=steps,
        out=Path(os.path.normpath(base / fl["out"])),
        seeds=seeds,
        reaction_s=float(reaction),
        min_intervention_steps=t_t,
        hard_reset_steps=t_r,
        checkpoint=checkpoint,
        cache=folders["cache"],
        source=path,
    )
    for cell in cfg.cells():
        try:
            cell.config.validate()
        except ThriftyError as e:  # fleet-bench's flag names, as keys of this file
            msg = re.sub(r"--([a-z][a-z-]*)", lambda m: m.group(1).replace("-", "_"), str(e))
            raise ThriftyError(f"{path}: run {cell.name}: {msg}") from None
    return cfg


def _leftover(name: str, cells: dict[str, Any]) -> bool:
    """A temp folder an interrupted cell left beside its target (``.<cell>.tmp-*``/``.old-*``)."""
    m = re.fullmatch(r"\.(.+)\.(tmp|old)-.*", name)
    return m is not None and m.group(1) in cells


def fleet_config_diff(folder: Path, cell: FleetCell) -> list[str]:
    """The settings in which the fleet-bench run in ``folder`` differs from ``cell``'s."""
    cfg_path = folder / "config.json"
    try:
        old = json.loads(cfg_path.read_text())
    except (OSError, ValueError):
        raise ThriftyError(f"{cfg_path} is corrupt; remove {folder} to start over") from None
    if not isinstance(old, dict):
        raise ThriftyError(f"{cfg_path} is corrupt; remove {folder} to start over")
    new = cell.settings()
    return sorted(k for k in FLEET_COMPARED if old.get(k) != new.get(k))


def check_fleet_out(cfg: FleetSweepConfig) -> tuple[list[FleetCell], list[FleetCell]]:
    """The fleet grid's cells, split into (finished, to run); refuses an OUT holding anything
    else: allowed are the sweep's own files, this grid's fleet-bench folders with this grid's
    settings, and the temp folders an interrupted cell left (removed before it runs again)."""
    from thrifty_core.outpaths import check_output_dir

    check_output_dir(cfg.out, flag="[fleet] out")
    cells = cfg.cells()
    by_name = {c.name: c for c in cells}
    _check_entries(
        cfg.out,
        by_name,
        fleet_config_diff,
        "a fleet-bench folder",
        skip=lambda name: _leftover(name, by_name),
    )
    finished = [c for c in cells if c.finished]
    return finished, [c for c in cells if not c.finished]


def ray_cpus_per_node() -> int:
    """The most CPUs one alive node of the connected Ray cluster has (a cell runs on one node)."""
    import ray

    cpus = [int(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n.get("Alive")]
    return max(cpus, default=1) or 1


def check_address(address: str, timeout: float = ADDRESS_TIMEOUT_S) -> None:
    """A Ray address that answers on TCP within ``timeout`` s (``auto`` is left to Ray)."""
    if address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ThriftyError(
            f"--address {address!r}: give HOST:PORT (e.g. 10.0.0.5:6379), ray://HOST:PORT or auto"
        )
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as e:
        why = "timed out" if isinstance(e, TimeoutError) else (e.strerror or str(e))
        raise ThriftyError(f"--address {address}: cannot reach a Ray cluster there ({why})") from None


def ray_available() -> None:
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise ThriftyError("the sweep runs on Ray, which is not installed: pip install -e '.[sweep]'")


# ---------------------------------------------------------------------------- Ray side


class _Progress:
    """A Ray actor: the latest (stage, done, total) of every running cell."""

    def __init__(self) -> None:
        self.state: dict[str, tuple[str, int, int]] = {}

    def update(self, name: str, stage: str, done: int, total: int) -> None:
        self.state[name] = (stage, done, total)

    def snapshot(self) -> dict[str, tuple[str, int, int]]:
        return dict(self.state)


def run_cell(
    name: str, folder: str, config: dict[str, Any], log_path: str, progress: Any = None
) -> dict[str, Any]:
    """One cell (in a Ray worker): the experiment, its log in ``log_path``; never raises."""
    from thrifty_core.experiment import Experiment

    t0 = time.time()
    last = [0.0]

    def on_progress(stage: str, done: int, total: int) -> None:
        now = time.monotonic()
        if progress is not None and (now - last[0] >= 1.0 or done >= total):
            last[0] = now
            progress.update.remote(name, stage, done, total)

    result = {"name": name, "folder": folder, "ok": False, "error": None, "summary": None}
    try:
        import torch

        torch.set_num_threads(1)  # one run per core
        with open(log_path, "a", encoding="utf-8") as logf:

            def log(msg: str) -> None:
                logf.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
                logf.flush()

            log(f"start {name} in {folder}")
            try:
                summary = Experiment(ExperimentConfig(**config), folder, progress=on_progress, log=log).run()
            except BaseException:  # reported to the driver, the grid goes on
                import traceback

                logf.write(traceback.format_exc())
                raise
            log(f"done {name}")
        result.update(ok=True, summary=summary)
    except BaseException as e:  # noqa: BLE001 - a failed cell is reported, the others go on
        result["error"] = " ".join(f"{type(e).__name__}: {e}".split())[:500]
    result["seconds"] = time.time() - t0
    return result


@dataclass
class SweepResult:
    finished: list[str]  # folders with a summary, in grid order (skipped ones included)
    skipped: list[str]
    failed: list[tuple[str, str]]  # (folder, error)
    table: str
    seconds: float


def _init_ray(address: str | None, num_cpus: int | None) -> None:
    import logging

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    import ray

    kw: dict[str, Any] = dict(
        include_dashboard=False, log_to_driver=False, configure_logging=True, logging_level=logging.ERROR
    )
    # ray.init puts its own C-level handler on SIGTERM (a stack dump, then death): the caller's
    # handlers (the CLI unwinds on SIGTERM and Ctrl-C, ends its workers, exits 143 with one line)
    # are put back after it
    import signal
    import threading

    main = threading.current_thread() is threading.main_thread()
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)} if main else {}
    try:
        if address is None:
            # Ray starts its workers 15 niceness levels below the driver: beside anything else
            # (a test run, a second run outside Ray) the sweep's runs got almost no CPU (2 runs
            # at nice 19: 17 % of a core each). Its runs now run at the sweep's own priority,
            # so `nice -n 5 thrifty-study sweep` means what it says
            ray.init(num_cpus=num_cpus or os.cpu_count() or 1, _system_config={"worker_niceness": 0}, **kw)
        else:
            ray.init(address=address, **kw)
    except ConnectionError as e:
        raise ThriftyError(
            f"--address {address}: cannot connect to Ray ({' '.join(str(e).split())[:200]})"
        ) from None
    finally:
        for sig, handler in handlers.items():
            if handler is not None:  # None: not set from Python, nothing to put back
                signal.signal(sig, handler)


def _auto(res: dict[str, Any]) -> str:
    s = res["summary"]
    return f"auto {s.get('auto_success')}/{s.get('auto_episodes')}, "


def collect_ready(
    ray: Any,
    pending: dict[Any, Any],
    done_names: set[str],
    failed: list[tuple[str, str]],
    logs: Path,
    log: Any,
    bar: Any,
    detail: Callable[[dict[str, Any]], str] = lambda res: "",
) -> None:
    """One round of a grid's wait loop (both kinds of grid): the runs that finished within 2 s
    leave ``pending``; each is logged as done (``detail`` adds to the line) or failed (a worker
    that died counts as a failed run), and moves the bar."""
    ready, _ = ray.wait(list(pending), num_returns=1, timeout=2.0)
    for ref in ready:
        cell = pending.pop(ref)
        try:
            res = ray.get(ref)
        except Exception as e:  # noqa: BLE001 - a worker died (memory, signal)
            res = {"ok": False, "error": " ".join(f"{type(e).__name__}: {e}".split())[:500]}
        if res["ok"]:
            done_names.add(cell.name)
            log(f"done {cell.folder} ({detail(res)}{res['seconds']:.0f} s)")
        else:
            failed.append((str(cell.folder), res["error"]))
            log(f"FAILED {cell.folder}: {res['error']} (log: {logs / (cell.name + '.log')})")
        if bar is not None:
            bar.update(1)


def stop_ray(ray: Any, pending: dict[Any, Any]) -> None:
    """Cancel the runs still pending (an interrupted grid) and shut Ray down."""
    for ref in pending:
        try:
            ray.cancel(ref, force=True)
        except Exception:  # noqa: BLE001 - already finished or gone
            pass
    ray.shutdown()


def begin_grid(
    cfg: Any, check: Callable[[Any], tuple[list[Any], list[Any]]], address: str | None, log: Any, bar: Any
) -> tuple[list[Any], list[Any]]:
    """The start shared by both kinds of grid: check the out folder (``check``), the address and
    that Ray is installed (when there is work), report the finished cells as skipped, and set
    the progress bar's total. Returns (finished, to run)."""
    finished, todo = check(cfg)
    if address is not None:
        check_address(address)
    if todo:
        ray_available()
    for c in finished:
        log(f"skip {c.folder} (finished)")
    if bar is not None:
        bar.total = len(cfg.cells())
        bar.update(len(finished))
    return finished, todo


def run_sweep(
    cfg: SweepConfig,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True),
    bar: Any = None,
) -> SweepResult:
    """Run the grid's unfinished cells on Ray (local: one run per core); see the module docstring.

    ``bar``: an optional tqdm-like progress bar (``total``, ``n``, ``update``, ``set_postfix_str``)
    advanced once per finished cell."""
    t0 = time.time()
    finished, todo = begin_grid(cfg, check_out, address, log, bar)
    cells = cfg.cells()
    done_names = {c.name for c in finished}
    failed: list[tuple[str, str]] = []
    if todo:
        cfg.out.mkdir(parents=True, exist_ok=True)
        (cfg.out / "logs").mkdir(exist_ok=True)
        (cfg.out / "sweep.json").write_text(json.dumps(cfg.record(), indent=2, sort_keys=True))
        _init_ray(address, num_cpus)
        import ray

        pending: dict[Any, Cell] = {}
        shown = ""
        try:
            progress: Any = ray.remote(num_cpus=0)(_Progress).remote()  # a Ray actor handle
            remote = ray.remote(num_cpus=1, max_calls=1, max_retries=0)(run_cell)
            for c in todo:
                ref = remote.remote(
                    c.name, str(c.folder), asdict(c.config), str(cfg.out / "logs" / f"{c.name}.log"), progress
                )
                pending[ref] = c
            log(
                f"sweep: {len(todo)} run(s) on Ray ({len(finished)} finished before), "
                f"{int(ray.cluster_resources().get('CPU', 0))} CPU(s)"
            )
            while pending:
                collect_ready(ray, pending, done_names, failed, cfg.out / "logs", log, bar, _auto)
                if bar is not None and pending:
                    snap: dict[str, tuple[str, int, int]]
                    try:
                        snap = ray.get(progress.snapshot.remote(), timeout=5)
                    except Exception:  # noqa: BLE001 - progress is best effort
                        snap = {}
                    running = [
                        f"{n} {phase} {done}/{most}"
                        for n, (phase, done, most) in snap.items()
                        if n in {c.name for c in pending.values()}
                    ]
                    postfix = "; ".join(running)[:200]
                    if postfix != shown:
                        shown = postfix
                        bar.set_postfix_str(postfix)
        finally:  # interrupted: stop what still runs (each run resumes on the next sweep)
            stop_ray(ray, pending)
    from thrifty_core.tables import aggregate, csv_text, load_summaries, markdown

    ok_folders = [c.folder for c in cells if c.name in done_names]
    table = ""
    if ok_folders:
        rows = aggregate(load_summaries(ok_folders))
        table = markdown(rows)
        (cfg.out / "table.md").write_text(table)
        (cfg.out / "table.csv").write_text(csv_text(rows))
    return SweepResult(
        [str(f) for f in ok_folders], [str(c.folder) for c in finished], failed, table, time.time() - t0
    )
