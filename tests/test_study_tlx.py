"""NASA-TLX validation and weights."""

import pytest

from study.errors import TLXError
from study.tlx import PAIRS, raw_tlx, validate_ratings, validate_weights, \
    weighted_workload, weights_from_pairwise


def test_paper_scale():
    assert validate_ratings("paper", {"mental_demand": 1, "frustration": 5}) == {
        "mental_demand": 1, "frustration": 5}
    for bad in (0, 6, 2.5, "3", True, None):
        with pytest.raises(TLXError):
            validate_ratings("paper", {"mental_demand": bad, "frustration": 3})
    with pytest.raises(TLXError, match="missing TLX scale 'frustration'"):
        validate_ratings("paper", {"mental_demand": 3})
    with pytest.raises(TLXError, match="unknown TLX scale"):
        validate_ratings("per_condition", {"mental_demand": 3, "frustration": 3, "effort": 2})


def test_full_scale_steps_of_five():
    full = {"mental_demand": 0, "physical_demand": 5, "temporal_demand": 50,
            "performance": 100, "effort": 35, "frustration": 95}
    assert validate_ratings("full", full) == full
    for bad in (-5, 105, 7, 52):
        with pytest.raises(TLXError, match="0-100 in steps of 5"):
            validate_ratings("full", {**full, "effort": bad})
    assert raw_tlx(full) == pytest.approx(285 / 6)


def test_pairwise_weights():
    assert len(PAIRS) == 15
    # always choose the earlier subscale: weights 5,4,3,2,1,0
    choices = {f"{a}|{b}": a for a, b in PAIRS}
    w = weights_from_pairwise(choices)
    assert list(w.values()) == [5, 4, 3, 2, 1, 0] and sum(w.values()) == 15
    rev = {(b, a): a for a, b in PAIRS}  # tuple keys, either order
    assert weights_from_pairwise(rev) == w
    ratings = {"mental_demand": 100, "physical_demand": 0, "temporal_demand": 0,
               "performance": 0, "effort": 0, "frustration": 0}
    assert weighted_workload(ratings, w) == pytest.approx(500 / 15)
    missing = dict(list(choices.items())[:14])
    with pytest.raises(TLXError, match="need all 15 pairs"):
        weights_from_pairwise(missing)
    bad_choice = dict(choices)
    bad_choice["mental_demand|physical_demand"] = "effort"
    with pytest.raises(TLXError, match="not one of the two"):
        weights_from_pairwise(bad_choice)
    with pytest.raises(TLXError, match="not a pair"):
        weights_from_pairwise({**choices, "effort|effort": "effort"})
    with pytest.raises(TLXError, match="sum to 15"):
        validate_weights({k: 2 for k in w})
    with pytest.raises(TLXError, match="0-5"):
        validate_weights({**w, "mental_demand": 6, "physical_demand": 3})
