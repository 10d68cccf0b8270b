"""Concentration rules with a fake clock."""

from __future__ import annotations

import numpy as np
import pytest

from study.concentration import FACE_NAMES, Card, Concentration


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def game(n=12, seed=0):
    clock = Clock()
    return Concentration(n, rng=np.random.default_rng(seed), clock=clock, miss_delay=1.0), clock


def pair_of(g, face):
    return [i for i, f in enumerate(g.faces) if f == face]


def test_deal_has_pairs_of_distinct_faces():
    g, _ = game(24)
    assert len(g.faces) == 24
    counts = {f: g.faces.count(f) for f in set(g.faces)}
    assert set(counts.values()) == {2} and len(counts) == 12
    assert set(counts) <= set(FACE_NAMES)
    assert g.visible_faces() == [None] * 24
    with pytest.raises(ValueError, match="even number"):
        Concentration(13)


def test_match_stays_up_and_is_counted():
    g, _ = game()
    a, b = pair_of(g, g.faces[0])
    assert g.flip(a).kind == "first"
    r = g.flip(b)
    assert r.kind == "match" and r.other == a and r.face == g.faces[a]
    assert g.cards[a] is Card.MATCHED and g.cards[b] is Card.MATCHED
    assert g.pairs == 1 and g.moves == 1 and g.stats.total_pairs == 1


def test_miss_turns_back_after_the_delay():
    g, clock = game()
    a = 0
    b = next(i for i in range(1, 12) if g.faces[i] != g.faces[0])
    g.flip(a)
    r = g.flip(b)
    assert r.kind == "miss"
    assert g.visible_faces()[a] is not None and g.visible_faces()[b] is not None
    clock.t = 0.5
    assert not g.tick()
    clock.t = 1.0
    assert g.tick()
    assert g.visible_faces()[a] is None and g.visible_faces()[b] is None
    assert g.pairs == 0 and g.moves == 1


def test_a_third_flip_during_the_delay_hides_the_miss_at_once():
    g, clock = game()
    b = next(i for i in range(1, 12) if g.faces[i] != g.faces[0])
    c = next(i for i in range(1, 12) if i != b)
    g.flip(0)
    g.flip(b)
    r = g.flip(c)
    assert r.kind == "first"
    assert g.cards[0] is Card.DOWN and g.cards[b] is Card.DOWN and g.cards[c] is Card.UP


def test_invalid_flips_are_ignored_with_a_reason():
    g, _ = game()
    assert g.flip(99).why == "no such card"
    assert g.flip(-1).why == "no such card"
    assert g.flip("3").kind == "ignored"
    g.flip(0)
    assert g.flip(0).why == "already face up"
    assert g.stats.total_flips == 1


def test_a_finished_game_is_replaced_by_a_new_shuffle():
    g, _ = game(12, seed=3)
    first_deal = list(g.faces)
    for face in dict.fromkeys(first_deal):
        a, b = pair_of(g, face)
        g.flip(a)
        last = g.flip(b)
    assert last.game_finished and g.finished and g.pairs == 6
    assert g.new_game_if_finished()
    assert g.game == 2 and g.pairs == 0 and g.visible_faces() == [None] * 12
    assert g.faces != first_deal
    assert g.stats.total_pairs == 6 and g.stats.games_finished == 1
    assert not g.new_game_if_finished()


def test_memory_pick_uses_what_it_remembers():
    from study.concentration import memory_pick

    rng = np.random.default_rng(0)
    known = {0: "a", 3: "b", 5: "a", 7: "c"}
    assert memory_pick(known, [3, 4, 5, 6], "b", rng) == 3  # the first card's remembered partner
    assert memory_pick(known, [0, 2, 5, 7], None, rng) == 0  # a remembered pair, first card of a move
    picks = {memory_pick(known, [2, 4, 7], "z", rng) for _ in range(50)}
    assert picks == {2, 4}  # nothing remembered fits: only unknown cards
    assert memory_pick({1: "a"}, [1], None, rng) == 1  # all known: any card
