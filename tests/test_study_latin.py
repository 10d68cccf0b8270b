"""Condition orders: balanced (Williams) Latin squares and seeded random orders."""

from collections import Counter

import pytest

from study.latin import condition_order, latin_order, random_order, williams_design


def test_four_conditions_four_participants():
    orders = [latin_order(i, 4) for i in range(4)]
    for pos in range(4):
        assert sorted(o[pos] for o in orders) == [0, 1, 2, 3]  # each once per position
    for o in orders:
        assert sorted(o) == [0, 1, 2, 3]
    pairs = Counter((o[k], o[k + 1]) for o in orders for k in range(3))
    assert len(pairs) == 12 and set(pairs.values()) == {1}  # first-order carryover balance
    assert latin_order(4, 4) == latin_order(0, 4)  # participant 5 starts the square again
    assert orders[0] == [0, 1, 3, 2]


@pytest.mark.parametrize("n", range(1, 10))
def test_williams_balance_any_n(n):
    rows = williams_design(n)
    assert len(rows) == (n if n % 2 == 0 or n == 1 else 2 * n)
    reps = len(rows) // n
    for r in rows:
        assert sorted(r) == list(range(n))
    for pos in range(n):
        assert Counter(r[pos] for r in rows) == {c: reps for c in range(n)}
    if n > 1:
        pairs = Counter((r[k], r[k + 1]) for r in rows for k in range(n - 1))
        assert len(pairs) == n * (n - 1)
        assert set(pairs.values()) == {reps}


def test_random_order_is_seeded_permutation():
    a = [random_order(i, 4, seed=3) for i in range(20)]
    assert a == [random_order(i, 4, seed=3) for i in range(20)]
    assert all(sorted(o) == [0, 1, 2, 3] for o in a)
    assert len({tuple(o) for o in a}) > 3
    assert [random_order(i, 4, seed=4) for i in range(20)] != a
    assert condition_order("random", 2, 4, 3) == a[2]
    assert condition_order("latin", 2, 4) == latin_order(2, 4)
