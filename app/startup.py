"""Start-up of the participant server (``serve``), on its own thread so the page shows progress.

In order: the study file (created with the paper's design if it does not exist; removed again if
the start fails while it is still empty), the policies (``app.prepare``, cached) while the robot
simulators start (:class:`SimulatorBoot`), the 3D scene, the key bridge, then the demo or the
study's session and the experimenter page; at last the UI loop. A failure is shown on the page
and ends ``ThriftyApp.run`` with one line.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.prepare import DEFAULT_ALGORITHMS, PrepareConfig, default_cache_dir, prepare
from thrifty_core.errors import ThriftyError

if TYPE_CHECKING:
    from app.server import ServeConfig, ThriftyApp

log = logging.getLogger(__name__)


def create_study_if_missing(cfg: ServeConfig) -> tuple[Path, list[Path]] | None:
    """Create the study file with the paper's design (study/default_study.toml) when it does not
    exist; returns it and the folders created for it (removed if the start-up fails)."""
    if cfg.study is None or cfg.demo or Path(cfg.study).exists():
        return None
    from study.protocol import Study
    from thrifty_core.outpaths import created_parents

    created = (Path(cfg.study), [p for p in Path(cfg.study).absolute().parents if not p.exists()])
    with created_parents(cfg.study):
        Study.create(cfg.study).close()
    log.info("created study %s with the default design", cfg.study)
    return created


def algorithms_needed(cfg: ServeConfig) -> tuple[str, ...]:
    """The algorithms to prepare: the demo's, or the study's conditions' and practices'."""
    if cfg.demo or cfg.study is None:
        return DEFAULT_ALGORITHMS
    from study.protocol import Study

    st = Study.open(cfg.study, readonly=True)
    try:
        c = st.config
        algos = {x.algorithm for x in c.conditions}
        algos |= {c.practice.robot_gated_algorithm, c.practice.human_gated_algorithm}
    finally:
        st.close()
    return tuple(sorted(algos))


def study_task_options(study: Path | None) -> dict[str, Any] | None:
    """The study's task settings, as PrepareConfig fields (None without a study)."""
    if study is None:
        return None
    from study.protocol import Study

    st = Study.open(study, readonly=True)
    try:
        t = st.config.task
        return {
            "task": t.name,
            "action_scale": float(t.action_scale),
            "noise_std": float(t.noise_std),
            "horizon": t.horizon,
        }
    finally:
        st.close()


def robots_needed(cfg: ServeConfig) -> int:
    """The simulators this start runs: ``--robots``, or more when the study has a condition
    (or practice) with more robots (a fleet with several operator seats, issue 14)."""
    if cfg.study is None or cfg.demo or not Path(cfg.study).exists():
        return cfg.robots
    from study.protocol import Study

    st = Study.open(cfg.study, readonly=True)
    try:
        c = st.config
        return max([cfg.robots, c.practice.robots, *(x.robots for x in c.conditions)])
    finally:
        st.close()


def prepare_config(cfg: ServeConfig) -> PrepareConfig:
    """The preparation this start needs: the study's task, the algorithms it uses."""
    pcfg = cfg.prepare
    task = study_task_options(cfg.study)
    if task is not None:
        pcfg = replace(pcfg, **task)
    return replace(pcfg, algorithms=algorithms_needed(cfg))


class SimulatorBoot:
    """The robot simulators, started on a thread of their own while the policies are prepared."""

    def __init__(self, pcfg: PrepareConfig, n: int) -> None:
        self.pcfg = pcfg
        self.n = n
        self.robots: list[Any] = []
        self.error: BaseException | None = None
        self.claimed = False  # the app owns the robots (it closes them)
        self._thread = threading.Thread(target=self._boot, name="thrifty-simulators", daemon=True)
        # every worker process started so far, even while the start goes on: cancel() (the app
        # stopping, on another thread) closes them at once, so none outlives the command and no
        # shared-memory pose buffer is left behind
        self._lock = threading.Lock()
        self._started: list[Any] = []
        self._cancelled = False

    def _register(self, robot: Any) -> None:
        with self._lock:
            if not self._cancelled:
                self._started.append(robot)
                return
        robot.close()
        raise ThriftyError("the simulators' start was cancelled: the server is stopping")

    def _boot(self) -> None:
        from thrifty_core.fleet.workers import start_robots

        try:
            self.robots = start_robots(
                self.pcfg.task, self.n, self.pcfg.task_options(), on_start=self._register
            )
        except BaseException as exc:  # noqa: BLE001 - raised again by result()
            self.error = exc

    def cancel(self) -> None:
        """Close every simulator started (the app is stopping), without waiting for the start to
        finish; a worker the start would begin after this is closed at once."""
        with self._lock:
            self._cancelled = True
            started = list(self._started)
        for r in started:
            r.close()

    def start(self) -> SimulatorBoot:
        self._thread.start()
        return self

    @property
    def started(self) -> bool:
        return self._thread.ident is not None

    def result(self) -> list[Any]:
        """Wait for the simulators; raises what their start raised."""
        if self.started:
            self._thread.join()
        if self.error is not None:
            raise self.error
        self.claimed = True
        return self.robots

    def abandon(self, timeout: float = 120.0) -> None:
        """The start-up failed: wait for simulators still starting, then close the unclaimed."""
        if self.started:
            self._thread.join(timeout)
        if not self.claimed:
            for r in self.robots:
                r.close()


class StartupProgress:
    """One progress line and bar on the participant page (the bar never goes back)."""

    def __init__(self, gui: Any) -> None:
        self.md: Any = gui.add_markdown("### Preparing thrifty-study…\n\nStarting.")
        self.bar: Any = gui.add_progress_bar(0.0, animated=True)  # viser types its value read-only

    def __call__(self, stage: str, frac: float, detail: str) -> None:
        self.md.content = f"### Preparing thrifty-study…\n\n**{stage}**: {detail}"
        # one bar over the whole start-up: it never goes back (app.prepare.ProgressPlan)
        self.bar.value = max(self.bar.value, min(100.0, 100.0 * frac))
        log.info("prepare %s %.0f%% %s", stage, 100 * frac, detail)

    def failed(self, exc: BaseException) -> None:
        self.md.content = f"### thrifty-study could not start\n\n⚠️ {exc}"
        self.bar.visible = False

    def remove(self) -> None:
        self.md.remove()
        self.bar.remove()


def start_up(app: ThriftyApp) -> None:
    """The start-up sequence (the thread ``ThriftyApp.start`` runs); sets ``app.ready`` when the
    app is up, prepared (``--prepare-only``) or failed (``app.startup_error``)."""
    cfg = app.cfg
    progress = app.progress
    boot: SimulatorBoot | None = None
    try:
        pcfg = prepare_config(cfg)
        n_robots = robots_needed(cfg)
        boot = app.boot = SimulatorBoot(pcfg, n_robots)
        if not cfg.prepare_only:  # the simulators start while the policies are prepared
            progress("simulators", 0.0, f"starting {n_robots} robot simulators")
            boot.start()
        app.prepared = prepare(pcfg, cfg.cache or default_cache_dir(), progress)
        robots = boot.result()
        app.robots = robots
        if cfg.prepare_only:
            progress("ready", 1.0, "prepared (--prepare-only)")
            app.ready.set()
            return
        progress("scene", 0.95, "building the 3D scene")
        loop = app.attach(robots)
        progress.remove()
        app.ready.set()
        loop.start()
    except BaseException as exc:  # any start-up failure is reported to run() and the log
        if app.stopping.is_set():  # the server is stopping (Ctrl-C, SIGTERM): its workers were ended
            log.info("start-up stopped: the server is stopping")
        elif isinstance(exc, (ThriftyError, OSError)):
            log.error("start-up failed: %s", exc)  # a user's problem: one line, no traceback
        else:
            log.exception("start-up failed")
        app.startup_error = exc
        app.message = f"start-up failed: {exc}"
        if boot is not None:
            boot.abandon()
        progress.failed(exc)
        app.ready.set()


__all__ = [
    "SimulatorBoot",
    "StartupProgress",
    "algorithms_needed",
    "create_study_if_missing",
    "prepare_config",
    "robots_needed",
    "start_up",
    "study_task_options",
]
