"""Algorithm 1 headless: the paper's simulation experiments with a scripted supervisor.

One run = one algorithm on one task with one seed:

1. Offline demos D_h from the key-press supervisor (30 for peg insertion; BC gets 50% more on
   peg and twice as many on stacking, as in the appendix).
2. Initial BC fit of the ensemble with a hold-out (thresholds / classifier from it), then a
   refit on all of D_h (Algorithm 1 line 2; ``Agent.fit_initial``).
3. D_r from ``q_rollouts`` autonomous episodes of pi_r; Q fit on D_r U D_h (risk algorithms).
4. Iterations of ~``iteration_steps`` env steps: a fleet of one robot whose "human" is the
   supervisor (robot-gated: it answers requests until the algorithm cedes; HG-DAgger: it takes
   over and hands back with the simulated gate). Each iteration ends at the first episode
   boundary after its step budget; then pi_r is retrained on D_h, ``q_rollouts`` new
   autonomous episodes join D_r, and Q is refit on D_r U D_h.
5. ``eval_episodes`` autonomous episodes of the final pi_r (Auto Succ.).
6. ``exec_episodes`` episodes of the final pi_r WITH its gate and the supervisor answering,
   learning off (no labels kept, no retraining, thresholds frozen, no LazyDAgger noise, which
   only serves to spread training data): the execution-time half of
   appendix Table 4 (T Ints, T Acts (H) online only, T Acts (R)) and the mixed policy's
   success there. Same scenes (seeds) as the autonomous evaluation. Not for BC (N/A in the
   paper). The appendix does not say how many execution episodes it ran; the default, 20, is
   the order its Table 4 implies (2,100-3,000 execution actions at up to 175 per episode).

Outputs in ``out/``: ``config.json``, ``state.json`` (resume point), ``checkpoints/iter_K/``
(agent: torch tensors + JSON, no pickles), ``data/`` (D_h, D_r as .npz), ``steps/iter_K.csv``
and ``steps/exec.csv`` (per-step gate log), ``episodes.csv`` (column ``stage``: train, then exec)
and ``summary.json`` (the metrics of appendix tables 4 and 5, the execution-time columns, and
SafeDAgger/LazyDAgger's labelled-unsafe fraction per classifier fit).
A run interrupted at any point resumes from its last completed iteration; in the autonomous
evaluation, from its last saved chunk of ``EVAL_CHUNK`` episodes per rollout worker (the
execution-time episodes rerun whole).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from thrifty_core import events
from thrifty_core.agent_controller import AgentController
from thrifty_core.control import Control
from thrifty_core.demos import SEED_DEMOS, SEED_ONLINE, collect_demos
from thrifty_core.errors import ThriftyError
from thrifty_core.events import Emitter, Event, ListSink
from thrifty_core.fleet import Fleet, Label, LocalBackend, run_headless
from thrifty_core.fleet.responders import ScriptedResponder
from thrifty_core.outpaths import check_input_file
from thrifty_core.rollouts import (
    TRANSITION_KEYS,
    autonomous_rollouts,
    concat_transitions,
    episode_outcomes,
    episode_transitions,
)
from thrifty_core.tasks import make_task

if TYPE_CHECKING:
    from thrifty_core.learning.agent import Agent
    from thrifty_core.learning.ensemble import FitReport
    from thrifty_core.tasks.base import Task

SEED_ROLLOUTS = 300_000
SEED_MAX = 100_000  # keeps every derived seed (SEED_ONLINE + 10_000 * seed + episode) < 2**32
SEED_EVAL = 0
# evaluation episodes per saved chunk and rollout worker: an interrupted evaluation resumes at
# the first chunk not saved (each episode has its own seed, so the chunks add up to one run)
EVAL_CHUNK = 10
REFIT_SCHEDULES = ("fixed", "growing")
BC_DEMO_FACTOR = {"peg": 1.5, "stack": 2.0}
STATE_VERSION = 1


@dataclass
class ExperimentConfig:
    algo: str
    task: str = "peg"
    online_steps: int = 10_000
    iteration_steps: int = 2_000
    seed: int = 0
    demos: int = 30
    bc_demo_factor: float | None = None
    demo_mode: str = "keys"
    supervisor_mode: str = "keys"
    q_rollouts: int = 10
    eval_episodes: int = 100
    alpha_h: float = 0.01
    policy_steps: int | None = None  # override the 5 x 500 ensemble steps (quick runs)
    q_steps: int | None = None  # override Q gradient steps (quick runs)
    demos_file: str | None = None  # reuse demos from an HDF5 file instead of collecting
    horizon: int | None = None  # None: the task's (175); smaller only for quick tests
    physics: str = "lite"  # robosuite's lite_physics (its default, True) or "classic" (False)
    rollout_workers: int = 1  # >1: eval and Q rollouts in that many simulator processes, batched policy
    exec_episodes: int = 20  # execution-time episodes (gate + supervisor, learning off); 0: skip
    # gradient steps of the refits after online iteration k (policy, and SafeDAgger/LazyDAgger's
    # classifier): "fixed" = the initial fit's 5 x 500 every time (the appendix gives one count);
    # "growing" = 500 x (5 + k), as the authors' code (their thriftydagger.py / lazydagger.py)
    refit_schedule: str = "fixed"

    def validate(self) -> None:
        from thrifty_core.learning.gating import get_algorithm
        from thrifty_core.tasks import TASK_NAMES

        get_algorithm(self.algo)
        if self.task not in TASK_NAMES:
            raise ThriftyError(f"unknown task {self.task!r}; choose one of: {', '.join(TASK_NAMES)}")
        for name in ("online_steps", "iteration_steps", "demos", "eval_episodes"):
            if getattr(self, name) < 1 and not (name == "online_steps" and self.algo == "bc"):
                raise ThriftyError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.q_rollouts < 0:
            raise ThriftyError("--q-rollouts must be >= 0")
        if (
            isinstance(self.exec_episodes, bool)
            or not isinstance(self.exec_episodes, int)
            or self.exec_episodes < 0
        ):
            raise ThriftyError(f"--exec-episodes must be >= 0, got {self.exec_episodes}")
        if not 0 < self.alpha_h < 1:
            raise ThriftyError(f"--alpha-h must be in (0, 1), got {self.alpha_h}")
        # everything a later phase would refuse is refused here, before the run folder exists
        if not 0 <= self.seed <= SEED_MAX:
            raise ThriftyError(f"--seed must be 0..{SEED_MAX}, got {self.seed}")
        for name in ("policy_steps", "q_steps", "horizon"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ThriftyError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
        if (
            isinstance(self.rollout_workers, bool)
            or not isinstance(self.rollout_workers, int)
            or not 1 <= self.rollout_workers <= 64
        ):
            raise ThriftyError(f"--rollout-workers must be 1..64, got {self.rollout_workers}")
        if self.refit_schedule not in REFIT_SCHEDULES:
            raise ThriftyError(f"--refit-schedule must be fixed or growing, got {self.refit_schedule!r}")
        if self.physics not in ("lite", "classic"):
            raise ThriftyError(f"--physics must be lite or classic, got {self.physics!r}")
        for name in ("demo_mode", "supervisor_mode"):
            if getattr(self, name) not in ("keys", "continuous"):
                raise ThriftyError(
                    f"--{name.replace('_', '-')} must be keys or continuous, got {getattr(self, name)!r}"
                )
        if self.bc_demo_factor is not None and not 0 < self.bc_demo_factor <= 100:
            raise ThriftyError(f"bc_demo_factor must be in (0, 100], got {self.bc_demo_factor}")
        if self.demos_file is not None:
            p = check_input_file(self.demos_file, f"--demos-file {self.demos_file}")
            try:
                with open(p, "rb") as f:
                    sig = f.read(8)
            except OSError as e:
                raise ThriftyError(f"--demos-file {p}: cannot read it ({e.strerror})") from None
            if sig != b"\x89HDF\r\n\x1a\n":
                raise ThriftyError(
                    f"--demos-file {p}: not an HDF5 file (write one with `thrifty-study demos`)"
                )

    @property
    def n_demos(self) -> int:
        if self.algo != "bc":
            return self.demos
        factor = self.bc_demo_factor if self.bc_demo_factor is not None else BC_DEMO_FACTOR[self.task]
        return int(round(self.demos * factor))


@dataclass
class EpisodeRecord:
    iteration: int
    episode: int
    seed: int
    success: bool
    steps: int
    human_actions: int
    robot_actions: int
    interventions: int


@dataclass
class RunState:
    version: int = STATE_VERSION
    iteration: int = 0  # completed online iterations
    env_steps: int = 0  # online env steps so far (human + robot)
    episodes_started: int = 0
    phase: str = "online"  # online | eval | exec | complete
    episodes: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    offline_human_actions: int = 0
    auto_success: int | None = None
    auto_episodes: int = 0
    eval_done: int = 0  # evaluation episodes finished and saved (resume point of phase eval)
    eval_success: int = 0  # successes among them
    # one per evaluation episode, in seed order: {"seed", "success", "steps"} (for paired
    # comparisons on the same seeds; a run whose evaluation began before these were recorded
    # has fewer than eval_done)
    eval_outcomes: list[dict[str, Any]] = field(default_factory=list)
    robot_mode_steps: int = 0
    # one entry per discrepancy-classifier fit (SafeDAgger/LazyDAgger): iteration (0 = the
    # initial fit), rows of D_h, labelled-unsafe rows and their share
    classifier_fits: list[dict[str, Any]] = field(default_factory=list)
    exec_episodes: list[dict[str, Any]] = field(default_factory=list)  # execution-time episodes


def refit_steps(config: ExperimentConfig, iteration: int, default: int) -> int | None:
    """Gradient steps of a refit after online iteration ``iteration`` (1-based): the initial
    fit's (``config.policy_steps``, else the model's ``default``; None = the model's own) with
    the fixed schedule, that x (5 + k) / 5 with the growing one (500 x (5 + k) by default)."""
    if config.refit_schedule == "fixed":
        return config.policy_steps
    base = config.policy_steps if config.policy_steps is not None else default
    return max(1, round(base * (5 + iteration) / 5))


def _atomic_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default))
    os.replace(tmp, path)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _load_transitions(path: Path, *, empty_ok: bool) -> dict[str, np.ndarray]:
    """A run's D_h or D_r (``TRANSITION_KEYS``, one row per transition); a damaged file is one
    ThriftyError naming it."""

    def bad(what: str) -> ThriftyError:
        return ThriftyError(f"{path}: {what}; restore it, or start the run again in a new --out")

    if not path.is_file():
        raise bad("missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise bad(f"not a readable .npz ({type(exc).__name__}: {exc})") from None
    if not arrays and empty_ok:
        return arrays
    if set(arrays) != set(TRANSITION_KEYS):
        raise bad(f"holds {sorted(arrays)}, not the transitions {list(TRANSITION_KEYS)}")
    if len({len(a) for a in arrays.values()}) != 1 or not len(arrays["obs"]):
        raise bad("its arrays have different or zero lengths")
    return arrays


class StepLog(AgentController):
    """Per-step decisions: the agent's controller (thrifty_core.agent_controller), recording
    what the gate saw and said."""

    FIELDS = (
        "iteration",
        "episode",
        "t",
        "mode",
        "ask_or_cede",
        "reason",
        "novelty",
        "risk",
        "delta_h",
        "beta_h",
        "delta_r",
        "beta_r",
    )

    def __init__(self, agent: Any, iteration: int, learn: bool = True) -> None:
        super().__init__(agent, learn=learn)  # learn False (execution time): no tuning, no re-tuning
        self.iteration = iteration
        self.rows: list[tuple] = []
        self.episode = 0
        self.t = 0

    def _th(self) -> tuple:
        th = self.agent.thresholds
        return tuple(getattr(th, k, None) for k in ("delta_h", "beta_h", "delta_r", "beta_r"))

    def decide_robot(self, obs: np.ndarray):
        d = super().decide_robot(obs)  # human-gated: the simulated human takes over through the fleet
        self.rows.append(
            (
                self.iteration,
                self.episode,
                self.t,
                "robot",
                int(d.ask_help),
                d.reason,
                _f(d.novelty),
                _f(d.risk),
                *self._th(),
            )
        )
        return d

    def decide_human(self, obs: np.ndarray, a_h: np.ndarray):
        d = super().decide_human(obs, a_h)
        sig = getattr(self.agent, "last_signals", None)
        self.rows.append(
            (
                self.iteration,
                self.episode,
                self.t,
                "human",
                int(d.cede),
                d.reason,
                _f(getattr(sig, "novelty", None)),
                _f(getattr(sig, "risk", None)),
                *self._th(),
            )
        )
        return d

    def csv_text(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.FIELDS)
        w.writerows(self.rows)
        return buf.getvalue()


def _f(x: Any) -> float | str:
    if x is None:
        return ""
    x = float(x)
    return "" if math.isnan(x) else round(x, 6)


def stored_config_diff(out: str | os.PathLike[str], config: ExperimentConfig) -> list[str]:
    """The fields in which the run in ``out`` (its ``config.json``) differs from ``config``
    (empty: the same run). Fields added after a run started take their defaults."""
    cfg_path = Path(out) / "config.json"
    try:
        old = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ThriftyError(f"{cfg_path} is corrupt; remove {out} to start over") from None
    if not isinstance(old, dict):
        raise ThriftyError(f"{cfg_path} is corrupt; remove {out} to start over")
    new = asdict(config)
    old = {**asdict(ExperimentConfig(algo=config.algo)), **old}
    return sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))


class Experiment:
    """A resumable Algorithm-1 run; see the module docstring."""

    def __init__(
        self,
        config: ExperimentConfig,
        out: str | os.PathLike[str],
        progress: Callable[[str, int, int], None] | None = None,
        log: Callable[[str], None] = print,
    ) -> None:
        from thrifty_core.outpaths import check_output_dir

        config.validate()
        self.config = config
        self.out = Path(out)
        check_output_dir(self.out, flag="--out")  # a file, or unwritable: refused, nothing made
        self.progress = progress or (lambda stage, done, total: None)
        self.log = log
        self.task: Task  # set by run() (the simulator) and by _setup/_load (the agent)
        self.agent: Agent
        self.state = RunState()
        self.dh: dict[str, np.ndarray] = {}  # D_h as transitions (obs, act, next_obs, goal, done)
        self.dr: dict[str, np.ndarray] = {}  # D_r, same layout

    # ------------------------------------------------------------------ files
    def _check_out(self) -> bool:
        """Returns True when resuming an existing run in ``out``."""
        cfg_path = self.out / "config.json"
        if cfg_path.exists():
            diff = stored_config_diff(self.out, self.config)
            if diff:
                raise ThriftyError(
                    f"{self.out} holds a run with a different configuration "
                    f"({', '.join(diff)}); use another --out or the same flags to resume"
                )
            return (self.out / "state.json").exists()
        if self.out.exists() and any(self.out.iterdir()):
            raise ThriftyError(f"{self.out} exists and is not an experiment folder; choose an empty --out")
        self.out.mkdir(parents=True, exist_ok=True)
        _atomic_json(cfg_path, asdict(self.config))
        return False

    def _save(self) -> None:
        from thrifty_core.learning.checkpoint import save_agent

        ck = self.out / "checkpoints" / f"iter_{self.state.iteration}"
        if ck.exists():
            shutil.rmtree(ck)
        save_agent(self.agent, ck)
        (self.out / "data").mkdir(exist_ok=True)
        _save_npz(self.out / "data" / "D_h.npz", **self.dh)
        _save_npz(self.out / "data" / "D_r.npz", **self.dr)
        self.state.timings["saved_at"] = time.time()
        _atomic_json(self.out / "state.json", asdict(self.state))

    def _read_state(self) -> RunState:
        """The run's ``state.json``, checked before anything else is done (state_check.py)."""
        from thrifty_core.state_check import check_state, dataclass_fields

        path = self.out / "state.json"
        try:
            raw = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ThriftyError(
                f"{path} is not valid JSON ({exc}); restore it, or start again in a new --out"
            ) from None
        if isinstance(raw, dict) and raw.get("version") != STATE_VERSION:
            raise ThriftyError(
                f"{path} has state version {raw.get('version')}, this program reads {STATE_VERSION}"
            )
        c = self.config
        check_state(
            path,
            raw,
            state_fields=dataclass_fields(RunState),
            episode_fields=dataclass_fields(EpisodeRecord),
            eval_episodes=c.eval_episodes,
            iterations=-(-c.online_steps // c.iteration_steps),
        )
        return RunState(**raw)

    def _load(self, state: RunState) -> None:
        from thrifty_core.learning.checkpoint import load_agent

        self.state = state
        self.agent = load_agent(self.out / "checkpoints" / f"iter_{self.state.iteration}")
        self.dh = _load_transitions(self.out / "data" / "D_h.npz", empty_ok=False)
        self.dr = _load_transitions(self.out / "data" / "D_r.npz", empty_ok=True)

    def _task_options(self) -> dict[str, Any]:
        opts: dict[str, Any] = {"physics": self.config.physics}
        if self.config.horizon is not None:
            opts["horizon"] = int(self.config.horizon)
        return opts

    # ------------------------------------------------------------------ phases
    def _demos(self) -> list:
        """The offline demo episodes (collected with the supervisor, or read from a file)."""
        c = self.config
        if c.demos_file:
            from thrifty_core.datasets import load_dataset

            ds = load_dataset(c.demos_file)
            eps = [e for e in ds.episodes if e.success][: c.n_demos]
            if len(eps) < c.n_demos:
                raise ThriftyError(f"{c.demos_file} has {len(eps)} successful demos; {c.n_demos} needed")
        else:
            eps, stats, task = collect_demos(
                c.task,
                c.n_demos,
                mode=c.demo_mode,
                seed=SEED_DEMOS + 1000 * c.seed,
                task_options=self._task_options(),
                progress=lambda ok, tried, n: self.progress("demos", ok, c.n_demos),
            )
            task.close()
        return eps

    def _rollouts(
        self,
        n: int,
        seed0: int,
        stage: str,
        done0: int = 0,
        total: int | None = None,
        outcomes: list[dict[str, Any]] | None = None,
    ) -> tuple[dict[str, np.ndarray], int]:
        """``n`` autonomous episodes of pi_r: transitions for D_r and the success count (in
        ``rollout_workers`` simulator processes with one batched policy call per step when > 1).
        Progress counts from ``done0`` of ``total`` (a chunk of a longer evaluation); each
        episode's seed, success and steps are appended to ``outcomes`` when given."""
        total = n if total is None else total
        if self.config.rollout_workers > 1 and n > 1:
            from thrifty_core.parallel_rollouts import parallel_rollouts

            trans, successes, lengths = parallel_rollouts(
                self.config.task,
                self._task_options(),
                lambda obs: self.agent.evaluate(obs).action,
                range(seed0, seed0 + n),
                self.config.rollout_workers,
                lambda i: self.progress(stage, done0 + i, total),
            )
        else:
            trans, successes, lengths = autonomous_rollouts(
                self.task,
                lambda obs: self.agent.evaluate(obs).action,
                range(seed0, seed0 + n),
                lambda i: self.progress(stage, done0 + i, total),
            )
        if outcomes is not None:
            outcomes.extend(episode_outcomes(trans, lengths, seed0))
        return trans, successes

    def _transitions(self):
        from thrifty_core.learning.qrisk import Transitions

        both = concat_transitions(self.dr, self.dh)
        return Transitions(*(both[k] for k in ("obs", "act", "next_obs", "goal", "done")))

    def _fit_q(self) -> None:
        if self.agent.spec.uses_risk:
            t0 = time.time()
            self.agent.fit_q(
                self._transitions(), lambda s, d, n: self.progress("fit Q", d, n), steps=self.config.q_steps
            )
            self.state.timings["fit_q_s"] = self.state.timings.get("fit_q_s", 0.0) + time.time() - t0

    # ------------------------------------------------------------------ online
    def _run_fleet(
        self,
        it: int,
        first_episode: int,
        seeds: Callable[[int], int],
        stop: Callable[[Fleet], bool],
        learn: bool,
    ) -> tuple[Fleet, list[Label], list[EpisodeRecord], StepLog]:
        """Episodes of pi_r with its gate and the scripted supervisor answering, until ``stop``
        holds at an episode boundary. ``learn=False`` (execution time): thresholds frozen (no
        tuning samples, no re-tuning); the caller keeps no labels."""
        c = self.config
        sink = ListSink()
        emitter = Emitter(sink)
        log = StepLog(self.agent, it, learn=learn)
        labels: list[Label] = []
        episode_ints = [0]
        records: list[EpisodeRecord] = []

        def on_event(ev: Event) -> None:
            if isinstance(ev, (events.HelpRequest, events.Takeover)):
                episode_ints[0] += 1
            elif isinstance(ev, events.EpisodeEnd):
                idx = first_episode + int(ev.episode or 0)
                records.append(
                    EpisodeRecord(
                        it,
                        idx,
                        seeds(idx),
                        bool(ev.success),
                        int(ev.steps),
                        int(ev.human_actions),
                        int(ev.robot_actions),
                        episode_ints[0],
                    )
                )
                episode_ints[0] = 0
                log.episode = idx + 1
                log.t = 0
            elif isinstance(ev, (events.RobotAction, events.HumanAction)):
                log.t = int(ev.t or 0)

        emitter.add_listener(on_event)
        spec = self.agent.spec
        fleet = Fleet(
            1,
            log,
            emitter,
            steps=10**9,
            human_gated=not spec.robot_gated,
            seeds=lambda robot, ep: seeds(first_episode + ep),
            # LazyDAgger's noise spreads the training data; with learning off there is none
            human_noise_std=spec.supervisor_noise_std if learn else 0.0,
            rng=np.random.default_rng([c.seed, it]),
            on_label=labels.append,
        )
        log.episode = first_episode
        from thrifty_core.simulated_human import SimulatedHuman
        from thrifty_core.supervisors import make_supervisor

        responder = ScriptedResponder(
            lambda: make_supervisor(self.task.spec, mode=c.supervisor_mode),
            1,
            robot_action=(lambda obs: self.agent.evaluate(obs).action) if not spec.robot_gated else None,
            simulated_human=SimulatedHuman if not spec.robot_gated else None,
        )

        def on_tick(f: Fleet) -> None:
            if stop(f) and f.robots[0].t == 0 and f.serving is None:
                f.finish("iteration" if learn else "execution")

        run_headless(fleet, LocalBackend([self.task], record_states=False), responder, on_tick=on_tick)
        return fleet, labels, records, log

    def _iteration(self) -> None:
        c = self.config
        it = self.state.iteration + 1
        budget = min(c.iteration_steps, c.online_steps - self.state.env_steps)
        start_steps = self.state.env_steps

        def stop(f: Fleet) -> bool:
            done_steps = f.counters.human_actions + f.counters.robot_actions
            self.progress("online", start_steps + done_steps, c.online_steps)
            return done_steps >= budget

        t0 = time.time()
        fleet, labels, records, log = self._run_fleet(
            it,
            self.state.episodes_started,
            lambda idx: SEED_ONLINE + 10_000 * c.seed + idx,
            stop,
            learn=True,
        )
        self.state.timings[f"iter_{it}_online_s"] = time.time() - t0
        # aggregate
        self.state.env_steps += fleet.counters.human_actions + fleet.counters.robot_actions
        self.state.robot_mode_steps += fleet.counters.robot_actions
        self.state.episodes_started += fleet.robots[0].episodes_done
        self.state.episodes.extend(asdict(r) for r in records)
        human = [lab for lab in labels if lab.mode is Control.HUMAN]
        robot = [lab for lab in labels if lab.mode is Control.ROBOT]
        if human:
            self.dh = concat_transitions(self.dh, _label_transitions(human))
        if robot:
            self.dr = concat_transitions(self.dr, _label_transitions(robot))
        steps_dir = self.out / "steps"
        steps_dir.mkdir(exist_ok=True)
        tmp = steps_dir / f"iter_{it}.csv.tmp"
        tmp.write_text(log.csv_text())
        os.replace(tmp, steps_dir / f"iter_{it}.csv")
        # retrain (Algorithm 1 lines 24-26)
        t0 = time.time()
        self.agent.fit_policy(
            self.dh["obs"],
            self.dh["act"],
            lambda s, d, n: self.progress("fit policy", d, n),
            steps=refit_steps(c, it, self.agent.config.ensemble.total_steps),
        )
        if self.agent.classifier is not None:
            rep = self.agent.fit_classifier(
                self.dh["obs"],
                self.dh["act"],
                lambda s, d, n: self.progress("fit classifier", d, n),
                steps=refit_steps(c, it, self.agent.classifier.config.steps),
            )
            self._record_classifier_fit(it, rep)
        if self.agent.spec.uses_risk:
            part, _ = self._rollouts(
                c.q_rollouts, SEED_ROLLOUTS + 10_000 * c.seed + 100 * it, "rollouts for Q"
            )
            self.dr = concat_transitions(self.dr, part)
            self._fit_q()
        self.agent.new_iteration()
        self.state.timings[f"iter_{it}_train_s"] = time.time() - t0
        self.state.iteration = it
        if self.state.env_steps >= c.online_steps:
            self.state.phase = "eval"
        self._save()

    def _record_classifier_fit(self, it: int, rep: FitReport) -> None:
        self.state.classifier_fits.append(
            {
                "iteration": it,
                "rows": int(rep.extra["rows"]),
                "unsafe": int(rep.extra["positives"]),
                "unsafe_fraction": float(rep.extra["unsafe_fraction"]),
            }
        )

    def _execution(self) -> None:
        """Execution time (appendix Table 4, right half): the final pi_r with its gate and the
        supervisor answering, learning off, on the autonomous evaluation's scenes."""
        c = self.config
        n = c.exec_episodes

        def stop(f: Fleet) -> bool:
            self.progress("execution", f.robots[0].episodes_done, n)
            return f.robots[0].episodes_done >= n

        t0 = time.time()
        _, _, records, log = self._run_fleet(0, 0, lambda idx: SEED_EVAL + idx, stop, learn=False)
        self.state.exec_episodes = [asdict(r) for r in records[:n]]
        (self.out / "steps").mkdir(exist_ok=True)
        tmp = self.out / "steps" / "exec.csv.tmp"
        tmp.write_text(log.csv_text())
        os.replace(tmp, self.out / "steps" / "exec.csv")
        self.state.timings["exec_s"] = time.time() - t0

    def _evaluate(self) -> None:
        """The autonomous evaluation in chunks, each saved to state.json when it finishes: a
        resumed run starts at the first unsaved episode (seeds ``SEED_EVAL + i`` whatever the
        chunking, so an interrupted evaluation counts the same episodes as a whole one)."""
        n = self.config.eval_episodes
        st = self.state
        if 0 < st.eval_done < n:
            self.log(f"evaluation resumes at episode {st.eval_done + 1} of {n}")
        chunk = EVAL_CHUNK * max(1, self.config.rollout_workers)
        while st.eval_done < n:
            first, k = st.eval_done, min(chunk, n - st.eval_done)
            t0 = time.time()
            outs: list[dict[str, Any]] = []
            _, succ = self._rollouts(
                k, SEED_EVAL + first, "autonomous eval", done0=first, total=n, outcomes=outs
            )
            st.eval_outcomes.extend(outs)
            st.eval_success += int(succ)
            st.eval_done += k
            st.timings["eval_s"] = st.timings.get("eval_s", 0.0) + time.time() - t0
            _atomic_json(self.out / "state.json", asdict(st))
        st.auto_success = st.eval_success
        st.auto_episodes = n

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        resuming = self._check_out()
        self._lock()
        c = self.config
        try:  # everything a resume reads is checked before the simulator starts
            if resuming:
                self._load(self._read_state())
            self.task = make_task(c.task, **self._task_options())
        except BaseException:
            self._unlock()
            raise
        try:
            if resuming:
                self.log(
                    f"resuming {self.out} at iteration {self.state.iteration} "
                    f"({self.state.env_steps} online steps, phase {self.state.phase})"
                )
            else:
                self._setup(self._demos())
            while self.state.phase == "online":
                self._iteration()
            if self.state.phase == "eval":
                self._evaluate()
                runs_exec = self.agent.spec.learns_online and c.exec_episodes > 0
                self.state.phase = "exec" if runs_exec else "complete"
                _atomic_json(self.out / "state.json", asdict(self.state))
            if self.state.phase == "exec":  # resumed here: rerun it whole (the agent is unchanged)
                self._execution()
                self.state.phase = "complete"
                _atomic_json(self.out / "state.json", asdict(self.state))
            summary = summarize(self.config, self.state)
            _atomic_json(self.out / "summary.json", summary)
            self._write_episodes_csv()
            return summary
        finally:
            self.task.close()
            self._unlock()

    def _lock(self) -> None:
        """One process per run folder: a second one would interleave its writes with the first's."""
        import fcntl

        self._lock_file: IO[str] | None = open(self.out / ".lock", "w")
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock_file.close()
            self._lock_file = None
            raise ThriftyError(
                f"another process is running the experiment in {self.out}; "
                "wait for it (or stop it) and run this command again to resume"
            ) from None

    def _unlock(self) -> None:
        f = getattr(self, "_lock_file", None)
        if f is not None:
            f.close()  # closing the file releases the lock
            self._lock_file = None

    def _setup(self, eps) -> None:
        """Algorithm 1 lines 1-5: D_h, initial BC and thresholds, D_r and Q."""
        from thrifty_core.learning.agent import Agent, AgentConfig

        c = self.config
        self.dh = episode_transitions(eps)
        self.state.offline_human_actions = int(len(self.dh["obs"]))
        self.agent = Agent(
            AgentConfig(
                algorithm=c.algo, obs_dim=self.task.spec.obs_dim, act_dim=5, alpha_h=c.alpha_h, seed=c.seed
            )
        )
        t0 = time.time()
        init = self.agent.fit_initial(
            self.dh["obs"],
            self.dh["act"],
            lambda s, d, n: self.progress(f"fit {s}", d, n),
            steps=c.policy_steps,
            classifier_steps=c.policy_steps,
        )
        if init.classifier is not None:
            self._record_classifier_fit(0, init.classifier)
        self.state.timings["fit_initial_s"] = time.time() - t0
        if self.agent.spec.uses_risk:
            part, _ = self._rollouts(c.q_rollouts, SEED_ROLLOUTS + 10_000 * c.seed, "rollouts for Q")
            self.dr = concat_transitions(self.dr, part)
            self._fit_q()
        self.state.phase = "online" if (self.agent.spec.learns_online and c.online_steps > 0) else "eval"
        self._save()

    def _write_episodes_csv(self) -> None:
        """Training episodes (``stage`` train), then execution-time ones (``stage`` exec)."""
        rows = [{**e, "stage": "train"} for e in self.state.episodes]
        rows += [{**e, "stage": "exec"} for e in self.state.exec_episodes]
        if not rows:
            return
        fields = list(rows[0].keys())
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
        tmp = self.out / "episodes.csv.tmp"
        tmp.write_text(buf.getvalue())
        os.replace(tmp, self.out / "episodes.csv")


def _label_transitions(labels: list[Label]) -> dict[str, np.ndarray]:
    return {
        "obs": np.array([x.obs for x in labels]),
        "act": np.array([x.action for x in labels]),
        "next_obs": np.array([x.next_obs for x in labels]),
        "goal": np.array([x.success for x in labels]),
        "done": np.array([x.done for x in labels]),
    }


def _mean_std(xs: list[float]) -> tuple[float | None, float | None]:
    if not xs:
        return None, None
    a = np.asarray(xs, dtype=float)
    return float(a.mean()), float(a.std())


def summarize(config: ExperimentConfig, state: RunState) -> dict[str, Any]:
    """The metrics of appendix tables 4 and 5 from a run's state."""
    eps = state.episodes
    ok = [e for e in eps if e["success"]]
    ints = _mean_std([e["interventions"] for e in ok])
    acts_h = _mean_std([e["human_actions"] for e in ok])
    acts_r = _mean_std([e["robot_actions"] for e in ok])
    t_ints = sum(e["interventions"] for e in eps)
    t_h_online = sum(e["human_actions"] for e in eps)
    t_r = sum(e["robot_actions"] for e in eps)
    robot_steps = state.robot_mode_steps
    ex = state.exec_episodes
    ex_ints = sum(e["interventions"] for e in ex)
    ex_r = sum(e["robot_actions"] for e in ex)
    fits = state.classifier_fits
    return {
        "algo": config.algo,
        "task": config.task,
        "seed": config.seed,
        "online_steps": state.env_steps,
        "iterations": state.iteration,
        "episodes": len(eps),
        "ints_mean": ints[0],
        "ints_std": ints[1],
        "acts_h_mean": acts_h[0],
        "acts_h_std": acts_h[1],
        "acts_r_mean": acts_r[0],
        "acts_r_std": acts_r[1],
        "auto_success": state.auto_success,
        "auto_episodes": state.auto_episodes,
        "t_ints": t_ints,
        "t_acts_h": state.offline_human_actions + t_h_online,
        "t_acts_h_offline": state.offline_human_actions,
        "t_acts_r": t_r,
        "train_success": len(ok),
        "train_episodes": len(eps),
        "alpha_h": config.alpha_h,
        # achieved context-switch rate: interventions (robot -> human) per autonomous step
        "switch_rate": (t_ints / robot_steps) if robot_steps else None,
        # execution time (Table 4, right half): gate + supervisor, learning off; T Acts (H) is
        # online only. None when not run (BC, exec_episodes 0, runs from before issue 13).
        "exec_episodes": len(ex) if ex else None,
        "exec_success": sum(bool(e["success"]) for e in ex) if ex else None,
        "exec_t_ints": ex_ints if ex else None,
        "exec_t_acts_h": sum(e["human_actions"] for e in ex) if ex else None,
        "exec_t_acts_r": ex_r if ex else None,
        "exec_switch_rate": (ex_ints / ex_r) if ex and ex_r else None,
        # SafeDAgger/LazyDAgger: labelled-unsafe share of D_h at each classifier fit (the
        # appendix: beta_h = 0.008 marks "about 20%" unsafe); None for the other algorithms
        "unsafe_fraction_initial": fits[0]["unsafe_fraction"] if fits else None,
        "unsafe_fraction_last": fits[-1]["unsafe_fraction"] if fits else None,
        "unsafe_fraction_mean": float(np.mean([f["unsafe_fraction"] for f in fits])) if fits else None,
        "classifier_fits": fits,
        "timings": state.timings,
        "phase": state.phase,
    }
