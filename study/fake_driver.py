"""A fake study driver: runs a participant's session emitting plausible events, no simulator.

For tests and demos of the study layer (export, report) before the fleet runner exists. It
uses the same protocol calls a real driver uses (``current_step`` / events / ``complete`` or
``submit_tlx`` / ``next``) and emits through ``thrifty_core.events.Emitter``:
``condition_start``, ``robot_action`` / ``human_action`` (small ``obs``/``action``/``state``
arrays), ``help_request`` / ``help_served`` / ``help_ended`` (robot-gated FIFO queue, one
human), ``takeover`` / ``handback`` (human-gated), ``success``, ``episode_end``, ``reset``,
Concentration ``game_new`` / ``game_flip`` / ``game_match`` / ``game_miss``, ``condition_end``.
"""

from __future__ import annotations

import random
from collections import deque
from typing import Any

import numpy as np

from study.protocol import Step, Study
from study.tlx import FULL_SCALE_KEYS, PAIRS
from thrifty_core.events import Emitter, FakeClock

OBS_DIM, ACT_DIM, STATE_DIM = 51, 5, 12
FLEET_STEP_S = 0.25  # fake seconds per fleet step


class _Arrays:
    def __init__(self, rng: random.Random) -> None:
        self.np_rng = np.random.default_rng(rng.randrange(2**32))

    def __call__(self, action: np.ndarray | None = None) -> dict[str, np.ndarray]:
        a = action if action is not None else self.np_rng.uniform(-1, 1, ACT_DIM)
        return {
            "obs": self.np_rng.normal(size=OBS_DIM).astype(np.float32),
            "action": np.asarray(a, dtype=np.float32),
            "executed": np.clip(
                np.asarray(a, dtype=np.float64) + self.np_rng.normal(0, 0.02, ACT_DIM), -1, 1
            ),
            "state": self.np_rng.normal(size=STATE_DIM),
        }


class _Concentration:
    """A trivially simulated memory game: each pair of flips matches with probability p."""

    def __init__(self, emit: Emitter, cards: int, rng: random.Random) -> None:
        self.emit, self.cards, self.rng = emit, cards, rng
        self.game = 0
        self.pairs = 0
        self.emit("game_new", game=self.game, cards=cards)

    def play_turn(self) -> None:
        a, b = self.rng.sample(range(self.cards), 2)
        self.emit("game_flip", card=a, face=a // 2, game=self.game)
        self.emit("game_flip", card=b, face=b // 2, game=self.game)
        if self.rng.random() < 0.35:
            self.pairs += 1
            self.emit("game_match", face=a // 2, pairs=self.pairs, game=self.game)
            if self.pairs == self.cards // 2:
                self.game += 1
                self.pairs = 0
                self.emit("game_new", game=self.game, cards=self.cards)
        else:
            self.emit("game_miss", cards=[a, b], game=self.game)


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
) -> None:
    """Emit ``steps`` fleet steps of ``robots`` robots (no condition_start/end)."""
    arrays = _Arrays(rng)
    game = _Concentration(emit, cards, rng) if cards and gating == "robot" else None
    waiting: deque[tuple[int, float]] = deque()
    queued: set[int] = set()
    human_on: int | None = None
    human_left = 0
    ep_step = [0] * robots
    episodes = 0
    for r in range(robots):
        emit("reset", robot=r, fleet_step=0, seed=rng.randrange(10_000))
    for t in range(steps):
        for r in range(robots):
            if r in queued:
                continue  # waits for help
            if human_on == r:
                emit("human_action", robot=r, fleet_step=t, key="w", mode=1, arrays=arrays())
                human_left -= 1
                if human_left <= 0:
                    how = "hand_back" if gating == "human" else "cede"
                    emit(
                        "help_ended" if gating == "robot" else "handback",
                        robot=r,
                        fleet_step=t,
                        how=how,
                        human_actions=help_len,
                    )
                    human_on = None
            else:
                emit("robot_action", robot=r, fleet_step=t, mode=0, arrays=arrays())
                if gating == "robot" and rng.random() < p_help:
                    emit(
                        "help_request",
                        robot=r,
                        fleet_step=t,
                        reason="novelty",
                        queue_position=len(waiting),
                        novelty=rng.random(),
                        risk=rng.random(),
                    )
                    waiting.append((r, clock.monotonic()))
                    queued.add(r)
            ep_step[r] += 1
            if ep_step[r] >= episode_len and r not in queued:
                success = rng.random() < 0.7
                if success:
                    emit("success", robot=r, fleet_step=t)
                if human_on == r:
                    emit(
                        "help_ended" if gating == "robot" else "handback",
                        robot=r,
                        fleet_step=t,
                        how="episode_end",
                        human_actions=help_len - human_left,
                    )
                    human_on = None
                emit(
                    "episode_end",
                    robot=r,
                    fleet_step=t,
                    success=success,
                    steps=ep_step[r],
                    human_actions=0,
                    robot_actions=ep_step[r],
                )
                episodes += 1
                if max_episodes is not None and episodes >= max_episodes:
                    return
                emit("reset", robot=r, fleet_step=t, seed=rng.randrange(10_000))
                ep_step[r] = 0
        if human_on is None:
            if gating == "robot" and waiting:
                r, since = waiting.popleft()
                queued.discard(r)
                emit("help_served", robot=r, fleet_step=t, wait_s=clock.monotonic() - since)
                emit("chime", robot=r, fleet_step=t)
                human_on, human_left = r, help_len
            elif gating == "human" and rng.random() < 0.1:
                r = rng.randrange(robots)
                emit("takeover", robot=r, fleet_step=t, source="button")
                human_on, human_left = r, help_len
            elif game is not None:
                game.play_turn()
        clock.advance(FLEET_STEP_S)


def run_step(study: Study, participant_id: str, step: Step, clock: FakeClock, rng: random.Random) -> None:
    """Emit the events of one step (does not complete it)."""
    emit = study.emitter(participant_id)
    p = step.params
    if step.kind == "practice_concentration":
        game = _Concentration(emit, p["cards"], rng)
        while game.game == 0:
            game.play_turn()
            clock.advance(1.0)
    elif step.kind in ("practice_operator_demo", "practice_robot_gated"):
        run_fleet(emit, clock, rng, steps=40, robots=1, gating="robot", cards=None, max_episodes=1)
    elif step.kind == "practice_human_gated":
        run_fleet(emit, clock, rng, steps=10, robots=p["robots"], gating="human", cards=None)
    elif step.kind == "condition":
        emit(
            "condition_start",
            algorithm=step.algorithm,
            condition=step.condition,
            condition_index=step.position,
            fleet_steps=p["fleet_steps"],
            robots=p["robots"],
            env_kwargs={
                "env_name": "NutAssemblyRound",
                "action_scale": 2.0,
                "noise_std": 0.02,
                "horizon": 175,
            },
        )
        run_fleet(
            emit,
            clock,
            rng,
            steps=p["fleet_steps"],
            robots=p["robots"],
            gating=step.gating or "robot",
            cards=p.get("cards"),
        )
        emit("condition_end", reason="done", fleet_steps=p["fleet_steps"])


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
        if step.kind == "tlx":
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
