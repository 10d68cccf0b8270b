"""NASA-TLX questionnaires: scales, validation, pairwise weights.

Modes (``[tlx] mode`` in the study config):

* ``paper`` and ``per_condition``: the paper's two questions, mental demand and frustration,
  integers 1 (very low) to 5 (very high). ``paper`` asks once after all conditions (one answer
  per condition); ``per_condition`` asks right after each condition.
* ``full``: the six NASA-TLX subscales, integers 0-100 in steps of 5, right after each
  condition. The **performance** subscale is reversed in the standard: its anchors are
  0 = "perfect" and 100 = "failure" (so a high number is still high workload). Values are stored
  exactly as the participant marked them, never flipped.
* optional pairwise weights (``full`` only): the 15 comparisons "which of these two contributed
  more to your workload?"; a subscale's weight is how often it was chosen (0-5, sum 15); the
  weighted workload is ``sum(weight * rating) / 15``. ``[tlx] pairwise_when``: ``session``
  (default, the standard's way: once, after all parts, weights for every part) or
  ``each_part``. Pairs and sides are shown in a seeded random order per participant
  (:func:`pair_order`).

Administering it: :class:`Questionnaire` is one TLX step as the participant fills it in
(``Study.tlx_questionnaire`` builds it; the page, ``app.tlx_form``, and the simulated person
send its marks): no mark is pre-set, every scale and comparison is required, and what is
missing is named as the participant sees it ("Part 2 of 4: Effort", "comparison 7 of 15").
Parts that did not complete are not asked unless ``[tlx] ask_incomplete``.
"""

from __future__ import annotations

import hashlib
import itertools
import random
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from study.errors import TLXError


@dataclass(frozen=True)
class Scale:
    key: str
    label: str
    question: str
    low: str
    high: str


FULL_SCALES: tuple[Scale, ...] = (
    Scale("mental_demand", "Mental demand", "How mentally demanding was the task?", "Very low", "Very high"),
    Scale(
        "physical_demand",
        "Physical demand",
        "How physically demanding was the task?",
        "Very low",
        "Very high",
    ),
    Scale(
        "temporal_demand",
        "Temporal demand",
        "How hurried or rushed was the pace of the task?",
        "Very low",
        "Very high",
    ),
    Scale(
        "performance",
        "Performance",
        "How successful were you in accomplishing what you were asked to do?",
        "Perfect",
        "Failure",
    ),  # reversed anchors, as in the standard
    Scale(
        "effort",
        "Effort",
        "How hard did you have to work to accomplish your level of performance?",
        "Very low",
        "Very high",
    ),
    Scale(
        "frustration",
        "Frustration",
        "How insecure, discouraged, irritated, stressed, and annoyed were you?",
        "Very low",
        "Very high",
    ),
)
SCALES: dict[str, Scale] = {s.key: s for s in FULL_SCALES}
PAPER_SCALES: tuple[str, ...] = ("mental_demand", "frustration")
FULL_SCALE_KEYS: tuple[str, ...] = tuple(s.key for s in FULL_SCALES)
# The 15 unordered pairs of the six subscales, in a fixed order.
PAIRS: tuple[tuple[str, str], ...] = tuple(itertools.combinations(FULL_SCALE_KEYS, 2))


@dataclass(frozen=True)
class ScaleRange:
    low: int
    high: int
    step: int


def scales_for(mode: str) -> tuple[str, ...]:
    if mode in ("paper", "per_condition"):
        return PAPER_SCALES
    if mode == "full":
        return FULL_SCALE_KEYS
    raise TLXError(f"unknown TLX mode {mode!r} (choose paper, per_condition or full)")


def range_for(mode: str) -> ScaleRange:
    scales_for(mode)
    return ScaleRange(0, 100, 5) if mode == "full" else ScaleRange(1, 5, 1)


def validate_ratings(mode: str, ratings: Mapping[str, Any], where: str = "") -> dict[str, int]:
    """Check one condition's answers: exactly the mode's scales, integers on the scale."""
    prefix = f"{where}: " if where else ""
    if not isinstance(ratings, Mapping):
        raise TLXError(f"{prefix}TLX ratings must be a mapping of scale -> value")
    keys = scales_for(mode)
    rng = range_for(mode)
    extra = sorted(set(ratings) - set(keys))
    if extra:
        raise TLXError(
            f"{prefix}unknown TLX scale(s) {', '.join(map(str, extra))} for mode "
            f"{mode!r} (expected {', '.join(keys)})"
        )
    out: dict[str, int] = {}
    for k in keys:
        if k not in ratings:
            raise TLXError(f"{prefix}missing TLX scale {k!r}")
        v = ratings[k]
        if isinstance(v, bool) or not isinstance(v, int):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise TLXError(f"{prefix}TLX {k} must be an integer, got {v!r}")
        if not rng.low <= v <= rng.high or (v - rng.low) % rng.step:
            what = (
                f"an integer {rng.low}-{rng.high}"
                if rng.step == 1
                else f"{rng.low}-{rng.high} in steps of {rng.step}"
            )
            raise TLXError(f"{prefix}TLX {k} must be {what}, got {v}")
        out[k] = v
    return out


def _pair_key(p: Any) -> frozenset[str]:
    if isinstance(p, str):
        parts = p.split("|")
    else:
        parts = list(p)
    if len(parts) != 2:
        raise TLXError(f"a TLX pair must name two subscales, got {p!r}")
    return frozenset(parts)


def weights_from_pairwise(choices: Mapping[Any, str]) -> dict[str, int]:
    """The 15 pairwise choices -> per-subscale weights (0-5, sum 15).

    ``choices`` maps each pair (a tuple ``(a, b)`` or a string ``"a|b"``, either order) to the
    subscale the participant chose from that pair.
    """
    if not isinstance(choices, Mapping):
        raise TLXError("TLX pairwise choices must be a mapping of pair -> chosen subscale")
    wanted = {frozenset(p): p for p in PAIRS}
    seen: set[frozenset[str]] = set()
    weights = {k: 0 for k in FULL_SCALE_KEYS}
    for pair, chosen in choices.items():
        key = _pair_key(pair)
        if key not in wanted:
            raise TLXError(f"{pair!r} is not a pair of two different NASA-TLX subscales")
        if key in seen:
            raise TLXError(f"TLX pair {pair!r} answered twice")
        if chosen not in key:
            raise TLXError(f"TLX pair {pair!r}: the choice {chosen!r} is not one of the two")
        seen.add(key)
        weights[chosen] += 1
    missing = [f"{a}|{b}" for a, b in PAIRS if frozenset((a, b)) not in seen]
    if missing:
        raise TLXError(f"TLX pairwise comparisons need all 15 pairs; missing {', '.join(missing)}")
    validate_weights(weights)
    return weights


def validate_weights(weights: Mapping[str, Any]) -> dict[str, int]:
    """Weights given directly: the six subscales, integers 0-5, summing to 15."""
    if set(weights) != set(FULL_SCALE_KEYS):
        raise TLXError(f"TLX weights must give exactly the six subscales {', '.join(FULL_SCALE_KEYS)}")
    out = {}
    for k in FULL_SCALE_KEYS:
        v = weights[k]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 5:
            raise TLXError(f"TLX weight {k} must be an integer 0-5, got {v!r}")
        out[k] = v
    total = sum(out.values())
    if total != 15:
        raise TLXError(f"TLX weights must sum to 15 (one per comparison), got {total}")
    return out


def weighted_workload(ratings: Mapping[str, int], weights: Mapping[str, int]) -> float:
    """The overall weighted workload score, ``sum(w * r) / 15`` (0-100)."""
    validate_weights(weights)
    validate_ratings("full", ratings)
    return sum(weights[k] * ratings[k] for k in FULL_SCALE_KEYS) / 15.0


def raw_tlx(ratings: Mapping[str, int]) -> float:
    """The unweighted ("raw TLX") mean of the full subscales."""
    validate_ratings("full", ratings)
    return sum(ratings[k] for k in FULL_SCALE_KEYS) / len(FULL_SCALE_KEYS)


# --------------------------------------------------------------------------- administering it
def pair_order(seed: int, participant_id: str, salt: str = "") -> list[tuple[str, str]]:
    """The 15 comparisons in the order, and with the sides (left, right), shown to one
    participant: a shuffle seeded by ``sha256(f"{seed}|{participant_id}|{salt}")`` (the study
    seed, the participant ID and, for ``pairwise_when = "each_part"``, the step), so it is
    random per participant and the same every time it is computed."""
    digest = hashlib.sha256(f"{seed}|{participant_id}|{salt}".encode()).digest()
    rng = random.Random(int.from_bytes(digest[:8], "big"))
    pairs = list(PAIRS)
    rng.shuffle(pairs)
    return [(a, b) if rng.random() < 0.5 else (b, a) for a, b in pairs]


def scores(ratings: Mapping[str, int], weights: Mapping[str, int] | None) -> dict[str, float | None]:
    """``raw_tlx`` (mean of the six) and ``weighted_tlx`` (``sum(w * r) / 15``; None without
    weights) of one part's full-mode ratings."""
    return {
        "raw_tlx": raw_tlx(ratings),
        "weighted_tlx": None if weights is None else weighted_workload(ratings, weights),
    }


@dataclass(frozen=True)
class Part:
    """One part (condition run) the questionnaire asks about, as the participant knows it."""

    condition: str  # the condition's name: stored with the answers, never shown
    label: str  # "Part 2 of 4"
    reminder: str  # a neutral reminder of what the part was (no algorithm name)
    complete: bool = True  # its run completed (answers about other parts are flagged)


class Questionnaire:
    """One TLX step as the participant fills it in: nothing is pre-set, every scale of every
    part and every comparison must be answered. Answers arrive one at a time (a radio mark on
    the page: :meth:`answer`) and :meth:`payload` gives what ``Study.submit_tlx`` takes; it
    refuses (naming what is missing) while anything is unanswered. Pure: no I/O, no threads
    (the caller locks)."""

    def __init__(
        self,
        mode: str,
        parts: list[Part],
        *,
        pairs: list[tuple[str, str]] | None = None,
        weights_step: bool = False,
    ) -> None:
        self.mode = mode
        self.scales = scales_for(mode) if parts else ()
        self.range = range_for(mode)
        self.parts = list(parts)
        self.pairs = [tuple(p) for p in pairs] if pairs else []
        self.weights_step = weights_step
        self.ratings: dict[int, dict[str, int]] = {}
        self.choices: dict[int, str] = {}
        self.refused = ""  # the last refusal, for the page
        self.show_missing = False  # after a refused Submit: mark what is missing

    @property
    def values(self) -> list[int]:
        return list(range(self.range.low, self.range.high + 1, self.range.step))

    def rate(self, part: int, scale: str, value: int) -> None:
        if not 0 <= part < len(self.parts):
            raise TLXError(f"no part {part} in this questionnaire")
        if scale not in self.scales:
            raise TLXError(f"no scale {scale!r} in this questionnaire")
        if isinstance(value, bool) or not isinstance(value, int) or value not in self.values:
            raise TLXError(f"{SCALES[scale].label}: {value!r} is not a mark of the scale")
        self.ratings.setdefault(part, {})[scale] = value

    def choose(self, pair: int, scale: str) -> None:
        if not 0 <= pair < len(self.pairs):
            raise TLXError(f"no comparison {pair} in this questionnaire")
        if scale not in self.pairs[pair]:
            raise TLXError(f"comparison {pair + 1}: {scale!r} is not one of its two scales")
        self.choices[pair] = scale

    def answer(self, code: Any) -> None:
        """One mark from the page: ``r:<part>:<scale>:<value>`` or ``p:<pair>:<scale>``."""
        if not isinstance(code, str) or len(code) > 64:
            raise TLXError("a TLX answer must be a short string")
        bits = code.split(":")
        try:
            if bits[0] == "r" and len(bits) == 4:
                self.rate(int(bits[1]), bits[2], int(bits[3]))
                return
            if bits[0] == "p" and len(bits) == 3:
                self.choose(int(bits[1]), bits[2])
                return
        except ValueError:
            pass
        raise TLXError(f"not a TLX answer: {code[:40]!r}")

    def missing(self) -> list[str]:
        """What is still unanswered, as the page names it ("Part 1 of 4: Effort", "comparison
        7 of 15")."""
        out = []
        for k, part in enumerate(self.parts):
            got = self.ratings.get(k, {})
            out += [f"{part.label}: {SCALES[s].label}" for s in self.scales if s not in got]
        n = len(self.pairs)
        out += [f"comparison {i + 1} of {n}" for i in range(n) if i not in self.choices]
        return out

    def payload(self) -> tuple[dict[str, dict[str, int]], Any]:
        """``(ratings, pairwise)`` for ``Study.submit_tlx``; refused while anything is missing."""
        missing = self.missing()
        if missing:
            shown = ", ".join(missing[:8]) + (f" and {len(missing) - 8} more" if len(missing) > 8 else "")
            raise TLXError(f"please answer every question before you submit; not answered yet: {shown}")
        ratings = {p.condition: dict(self.ratings[k]) for k, p in enumerate(self.parts)}
        pairwise: Any = None
        if self.pairs:
            choices = {f"{a}|{b}": self.choices[i] for i, (a, b) in enumerate(self.pairs)}
            pairwise = choices if self.weights_step else {p.condition: choices for p in self.parts}
        return ratings, pairwise
