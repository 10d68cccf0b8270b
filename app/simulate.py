"""``thrifty-study simulate``: a dry run of a study with simulated participants, no browser.

Each participant goes through the real protocol (``study.protocol``) and the real live
conditions (worker processes, the realtime fleet driver, the study store), exactly as with the
browser, except that :class:`study.person.SimulatedPerson` (the one person model, drawn per
participant from :class:`study.person.PersonModel`) presses the keys, flips the cards and
answers the questionnaire, and a simulated experimenter starts each next part.

Clocks (``clock``): ``real`` keeps time on the machine's clock (``speed`` 0, the default, runs
unpaced with a person who acts at once; ``speed`` S > 0 runs the study's pace S times faster
with the person's delays divided by S). ``virtual`` runs the same code on a
:class:`thrifty_core.fleet.clock.VirtualClock`: each fleet step lasts the study's pace (divided
by ``speed``, default 1), the person's delays last what was drawn, and nothing sleeps, so a
condition takes only the simulators' compute time; every time in the study file (event times,
step start/end) is virtual time.

Operators: a condition with ``operators`` = M > 1 has M simulated people, one per operator
seat, each drawn from the person model (seat 0 is the participant, who also plays
Concentration and answers the questionnaire; the others only serve robots). Seat k sees the
robot operator k holds as the one it serves (:class:`SeatView`) and its keys, take-overs and
hand-backs are operator k's, as a browser tab of that seat sends them.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from app.prepare import PrepareConfig, default_cache_dir, prepare
from app.session import SessionController
from study.person import TIMES, PersonModel, PersonParams, SimulatedPerson
from thrifty_core.errors import ThriftyError
from thrifty_core.fleet.clock import RealClock, VirtualClock

CLOCKS = ("real", "virtual")
SEAT_DRAW = 100_000  # operator seat j's person is the model's draw SEAT_DRAW * j + participant index


@dataclass
class SimulateResult:
    participants: list[str]
    seconds: float  # real seconds the whole run took
    person_errors: list[str]
    clock: str = "real"
    virtual_seconds: float | None = None  # virtual time that passed (clock "virtual")
    params: dict[str, PersonParams] | None = None  # each participant's drawn person
    prepared_folder: Path | None = None  # the base policies' folder in the cache


def check_clock(clock: object) -> str:
    if clock not in CLOCKS:
        raise ThriftyError(f"--clock must be real or virtual, got {clock!r}")
    return str(clock)


class _SeatFleet:
    """The fleet as operator ``k`` sees it: ``serving`` is the robot that operator holds."""

    def __init__(self, fleet: Any, operator: int) -> None:
        self._fleet = fleet
        self._operator = operator

    @property
    def serving(self) -> int | None:
        return self._fleet.robot_of(self._operator)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fleet, name)


class _SeatCondition:
    """A live condition as operator ``k`` sees it (its fleet: :class:`_SeatFleet`)."""

    def __init__(self, cond: Any, operator: int) -> None:
        self._cond = cond
        self.fleet = _SeatFleet(cond.fleet, operator)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._cond, name)


class _SeatActivity:
    def __init__(self, activity: Any, condition: _SeatCondition | None) -> None:
        self._activity = activity
        self.condition = condition

    def __getattr__(self, name: str) -> Any:
        return getattr(self._activity, name)


class SeatView:
    """What the simulated person in operator seat ``operator`` (>= 1) sees and does, as the
    session controller ``ctrl`` the participant's person uses: the activity, with the robot
    this operator holds as the one served (no condition while the running one has fewer
    seats); keys, take-overs and hand-backs as this operator's (``LiveCondition.shown_key``:
    a key counts only for the robot the seat still holds when it arrives)."""

    def __init__(self, ctrl: Any, operator: int) -> None:
        self.ctrl = ctrl
        self.operator = operator
        self._seat: tuple[int, _SeatCondition] | None = None  # (id of the condition, its view)

    def _condition(self) -> Any:
        cond = self.ctrl.activity.condition
        return cond if cond is not None and self.operator < cond.operators else None

    @property
    def activity(self) -> _SeatActivity:
        a = self.ctrl.activity
        cond = self._condition()
        view = None
        if cond is not None:
            if self._seat is None or self._seat[0] != id(cond):  # one view per condition
                self._seat = (id(cond), _SeatCondition(cond, self.operator))
            view = self._seat[1]
        return _SeatActivity(a, view)

    def key(self, key: str) -> None:
        cond = self._condition()
        if cond is not None and not cond.finished:
            cond.shown_key(key, cond.fleet.robot_of(self.operator), operator=self.operator)

    def take_over(self, robot: int, source: str = "button") -> None:
        if self._condition() is not None:
            self.ctrl.take_over(robot, source, operator=self.operator)

    def hand_back(self) -> None:
        if self._condition() is not None:
            self.ctrl.hand_back(operator=self.operator)


def _seat_person(
    ctrl: Any, operator: int, params: PersonParams, clock: RealClock | VirtualClock
) -> SimulatedPerson:
    """The simulated person of operator seat ``operator`` (>= 1), started: robots only."""
    view = SeatView(ctrl, operator)
    return SimulatedPerson(
        lambda: view, play_cards=False, answer_tlx=False, params=params, clock=clock
    ).start()


def seats_needed(config: Any) -> int:
    """Simulated people a participant needs: the most operators of any condition."""
    return max([1, *(c.operators for c in config.conditions)])


def person_for(model: PersonModel, index: int, seed: int, speed: float, clock: str) -> PersonParams:
    """Participant ``index``'s person: drawn from ``model``; at real-clock speed 0 (unpaced) a
    person who acts at once; at speed S the delays divided by S."""
    p = model.draw(index, seed)
    kw: dict[str, Any] = {}
    if clock == "real" and speed == 0:
        kw = {n: 0.0 for n in TIMES}
        kw.update(flip_interval_s=0.05, trial_sigma=0.0)
    elif speed != 1:
        kw = {n: getattr(p, n) / speed for n in TIMES}
    return replace(p, **kw) if kw else p


def simulate_study(
    study_path: Path,
    participants: int,
    *,
    steps: int | None = None,
    speed: float | None = None,
    clock: str = "real",
    cache: Path | None = None,
    prepare_config: PrepareConfig | None = None,
    person_model: PersonModel | None = None,
    robots: int = 3,
    log: Callable[[str], None] = print,
    threshold_overrides: dict[str, dict[str, float]] | None = None,
) -> SimulateResult:
    from study.api import check_new_study_file, check_study_file, remove_new_study
    from study.protocol import SIMULATED_NOTE, Study
    from thrifty_core.fleet.workers import start_robots
    from thrifty_core.outpaths import check_number, check_output_dir, created_parents

    # everything is checked first: a refused run creates no study file, folder or cache
    clock = check_clock(clock)
    if isinstance(participants, bool) or not isinstance(participants, int) or participants < 1:
        raise ThriftyError(f"--participants must be >= 1, got {participants}")
    if steps is not None and steps < 1:
        raise ThriftyError(f"--steps must be >= 1, got {steps}")
    if speed is None:
        speed = 1.0 if clock == "virtual" else 0.0
    speed = check_number(speed, "--speed", minimum=0, maximum=1000)
    if clock == "virtual" and speed <= 0:
        raise ThriftyError("--speed must be > 0 with --clock virtual (a fleet step must take some time)")
    model = person_model or PersonModel()
    study_path = Path(study_path)
    created = not study_path.exists()
    if created:
        check_new_study_file(study_path)
    else:
        check_study_file(study_path)
    cache = Path(cache) if cache is not None else default_cache_dir()
    check_output_dir(cache, flag="--cache")
    new_folders = [p for p in Path(study_path).absolute().parents if not p.exists()]
    vclock = VirtualClock() if clock == "virtual" else None
    if created:
        with created_parents(study_path):
            study = Study.create(study_path, clock=vclock)
    else:
        study = Study.open(study_path, vclock)
        real = [p.participant_id for p in study.participants() if not p.simulated]
        if real:  # a dry run never mixes simulated participants in with real ones
            study.close()
            raise ThriftyError(
                f"--study {study_path}: holds {len(real)} participant(s) not added by simulate "
                f"(e.g. {real[0]}); simulated participants go into a new study file or one that "
                "holds only simulated ones"
            )
    t0 = time.monotonic()
    done: list[str] = []
    params: dict[str, PersonParams] = {}
    ok = False
    try:
        t = study.config.task
        algos = {c.algorithm for c in study.config.conditions}
        algos |= {study.config.practice.robot_gated_algorithm, study.config.practice.human_gated_algorithm}
        base = prepare_config or PrepareConfig()
        pcfg = PrepareConfig(
            **{
                **base.__dict__,
                "task": t.name,
                "action_scale": float(t.action_scale),
                "noise_std": float(t.noise_std),
                "horizon": t.horizon,
                "algorithms": tuple(sorted(algos)),
            }
        )
        last = [0.0]

        def progress(stage: str, frac: float, detail: str) -> None:
            if time.monotonic() - last[0] > 5 or frac >= 1:
                last[0] = time.monotonic()
                log(f"prepare: {stage} {100 * frac:.0f}% {detail}")

        prepared = prepare(pcfg, cache, progress)
        # as many simulators as the study's largest fleet needs (at least ``robots``)
        robots = max([robots, study.config.practice.robots, *(c.robots for c in study.config.conditions)])
        workers = start_robots(pcfg.task, robots, pcfg.task_options())
        errors: list[str] = []
        keeper: RealClock | VirtualClock = vclock if vclock is not None else RealClock()
        first_index = len(study.participants())
        try:
            for k in range(participants):
                person = person_for(model, first_index + k, study.config.seed, speed, clock)
                pid = study.add_participant(
                    note=f"{SIMULATED_NOTE}: person draw {first_index + k}, clock {clock}, speed {speed:g}"
                    + (f", {steps} fleet steps per condition" if steps is not None else "")
                )
                params[pid] = person
                # the other operator seats' people (drawn apart from every participant's)
                helpers = [
                    person_for(model, SEAT_DRAW * j + first_index + k, study.config.seed, speed, clock)
                    for j in range(1, seats_needed(study.config))
                ]
                log(f"participant {pid} ({k + 1}/{participants})")
                keeper.attach()  # virtual time waits for this loop while it works
                try:
                    _run_participant(
                        study,
                        pid,
                        prepared,
                        workers,
                        person,
                        keeper,
                        speed,
                        steps,
                        log,
                        errors,
                        threshold_overrides,
                        helpers,
                    )
                finally:
                    keeper.detach()
                done.append(pid)
        finally:
            for w in workers:
                w.close()
        ok = True
        return SimulateResult(
            done,
            time.monotonic() - t0,
            errors,
            clock=clock,
            virtual_seconds=vclock.monotonic() if vclock is not None else None,
            params=params,
            prepared_folder=prepared.folder,
        )
    finally:
        study.close()
        if created and not ok and not done:
            remove_new_study(study_path, new_folders)


def _run_participant(
    study,
    pid: str,
    prepared,
    workers: list,
    person: PersonParams,
    keeper: RealClock | VirtualClock,
    speed: float,
    steps: int | None,
    log: Callable[[str], None],
    errors: list[str],
    threshold_overrides: dict[str, dict[str, float]] | None = None,
    helpers: list[PersonParams] | None = None,
) -> None:
    ctrl = SessionController(
        study,
        pid,
        prepared,
        workers,
        speed=speed,
        threshold_overrides=threshold_overrides,
        steps_override=steps,
        exploration_steps=min(steps or 30, 30),
        practice_max_steps=max(100, 4 * (steps or 30)),
    )
    bot = SimulatedPerson(lambda: ctrl, params=person, clock=keeper).start()
    seats = [_seat_person(ctrl, j, p, keeper) for j, p in enumerate(helpers or [], start=1)]
    try:
        shown = None
        while ctrl.activity.kind != "done":
            ctrl.tick()
            a = ctrl.activity
            if a.version != shown:
                shown = a.version
                log(f"  {a.kind}: {a.title}")
            if a.kind == "waiting":
                ctrl.next()
            if a.condition is not None and a.condition.error:
                raise ThriftyError(f"participant {pid}: {a.condition.error}")
            keeper.sleep(0.05)
    finally:
        for b in [bot, *seats]:
            b.stop()
            errors.extend(b.errors)
        ctrl.close()


if __name__ == "__main__":  # pragma: no cover
    simulate_study(Path(sys.argv[1]), int(sys.argv[2]))
