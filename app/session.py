"""Running a participant's session: what each protocol step does, for the app and headless.

:class:`Activity` is what the participant is doing right now (a Concentration game, a live
condition, a TLX form, or waiting). :class:`SessionController` turns the study protocol's steps
into activities and records everything through the study store; :class:`DemoController` runs
one condition forever with a switchable algorithm (``serve --demo``). The browser UI
(``app.server``) and the simulated participant (``study.person``) both drive these objects: the
same code runs a study with a person or with a bot.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from app.live import LiveCondition, OnlineLearner
from app.prepare import Prepared
from study.concentration import Concentration, FlipResult
from thrifty_core import events
from thrifty_core.counters import SLOW_REALTIME_FACTOR
from thrifty_core.errors import ThriftyError
from thrifty_core.events import Emitter, ListSink
from thrifty_core.fleet.clock import RealClock, VirtualClock
from thrifty_core.learning.gating import ALGORITHMS, USER_STUDY_ALGORITHMS

log = logging.getLogger(__name__)

# the demo's algorithm menu: the user study's algorithms, labelled from the registry
DEMO_ALGORITHMS = {f"{ALGORITHMS[a].label} ({ALGORITHMS[a].gating}-gated)": a for a in USER_STUDY_ALGORITHMS}


class ActivityKind(StrEnum):
    """What the participant page shows (equal to its string value, as the pages compare it)."""

    WAITING = "waiting"
    CONCENTRATION = "concentration"
    CONDITION = "condition"
    TLX = "tlx"
    DONE = "done"


@dataclass
class Activity:
    """What the participant page should show."""

    kind: ActivityKind
    title: str
    instructions: str = ""
    game: Concentration | None = None
    condition: LiveCondition | None = None
    tlx: dict[str, Any] | None = None  # the TLX step's params
    questionnaire: Any = None  # the TLX form being filled in (study.tlx.Questionnaire)
    step_index: int | None = None
    version: int = 0  # bumps whenever the activity changes (UI rebuild)


class GameRecorder:
    """Concentration flips -> events."""

    def __init__(self, game: Concentration, emit: Callable[..., Any], operator: int | None = None) -> None:
        self.game = game
        self.emit = emit
        self.operator = operator  # None: the participant's game (operator 0); k: seat k+1's own
        emit(events.GameNew(cards=game.n_cards, game=game.game, operator=operator))

    def flip(self, card: Any) -> FlipResult:
        r = self.game.flip(card)
        if r.kind == "ignored":
            return r
        op = self.operator
        self.emit(events.GameFlip(card=r.card, face=r.face, game=self.game.game, operator=op))
        if r.kind == "match":
            self.emit(
                events.GameMatch(
                    face=r.face,
                    pairs=self.game.pairs,
                    total_pairs=self.game.stats.total_pairs,
                    game=self.game.game,
                    operator=op,
                )
            )
        elif r.kind == "miss":
            self.emit(events.GameMiss(cards=[r.other, r.card], game=self.game.game, operator=op))
        return r

    def new_game_if_finished(self) -> bool:
        if self.game.new_game_if_finished():
            self.emit(events.GameNew(cards=self.game.n_cards, game=self.game.game, operator=self.operator))
            return True
        return False


class _Base:
    """Shared plumbing: workers, prepared agents, the current activity."""

    def __init__(
        self,
        prepared: Prepared,
        robots: list,
        *,
        speed: float,
        seed: int = 0,
        threshold_overrides: dict[str, dict[str, float]] | None = None,
        event_hooks: list[Callable[[Any], None]] | None = None,
        pace_s: float | None = None,
        clock: RealClock | VirtualClock | None = None,
    ) -> None:
        # the clock every live condition keeps time on (a virtual one for `simulate --clock
        # virtual`; it must be the one the events are stamped with) and the study's pace
        self.clock = clock if clock is not None else RealClock()
        self.pace_s = pace_s
        self.prepared = prepared
        self.threshold_overrides = dict(threshold_overrides or {})
        # called (on the fleet thread) with every event of every live condition, after it is
        # durable: the app plays the chime from here
        self.event_hooks: list[Callable[[Any], None]] = list(event_hooks or [])
        self.workers = robots
        self.speed = speed
        self.seed = seed
        self.lock = threading.RLock()
        self.activity = Activity(ActivityKind.WAITING, "Please wait")
        self.recorder: GameRecorder | None = None
        self._new_game_at: float | None = None  # when a finished Concentration game is replaced
        # operator seats 2..M of a robot-gated condition: their own games, stored through the
        # condition's emitter with `operator` (seat -> (activity version, recorder))
        self._seat_recorders: dict[int, tuple[int, GameRecorder]] = {}
        self.message = ""
        self._version = 0
        self._rng = np.random.default_rng(seed)

    def _set(self, activity: Activity) -> None:
        self._version += 1
        activity.version = self._version
        self.activity = activity

    # ------------------------------------------------------------ participant input
    def flip(self, card: Any) -> FlipResult | None:
        with self.lock:
            if self.recorder is None:
                return None
            r = self.recorder.flip(card)
            if r.game_finished:
                self._game_finished()
            return r

    def seat_game(self, seat: int, activity: Activity | None = None) -> Concentration | None:
        """The Concentration game operator seat ``seat`` plays: the session's for seat 0; for
        the other seats of a robot-gated part with a game, one of their own (as many cards),
        dealt when first shown and recorded like the participant's, with ``operator = seat``."""
        activity = self.activity if activity is None else activity
        if seat == 0:
            return activity.game
        cond = activity.condition
        if activity.game is None or cond is None or cond.finished or not 0 < seat < cond.operators:
            return None
        with self.lock:
            have = self._seat_recorders.get(seat)
            if have is None or have[0] != activity.version:
                game = Concentration(
                    activity.game.n_cards,
                    rng=np.random.default_rng([activity.version, seat]),
                    clock=self.clock.monotonic,
                )
                have = self._seat_recorders[seat] = (
                    activity.version,
                    GameRecorder(game, cond.fleet.emit, operator=seat),
                )
            return have[1].game

    def seat_flip(self, seat: int, card: Any) -> FlipResult | None:
        """A flip on seat ``seat``'s page (seat 0: the participant's :meth:`flip`)."""
        if seat == 0:
            return self.flip(card)
        if self.seat_game(seat) is None:
            return None
        with self.lock:
            have = self._seat_recorders.get(seat)
            if have is None or have[0] != self.activity.version:
                return None
            return have[1].flip(card)

    def key(self, key: str) -> None:
        cond = self.activity.condition
        if cond is not None and not cond.finished:
            cond.key(key)

    def take_over(self, robot: int, source: str = "button", operator: int = 0) -> None:
        cond = self.activity.condition
        if cond is not None and cond.fleet.human_gated and not cond.finished:
            cond.take_over(robot, source, operator=operator)

    def hand_back(self, operator: int = 0) -> None:
        cond = self.activity.condition
        if cond is not None and cond.fleet.human_gated and not cond.finished:
            cond.hand_back(operator=operator)

    def _game_finished(self) -> None:
        """A Concentration game was finished: a new one replaces it (after a short pause)."""
        self._new_game_at = self.clock.monotonic() + 1.0

    def tick(self) -> None:
        """Called ~20x a second by the UI loop (or the simulated participant)."""
        with self.lock:
            if self.recorder is not None:
                self.recorder.game.tick()
                due = self._new_game_at
                if due is not None and self.clock.monotonic() >= due:
                    self._new_game_at = None
                    self.recorder.new_game_if_finished()
            for version, rec in list(self._seat_recorders.values()):
                if version == self.activity.version:  # seats' games: a miss turns back; dealt again
                    rec.game.tick()
                    rec.new_game_if_finished()
            cond = self.activity.condition
            if cond is not None:
                cond.poll_learning()

    def _new_game(self, cards: int, emit) -> Concentration:
        game = Concentration(
            int(cards), rng=np.random.default_rng(self._rng.integers(2**31)), clock=self.clock.monotonic
        )
        self.recorder = GameRecorder(game, emit)
        return game

    def _condition(
        self,
        *,
        name: str,
        algorithm: str,
        emitter: Emitter,
        steps: int,
        robots: int,
        online: bool,
        seed: int,
        fleet: dict[str, Any] | None = None,
    ) -> LiveCondition:
        """A live condition on the shared workers. ``fleet``: the step's operator seats and
        allocation (``operators``, ``allocation``, ``min_intervention_steps``,
        ``hard_reset_steps``; study.protocol.build_plan); absent: one operator, FIFO."""
        agent = self.prepared.load_agent(algorithm)
        if algorithm in self.threshold_overrides:
            agent.set_thresholds(**self.threshold_overrides[algorithm])
        learner = None
        if online:
            import h5py  # noqa: F401  (datasets need it; fail early)

            from thrifty_core.datasets import load_dataset

            if self.prepared.demos is None:
                raise ThriftyError("online learning needs the prepared demos file; none was prepared")
            ds = load_dataset(self.prepared.demos)
            obs, act = ds.stacked()
            learner = OnlineLearner(obs, act)
        if robots > len(self.workers):
            raise ThriftyError(f"the condition needs {robots} robots; the server runs {len(self.workers)}")
        f = fleet or {}
        operators = int(f.get("operators", 1))
        allocation = str(f.get("allocation", "fifo"))
        constraints = None
        if operators > 1 or allocation != "fifo":
            # Fleet-DAgger's constraint violations (hard resets) come with the fleet setting; one
            # operator with FIFO is the paper's study, unchanged
            constraints = self._constraints()
        for hook in self.event_hooks:
            emitter.add_listener(hook)
        return LiveCondition(
            name=name,
            algorithm=algorithm,
            agent=agent,
            robots=self.workers,
            emitter=emitter,
            steps=steps,
            speed=self.speed,
            online=learner,
            seed=seed,
            n_robots=robots,
            pace_s=self.pace_s,
            clock=self.clock,
            operators=operators,
            allocation=allocation,
            min_intervention_steps=int(f.get("min_intervention_steps", 3)),
            hard_reset_steps=int(f.get("hard_reset_steps", 0)),
            constraints=constraints,
        ).start()

    def _constraints(self) -> Callable[[np.ndarray], str | None] | None:
        """The task's constraint check on a flat observation (thrifty_core.tasks.constraints),
        None for a task without constraints."""
        from thrifty_core.tasks.constraints import CONSTRAINTS

        spec = self.workers[0].spec if self.workers else None
        task = CONSTRAINTS.get(self.prepared.config.task)
        if spec is None or task is None:
            return None
        slices = spec.obs_slices()

        def violation(obs: np.ndarray) -> str | None:
            return task.violation(obs, slices)

        return violation

    def close(self) -> None:
        cond = self.activity.condition
        if cond is not None and not cond.finished:
            cond.stop("server stopped")
            cond.wait(10)


def practice_progress(cond: LiveCondition, params: dict[str, Any]) -> dict[str, Any]:
    """The robot-gated practice rule: at least ``min_interventions`` (1) help requests served and
    handed back (a finished intervention) and ``min_human_actions`` human steps in all; read from
    the fleet's counters (the export's). ``params``: the step's (study.protocol.build_plan)."""
    c = cond.fleet.counters
    need_i = int(params.get("min_interventions", 1))
    need_h = int(params.get("min_human_actions", 1))
    done_i, done_h = c.handed_back, c.human_actions
    return {
        "interventions": done_i,
        "min_interventions": need_i,
        "human_actions": done_h,
        "min_human_actions": need_h,
        "met": done_i >= need_i and done_h >= need_h,
    }


def _log_pace(cond: LiveCondition) -> None:
    snap = cond.snapshot()
    if snap.realtime_factor is not None and snap.realtime_factor < SLOW_REALTIME_FACTOR:
        log.warning(
            "condition %s ran at %.2fx real time (below %.1fx: %d fleet steps in %.1f s, nominal "
            "%.3f s each); its wall clock times are inflated",
            cond.name,
            snap.realtime_factor,
            SLOW_REALTIME_FACTOR,
            snap.fleet_step,
            snap.elapsed_s,
            snap.nominal_step_s or 0.0,
        )


class SessionController(_Base):
    """One participant's session of a study (see ``study.protocol``)."""

    def __init__(
        self,
        study,
        participant_id: str,
        prepared: Prepared,
        robots: list,
        *,
        speed: float = 1.0,
        resume: bool = False,
        threshold_overrides: dict[str, dict[str, float]] | None = None,
        steps_override: int | None = None,
        exploration_steps: int | None = None,
        event_hooks: list[Callable[[Any], None]] | None = None,
        practice_max_steps: int | None = None,
    ) -> None:
        super().__init__(
            prepared,
            robots,
            speed=speed,
            threshold_overrides=threshold_overrides,
            event_hooks=event_hooks,
            pace_s=study.config.pace_s,
            clock=study.clock if isinstance(study.clock, VirtualClock) else None,
        )
        # dry runs: the robot-gated practice also ends after this many fleet steps (flagged
        # practice_rule_not_met if its rule was not met); None: only its rule or the experimenter
        self.practice_max_steps = practice_max_steps
        self.steps_override = steps_override  # dry runs: fleet steps per condition instead of the config's
        self.exploration_steps = exploration_steps  # free exploration ends by itself after this many
        self.study = study
        self.pid = participant_id
        self.on_change: Callable[[], None] | None = None
        self._seed_counter = 0
        prog = study.progress(participant_id)
        if prog.state == "finished":
            self._set(Activity(ActivityKind.DONE, "Thank you!", "The session is complete."))
            return
        if prog.current is not None:
            if not resume:
                raise ThriftyError(
                    f"participant {participant_id!r} has an active step "
                    f"({prog.current.title}); resume the session"
                )
            study.resume(participant_id)
        elif prog.state == "not_started":
            study.start(participant_id)
        else:
            # between steps: the next one starts when the experimenter says so
            self._set(
                Activity(ActivityKind.WAITING, "Please wait", "The experimenter will start the next part.")
            )
            return
        self.start_current()

    # ------------------------------------------------------------ steps
    def start_current(self) -> None:
        """Start the activity of the participant's active step."""
        with self.lock:
            step = self.study.current_step(self.pid)
            if step is None:
                self._set(
                    Activity(
                        ActivityKind.WAITING, "Please wait", "The experimenter will start the next part."
                    )
                )
                return
            # pinned to this attempt: a late event of its fleet is never filed in the next step
            emitter = self.study.emitter(self.pid, step.run_id)
            self.recorder = None
            p = step.params
            self._seed_counter += 1
            seed = 1000 * step.index + step.attempt + 17 * self._seed_counter
            if step.kind == "practice_concentration":
                game = self._new_game(p.get("cards", 12), emitter)
                self._set(
                    Activity(
                        ActivityKind.CONCENTRATION,
                        "Practice: Concentration",
                        "Find the matching pairs: click two cards. A match stays face up.",
                        game=game,
                        step_index=step.index,
                    )
                )
            elif step.kind in (
                "practice_operator_demo",
                "practice_robot_gated",
                "practice_human_gated",
                "condition",
            ):
                human = step.gating == "human"
                if step.kind == "condition":
                    steps = int(self.steps_override or p["fleet_steps"])
                    title = f"Part {step.position} of {p.get('of')}"
                elif step.kind == "practice_human_gated" and self.exploration_steps:
                    steps = int(self.exploration_steps)
                    title = "Practice: the human-gated interface"
                elif step.kind == "practice_robot_gated" and self.practice_max_steps:
                    steps = int(self.practice_max_steps)  # dry runs: no experimenter to end it
                    title = "Practice: help the robots"
                else:
                    steps = 10**9  # practice: ends by its rule (see tick) or when the experimenter says
                    title = {
                        "practice_operator_demo": "Practice: watch the experimenter",
                        "practice_robot_gated": "Practice: help the robots",
                        "practice_human_gated": "Practice: the human-gated interface",
                    }[step.kind]
                cond = self._condition(
                    name=step.condition or step.kind,
                    algorithm=step.algorithm,
                    emitter=emitter,
                    steps=steps,
                    robots=int(p.get("robots", 3)),
                    online=bool(p.get("online_learning", False)),
                    seed=seed,
                    fleet=p,
                )
                game = None
                if not human and p.get("cards"):
                    # through the fleet's emitter: its counters (the export's) count the pairs too
                    game = self._new_game(p["cards"], cond.fleet.emit)
                instr = (
                    "Watch all robots; take over a robot (its button or number key) when you think it "
                    "needs help, and hand it back when it can continue."
                    if human
                    else "Play Concentration. When you hear the chime, help the robot shown with the keys."
                )
                self._set(
                    Activity(
                        ActivityKind.CONDITION, title, instr, game=game, condition=cond, step_index=step.index
                    )
                )
            elif step.kind == "tlx":
                # participants know the conditions as "Part 2 of 4" with a neutral reminder,
                # never by the algorithm's name; parts that did not complete are not asked
                # unless [tlx] ask_incomplete (study.protocol.Study.tlx_questionnaire)
                q = self.study.tlx_questionnaire(self.pid)
                if q is None:
                    self._complete("not asked: the part it rates did not complete")
                    return
                if q.weights_step:
                    title, instr = (
                        "Questionnaire: what made the work demanding",
                        "Answer each of the 15 comparisons, then Submit.",
                    )
                else:
                    title, instr = "Questionnaire", "Mark every scale for each part, then Submit."
                labels = {x.condition: x.label for x in q.parts}
                self._set(
                    Activity(
                        ActivityKind.TLX,
                        title,
                        instr,
                        tlx=dict(p, labels=labels),
                        questionnaire=q,
                        step_index=step.index,
                    )
                )
            else:  # pragma: no cover - the protocol has no other kinds
                raise ThriftyError(f"unknown step kind {step.kind!r}")
        self._changed()

    def tick(self) -> None:
        super().tick()
        with self.lock:
            a = self.activity
            step = None
            if a.kind == "concentration" and a.game is not None and a.game.stats.games_finished >= 1:
                self._complete("practice game finished")
            elif a.kind == "condition" and a.condition is not None:
                cond = a.condition
                step = self.study.current_step(self.pid)
                kind = step.kind if step is not None else None
                if not cond.fleet.finished:
                    if kind == "practice_operator_demo" and cond.fleet.counters.episodes >= 1:
                        cond.stop("practice episode done")
                    elif kind == "practice_robot_gated" and practice_progress(cond, step.params)["met"]:
                        cond.stop("practice done")
                if cond.finished:
                    if cond.error:
                        self._abort(f"error: {cond.error}", problem=cond.error)
                    else:
                        flags: tuple[str, ...] = ()
                        if kind == "condition":
                            _log_pace(cond)
                        elif (
                            kind == "practice_robot_gated" and not practice_progress(cond, step.params)["met"]
                        ):
                            flags = ("practice_rule_not_met",)
                        self._complete("condition finished", flags=flags)

    def practice_status(self) -> dict[str, Any] | None:
        """The robot-gated practice's progress (None when that practice is not running)."""
        a = self.activity
        step = self.study.current_step(self.pid) if a.kind == "condition" else None
        if step is None or step.kind != "practice_robot_gated" or a.condition is None:
            return None
        return practice_progress(a.condition, step.params)

    def _complete(self, note: str, by: str = "app", flags: tuple[str, ...] = ()) -> None:
        self.recorder = None
        try:
            self.study.complete(self.pid, note=note, by=by, flags=flags)
        except ThriftyError as exc:
            self.message = str(exc)
            log.warning("could not complete the step: %s", exc)
        self._after_step()

    def _abort(self, reason: str, problem: str | None = None, by: str = "app") -> None:
        self.recorder = None
        try:
            self.study.abort(self.pid, reason, by=by)
        except ThriftyError as exc:  # e.g. the store still fails: the experimenter aborts later
            self.message = str(exc)
            log.warning("could not abort the step: %s", exc)
        self._after_step(problem)

    def _after_step(self, problem: str | None = None) -> None:
        if problem is not None:
            # the part stopped because something failed (the study store, a simulator): say so
            what = (
                problem.split(": ", 1)[1]
                if problem.startswith(("StoreError: ", "WorkerError: "))
                else problem
            )
            self._set(
                Activity(
                    ActivityKind.WAITING,
                    "This part was stopped",
                    f"⚠️ A problem stopped this part: {what}\n\nPlease tell the experimenter.",
                )
            )
            self._changed()
            return
        if self.study.progress(self.pid).state == "finished":
            self._set(
                Activity(
                    ActivityKind.DONE, "Thank you!", "The session is complete. Thank you for taking part."
                )
            )
        else:
            self._set(
                Activity(
                    ActivityKind.WAITING,
                    "Well done",
                    "Please wait: the experimenter will start the next part.",
                )
            )
        self._changed()

    # ------------------------------------------------------------ experimenter
    def next(self) -> None:
        """Start the next step (the experimenter's "next" button)."""
        with self.lock:
            a = self.activity
            if a.kind not in ("waiting",):
                raise ThriftyError("the current part is still running: complete or abort it first")
            step = self.study.next(self.pid)
            if step is None:
                self._after_step()
                return
            self.start_current()

    def complete(self, note: str = "", by: str = "experimenter") -> None:
        """The experimenter's "Complete current part". A condition that has not run its fleet
        steps is stopped and stored as ``ended_early`` (steps run vs planned, ``by``, ``note``);
        a robot-gated practice ended before its rule was met gets flag ``practice_rule_not_met``."""
        with self.lock:
            flags: tuple[str, ...] = ()
            prog = self.practice_status()
            if prog is not None and not prog["met"]:
                flags = ("practice_rule_not_met",)
            cond = self.activity.condition
            if cond is not None and not cond.finished:
                cond.stop(f"ended by the {by}")
                cond.wait(10)
                step = self.study.current_step(self.pid)
                if step is not None and step.kind == "condition":
                    _log_pace(cond)
            if self.study.current_step(self.pid) is not None and self.activity.kind != "tlx":
                self._complete(note or f"ended by the {by}", by=by, flags=flags)

    def running_status(self) -> dict[str, Any] | None:
        """What ending the current part now would mean (the experimenter page's confirmation):
        kind, title, fleet steps run and planned, whether it would be stored as ended early."""
        a = self.activity
        step = self.study.current_step(self.pid)
        if step is None:
            return None
        out: dict[str, Any] = {
            "kind": step.kind,
            "title": a.title,
            "position": step.position,
            "ended_early": False,
            "steps_run": None,
            "steps_planned": None,
        }
        cond = a.condition
        if cond is not None:
            snap = cond.snapshot()
            out.update(steps_run=snap.fleet_step, steps_planned=snap.steps)
            out["ended_early"] = (
                step.kind == "condition" and not cond.finished and snap.fleet_step < snap.steps
            )
        return out

    def abort(self, reason: str) -> None:
        if not str(reason or "").strip():
            raise ThriftyError("give a reason to abort the part (it is stored with the data)")
        with self.lock:
            cond = self.activity.condition
            if cond is not None and not cond.finished:
                cond.stop("aborted")
                cond.wait(10)
            if self.study.current_step(self.pid) is not None:
                self._abort(reason.strip(), by="experimenter")

    def tlx_answer(self, code: Any) -> None:
        """One mark on the questionnaire (``study.tlx.Questionnaire.answer``); kept until Submit."""
        with self.lock:
            q = self.activity.questionnaire if self.activity.kind == "tlx" else None
            if q is None:
                raise ThriftyError("no questionnaire is open")
            q.answer(code)

    def submit_tlx(self, ratings: dict[str, dict[str, int]] | None = None, pairwise: Any = None) -> None:
        """Store the questionnaire's answers: the marks given with :meth:`tlx_answer` (refused,
        naming what is missing, while any is unanswered), or ``ratings``/``pairwise`` directly."""
        with self.lock:
            if self.activity.kind != "tlx":
                raise ThriftyError("no questionnaire is open")
            q = self.activity.questionnaire
            if ratings is None and q is not None:
                try:
                    ratings, pairwise = q.payload()
                except ThriftyError:
                    q.show_missing = True  # the page names and outlines what is missing
                    raise
            try:
                self.study.submit_tlx(self.pid, ratings or {}, pairwise)
            except ThriftyError as exc:
                if q is not None:
                    q.refused = str(exc)
                raise
            self._after_step()

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()


class DemoController(_Base):
    """``serve --demo``: one endless condition; the algorithm can be switched live."""

    def __init__(
        self,
        prepared: Prepared,
        robots: list,
        *,
        speed: float = 1.0,
        algorithm: str = "thrifty",
        cards: int = 24,
        threshold_overrides: dict[str, dict[str, float]] | None = None,
        event_hooks: list[Callable[[Any], None]] | None = None,
        operators: int = 1,
        allocation: str = "fifo",
    ) -> None:
        super().__init__(
            prepared, robots, speed=speed, threshold_overrides=threshold_overrides, event_hooks=event_hooks
        )
        # serve --demo --operators M: M operator seats (app.roles), FIFO unless --allocation
        self.fleet_params: dict[str, Any] = {"operators": int(operators), "allocation": str(allocation)}
        self.sink = ListSink()
        self.cards = cards
        self.algorithm = algorithm
        self.switch(algorithm)

    def _fleet_params(self, algorithm: str) -> dict[str, Any]:
        """The demo's seats and allocation; a human-gated algorithm is served FIFO (the only
        allocation a human-gated fleet has)."""
        p = dict(self.fleet_params)
        spec = ALGORITHMS.get(algorithm)
        if spec is not None and spec.gating == "human":
            p["allocation"] = "fifo"
        return p

    def switch(self, algorithm: str) -> None:
        with self.lock:
            old = self.activity.condition
            if old is not None and not old.finished:
                old.stop("switched algorithm")
                old.wait(15)
            self.algorithm = algorithm
            self.sink = ListSink()
            emitter = Emitter(self.sink)
            cond = self._condition(
                name=f"demo:{algorithm}",
                algorithm=algorithm,
                emitter=emitter,
                steps=10**9,
                robots=len(self.workers),
                online=False,
                seed=int(self._rng.integers(1000)),
                fleet=self._fleet_params(algorithm),
            )
            game = None
            if cond.fleet.human_gated:
                self.recorder = None
                instr = "Take over a robot with its button or number key; hand it back when it is fine."
            else:
                game = self._new_game(self.cards, cond.fleet.emit)
                instr = "Play Concentration; when the chime rings, help the robot with the keys."
            name = next((k for k, v in DEMO_ALGORITHMS.items() if v == algorithm), algorithm)
            self._set(Activity(ActivityKind.CONDITION, f"Demo: {name}", instr, game=game, condition=cond))
