"""The one simulated participant: a documented person model and the thread that acts it out.

:class:`PersonParams` is one participant: named timings, a Concentration memory and the
human-gated monitoring rule. :class:`PersonModel` is the population they are drawn from
(seeded, per participant: :meth:`PersonModel.draw`). :class:`SimulatedPerson` acts through the
same controller interface as the browser (``app.session``'s controllers: ``activity``,
``key``, ``flip``, ``take_over``, ``hand_back``, ``tlx_answer``) on an injected clock, so
``thrifty-study simulate`` runs it on real or virtual time. The browser bot (``app.bot``) takes
its default timings from :data:`DEFAULT_PARAMS`. docs/DATA.md "The simulated participant" lists
every parameter with its source.

What the person does (following the paper's instructions to participants, appendix 7.4):

* **robot-gated** conditions: plays Concentration until the chime; a served robot gets its
  first key ``chime_reaction_s`` (hear the chime, hand from the mouse to the keyboard) plus
  ``first_key_s`` (look at the robot, decide) after it is served (only ``first_key_s`` when
  the person is already at the keyboard, the next robot of the queue); then one key per env
  step (the scripted supervisor's key for the state, "keys" mode), ``key_interval_s`` after
  the previous step finished; back at the game ``return_to_game_s`` after the robot is handed
  back;
* **Concentration**: a flip every ``flip_interval_s``; each seen face is remembered with
  probability ``memory``, at most ``memory_capacity`` faces at once (the oldest is forgotten);
* **human-gated** (HG-DAgger, "monitor all of the robots and intervene when they deem it
  appropriate"): looks at one robot per ``glance_s`` in turn; at each new state it sees it
  compares the expert's action with the robot's (:class:`thrifty_core.simulated_human.SimulatedHuman`:
  takes over after ``takeover_patience`` states in a row of strong disagreement, hands back
  after ``handback_patience`` agreeing steps, or after ``max_hold_steps``); while holding a
  robot it watches only that one;
* the questionnaire: every scale ``tlx_value`` (or a seeded random value) — a simulation says
  nothing about workload.

Every delay is drawn per event from a lognormal around the participant's value (shape
``trial_sigma``; reaction times are right-skewed), so two runs with the same seed agree.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from study.concentration import memory_pick
from thrifty_core.errors import ThriftyError
from thrifty_core.fleet.clock import RealClock, VirtualClock
from thrifty_core.simulated_human import SimulatedHuman, SimulatedHumanConfig

log = logging.getLogger(__name__)

POLL_S = 0.01  # how often the person looks again while a step runs (virtual or real seconds)
LISTEN_S = 0.05  # between card flips the person still hears the chime within this long
MAX_DELAY_S = 60.0


class PersonError(ThriftyError, ValueError):
    """A person-model parameter out of range."""


# the timing parameters (seconds): the per-participant spread and the per-event draws apply to them
TIMES = (
    "chime_reaction_s",
    "first_key_s",
    "key_interval_s",
    "return_to_game_s",
    "flip_interval_s",
    "glance_s",
)


def _check_number(name: str, value: Any, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PersonError(f"person parameter {name} must be a number, got {value!r}")
    if not math.isfinite(value) or not lo <= value <= hi:
        raise PersonError(f"person parameter {name} must be in [{lo:g}, {hi:g}], got {value!r}")


def _check_int(name: str, value: Any, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise PersonError(f"person parameter {name} must be an integer in [{lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class PersonParams:
    """One simulated participant (defaults: the population medians; sources in docs/DATA.md)."""

    chime_reaction_s: float = 0.64
    """Chime -> attending the teleop view with a hand on the keyboard: simple reaction time
    (~0.24 s, Card, Moran & Newell 1983, Model Human Processor) + homing the hand from the mouse
    to the keyboard (H = 0.40 s, Keystroke-Level Model, Card, Moran & Newell 1980)."""
    first_key_s: float = 1.35
    """Teleop view -> first key: the KLM's mental preparation M = 1.35 s."""
    key_interval_s: float = 0.28
    """A teleop step finished -> the next key: the KLM's keystroke K for an average
    non-secretary typist, 0.28 s."""
    return_to_game_s: float = 0.40
    """Robot handed back -> next card flip: homing back to the mouse, KLM H = 0.40 s."""
    flip_interval_s: float = 1.30
    """Card -> next card: point with the mouse (KLM P = 1.1 s) + click (BB = 0.2 s)."""
    memory: float = 0.8
    """Probability that a seen card's face is stored (an assumption; no study measured it)."""
    memory_capacity: int = 4
    """Card faces held at once: working-memory capacity about 4 items (Cowan 2001)."""
    glance_s: float = 0.30
    """Human-gated: time per look at one robot (a saccade + fixation, ~0.23 s + perception,
    Card, Moran & Newell 1983)."""
    takeover_threshold: float = SimulatedHumanConfig.takeover_threshold
    """Human-gated: ||a_expert - a_robot||^2 above this is strong disagreement."""
    takeover_patience: int = SimulatedHumanConfig.takeover_patience
    """Human-gated: take over after this many seen states in a row of strong disagreement."""
    handback_threshold: float = SimulatedHumanConfig.handback_threshold
    """Human-gated: ||a_expert - a_robot||^2 below this is agreement."""
    handback_patience: int = SimulatedHumanConfig.handback_patience
    """Human-gated: hand back after this many agreeing steps in a row."""
    max_hold_steps: int = 25
    """Human-gated: hand back after this many steps at the latest."""
    trial_sigma: float = 0.25
    """Shape of the per-event lognormal around each timing (0 = always exactly the value)."""
    tlx_value: int | None = None
    """Every TLX scale gets this value (nearest on the scale); None: a seeded random value."""
    seed: int = 0
    """Seed of this person's random choices (delays, remembered cards, TLX)."""

    def __post_init__(self) -> None:
        for name in TIMES:
            _check_number(name, getattr(self, name), 0.0, MAX_DELAY_S)
        _check_number("memory", self.memory, 0.0, 1.0)
        _check_number("trial_sigma", self.trial_sigma, 0.0, 2.0)
        _check_number("takeover_threshold", self.takeover_threshold, 0.0, 1e6)
        _check_number("handback_threshold", self.handback_threshold, 0.0, 1e6)
        _check_int("memory_capacity", self.memory_capacity, 0, 1000)
        _check_int("takeover_patience", self.takeover_patience, 1, 1000)
        _check_int("handback_patience", self.handback_patience, 1, 1000)
        _check_int("max_hold_steps", self.max_hold_steps, 1, 100_000)
        _check_int("seed", self.seed, 0, 2**63 - 1)
        if self.tlx_value is not None:
            _check_int("tlx_value", self.tlx_value, 0, 100)

    def gate_config(self) -> SimulatedHumanConfig:
        return SimulatedHumanConfig(
            takeover_threshold=self.takeover_threshold,
            takeover_patience=self.takeover_patience,
            handback_threshold=self.handback_threshold,
            handback_patience=self.handback_patience,
        )

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


DEFAULT_PARAMS = PersonParams()


@dataclass(frozen=True)
class PersonModel:
    """The population: medians (``median``) and how participants differ.

    Each participant's timings are the medians times a lognormal factor of shape ``spread``
    (between-participant coefficient of variation ~0.3; typing speed varies by ~0.4 across
    people, Dhakal et al. 2018, 51.6 +- 20.2 words per minute); ``memory`` varies by a normal of
    sd ``memory_sd`` (clipped to [0, 1])."""

    median: PersonParams = DEFAULT_PARAMS
    spread: float = 0.3
    memory_sd: float = 0.1

    def __post_init__(self) -> None:
        _check_number("spread", self.spread, 0.0, 2.0)
        _check_number("memory_sd", self.memory_sd, 0.0, 1.0)

    def draw(self, index: int, seed: int = 0) -> PersonParams:
        """Participant ``index`` (0-based) of a study seeded ``seed``: the same every run."""
        _check_int("participant index", index, 0, 10**9)
        rng = np.random.default_rng([int(seed), int(index), 16])
        m = self.median
        times = {n: float(getattr(m, n) * rng.lognormal(0.0, self.spread)) for n in TIMES}
        times = {n: min(v, MAX_DELAY_S) for n, v in times.items()}
        memory = float(np.clip(m.memory + rng.normal(0.0, self.memory_sd), 0.0, 1.0))
        kw: dict[str, Any] = dict(times, memory=memory, seed=int(rng.integers(2**31)))
        return replace(m, **kw)


class CardMemory:
    """Remembers faces of seen cards: each with probability ``memory``, at most ``capacity``."""

    def __init__(self, memory: float, rng: np.random.Generator, capacity: int = 4) -> None:
        self.memory = memory
        self.capacity = capacity
        self.rng = rng
        self.known: OrderedDict[int, str] = OrderedDict()
        self.game = -1

    def _store(self, card: int, face: str) -> None:
        if self.capacity <= 0 or self.rng.random() >= self.memory:
            return
        self.known.pop(card, None)
        self.known[card] = face
        while len(self.known) > self.capacity:
            self.known.popitem(last=False)  # the oldest face is forgotten

    def choose(self, game: Any) -> int | None:
        if game.game != self.game:
            self.game = game.game
            self.known = OrderedDict()
        faces = game.visible_faces()
        down = [i for i, f in enumerate(faces) if f is None]
        for i in list(self.known):  # matched cards need no remembering
            if faces[i] is not None and game.cards[i].value == "matched":
                self.known.pop(i)
        if not down:
            return None
        first = game.first
        return memory_pick(dict(self.known), down, game.faces[first] if first is not None else None, self.rng)

    def saw(self, card: int, face: str | None) -> None:
        if face is not None:
            self._store(card, face)


class SimulatedPerson:
    """Runs in its own thread; ``controller()`` returns the current session/demo controller."""

    def __init__(
        self,
        controller: Callable[[], Any],
        *,
        play_cards: bool = True,
        answer_tlx: bool = True,
        params: PersonParams | None = None,
        clock: RealClock | VirtualClock | None = None,
    ) -> None:
        self.controller = controller
        self.play_cards = play_cards
        self.answer_tlx = answer_tlx
        self.params = params or DEFAULT_PARAMS
        self.clock = clock if clock is not None else RealClock()
        self.rng = np.random.default_rng(self.params.seed)
        self.memory = CardMemory(self.params.memory, self.rng, self.params.memory_capacity)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ident: int | None = None
        self._supervisors: dict[tuple[int, int], Any] = {}
        self._gates: dict[tuple[int, int], SimulatedHuman] = {}
        self._cond_id: int | None = None
        # what the person is doing: the robot served as they last saw it, when they act next
        self._served: int | None = None
        self._at_keyboard = False
        self._next_key_at: float | None = None
        self._await: tuple[int, int, float] | None = None  # (robot, its human_actions, when) after a key
        self._takeover_until = -math.inf  # human-gated: a take-over was asked for, not yet seen
        self._hold_steps = 0
        self._next_flip_at = 0.0
        self._next_glance_at = 0.0
        self._glance_robot = 0
        self._seen_state: dict[int, tuple[int, int]] = {}  # robot -> (episode, t) last judged
        self._tlx_done: set[int] = set()
        self.keys_pressed = 0
        self.flips = 0
        self.takeovers = 0
        self.handbacks = 0
        self.errors: list[str] = []

    # ------------------------------------------------------------------ thread
    def start(self) -> SimulatedPerson:
        self._thread = threading.Thread(target=self._run, name="simulated-person", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if isinstance(self.clock, VirtualClock) and self._ident is not None:
            self.clock.wake(self._ident)
        if self._thread is not None:
            self._thread.join(5)

    def delay(self, name: str) -> float:
        """One draw of timing ``name`` around this person's value (lognormal, median = value)."""
        v = float(getattr(self.params, name))
        s = self.params.trial_sigma
        return v if s == 0 or v == 0 else float(min(MAX_DELAY_S, v * self.rng.lognormal(0.0, s)))

    def _run(self) -> None:
        self._ident = threading.get_ident()
        self.clock.attach()
        try:
            while not self._stop.is_set():
                try:
                    wait = self.act(self.controller())
                except Exception as exc:  # recorded in .errors, reported by simulate
                    self.errors.append(f"{type(exc).__name__}: {exc}")
                    log.exception("simulated person error")
                    wait = 0.2
                if not self._stop.is_set():
                    self.clock.sleep(max(POLL_S, wait))
        finally:
            self.clock.detach()

    # ------------------------------------------------------------------ one look
    def act(self, ctrl: Any) -> float:
        """Look at the page once, act if it is time; return the seconds until the next look."""
        if ctrl is None:
            return 0.1
        a = ctrl.activity
        now = self.clock.monotonic()
        cond = a.condition
        if cond is not None and id(cond) != self._cond_id:
            self._new_condition(cond, now)
        if cond is not None and not cond.finished:
            wait = self._robots(ctrl, cond, now)
            if wait is not None:
                return wait
        if a.kind == "tlx" and self.answer_tlx and a.version not in self._tlx_done:
            self._tlx_done.add(a.version)
            self._tlx(ctrl, a)
            return 0.1
        if self.play_cards and a.game is not None:
            if now < self._next_flip_at:  # (a chime interrupts the wait for the next flip)
                return (
                    min(LISTEN_S, self._next_flip_at - now) if cond is not None else self._next_flip_at - now
                )
            card = self.memory.choose(a.game)
            if card is not None:
                r = ctrl.flip(card)
                if r is not None and r.kind != "ignored":
                    self.flips += 1
                    self.memory.saw(card, r.face)
            self._next_flip_at = now + self.delay("flip_interval_s")
            return min(LISTEN_S, self._next_flip_at - now) if cond is not None else self._next_flip_at - now
        return 0.05

    def _new_condition(self, cond: Any, now: float) -> None:
        self._cond_id = id(cond)
        self._served = None
        self._at_keyboard = False
        self._next_key_at = None
        self._await = None
        self._seen_state = {}
        self._next_glance_at = now
        self._gates = {}

    def _supervisor(self, cond: Any, robot: int) -> Any:
        key = (id(cond), robot)
        sup = self._supervisors.get(key)
        if sup is None:
            from thrifty_core.supervisors import make_supervisor

            sup = make_supervisor(cond.robots[robot].spec, mode="keys")
            self._supervisors[key] = sup
        return sup

    def _gate(self, cond: Any, robot: int) -> SimulatedHuman:
        key = (id(cond), robot)
        g = self._gates.get(key)
        if g is None:
            g = self._gates[key] = SimulatedHuman(self.params.gate_config())
        return g

    def _robots(self, ctrl: Any, cond: Any, now: float) -> float | None:
        """The robots' part of a look; None: nothing to do with them now (play cards)."""
        fleet = cond.fleet
        with cond.driver.lock:
            serving = fleet.serving
            r = fleet.robots[serving] if serving is not None else None
            busy = r is not None and (r.busy or bool(r.pending))
            obs = None if r is None else r.obs
            done_keys = 0 if r is None else r.human_actions
            human_gated = fleet.human_gated
            robots = [
                (x.id, x.obs, x.episode, x.t, x.mode.value == "autonomous" and not x.busy)
                for x in fleet.robots
            ]
        if serving is None:
            if self._served is not None:  # the robot went back: back to the game
                self._served = None
                self._await = None
                if self._at_keyboard:
                    self._at_keyboard = False
                    self._next_flip_at = now + self.delay("return_to_game_s")
                    self._next_glance_at = self._next_flip_at
            if human_gated:
                if now < self._takeover_until:
                    return POLL_S  # the take-over is on its way to the fleet
                return self._monitor(ctrl, cond, robots, now)
            return None
        if serving != self._served:  # a robot is served (the chime) or taken over
            reacted = self._at_keyboard
            self._served = serving
            self._await = None
            self._hold_steps = 0
            took_over = now < self._takeover_until
            self._takeover_until = -math.inf
            if human_gated and took_over and self._next_key_at is not None:
                pass  # the person took it over: its first key was already planned
            else:
                d = self.delay("first_key_s")
                if not reacted:
                    d += self.delay("chime_reaction_s")
                self._next_key_at = now + d
            self._at_keyboard = True
        if busy or obs is None:
            return POLL_S
        if self._await is not None:  # the key's step: wait for it, then the interval
            robot, before, pressed = self._await
            if robot == serving and done_keys <= before and now - pressed < 2.0:
                return POLL_S  # (a key that never became a step is given up after 2 s)
            self._await = None
            self._next_key_at = now + self.delay("key_interval_s")
        if self._next_key_at is not None and now < self._next_key_at:
            return self._next_key_at - now
        if human_gated and self._wants_hand_back(cond, serving, obs):
            ctrl.hand_back()
            self.handbacks += 1
            self._next_key_at = None
            return POLL_S
        key = self._supervisor(cond, serving).act_key(obs)
        if key is not None:  # None: the supervisor has nothing to do at this state
            ctrl.key(key)
            self.keys_pressed += 1
            self._hold_steps += 1
            self._await = (serving, done_keys, now)
            self._next_key_at = None
            return POLL_S
        self._next_key_at = now + self.delay("key_interval_s")
        return self._next_key_at - now

    def _monitor(self, ctrl: Any, cond: Any, robots: list[tuple], now: float) -> float:
        """Human-gated, holding no robot: one glance at the next robot in turn."""
        if now < self._next_glance_at:
            return self._next_glance_at - now
        self._next_glance_at = now + self.delay("glance_s")
        n = len(robots)
        robot, obs, episode, t, free = robots[self._glance_robot % n]
        self._glance_robot = (self._glance_robot + 1) % n
        if not free or obs is None or self._seen_state.get(robot) == (episode, t):
            return self._next_glance_at - now  # nothing new to judge on this robot
        self._seen_state[robot] = (episode, t)
        expert = self._supervisor(cond, robot).act(obs)
        proposal = cond.controller.agent.evaluate(obs).action
        if self._gate(cond, robot).wants_control(expert, proposal, False):
            ctrl.take_over(robot, "simulated")
            self.takeovers += 1
            self._takeover_until = now + 5.0
            self._next_key_at = now + self.delay("key_interval_s")  # press the number key
            return POLL_S
        return self._next_glance_at - now

    def _wants_hand_back(self, cond: Any, robot: int, obs: Any) -> bool:
        if self._hold_steps >= self.params.max_hold_steps:
            return True
        expert = self._supervisor(cond, robot).act(obs)
        proposal = cond.controller.agent.evaluate(obs).action
        return not self._gate(cond, robot).wants_control(expert, proposal, True)

    def _tlx(self, ctrl: Any, a: Any) -> None:
        """Mark every scale and every comparison, as the page would send them, then submit."""
        q = a.questionnaire
        if q is None:  # pragma: no cover - a TLX activity always has its questionnaire
            return
        values = q.values
        for k in range(len(q.parts)):
            for s in q.scales:
                v = self.params.tlx_value
                v = min(values, key=lambda x: abs(x - v)) if v is not None else int(self.rng.choice(values))
                ctrl.tlx_answer(f"r:{k}:{s}:{v}")
        for i, pair in enumerate(q.pairs):
            ctrl.tlx_answer(f"p:{i}:{pair[int(self.rng.integers(2))]}")
        ctrl.submit_tlx()
