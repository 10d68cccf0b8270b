"""A fake session (a test double): runs a participant's session emitting plausible events, no
simulator, no fleet.

The study layer's tests (store, protocol, export, TLX) use it where the real fleet
(``thrifty_core.fleet``, driven by ``app.session`` and ``app.simulate``) would cost a simulator.
It is not a second fleet: it makes no gating decisions and keeps no queue rules beyond a FIFO of
requests; it only produces events of the real classes (``thrifty_core.events``) with the
fields the real emitters fill. It uses the same protocol calls a real driver uses
(``current_step`` / events / ``complete`` or ``submit_tlx`` / ``next``) and emits through
``thrifty_core.events.Emitter``:
``condition_start``, ``robot_action`` / ``human_action`` (small ``obs``/``action``/``state``
arrays), ``help_request`` / ``help_served`` / ``help_ended`` (robot-gated FIFO queue, one
human), ``takeover`` / ``handback`` (human-gated), ``success``, ``episode_end``, ``reset``,
Concentration ``game_new`` / ``game_flip`` / ``game_match`` / ``game_miss``, ``condition_end``.
The executed actions carry the study's injected noise (``task.noise_std``, 0.1414 by default,
as the real fleet's ``human_noise_std``) on the first four dimensions of every action, robot
ones included (the real fleet adds it to human actions only; the fake only needs arrays of the
right shape and scale).
"""

from __future__ import annotations

import random
from collections import deque
from typing import Any

import numpy as np

from study.protocol import Step, StepKind, Study
from study.tlx import FULL_SCALE_KEYS, PAIRS
from thrifty_core import events as ev
from thrifty_core.events import Emitter, FakeClock

OBS_DIM, ACT_DIM, STATE_DIM = 51, 5, 12
FLEET_STEP_S = 0.25  # fake seconds per fleet step


class _Arrays:
    def __init__(self, rng: random.Random, noise_std: float) -> None:
        self.np_rng = np.random.default_rng(rng.randrange(2**32))
        self.noise_std = float(noise_std)

    def __call__(self, action: np.ndarray | None = None) -> dict[str, np.ndarray]:
        a = action if action is not None else self.np_rng.uniform(-1, 1, ACT_DIM)
        return {
            "obs": self.np_rng.normal(size=OBS_DIM).astype(np.float32),
            "action": np.asarray(a, dtype=np.float32),
            "executed": np.clip(
                np.asarray(a, dtype=np.float64)
                + np.r_[self.np_rng.normal(0, self.noise_std, ACT_DIM - 1), 0.0],
                -1,
                1,
            ),
            "state": self.np_rng.normal(size=STATE_DIM),
        }


class _Concentration:
    """A trivially simulated memory game: each pair of flips matches with probability p."""

    def __init__(self, emit: Emitter, cards: int, rng: random.Random) -> None:
        self.emit, self.cards, self.rng = emit, cards, rng
        self.game = 0
        self.pairs = 0
        self.emit(ev.GameNew(game=self.game, cards=cards))

    def play_turn(self) -> None:
        a, b = self.rng.sample(range(self.cards), 2)
        self.emit(ev.GameFlip(card=a, face=a // 2, game=self.game))
        self.emit(ev.GameFlip(card=b, face=b // 2, game=self.game))
        if self.rng.random() < 0.35:
            self.pairs += 1
            self.emit(ev.GameMatch(face=a // 2, pairs=self.pairs, game=self.game))
            if self.pairs == self.cards // 2:
                self.game += 1
                self.pairs = 0
                self.emit(ev.GameNew(game=self.game, cards=self.cards))
        else:
            self.emit(ev.GameMiss(cards=[a, b], game=self.game))


def run_fleet(
    emit: Emitter,
    clock: FakeClock,
    rng: random.Random,
    *,
    steps: int,
    robots: int,
    gating: str,
    cards: int | None,
    episode_len: int = 12,
    p_help: float = 0.08,
    help_len: int = 4,
    max_episodes: int | None = None,
    noise_std: float = 0.1414,
) -> None:
    """Emit ``steps`` fleet steps of ``robots`` robots (no condition_start/end)."""
    arrays = _Arrays(rng, noise_std)
    game = _Concentration(emit, cards, rng) if cards and gating == "robot" else None
    waiting: deque[tuple[int, float]] = deque()
    queued: set[int] = set()
    human_on: int | None = None
    human_left = 0
    ep_step = [0] * robots
    episodes = 0
    for r in range(robots):
        emit(ev.Reset(robot=r, fleet_step=0, seed=rng.randrange(10_000)))
    for t in range(steps):
        for r in range(robots):
            if r in queued:
                continue  # waits for help
            if human_on == r:
                emit(ev.HumanAction(robot=r, fleet_step=t, key="w", arrays=arrays()))
                human_left -= 1
                if human_left <= 0:
                    how = "hand_back" if gating == "human" else "cede"
                    ended = ev.HelpEnded if gating == "robot" else ev.Handback
                    emit(ended(robot=r, fleet_step=t, how=how, human_actions=help_len))
                    human_on = None
            else:
                emit(ev.RobotAction(robot=r, fleet_step=t, arrays=arrays()))
                if gating == "robot" and rng.random() < p_help:
                    emit(
                        ev.HelpRequest(
                            robot=r,
                            fleet_step=t,
                            reason="novelty",
                            queue_position=len(waiting),
                            novelty=rng.random(),
                            risk=rng.random(),
                        )
                    )
                    waiting.append((r, clock.monotonic()))
                    queued.add(r)
            ep_step[r] += 1
            if ep_step[r] >= episode_len and r not in queued:
                success = rng.random() < 0.7
                if success:
                    emit(ev.Success(robot=r, fleet_step=t))
                if human_on == r:
                    ended = ev.HelpEnded if gating == "robot" else ev.Handback
                    emit(ended(robot=r, fleet_step=t, how="episode_end", human_actions=help_len - human_left))
                    human_on = None
                emit(
                    ev.EpisodeEnd(
                        robot=r,
                        fleet_step=t,
                        success=success,
                        steps=ep_step[r],
                        human_actions=0,
                        robot_actions=ep_step[r],
                    )
                )
                episodes += 1
                if max_episodes is not None and episodes >= max_episodes:
                    return
                emit(ev.Reset(robot=r, fleet_step=t, seed=rng.randrange(10_000)))
                ep_step[r] = 0
        if human_on is None:
            if gating == "robot" and waiting:
                r, since = waiting.popleft()
                queued.discard(r)
                emit(ev.HelpServed(robot=r, fleet_step=t, wait_s=clock.monotonic() - since))
                emit(ev.Chime(robot=r, fleet_step=t))
                human_on, human_left = r, help_len
            elif gating == "human" and rng.random() < 0.1:
                r = rng.randrange(robots)
                emit(ev.Takeover(robot=r, fleet_step=t, source="button"))
                human_on, human_left = r, help_len
            elif game is not None:
                game.play_turn()
        clock.advance(FLEET_STEP_S)


def _practice_concentration(
    study: Study, step: Step, emit: Emitter, clock: FakeClock, rng: random.Random
) -> None:
    game = _Concentration(emit, step.params["cards"], rng)
    while game.game == 0:
        game.play_turn()
        clock.advance(1.0)


def _practice_robot_gated(
    study: Study, step: Step, emit: Emitter, clock: FakeClock, rng: random.Random
) -> None:
    noise = study.config.task.noise_std
    run_fleet(
        emit, clock, rng, steps=40, robots=1, gating="robot", cards=None, max_episodes=1, noise_std=noise
    )


def _practice_human_gated(
    study: Study, step: Step, emit: Emitter, clock: FakeClock, rng: random.Random
) -> None:
    noise = study.config.task.noise_std
    run_fleet(
        emit, clock, rng, steps=10, robots=step.params["robots"], gating="human", cards=None, noise_std=noise
    )


def _condition(study: Study, step: Step, emit: Emitter, clock: FakeClock, rng: random.Random) -> None:
    p = step.params
    noise = study.config.task.noise_std
    emit(
        ev.ConditionStart(
            algorithm=step.algorithm,
            name=step.condition,
            planned_steps=p["fleet_steps"],
            robots=p["robots"],
            env_kwargs={
                "env_name": "NutAssemblyRound",
                "action_scale": 2.0,
                "noise_std": noise,
                "horizon": 175,
            },
        )
    )
    run_fleet(
        emit,
        clock,
        rng,
        steps=p["fleet_steps"],
        robots=p["robots"],
        gating=step.gating or "robot",
        cards=p.get("cards"),
        noise_std=noise,
    )
    emit(ev.ConditionEnd(reason="done", steps=p["fleet_steps"]))


_RUNS = {
    StepKind.PRACTICE_CONCENTRATION: _practice_concentration,
    StepKind.PRACTICE_OPERATOR_DEMO: _practice_robot_gated,
    StepKind.PRACTICE_ROBOT_GATED: _practice_robot_gated,
    StepKind.PRACTICE_HUMAN_GATED: _practice_human_gated,
    StepKind.CONDITION: _condition,
}


def run_step(study: Study, participant_id: str, step: Step, clock: FakeClock, rng: random.Random) -> None:
    """Emit the events of one step (does not complete it; a TLX step emits nothing)."""
    run = _RUNS.get(step.kind)
    if run is not None:
        run(study, step, study.emitter(participant_id), clock, rng)


def fake_tlx_answers(
    step: Step, rng: random.Random, asked: list[str] | None = None
) -> tuple[dict[str, Any], Any]:
    """Random answers for a TLX step; ``asked``: the parts it asks about (default: all it rates)."""
    p = step.params
    lo, hi, st = p["low"], p["high"], p["step"]
    rates = p["rates"] if asked is None else asked
    ratings = {c: {s: rng.randrange(lo, hi + 1, st) for s in p["scales"]} for c in rates}
    pairwise = None
    if "weights_for" in p:  # the session's pairwise step: the 15 choices, no ratings
        return {}, {f"{a}|{b}": rng.choice((a, b)) for a, b in PAIRS}
    if p.get("pairwise"):
        pairwise = {c: {f"{a}|{b}": rng.choice((a, b)) for a, b in PAIRS} for c in rates}
        assert set(FULL_SCALE_KEYS) == set(p["scales"])
    return ratings, pairwise


def drive_session(
    study: Study, participant_id: str, clock: FakeClock, *, seed: int = 0, max_steps: int | None = None
) -> int:
    """Run the participant's session from wherever it is; return the number of steps run."""
    rng = random.Random(seed)
    step = study.current_step(participant_id)
    if step is None:
        step = study.next(participant_id)
    n = 0
    while step is not None and (max_steps is None or n < max_steps):
        if step.kind is StepKind.TLX:
            q = study.tlx_questionnaire(participant_id)
            if q is None:  # nothing to ask (the parts it rates did not complete)
                study.complete(participant_id, note="not asked")
            else:
                ratings, pairwise = fake_tlx_answers(step, rng, [x.condition for x in q.parts])
                study.submit_tlx(participant_id, ratings, pairwise)
        else:
            run_step(study, participant_id, step, clock, rng)
            study.complete(participant_id)
        n += 1
        clock.advance(5.0)
        if max_steps is not None and n >= max_steps:
            break
        step = study.next(participant_id)
    return n


def small_config(
    fleet_steps: int = 20,
    *,
    tlx_mode: str = "paper",
    pairwise: bool = False,
    ordering: str = "latin",
    pairwise_when: str = "session",
    ask_incomplete: bool = False,
    **practice: bool,
):
    """The paper's design with short conditions (tests, demos)."""
    from study.config import config_from_dict, load_config

    d = load_config().to_dict()
    for c in d["conditions"]:
        c["fleet_steps"] = fleet_steps
    d["tlx"] = {
        "mode": tlx_mode,
        "pairwise_weights": pairwise,
        "pairwise_when": pairwise_when,
        "ask_incomplete": ask_incomplete,
    }
    d["study"]["ordering"] = ordering
    d["practice"].update(practice)
    return config_from_dict(d, source="small_config")
