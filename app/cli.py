"""The ``thrifty-study`` command line: one console script, tyro dataclass subcommands.

Each subcommand is a dataclass with a ``run()`` method; heavy imports (torch, robosuite, viser)
happen inside ``run`` so ``--help`` stays fast. User errors (:class:`ThriftyError`) print one
line and exit with status 2, without a traceback.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from app.bot import Bot  # light (numpy); Playwright is imported when the bot runs
from thrifty_core.errors import ThriftyError

TaskName = Literal["peg", "stack"]


def _progress_bar(total: int, desc: str, unit: str = "it"):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr)


@dataclass
class Demos:
    """Collect successful demonstrations with the scripted supervisor into an HDF5 file."""

    out: Path
    """Output HDF5 file (robomimic-style layout, see docs/DATA.md)."""
    task: TaskName = "peg"
    episodes: int = 30
    """Number of successful demos to keep (failed attempts are counted, not kept)."""
    mode: Literal["keys", "continuous"] = "keys"
    """Supervisor mode: 'keys' acts like a person at the keyboard (one key per step)."""
    seed: int = 100_000
    """Seed of the first episode; attempt i uses seed + i."""
    action_scale: float = 1.0
    """Metres/radians per unit action relative to robosuite's default (the user study used 2)."""
    noise_std: float = 0.0
    """Gaussian noise added to executed motion commands (the user study used 0.02)."""
    force: bool = False
    """Overwrite an existing output file."""

    def run(self) -> int:
        from thrifty_core.demos import write_demos

        if self.out.exists() and not self.force:
            raise ThriftyError(f"{self.out} exists; pass --force to overwrite it")
        if self.out.suffix not in (".hdf5", ".h5"):
            raise ThriftyError(f"output must end in .hdf5 or .h5, got {self.out.name}")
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
                task_options={"action_scale": self.action_scale, "noise_std": self.noise_std},
                progress=progress,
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
    force: bool = False

    def run(self) -> int:
        from thrifty_core.datasets import convert_paper_demos

        if self.out.exists() and not self.force:
            raise ThriftyError(f"{self.out} exists; pass --force to overwrite it")
        ds = convert_paper_demos(self.src, self.out)
        print(f"wrote {len(ds)} demos ({ds.num_transitions} transitions) to {self.out}")
        return 0


@dataclass
class StudyCreate:
    """Create a study database (one SQLite file) from a config (default: the paper's design)."""

    db: Path
    config: Path | None = None
    """Study config (TOML; see study/default_study.toml)."""

    def run(self) -> int:
        from study.api import create_study

        print(create_study(self.db, self.config))
        return 0


@dataclass
class StudyAdd:
    """Add a participant (a random ID unless --id is given)."""

    db: Path
    id: str | None = None
    note: str = ""

    def run(self) -> int:
        from study.api import add_participant

        print(add_participant(self.db, self.id, self.note))
        return 0


@dataclass
class StudyProgress:
    """Show the study's progress, or one participant's."""

    db: Path
    participant: str | None = None

    def run(self) -> int:
        from study.api import show_progress

        print(show_progress(self.db, self.participant))
        return 0


@dataclass
class StudyAbort:
    """Abort a participant's current step (it is kept, flagged aborted)."""

    db: Path
    participant: str
    reason: str

    def run(self) -> int:
        from study.api import abort_step

        print(abort_step(self.db, self.participant, self.reason))
        return 0


@dataclass
class StudyCmd:
    """Experimenter commands for a study database."""

    action: Annotated[
        Union[
            Annotated[StudyCreate, tyro.conf.subcommand("create")],
            Annotated[StudyAdd, tyro.conf.subcommand("add")],
            Annotated[StudyProgress, tyro.conf.subcommand("progress")],
            Annotated[StudyAbort, tyro.conf.subcommand("abort")],
        ],
        tyro.conf.OmitSubcommandPrefixes,
        tyro.conf.OmitArgPrefixes,
    ]

    def run(self) -> int:
        return self.action.run()


@dataclass
class Export:
    """Export a study to CSV files and robomimic-style HDF5 (columns in docs/DATA.md)."""

    study: Path
    """The study's SQLite file."""
    out: Path
    """A new (or empty) folder."""
    overwrite: bool = False

    def run(self) -> int:
        from study.api import export

        print(f"exported to {export(self.study, self.out, self.overwrite)}")
        return 0


@dataclass
class Report:
    """Write the study report (Markdown + PNG figures: wall clock, TLX, successes, pairs)."""

    study: Path
    out: Path
    overwrite: bool = False

    def run(self) -> int:
        from study.api import report

        print(f"report in {report(self.study, self.out, self.overwrite)}")
        return 0


@dataclass
class Serve:
    """Run the live app: the participant page, the experimenter page, three robots."""

    study: Path | None = None
    """The study's SQLite file (create it with `thrifty-study study create`)."""
    participant: str | None = None
    """Start (or resume) this participant's session at once (else: from the experimenter page)."""
    demo: bool = False
    """Demo mode: no study; switch algorithms live and watch the counters."""
    host: str = "127.0.0.1"
    """Bind address. Anything but loopback needs --token."""
    port: int = 8080
    """Participant page."""
    experimenter_port: int = 8081
    bridge_port: int = 8082
    """The page's keyboard/sound channel (a small websocket server)."""
    token: str | None = None
    """Access token required from every page when not bound to loopback (?token=...)."""
    robots: int = 3
    speed: float = 1.0
    """Simulation speed: 1 = real time, 0 = as fast as the simulators go."""
    cache: Path | None = None
    """Where prepared demos and base policies are cached (default ./cache or $THRIFTY_CACHE)."""
    prepare_only: bool = False
    """Prepare demos and base policies (or check the cache), then exit."""
    debug_endpoint: bool = False
    """Serve robot state at /debug/state on the bridge port (for `thrifty-study bot`)."""

    def run(self) -> int:
        import logging

        from app.server import ServeConfig, ThriftyApp

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        for noisy in ("websockets", "viser", "httpx"):
            logging.getLogger(noisy).setLevel(logging.WARNING)
        cfg = ServeConfig(host=self.host, port=self.port, experimenter_port=self.experimenter_port,
                          bridge_port=self.bridge_port, study=self.study, participant=self.participant,
                          demo=self.demo, robots=self.robots, speed=self.speed, cache=self.cache,
                          token=self.token, prepare_only=self.prepare_only, debug_endpoint=self.debug_endpoint)
        return ThriftyApp(cfg).run()


@dataclass
class Simulate:
    """Dry-run a study with simulated participants (no browser): the real protocol, fleet and store."""

    study: Path
    """The study's SQLite file (created with the paper's design if missing)."""
    participants: int = 1
    steps: int | None = None
    """Fleet steps per condition instead of the config's (350): a quick dry run."""
    speed: float = 0.0
    """Simulation speed (0 = as fast as possible, 1 = real time with person-like timings)."""
    cache: Path | None = None

    def run(self) -> int:
        from app.simulate import simulate_study

        res = simulate_study(self.study, self.participants, steps=self.steps, speed=self.speed,
                             cache=self.cache, log=lambda m: print(m, flush=True))
        print(f"simulated {len(res.participants)} participant(s) in {res.seconds:.0f} s: "
              f"{', '.join(res.participants)}; data in {self.study}")
        if res.person_errors:
            print(f"the simulated person hit {len(res.person_errors)} error(s), first: {res.person_errors[0]}")
            return 1
        return 0


AlgoName = Literal["thrifty", "thrifty-no-novelty", "thrifty-no-risk", "safedagger", "lazydagger", "hgdagger", "bc"]


@dataclass
class Experiment:
    """Run Algorithm 1 headless with the scripted supervisor (resumable; see docs/RESULTS.md)."""

    algo: AlgoName
    out: Path
    """Run folder. Re-running the same command resumes an interrupted run."""
    task: TaskName = "peg"
    online_steps: int = 10_000
    """Online env steps (human + robot) in total; iterations end at episode boundaries."""
    iteration_steps: int = 2_000
    """Env steps per iteration (retrain pi_r and Q after each)."""
    seed: int = 0
    demos: int = 30
    """Offline demos (BC gets 50% more on peg, 2x on stack, as in the paper)."""
    eval_episodes: int = 100
    """Autonomous episodes of the final policy (Auto Succ.)."""
    q_rollouts: int = 10
    """Autonomous episodes added to D_r for Q after every iteration."""
    alpha_h: float = 0.01
    """ThriftyDAgger's context-switch budget (switches per autonomous step)."""
    supervisor_mode: Literal["keys", "continuous"] = "keys"
    policy_steps: int | None = None
    """Override the ensemble's 5 x 500 gradient steps (quick runs)."""
    q_steps: int | None = None
    """Override the Q-function's gradient steps (quick runs)."""
    demos_file: Path | None = None
    """Reuse demos from an HDF5 file (thrifty-study demos) instead of collecting them."""
    horizon: int | None = None
    """Episode horizon (default: the task's 175); smaller only for quick smoke runs."""

    def run(self) -> int:
        from thrifty_core.experiment import Experiment as Run, ExperimentConfig

        cfg = ExperimentConfig(
            algo=self.algo, task=self.task, online_steps=self.online_steps,
            iteration_steps=self.iteration_steps, seed=self.seed, demos=self.demos,
            supervisor_mode=self.supervisor_mode, q_rollouts=self.q_rollouts,
            eval_episodes=self.eval_episodes, alpha_h=self.alpha_h, policy_steps=self.policy_steps,
            q_steps=self.q_steps, demos_file=str(self.demos_file) if self.demos_file else None,
            horizon=self.horizon,
        )
        bars: dict[str, object] = {}

        def progress(stage: str, done: int, total: int) -> None:
            bar = bars.get(stage)
            if bar is None or getattr(bar, "total", None) != total or done < bar.n:
                if bar is not None:
                    bar.close()
                bar = bars[stage] = _progress_bar(total, stage)
            bar.update(done - bar.n)

        try:
            summary = Run(cfg, self.out, progress=progress,
                          log=lambda m: print(m, file=sys.stderr)).run()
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
    """Also write the table as CSV here."""

    def run(self) -> int:
        from thrifty_core.tables import aggregate, csv_text, load_summaries, markdown

        if not self.dirs:
            raise ThriftyError("give at least one experiment folder")
        rows = aggregate(load_summaries(self.dirs))
        print(markdown(rows), end="")
        if self.csv is not None:
            tmp = self.csv.with_suffix(self.csv.suffix + ".tmp")
            tmp.write_text(csv_text(rows))
            tmp.replace(self.csv)
            print(f"wrote {self.csv}")
        return 0


Command = Union[
    Annotated[Serve, tyro.conf.subcommand("serve")],
    Annotated[Demos, tyro.conf.subcommand("demos")],
    Annotated[ConvertDemos, tyro.conf.subcommand("convert-demos")],
    Annotated[Experiment, tyro.conf.subcommand("experiment")],
    Annotated[Table, tyro.conf.subcommand("table")],
    Annotated[StudyCmd, tyro.conf.subcommand("study")],
    Annotated[Export, tyro.conf.subcommand("export")],
    Annotated[Report, tyro.conf.subcommand("report")],
    Annotated[Simulate, tyro.conf.subcommand("simulate")],
    Annotated[Bot, tyro.conf.subcommand("bot")],
]


def main(argv: list[str] | None = None) -> int:
    try:
        cmd = tyro.cli(Command, args=argv, prog="thrifty-study")
        return int(cmd.run() or 0)
    except ThriftyError as exc:
        print(f"thrifty-study: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("thrifty-study: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
