"""Condition orders: balanced Latin squares (Williams designs) and seeded random orders.

A Williams design for ``n`` conditions is a set of orders (rows) in which

* every condition appears equally often at every position, and
* every ordered pair of distinct conditions ``(a, b)`` appears equally often with ``b``
  immediately after ``a`` (first-order carryover balance).

For even ``n`` one ``n x n`` square does both (each adjacent pair exactly once). For odd ``n``
no single square balances carryover, so the design is the square plus its mirror image
(``2n`` rows; each condition twice per position, each adjacent pair exactly twice).

Participant ``i`` (0-based, in the order they were added) gets row ``i mod len(rows)``.
"""

from __future__ import annotations

import random

from study.errors import ConfigError


def williams_base(n: int) -> list[int]:
    """The first row 0, 1, n-1, 2, n-2, 3, ... (length n)."""
    if n < 1:
        raise ConfigError(f"a Latin square needs at least 1 condition, got {n}")
    row = [0]
    lo, hi = 1, n - 1
    take_lo = True
    while len(row) < n:
        if take_lo:
            row.append(lo)
            lo += 1
        else:
            row.append(hi)
            hi -= 1
        take_lo = not take_lo
    return row


def williams_design(n: int) -> list[list[int]]:
    """The rows of a Williams design for ``n`` conditions (n rows if n is even, else 2n)."""
    base = williams_base(n)
    rows = [[(c + shift) % n for c in base] for shift in range(n)]
    if n % 2 == 1 and n > 1:
        rows += [list(reversed(r)) for r in rows]
    return rows


def latin_order(participant_index: int, n: int) -> list[int]:
    """Condition indices in the order participant ``participant_index`` runs them."""
    if participant_index < 0:
        raise ConfigError(f"participant index must be >= 0, got {participant_index}")
    rows = williams_design(n)
    return list(rows[participant_index % len(rows)])


def random_order(participant_index: int, n: int, seed: int) -> list[int]:
    """A shuffle of ``range(n)`` that depends only on ``(seed, participant_index)``."""
    rng = random.Random(f"thrifty-study:{seed}:{participant_index}")
    order = list(range(n))
    rng.shuffle(order)
    return order


def condition_order(ordering: str, participant_index: int, n: int, seed: int = 0) -> list[int]:
    if ordering == "latin":
        return latin_order(participant_index, n)
    if ordering == "random":
        return random_order(participant_index, n, seed)
    raise ConfigError(f"unknown ordering {ordering!r} (choose latin or random)")
