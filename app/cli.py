"""The ``thrifty-study`` command line: one console script, tyro dataclass subcommands.

Each subcommand is a dataclass with a ``run()`` method; heavy imports (torch, robosuite, viser)
happen inside ``run`` so ``--help`` stays fast. Every ``run`` checks its arguments and output
paths before it does anything slow or writes anything.

One error path (:func:`main`): a user's error — a bad flag (tyro's parse errors included), a
bad path, :class:`ThriftyError`, ``OSError``, SQLite, HDF5 or TOML errors — prints exactly one
line ``thrifty-study: error: ...`` on stderr and exits with status 2. An unexpected internal
error exits with status 1 and one line naming the file that holds the full traceback (or the
traceback itself with ``--debug``). Ctrl-C exits 130 ("interrupted"); SIGTERM (``kill PID``)
unwinds the same way and exits 143 ("terminated"), after ending the worker processes the
command still runs (none is left running on its own).
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import sqlite3
import sys
import tempfile
import threading
import time
import tomllib
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import tyro

from app.bot_cli import Bot  # light (numpy); Playwright is imported when the bot runs
from thrifty_core.errors import Terminated, ThriftyError
from thrifty_core.learning.gating import ALGORITHM_NAMES

PROG = "thrifty-study"
TaskName = Literal["peg", "stack"]
ALIASES = {
    "study": {"--db": "--study"},
    "demos": {"--force": "--overwrite", "--no-force": "--no-overwrite"},
    "convert-demos": {"--force": "--overwrite", "--no-force": "--no-overwrite"},
}
"""Older flag names, still accepted (kept out of --help): the subcommand -> old -> new."""


def _progress_bar(total: int, desc: str, unit: str = "it") -> Any:  # a tqdm bar
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr)


@dataclass
class Demos:
    """Collect successful demonstrations with the scripted supervisor into an HDF5 file."""

    out: Path
    """Output HDF5 file, .hdf5 or .h5 (robomimic's layout, see docs/DATA.md); missing folders are created."""
    task: TaskName = "peg"
    """The task: peg insertion (Nut Assembly, one round nut) or block stacking."""
    episodes: int = 30
    """Number of successful demos to keep (failed attempts are counted, not kept)."""
    mode: Literal["keys", "continuous"] = "keys"
    """Supervisor mode: 'keys' acts like a person at the keyboard (one key per step)."""
    seed: int = 100_000
    """Seed of the first episode (>= 0); attempt i uses seed + i."""
    action_scale: float = 1.0
    """Metres/radians per unit action relative to robosuite's default (the user study used 2)."""
    noise_std: float = 0.0
    """Std of the Gaussian noise added to executed motion commands (the user study used 0.1414, i.e. variance 0.02; study/default_study.toml)."""
    physics: Literal["lite", "classic"] = "lite"
    """robosuite's physics stepping (lite_physics True or False; recorded in the file's env_args), as in `experiment --physics`."""
    overwrite: bool = False
    """Replace an existing output file (only that file; written to a temp name, then renamed)."""

    def run(self) -> int:
        from thrifty_core.demos import check_demo_args, write_demos

        opts = {"action_scale": self.action_scale, "noise_std": self.noise_std, "physics": self.physics}
        check_demo_args(
            self.out,
            self.task,
            self.episodes,
            mode=self.mode,
            seed=self.seed,
            task_options=opts,
            overwrite=self.overwrite,
        )
        bar = _progress_bar(self.episodes, f"demos ({self.task}, {self.mode})", "demo")
        attempts = [0]

        def progress(ok: int, tried: int, transitions: int) -> None:
            bar.update(ok - bar.n)
            attempts[0] = tried
            bar.set_postfix(attempts=tried, transitions=transitions)

        try:
            stats = write_demos(
                self.out,
                self.task,
                self.episodes,
                mode=self.mode,
                seed=self.seed,
                task_options=opts,
                progress=progress,
                overwrite=self.overwrite,
            )
        finally:
            bar.close()
        print(
            f"wrote {stats.succeeded} demos ({stats.transitions} transitions, "
            f"{stats.attempted - stats.succeeded} failed attempts) to {self.out}"
        )
        return 0


@dataclass
class ConvertDemos:
    """Convert the paper's 30 human keyboard demos (.npz, robosuite 1.2) to our HDF5 layout."""

    src: Path
    """The paper's file, e.g. ../shared/data/robosuite-30-human-demos.npz."""
    out: Path
    """Output HDF5 file, .hdf5 or .h5; missing folders are created."""
    overwrite: bool = False
    """Replace an existing output file (only that file; written to a temp name, then renamed)."""

    def run(self) -> int:
        from thrifty_core.datasets import convert_paper_demos
        from thrifty_core.outpaths import check_input_file, check_output_file

        check_input_file(self.src, f"--src {self.src}")
        check_output_file(
            self.out, flag="--out", overwrite=self.overwrite, suffixes=(".hdf5", ".h5"), inputs=[self.src]
        )
        ds = convert_paper_demos(self.src, self.out)
        print(f"wrote {len(ds)} demos ({ds.num_transitions} transitions) to {self.out}")
        return 0


@dataclass
class StudyCreate:
    """Create a study database (one SQLite file) from a config (default: the paper's design)."""

    study: Path
    """The new study file (e.g. runs/study.db; it must not exist; missing folders are created)."""
    config: Path | None = None
    """Study config (TOML; see study/default_study.toml). Default: the paper's design."""

    def run(self) -> int:
        from study.api import create_study

        if self.config is not None:
            from thrifty_core.outpaths import check_input_file

            check_input_file(self.config, f"--config {self.config}")
        print(create_study(self.study, self.config))
        return 0


@dataclass
class StudyAdd:
    """Add a participant (a random ID unless --id is given)."""

    study: Path
    """The study's SQLite file."""
    id: str | None = None
    """The participant's ID: 1-32 letters, digits, '_' or '-' (default: a random one)."""
    note: str = ""
    """A free-text note stored with the participant (exported in participants.csv)."""

    def run(self) -> int:
        from study.api import add_participant

        print(add_participant(self.study, self.id, self.note))
        return 0


@dataclass
class StudyProgress:
    """Show the study's progress, or one participant's."""

    study: Path
    """The study's SQLite file."""
    participant: str | None = None
    """Show only this participant's steps."""

    def run(self) -> int:
        from study.api import show_progress

        print(show_progress(self.study, self.participant))
        return 0


@dataclass
class StudyAbort:
    """Abort a participant's current step (it is kept, flagged aborted)."""

    study: Path
    """The study's SQLite file."""
    participant: str
    """The participant whose active (or next) step is aborted."""
    reason: str
    """Why (stored with the step; must not be empty)."""
    force: bool = False
    """Abort an active step although the program that runs it seems alive (started on another machine, where it cannot be checked, or a process ID in use): only once that program is closed. Without it such a step is refused: abort it in that program (its experimenter page), or close it, first."""

    def run(self) -> int:
        from study.api import abort_step

        print(abort_step(self.study, self.participant, self.reason, force=self.force))
        return 0


@dataclass
class StudyWithdraw:
    """Withdraw a participant: their remaining steps are aborted (flag withdrawn), the report leaves them out, the export marks them."""

    study: Path
    """The study's SQLite file."""
    participant: str
    """The participant who withdrew."""
    reason: str
    """Why (stored; must not be empty)."""
    force: bool = False
    """As for `study abort`: withdraw although the program running the active step seems alive (only once it is closed)."""

    def run(self) -> int:
        from study.withdrawal import withdraw

        print(withdraw(self.study, self.participant, self.reason, force=self.force))
        return 0


@dataclass
class StudyCmd:
    """Experimenter commands for a study database."""

    action: Annotated[
        Annotated[StudyCreate, tyro.conf.subcommand("create")]
        | Annotated[StudyAdd, tyro.conf.subcommand("add")]
        | Annotated[StudyProgress, tyro.conf.subcommand("progress")]
        | Annotated[StudyAbort, tyro.conf.subcommand("abort")]
        | Annotated[StudyWithdraw, tyro.conf.subcommand("withdraw")],
        tyro.conf.OmitSubcommandPrefixes,
        tyro.conf.OmitArgPrefixes,
    ]

    def run(self) -> int:
        return self.action.run()


@dataclass
class Export:
    """Export a study to CSV files, a codebook and robomimic-layout HDF5 (columns in docs/DATA.md)."""

    study: Path
    """The study's SQLite file."""
    out: Path
    """A new or empty folder (missing parents are created); never the study's own folder."""
    overwrite: bool = False
    """Replace an earlier export in --out: only a folder thrifty-study wrote (its .thrifty-study-output.json lists every file) holding nothing else, and never one that holds the study file."""
    participant: tuple[str, ...] = ()
    """Export only these participants (one or more IDs; default: everyone)."""

    def run(self) -> int:
        from study.api import export

        print(f"exported to {export(self.study, self.out, self.overwrite, self.participant)}")
        return 0


@dataclass
class Replay:
    """Replay a logged condition in the browser (robots, timeline, help requests and interventions)."""

    study: Path
    """The study's SQLite file."""
    participant: str | None = None
    """Open this participant first (default: the first with a logged condition)."""
    condition: str | None = None
    """Open this condition first (its latest attempt; the page lists every attempt)."""
    host: str = "127.0.0.1"
    """Address to serve the page on."""
    port: int = 8090
    """Port of the replay page."""

    def run(self) -> int:
        from app.replay import serve_replay

        return serve_replay(
            self.study, participant=self.participant, condition=self.condition, host=self.host, port=self.port
        )


@dataclass
class Report:
    """Write the study report (Markdown + PNG figures: wall clock, TLX, successes, pairs)."""

    study: Path
    """The study's SQLite file."""
    out: Path
    """A new or empty folder (missing parents are created); never the study's own folder."""
    overwrite: bool = False
    """Replace an earlier report in --out (the same rule as export's --overwrite)."""
    include_ended_early: bool = False
    """Also count condition runs that ended before their fleet steps (marked; default: only listed apart)."""

    def run(self) -> int:
        from study.api import report

        print(f"report in {report(self.study, self.out, self.overwrite, self.include_ended_early)}")
        return 0


@dataclass
class Serve:
    """Run the live app: the participant page, the experimenter page, three robots."""

    study: Path | None = None
    """The study's SQLite file; created with the paper's design (study/default_study.toml) if it does not exist (missing folders are created)."""
    participant: str | None = None
    """Start (or resume) this participant's session at once (else: from the experimenter page)."""
    demo: bool = False
    """Demo mode: no study; switch algorithms live and watch the counters."""
    host: str = "127.0.0.1"
    """Bind address. Anything but loopback needs --token."""
    port: int = 8080
    """Participant page (a taken port is refused, not replaced)."""
    experimenter_port: int = 8081
    """Experimenter page (study mode; on loopback unless --host is loopback)."""
    bridge_port: int = 8082
    """The page's keyboard/sound channel (a small websocket server)."""
    token: str | None = None
    """Access token required from every page when not bound to loopback (?token=...)."""
    robots: int = 3
    """Robots in the fleet (1..12; the paper's study used 3)."""
    speed: float = 1.0
    """Simulation speed: 1 = real time, 0 = as fast as the simulators go."""
    cache: Path | None = None
    """Where prepared demos and base policies are cached (default ./cache or $THRIFTY_CACHE)."""
    prepare_only: bool = False
    """Prepare demos and base policies (or check the cache), then exit."""
    debug_endpoint: bool = False
    """Serve robot state at /debug/state on the bridge port (for `thrifty-study bot`)."""
    key_lockout_s: float = 0.3
    """After the served robot changes, teleop keys are held off for this long (0..5 s) once the
    page has confirmed it shows the new robot."""
    side_view: bool = True
    """Show a side view of the served robot in the teleop view (to judge depth)."""
    operators: int = 1
    """Demo: operator seats, one browser tab each (?seat=K); a study sets them per condition."""
    allocation: str = "fifo"
    """Demo: the allocation policy of the seats (fifo, fleet-thrifty, cur, random)."""

    def run(self) -> int:
        import logging

        from app.server import ServeConfig, ThriftyApp

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        for noisy in ("websockets", "viser", "httpx"):
            logging.getLogger(noisy).setLevel(logging.WARNING)
        cfg = ServeConfig(
            host=self.host,
            port=self.port,
            experimenter_port=self.experimenter_port,
            bridge_port=self.bridge_port,
            study=self.study,
            participant=self.participant,
            demo=self.demo,
            robots=self.robots,
            speed=self.speed,
            cache=self.cache,
            token=self.token,
            prepare_only=self.prepare_only,
            debug_endpoint=self.debug_endpoint,
            key_lockout_s=self.key_lockout_s,
            side_view=self.side_view,
            operators=self.operators,
            allocation=self.allocation,
        )
        return ThriftyApp(cfg).run()


@dataclass
class Simulate:
    """Dry-run a study with simulated participants (no browser): the real protocol, fleet and store."""

    study: Path
    """The study's SQLite file (created with the paper's design if missing)."""
    participants: int = 1
    """Simulated participants to run, one after another."""
    steps: int | None = None
    """Fleet steps per condition instead of the config's (350): a quick dry run."""
    speed: float | None = None
    """Speed against the study's pace (real clock default 0 = unpaced, the person acts at once;
    S > 0: S times the pace, person delays divided by S; virtual clock default 1)."""
    clock: str = "real"
    """real (the machine's clock) or virtual (fleet steps take the study's pace, the person's
    delays are sampled, nothing sleeps; every time in the study file is virtual)."""
    cache: Path | None = None
    """Where prepared demos and base policies are cached (default ./cache or $THRIFTY_CACHE)."""
    chime_reaction_s: float | None = None
    """Person model: median chime -> hand on the keyboard, seconds (default 0.64)."""
    first_key_s: float | None = None
    """Person model: median teleop view -> first key, seconds (default 1.35)."""
    key_interval_s: float | None = None
    """Person model: median step finished -> next key, seconds (default 0.28)."""
    flip_interval_s: float | None = None
    """Person model: median card flip -> next flip, seconds (default 1.3)."""
    memory: float | None = None
    """Person model: probability a seen card face is remembered, 0..1 (default 0.8)."""
    spread: float | None = None
    """Person model: between-participant lognormal spread of the timings, 0..2 (default 0.3)."""

    def person_model(self):
        from dataclasses import replace

        from study.person import DEFAULT_PARAMS, PersonModel

        names = ("chime_reaction_s", "first_key_s", "key_interval_s", "flip_interval_s", "memory")
        given = {n: getattr(self, n) for n in names if getattr(self, n) is not None}
        median = replace(DEFAULT_PARAMS, **given)
        return PersonModel(median=median, **({} if self.spread is None else {"spread": self.spread}))

    def run(self) -> int:
        from app.simulate import check_clock, simulate_study

        check_clock(self.clock)
        res = simulate_study(
            self.study,
            self.participants,
            steps=self.steps,
            speed=self.speed,
            clock=self.clock,
            cache=self.cache,
            person_model=self.person_model(),
            log=lambda m: print(m, flush=True),
        )
        extra = f" ({res.virtual_seconds:.0f} s virtual)" if res.virtual_seconds is not None else ""
        print(
            f"simulated {len(res.participants)} participant(s) in {res.seconds:.0f} s{extra}: "
            f"{', '.join(res.participants)}; data in {self.study}"
        )
        if res.person_errors:
            print(
                f"the simulated person hit {len(res.person_errors)} error(s), first: {res.person_errors[0]}"
            )
            return 1
        return 0


# the CLI's algorithm choices are the registry's names (thrifty_core.learning.gating.ALGORITHMS)
if TYPE_CHECKING:
    AlgoName = str
else:
    AlgoName = Literal[ALGORITHM_NAMES]


@dataclass
class Experiment:
    """Run Algorithm 1 headless with the scripted supervisor (resumable; see docs/RESULTS.md)."""

    algo: AlgoName
    """The gating algorithm (the paper's seven)."""
    out: Path
    """Run folder (created with its parents). Re-running the same command resumes an interrupted run."""
    task: TaskName = "peg"
    """The task: peg insertion or block stacking."""
    online_steps: int = 10_000
    """Online env steps (human + robot) in total; iterations end at episode boundaries."""
    iteration_steps: int = 2_000
    """Env steps per iteration (retrain pi_r and Q after each)."""
    seed: int = 0
    """The run's seed (0..100000); demo, online and rollout seeds are derived from it."""
    demos: int = 30
    """Offline demos (BC gets 50% more on peg, 2x on stack, as in the paper)."""
    eval_episodes: int = 100
    """Autonomous episodes of the final policy (Auto Succ.)."""
    q_rollouts: int = 10
    """Autonomous episodes added to D_r for Q after every iteration."""
    alpha_h: float = 0.01
    """ThriftyDAgger's context-switch budget (switches per autonomous step)."""
    supervisor_mode: Literal["keys", "continuous"] = "keys"
    """The scripted supervisor's mode: 'keys' acts like a person at the keyboard."""
    policy_steps: int | None = None
    """Override the ensemble's 5 x 500 gradient steps (quick runs)."""
    q_steps: int | None = None
    """Override the Q-function's gradient steps (quick runs)."""
    demos_file: Path | None = None
    """Reuse demos from an HDF5 file (thrifty-study demos) instead of collecting them."""
    horizon: int | None = None
    """Episode horizon (default: the task's 175); smaller only for quick smoke runs."""
    physics: Literal["lite", "classic"] = "lite"
    """robosuite's physics stepping: lite (lite_physics=True, robosuite 1.5.2's default) or classic (mj_forward + mj_step per substep); recorded in config.json and the demos' env_args."""

    rollout_workers: int = 1
    """Run the evaluation and Q rollouts in this many simulator processes with one batched policy call per step (1: in this process, one after another)."""
    exec_episodes: int = 20
    """Execution-time episodes after training: the gate and the supervisor answering, learning off (Table 4's execution columns; 0: skip; BC: none)."""
    refit_schedule: Literal["fixed", "growing"] = "fixed"
    """Gradient steps of the refits after online iteration k: fixed = the initial fit's 5 x 500 each time (the appendix); growing = 500 x (5 + k), as the authors' code (docs/notes/learning.md)."""

    def run(self) -> int:
        from thrifty_core.experiment import Experiment as Run
        from thrifty_core.experiment import ExperimentConfig

        cfg = ExperimentConfig(
            algo=self.algo,
            task=self.task,
            online_steps=self.online_steps,
            iteration_steps=self.iteration_steps,
            seed=self.seed,
            demos=self.demos,
            supervisor_mode=self.supervisor_mode,
            q_rollouts=self.q_rollouts,
            eval_episodes=self.eval_episodes,
            alpha_h=self.alpha_h,
            policy_steps=self.policy_steps,
            q_steps=self.q_steps,
            demos_file=str(self.demos_file) if self.demos_file else None,
            horizon=self.horizon,
            physics=self.physics,
            rollout_workers=self.rollout_workers,
            exec_episodes=self.exec_episodes,
            refit_schedule=self.refit_schedule,
        )
        bars: dict[str, Any] = {}

        def progress(stage: str, done: int, total: int) -> None:
            bar = bars.get(stage)
            if bar is None or getattr(bar, "total", None) != total or done < bar.n:
                if bar is not None:
                    bar.close()
                bar = bars[stage] = _progress_bar(total, stage)
            bar.update(done - bar.n)

        run = Run(cfg, self.out, progress=progress, log=lambda m: print(m, file=sys.stderr))
        try:  # Run() has checked the config and --out; nothing was written before here
            summary = run.run()
        finally:
            for bar in bars.values():
                bar.close()
        from thrifty_core.tables import aggregate, markdown

        print(markdown(aggregate([summary])), end="")
        print(f"results in {self.out}/summary.json")
        return 0


@dataclass
class Table:
    """Print appendix tables 4/5 (Markdown) from experiment folders and write them as CSV."""

    dirs: tyro.conf.Positional[list[Path]]
    """Experiment folders (each with a summary.json)."""
    csv: Path | None = None
    """Also write the table as CSV here (a new file ending in .csv; never a file inside one of the folders)."""
    overwrite: bool = False
    """Replace an existing --csv file."""
    paper: bool = False
    """Print the appendix's row (Table 4 for peg, Table 5 for stack) in italics under each of ours."""
    paired: bool = False
    """Also compare the runs pairwise on their evaluation episodes (the same start states): exact McNemar test, Holm-corrected (needs runs whose state.json keeps eval_outcomes)."""

    def run(self) -> int:
        from thrifty_core.outpaths import check_output_file, created_parents
        from thrifty_core.tables import aggregate, csv_text, load_summaries, markdown

        if not self.dirs:
            raise ThriftyError("give at least one experiment folder")
        if self.csv is not None:
            check_output_file(self.csv, flag="--csv", overwrite=self.overwrite, suffixes=(".csv",))
            target = Path(os.path.realpath(self.csv))
            for d in self.dirs:  # a run's own files (episodes.csv, steps/*.csv) are never replaced
                if Path(os.path.realpath(d)) in target.parents:
                    raise ThriftyError(
                        f"--csv {self.csv}: is inside the experiment folder {d}; choose another output"
                    )
        summaries = load_summaries(self.dirs)
        rows = aggregate(summaries)
        paired = None
        if self.paired:  # checked before anything is printed or written
            from study.paired_eval import paired_report

            paired = paired_report(summaries)
        print(markdown(rows, paper=self.paper), end="")
        if paired is not None:
            print()
            print(paired, end="")
        if self.csv is not None:
            with created_parents(self.csv):
                tmp = self.csv.with_name(f".{self.csv.name}.tmp-{os.getpid()}")
                try:
                    tmp.write_text(csv_text(rows))
                    tmp.replace(self.csv)
                finally:
                    tmp.unlink(missing_ok=True)
            print(f"wrote {self.csv}")
        return 0


@dataclass
class Sweep:
    """Run a grid of experiments (tasks x algorithms x seeds), or of fleet-bench runs (robots x operators x seeds), on Ray: locally or on a cluster."""

    config: tyro.conf.Positional[Path]
    """Sweep config (TOML): [sweep] tasks, algorithms, seeds, out; optional [overrides] of `experiment` options; or a [fleet] table of fleet-bench runs (see README)."""
    address: str | None = None
    """An existing Ray cluster (HOST:PORT, ray://HOST:PORT or auto) instead of a local Ray; its nodes need this package and the out folder (a shared filesystem)."""

    def run(self) -> int:
        from thrifty_core.sweep import FleetSweepConfig, check_fleet_out, check_out, load_sweep, run_sweep

        cfg = load_sweep(self.config)  # everything is checked before Ray starts or a folder is made
        if isinstance(cfg, FleetSweepConfig):  # a [fleet] grid of fleet-bench runs
            from app.fleet_bench import run_fleet_sweep

            return _run_grid(
                cfg, self.address, check_fleet_out, run_fleet_sweep, "fleet sweep", "fleet-bench runs"
            )
        return _run_grid(cfg, self.address, check_out, run_sweep, "sweep", "runs")


def _run_grid(cfg: Any, address: str | None, check: Any, runner: Any, label: str, noun: str) -> int:
    """A sweep's whole run: check its out folder and the address (one line, exit 2, nothing
    started), run the grid with one progress bar, print its table and a summary line; exit 1
    when a run failed (the others went on)."""
    from thrifty_core.sweep import check_address, ray_available

    _, todo = check(cfg)
    if address is not None:
        check_address(address)
    if todo:
        ray_available()
    bar = _progress_bar(len(cfg.cells()), label, "run")
    try:
        res = runner(cfg, address=address, log=lambda m: bar.write(m, file=sys.stderr), bar=bar)
    finally:
        bar.close()
    if res.table:
        print(res.table, end="")
        print(f"table in {cfg.out}/table.md and {cfg.out}/table.csv")
    n = len(cfg.cells())
    print(
        f"sweep: {len(res.finished)} of {n} {noun} finished ({len(res.skipped)} before this sweep), "
        f"{len(res.failed)} failed, in {res.seconds:.0f} s"
    )
    if res.failed:
        first = res.failed[0]
        print(
            f"{PROG}: {len(res.failed)} run(s) failed; first: {first[0]}: {first[1]} "
            "(re-run the sweep to retry them)",
            file=sys.stderr,
        )
        return 1
    return 0


@dataclass
class FleetBench:
    """N robots x M simulated operators for each allocation policy (Fleet-DAgger's metrics): DIR/metrics.csv, DIR/metrics.png."""

    robots: int
    """N: robots, each in its own simulator worker process (at most 32)."""
    operators: int
    """M: simulated operators (the scripted supervisor), 1 <= M <= N."""
    out: Path
    """Output folder (new or empty; --overwrite replaces an earlier fleet-bench folder)."""
    policies: str = "fifo,fleet-thrifty,cur,random"
    """Allocation policies, comma-separated: fifo, fleet-thrifty, cur, random."""
    steps: int = 300
    """Fleet steps per policy."""
    task: str = "peg"
    """peg, stack, or fake (a point on a line: no simulator, for tests and machinery benchmarks)."""
    seed: int = 0
    """Seed of the reset seeds and the allocation's tie breaks (the same for every policy)."""
    reaction_s: float = 1.1
    """Operator reaction time in seconds, rounded up to whole fleet steps (0.55 s each for peg)."""
    min_intervention_steps: int = 3
    """t_T: fleet steps an operator keeps a robot before a preemptive policy may move them."""
    hard_reset_steps: int = 5
    """t_R: fleet steps an operator spends resetting a robot that violated a constraint."""
    checkpoint: Path | None = None
    """A saved robot-gated agent (checkpoint folder) as the robot policy; default: a small ThriftyDAgger agent prepared from scripted demos and cached in --cache."""
    cache: Path | None = None
    """Cache folder for the prepared policy (default: serve's, cache/ or $THRIFTY_CACHE)."""
    overwrite: bool = False
    """Replace an earlier fleet-bench output folder."""

    def run(self) -> int:
        from app.fleet_bench import fleet_bench, print_table

        results = fleet_bench(
            robots=self.robots,
            operators=self.operators,
            policies=self.policies,
            steps=self.steps,
            out=self.out,
            task=self.task,
            seed=self.seed,
            reaction_s=self.reaction_s,
            min_intervention_steps=self.min_intervention_steps,
            hard_reset_steps=self.hard_reset_steps,
            checkpoint=self.checkpoint,
            cache=self.cache,
            overwrite=self.overwrite,
            log=lambda m: print(m, file=sys.stderr),
        )
        print(print_table(results, self.reaction_s))
        for r in results:
            print(f"{r.policy}: {r.steps_per_s:.1f} fleet steps/s (N = {self.robots}, unpaced)")
        print(f"metrics in {self.out}/metrics.csv, plot in {self.out}/metrics.png")
        return 0


Command = (
    Annotated[Serve, tyro.conf.subcommand("serve")]
    | Annotated[Demos, tyro.conf.subcommand("demos")]
    | Annotated[ConvertDemos, tyro.conf.subcommand("convert-demos")]
    | Annotated[Experiment, tyro.conf.subcommand("experiment")]
    | Annotated[Table, tyro.conf.subcommand("table")]
    | Annotated[Sweep, tyro.conf.subcommand("sweep")]
    | Annotated[FleetBench, tyro.conf.subcommand("fleet-bench")]
    | Annotated[StudyCmd, tyro.conf.subcommand("study")]
    | Annotated[Export, tyro.conf.subcommand("export")]
    | Annotated[Report, tyro.conf.subcommand("report")]
    | Annotated[Replay, tyro.conf.subcommand("replay")]
    | Annotated[Simulate, tyro.conf.subcommand("simulate")]
    | Annotated[Bot, tyro.conf.subcommand("bot")]
)


DESCRIPTION = (
    "thrifty-study: run and demo ThriftyDAgger-style fleet supervision user studies, and their "
    "headless simulation experiments. Global flags (before the subcommand): --version; --debug "
    "(show the full traceback of an internal error). Errors print one line and exit 2."
)

_BOX_EDGE = re.compile(r"^[\s\u2500-\u257f]*$")  # box-drawing characters only
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
_HELP_HINT = re.compile(r"(thrifty-study(?: [\w-]+)* --help)")


class _UsageError(Exception):
    """tyro refused the command line (its message, reduced to one line)."""


def tyro_one_line(text: str) -> str:
    """tyro's error box (title, message, the argument's help, a --help hint) as one line.
    tyro draws it with Unicode box characters, or in plain ASCII when stdout is not UTF-8."""
    text = _ANSI.sub("", text)
    title = ""
    sections: list[list[str]] = [[]]
    boxed = "\u256d" in text
    for raw in text.splitlines():
        s = raw.rstrip()
        if not s.strip():
            continue
        if s.strip().startswith("\u256d"):  # the top edge holds the title
            title = s.strip().strip("\u256d\u256e\u2500 ")
            continue
        if s.strip().startswith("\u2570"):
            continue
        s = s.strip().strip("\u2502") if boxed else s
        if _BOX_EDGE.match(s) or set(s.strip()) <= {"-"}:
            sections.append([])
            continue
        sections[-1].append(s.rstrip())
    sections = [sec for sec in sections if sec]
    if not boxed and sections and len(sections[0]) == 1 and len(sections) > 1:
        title = sections.pop(0)[0].strip()  # plain: the title stands above the first rule
    first = sections[0] if sections else []
    # keep the message and the flags it names; drop the argument's help text (indented deeper)
    indent = min((len(ln) - len(ln.lstrip()) for ln in first), default=0)
    words = [ln.strip() for ln in first if len(ln) - len(ln.lstrip()) - indent < 8]
    msg = " ".join(w for w in words if w)
    if not msg:
        msg = title or "invalid command line"
    elif title.lower() == "missing subcommand":
        msg = f"missing subcommand: {msg[0].lower()}{msg[1:]}"
    hints = _HELP_HINT.findall(text)
    if hints:
        msg = f"{msg.rstrip('.')} (see `{hints[-1]}`)"
    return " ".join(msg.split())


def _parse(args: list[str]):
    """tyro.cli, with its error box captured and turned into :class:`_UsageError`."""
    if any(a in ("-h", "--help") for a in args):
        return tyro.cli(Command, args=args, prog=PROG, description=DESCRIPTION)  # help: exit 0
    captured = io.StringIO()
    old_columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "1000"  # one line per message line in the box (no wrapping)
    try:
        with contextlib.redirect_stderr(captured):
            cmd = tyro.cli(Command, args=args, prog=PROG, description=DESCRIPTION)
        sys.stderr.write(captured.getvalue())  # tyro's warnings, if any
        return cmd
    except SystemExit as exc:
        if exc.code in (0, None):
            sys.stderr.write(captured.getvalue())
            raise
        raise _UsageError(tyro_one_line(captured.getvalue())) from None
    finally:
        if old_columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old_columns


def version() -> str:
    try:
        from importlib.metadata import version as _v

        return _v("thrifty-study")
    except Exception:  # noqa: BLE001 - not installed (a source tree on sys.path)
        return "unknown"


def _error(message: str) -> int:
    line = " ".join(str(message).split()) or "failed"
    print(f"{PROG}: error: {line}", file=sys.stderr, flush=True)
    return 2


def _os_error(exc: OSError) -> str:
    what = getattr(exc, "filename", None)
    why = exc.strerror or str(exc)
    return f"{what}: {why}" if what else why


def _internal(exc: BaseException, debug: bool) -> int:
    if debug:
        traceback.print_exception(exc, file=sys.stderr)
        print(f"{PROG}: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    text = "".join(traceback.format_exception(exc))
    where = (
        Path(tempfile.gettempdir())
        / f"thrifty-study-error-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.txt"
    )
    try:
        where.write_text(f"thrifty-study {version()} {sys.argv!r}\n{text}", encoding="utf-8")
        saved = f"the full traceback is in {where}"
    except OSError:
        saved = "rerun with --debug to see the traceback"
    brief = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
    print(
        f"{PROG}: internal error ({brief}); {saved} (or rerun with --debug); please report it",
        file=sys.stderr,
        flush=True,
    )
    return 1


def _new_names(args: list[str]) -> list[str]:
    """Older flag names (``ALIASES``) replaced by today's, for the subcommand given."""
    names = ALIASES.get(args[0], {}) if args else {}
    out = list(args[:1])
    for a in args[1:]:
        flag, eq, value = a.partition("=")
        out.append(names[flag] + eq + value if flag in names else a)
    return out


def _quiet_stdout() -> None:
    """After a broken pipe: send what is left of stdout nowhere (no error at exit)."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def main(argv: list[str] | None = None) -> int:
    """The console script: see the module docstring for the exit statuses."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = False
    while args and args[0] in ("--debug", "--version"):
        if args[0] == "--version":
            print(f"{PROG} {version()}")
            return 0
        debug = True
        args.pop(0)
    args = _new_names(args)
    try:
        cmd = _parse(args)
    except _UsageError as exc:
        return _error(str(exc))
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    except BrokenPipeError:  # help piped into `head`
        _quiet_stdout()
        return 0
    previous = _on_sigterm()
    _SIGTERM_SEEN.clear()
    try:
        return int(cmd.run() or 0)
    except Exception as exc:  # noqa: BLE001 - sorted out by _failed, or the SIGTERM decides
        if not _SIGTERM_SEEN:
            return _failed(exc, debug)
        # a SIGTERM came, and something failed on the way out (a part that did not close): the
        # SIGTERM decides the exit, and the workers must still be ended, or the interpreter's
        # exit waits on a process pool that goes on alone
        if debug:
            traceback.print_exc()
        return _terminated()
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (Terminated)
        if not (isinstance(exc, Terminated) or _SIGTERM_SEEN):
            print(f"{PROG}: interrupted", file=sys.stderr)
            return 130
        return _terminated()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _terminated() -> int:
    """After a SIGTERM (also when a library turned the Terminated into a plain KeyboardInterrupt
    on its way up, as Ray's waits do): the command's own finally blocks have run; what is still
    running (a preparation thread's process pool, simulator workers) is ended here: a SIGTERM
    reaches only this process, and its workers would otherwise go on alone. Exit 143."""
    import multiprocessing

    for child in multiprocessing.active_children():
        child.terminate()
    print(f"{PROG}: terminated", file=sys.stderr)
    return 143


def _failed(exc: Exception, debug: bool) -> int:
    """The exit code and one line for a command that failed (no signal)."""
    try:
        raise exc
    except BrokenPipeError:  # output piped into `head` and the like
        _quiet_stdout()
        return 0
    except ThriftyError as exc:
        if debug:
            traceback.print_exc()
        return _error(str(exc))
    except OSError as exc:  # includes h5py's file errors
        if debug:
            traceback.print_exc()
        return _error(_os_error(exc))
    except sqlite3.Error as exc:
        return _error(f"SQLite: {exc}")
    except tomllib.TOMLDecodeError as exc:
        return _error(f"TOML: {exc}")
    except Exception as exc:  # noqa: BLE001 - an internal error: exit 1, traceback to a file
        return _internal(exc, debug)


_SIGTERM_SEEN: list[int] = []  # non-empty once this command got a SIGTERM


def _raise_terminated(signum: int, frame: Any) -> None:
    _SIGTERM_SEEN.append(signum)
    raise Terminated  # thrifty_core.errors: unwinds like Ctrl-C; main() exits 143


def _on_sigterm() -> Any:
    """Install the SIGTERM handler (main thread only); returns the handler it replaced."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_terminated)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
