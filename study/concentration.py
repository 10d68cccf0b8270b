"""Concentration (Memory), the distractor task participants play between help requests.

Pure game logic with an injected clock and random generator, so the app, the simulated
participant and the tests share it. Rules:

* flip a face-down card; flip a second one: a **match** stays face up, a **miss** turns back
  after ``miss_delay`` seconds (or at once when a third card is flipped during the delay);
* a finished game is replaced by a new shuffled one; pairs and moves are counted per game and
  in total (a move is one two-card attempt).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

FACE_NAMES = (
    "sun",
    "star",
    "heart",
    "drop",
    "leaf",
    "moon",
    "bolt",
    "hexagon",
    "diamond",
    "cross",
    "ring",
    "triangle",
)  # fmt: skip  (the SVGs in web_assets/cards/)


class Card(enum.Enum):
    DOWN = "down"
    UP = "up"
    MATCHED = "matched"


@dataclass
class FlipResult:
    kind: str  # "first" | "match" | "miss" | "ignored"
    card: int
    face: str | None = None
    other: int | None = None
    why: str = ""
    game_finished: bool = False


@dataclass
class GameStats:
    games_started: int = 0
    games_finished: int = 0
    total_pairs: int = 0
    total_moves: int = 0
    total_flips: int = 0


@dataclass
class Concentration:
    """A Concentration table of ``n_cards`` (an even number up to 24)."""

    n_cards: int = 24
    rng: np.random.Generator = field(default_factory=np.random.default_rng)
    clock: Callable[[], float] = lambda: 0.0
    miss_delay: float = 1.0

    def __post_init__(self) -> None:
        if self.n_cards % 2 or not 4 <= self.n_cards <= 2 * len(FACE_NAMES):
            raise ValueError(
                f"a game needs an even number of cards in 4..{2 * len(FACE_NAMES)}, got {self.n_cards}"
            )
        self.stats = GameStats()
        self.game = 0
        self._new_game()

    # ------------------------------------------------------------ state
    def _new_game(self) -> None:
        kinds = self.rng.choice(len(FACE_NAMES), self.n_cards // 2, replace=False)
        faces = np.concatenate([kinds, kinds])
        self.rng.shuffle(faces)
        self.faces = [FACE_NAMES[int(k)] for k in faces]
        self.cards = [Card.DOWN] * self.n_cards
        self.first: int | None = None
        self.miss: tuple[int, int] | None = None
        self.miss_until = 0.0
        self.pairs = 0
        self.moves = 0
        self.game += 1
        self.stats.games_started += 1

    @property
    def finished(self) -> bool:
        return all(c is Card.MATCHED for c in self.cards)

    def visible_faces(self) -> list[str | None]:
        """What the participant sees: the face for up/matched cards, None for face-down."""
        return [f if c is not Card.DOWN else None for f, c in zip(self.faces, self.cards)]

    # ------------------------------------------------------------ actions
    def tick(self) -> bool:
        """Turn back a miss whose delay has passed. Returns True if the table changed."""
        if self.miss is not None and self.clock() >= self.miss_until:
            self._hide_miss()
            return True
        return False

    def _hide_miss(self) -> None:
        if self.miss is not None:
            a, b = self.miss
            self.cards[a] = self.cards[b] = Card.DOWN
            self.miss = None

    def flip(self, card: int) -> FlipResult:
        """Flip ``card`` (0-based). Invalid flips are ignored with a reason, never raised."""
        if not isinstance(card, (int, np.integer)) or isinstance(card, bool) or not 0 <= card < self.n_cards:
            return FlipResult(
                "ignored", int(card) if isinstance(card, (int, np.integer)) else -1, why="no such card"
            )
        card = int(card)
        self.tick()
        if self.miss is not None:  # flipping during the miss delay: turn the miss back now
            self._hide_miss()
        if self.cards[card] is not Card.DOWN:
            return FlipResult("ignored", card, why="already face up")
        self.stats.total_flips += 1
        self.cards[card] = Card.UP
        face = self.faces[card]
        if self.first is None:
            self.first = card
            return FlipResult("first", card, face)
        other, self.first = self.first, None
        self.moves += 1
        self.stats.total_moves += 1
        if self.faces[other] == face:
            self.cards[card] = self.cards[other] = Card.MATCHED
            self.pairs += 1
            self.stats.total_pairs += 1
            done = self.finished
            if done:
                self.stats.games_finished += 1
            return FlipResult("match", card, face, other, game_finished=done)
        self.miss = (other, card)
        self.miss_until = self.clock() + self.miss_delay
        return FlipResult("miss", card, face, other)

    def new_game_if_finished(self) -> bool:
        """Replace a finished game with a new shuffled one. Returns True if it did."""
        if self.finished:
            self._new_game()
            return True
        return False


def memory_pick(
    known: dict[int, str], down: list[int], first_face: str | None, rng: np.random.Generator
) -> int:
    """The card a player with a memory flips next (the simulated participants and the bot).

    ``known``: card index -> face the player remembers; ``down``: face-down cards (not empty);
    ``first_face``: the face of the move's first card if it is up, else None. With a first card
    up, flip its remembered partner; otherwise flip one of a remembered pair; else an unknown
    card (any card when all are known)."""
    if first_face is not None:
        partner = [i for i, f in known.items() if f == first_face and i in down]
        if partner:
            return partner[0]
    else:
        by_face: dict[str, list[int]] = {}
        for i, f in known.items():
            if i in down:
                by_face.setdefault(f, []).append(i)
        for idx in by_face.values():
            if len(idx) >= 2:
                return idx[0]
    unknown = [i for i in down if i not in known]
    return int(rng.choice(unknown or down))
