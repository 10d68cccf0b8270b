"""A simulated participant that acts through the same controller interface as the browser.

It answers help requests with the scripted supervisor's key presses (one key per env step, as a
person at the keyboard), takes over and hands back robots in human-gated conditions with the
documented simulated-human gate, plays Concentration with an imperfect memory, and answers the
questionnaire. Timings (reaction time, key interval, flip interval) make it a slow or a fast
person. Used by ``serve --demo`` ("auto-answer") and ``thrifty-study simulate``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from study.concentration import memory_pick

log = logging.getLogger(__name__)


@dataclass
class PersonConfig:
    reaction_s: float = 0.8  # from a robot being served to the first key
    key_interval_s: float = 0.15  # between key presses (after the previous step finished)
    flip_interval_s: float = 0.6  # between card flips
    memory: float = 0.8  # probability of remembering a seen card's face
    tlx_value: int | None = None  # None: a random rating per scale
    seed: int = 0


class CardMemory:
    """Remembers faces of seen cards, each with probability ``memory``."""

    def __init__(self, memory: float, rng: np.random.Generator) -> None:
        self.memory = memory
        self.rng = rng
        self.known: dict[int, str] = {}
        self.game = -1

    def choose(self, game) -> int | None:
        if game.game != self.game:
            self.game = game.game
            self.known = {}
        faces = game.visible_faces()
        for i, f in enumerate(faces):  # what is face up now is seen
            if f is not None and game.cards[i].value == "up" and self.rng.random() < self.memory:
                self.known[i] = f
        down = [i for i, f in enumerate(faces) if f is None]
        if not down:
            return None
        first = game.first
        return memory_pick(self.known, down, game.faces[first] if first is not None else None, self.rng)

    def saw(self, card: int, face: str | None) -> None:
        if face is not None and self.rng.random() < self.memory:
            self.known[card] = face


class SimulatedPerson:
    """Runs in its own thread; ``controller()`` returns the current session/demo controller."""

    def __init__(
        self,
        controller: Callable[[], Any],
        *,
        play_cards: bool = True,
        answer_tlx: bool = True,
        config: PersonConfig | None = None,
    ) -> None:
        self.controller = controller
        self.play_cards = play_cards
        self.answer_tlx = answer_tlx
        self.config = config or PersonConfig()
        self.rng = np.random.default_rng(self.config.seed)
        self.memory = CardMemory(self.config.memory, self.rng)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._supervisors: dict[tuple[int, int], Any] = {}
        self._gates: dict[int, Any] = {}
        self._served_since: dict[int, float] = {}
        self.keys_pressed = 0
        self.flips = 0
        self.takeovers = 0
        self.errors: list[str] = []

    def start(self) -> SimulatedPerson:
        self._thread = threading.Thread(target=self._run, name="simulated-person", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)

    # ------------------------------------------------------------------ loop
    def _run(self) -> None:
        next_flip = time.monotonic()
        while not self._stop.is_set():
            try:
                ctrl = self.controller()
                if ctrl is None:
                    time.sleep(0.1)
                    continue
                a = ctrl.activity
                acted = False
                if a.condition is not None and not a.condition.finished:
                    acted = self._robots(ctrl, a.condition)
                if a.kind == "tlx" and self.answer_tlx:
                    self._tlx(ctrl, a)
                if not acted and self.play_cards and a.game is not None and time.monotonic() >= next_flip:
                    card = self.memory.choose(a.game)
                    if card is not None:
                        r = ctrl.flip(card)
                        if r is not None and r.kind != "ignored":
                            self.flips += 1
                            self.memory.saw(card, r.face)
                    next_flip = time.monotonic() + self.config.flip_interval_s
                time.sleep(0.02 if acted else 0.05)
            except Exception as exc:  # noqa: BLE001 - keep going, remember what happened
                self.errors.append(f"{type(exc).__name__}: {exc}")
                log.exception("simulated person error")
                time.sleep(0.2)

    def _supervisor(self, cond, robot: int):
        key = (id(cond), robot)
        sup = self._supervisors.get(key)
        if sup is None:
            from thrifty_core.supervisors import make_supervisor

            sup = make_supervisor(cond.robots[robot].spec, mode="keys")
            self._supervisors[key] = sup
        return sup

    def _robots(self, ctrl, cond) -> bool:
        fleet = cond.fleet
        with cond.driver.lock:
            serving = fleet.serving
            obs = None if serving is None else fleet.robots[serving].obs
            busy = serving is not None and (fleet.robots[serving].busy or bool(fleet.robots[serving].pending))
            human_gated = fleet.human_gated
            autos = [(r.id, r.obs) for r in fleet.robots if r.mode.value == "autonomous" and not r.busy]
        now = time.monotonic()
        if serving is None:
            self._served_since.clear()
            if human_gated:
                return self._maybe_take_over(ctrl, cond, autos)
            return False
        since = self._served_since.setdefault(serving, now)
        if now - since < self.config.reaction_s or busy or obs is None:
            return True
        if human_gated and self._wants_hand_back(cond, serving, obs):
            ctrl.hand_back()
            return True
        key = self._supervisor(cond, serving).act_key(obs)
        if key is not None:  # None: the supervisor has nothing to do at this state
            ctrl.key(key)
            self.keys_pressed += 1
        time.sleep(self.config.key_interval_s)
        return True

    def _gate(self, robot: int):
        g = self._gates.get(robot)
        if g is None:
            from thrifty_core.learning.gating import SimulatedHuman

            g = self._gates[robot] = SimulatedHuman()
        return g

    def _maybe_take_over(self, ctrl, cond, autos) -> bool:
        agent = cond.controller.agent
        for robot, obs in autos:
            if obs is None:
                continue
            expert = self._supervisor(cond, robot).act(obs)
            if self._gate(robot).wants_control(expert, agent.evaluate(obs).action, False):
                ctrl.take_over(robot, "simulated")
                self.takeovers += 1
                return True
        return False

    def _wants_hand_back(self, cond, robot: int, obs) -> bool:
        expert = self._supervisor(cond, robot).act(obs)
        robot_a = cond.controller.agent.evaluate(obs).action
        return not self._gate(robot).wants_control(expert, robot_a, True)

    def _tlx(self, ctrl, a) -> None:
        """Mark every scale and every comparison, as the page would send them, then submit."""
        q = a.questionnaire
        if q is None:  # pragma: no cover - a TLX activity always has its questionnaire
            return
        values = q.values
        for k in range(len(q.parts)):
            for s in q.scales:
                v = self.config.tlx_value
                v = min(values, key=lambda x: abs(x - v)) if v is not None else int(self.rng.choice(values))
                ctrl.tlx_answer(f"r:{k}:{s}:{v}")
        for i, pair in enumerate(q.pairs):
            ctrl.tlx_answer(f"p:{i}:{pair[int(self.rng.integers(2))]}")
        ctrl.submit_tlx()
