"""Within-subject statistics (study/stats.py) against values computed by hand, and the report's
"Statistics" section and withdrawn participants (study/withdrawal.py)."""

import csv
import math

import pytest
from fake_session import drive_session, small_config  # tests/fake_session.py

from study.protocol import Study
from study.report import write_report
from study.stats import holm, measure_stats, report_lines
from study.withdrawal import withdraw, withdrawn_participants
from thrifty_core.events import FakeClock

# participant -> condition -> value; no ties in any participant's row nor in any pair's |differences|
TABLE = {
    "P1": {"A": 10, "B": 20, "C": 30},
    "P2": {"A": 12, "B": 24, "C": 28},
    "P3": {"A": 11, "B": 18, "C": 35},
    "P4": {"A": 15, "B": 14, "C": 40},
    "P5": {"A": 9, "B": 22, "C": 27},
}


def test_friedman_and_wilcoxon_by_hand():
    m = measure_stats("x", "X", TABLE, ["A", "B", "C"])
    assert m.n == 5
    # ranks within each participant: A=1,B=2,C=3 except P4 (A=2,B=1): rank sums 6, 9, 15
    # chi2 = 12 / (n k (k+1)) * sum(R^2) - 3 n (k+1) = 12/60 * 342 - 60 = 8.4; df 2: p = exp(-8.4/2)
    assert m.friedman_chi2 == pytest.approx(8.4)
    assert m.friedman_df == 2
    assert m.friedman_p == pytest.approx(math.exp(-4.2))
    assert m.kendall_w == pytest.approx(8.4 / (5 * 2))  # 0.84
    ab, ac, bc = m.pairwise
    # A - B = -10, -12, -7, +1, -8 ... ranks of |d| (10, 12, 7, 1, 13) = 3, 4, 2, 1, 5: T+ = 1, T- = 14
    assert (ab.a, ab.b, ab.n) == ("A", "B", 5)
    assert (ab.t_plus, ab.t_minus, ab.statistic) == (1.0, 14.0, 1.0)
    # exact: P(T <= 1) = #{subsets of 1..5 with sum <= 1} / 2^5 = 2/32; two-sided 0.125
    assert ab.p == pytest.approx(0.125)
    assert ab.rank_biserial == pytest.approx((1 - 14) / 15)
    # A < C and B < C for every participant: T+ = 0, p = 2 * 1/32, r = -1
    for p in (ac, bc):
        assert (p.t_plus, p.t_minus) == (0.0, 15.0)
        assert p.p == pytest.approx(0.0625)
        assert p.rank_biserial == pytest.approx(-1.0)
    # Holm over 3: sorted 0.0625, 0.0625, 0.125 -> 3*0.0625, max(., 2*0.0625), max(., 0.125)
    assert [p.p_holm for p in (ab, ac, bc)] == pytest.approx([0.1875] * 3)
    assert not any(p.significant() for p in m.pairwise)
    assert m.sentence == (
        "X differs significantly across the 3 conditions (Friedman χ²(2) = 8.40, p = 0.015, "
        "Kendall's W = 0.84); no pair differs significantly (Wilcoxon, Holm-corrected); α = 0.05, n = 5."
    )


def test_two_conditions_significant_pair_and_sentence():
    # six participants, B higher for all: T+ = 0 -> exact two-sided p = 2/64
    t = {f"P{i}": {"A": float(i), "B": 10.0 + 2 * i} for i in range(6)}
    m = measure_stats("y", "Y", t, ["B", "A"])
    assert m.friedman_p is None and m.kendall_w is None  # Friedman needs 3+ conditions
    (p,) = m.pairwise
    assert p.p == pytest.approx(1 / 32) and p.p_holm == pytest.approx(1 / 32)
    assert p.rank_biserial == pytest.approx(1.0) and p.significant()
    assert m.sentence == "Y: B > A (p_Holm = 0.031, r = 1.00); α = 0.05, n = 6."


def test_holm_by_hand():
    # sorted 0.005, 0.01, 0.03, 0.04 -> 4*0.005=0.02, 3*0.01=0.03, 2*0.03=0.06, max(0.06, 0.04)
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.9, None, 0.5]) == [pytest.approx(1.0), None, pytest.approx(1.0)]
    # a pair without differences counts in the family (as p = 1): 0.02 x 3, not x 2
    assert holm([0.02, 0.03, None]) == [pytest.approx(0.06), pytest.approx(0.06), None]


def test_a_p_value_is_never_rounded_across_alpha():
    from study.stats import _fmt_p

    assert _fmt_p(0.0496) == "0.0496" and _fmt_p(0.04996) == "0.04996"
    assert _fmt_p(0.0504) == "0.050" and _fmt_p(0.031) == "0.031" and _fmt_p(0.0004) == "< 0.001"


def test_incomplete_cases_dropped_and_too_few():
    t = dict(TABLE)
    t["P6"] = {"A": 1.0, "B": 2.0}  # no C: not a complete case
    assert measure_stats("x", "X", t, ["A", "B", "C"]).n == 5
    one = measure_stats("x", "X", {"P1": TABLE["P1"], "P6": t["P6"]}, ["A", "B", "C"])
    assert one.n == 1 and not one.tested() and not one.pairwise
    assert one.sentence == (
        "X: not tested: needs at least 2 participants with a value in every condition (have 1)."
    )
    assert "Not computed" in "\n".join(report_lines([one], 1))


def test_all_equal_values():
    t = {p: {"A": 3.0, "B": 3.0, "C": 3.0} for p in ("P1", "P2", "P3")}
    m = measure_stats("z", "Z", t, ["A", "B", "C"])
    assert (m.friedman_chi2, m.friedman_p, m.kendall_w) == (0.0, 1.0, 0.0)
    assert all(p.p is None and p.n_nonzero == 0 for p in m.pairwise)
    assert "does not differ significantly" in m.sentence


@pytest.fixture(scope="module")
def three_participants(tmp_path_factory):
    db = tmp_path_factory.mktemp("stats") / "s.sqlite"
    clock = FakeClock()
    with Study.create(db, small_config(6), clock) as s:
        for i in range(3):
            drive_session(s, s.add_participant(f"P{i}"), clock, seed=10 + i)
    return db


def test_report_statistics_and_withdrawal(three_participants, tmp_path):
    db = three_participants
    out = write_report(db, tmp_path / "rep")
    md = (out / "report.md").read_text()
    assert "## Statistics (within-subject)" in md
    with open(out / "stats.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with Study.open(db) as s:
        names = [c.name for c in s.config.conditions]
    k = len(names)
    fried = [r for r in rows if r["test"] == "friedman"]
    wil = [r for r in rows if r["test"] == "wilcoxon"]
    measures = {r["measure"] for r in rows}
    assert {"human_teleop_s", "total_s", "robot_successes", "pairs_found", "interventions"} <= measures
    assert any(m.startswith("tlx_") for m in measures)
    # pairs found: only between the conditions with a Concentration game (not the human-gated one)
    with Study.open(db) as s:
        g = sum(c.gating != "human" and c.cards > 0 for c in s.config.conditions)
    assert g == k - 1 and {r["conditions"] for r in wil if r["measure"] == "pairs_found"} == {
        f"{a};{b}" for i, a in enumerate(names[:-1]) for b in names[i + 1 : -1]
    }
    assert len(wil) == (len(measures) - 1) * k * (k - 1) // 2 + g * (g - 1) // 2
    assert all(r["n"] == "3" for r in wil)
    if k >= 3:
        assert len(fried) == len(measures)
    # each measure's sentence is in the report
    assert md.count("- Human wall clock time (s)") == 1
    assert "Withdrawn" not in md

    # withdraw one: left out of the report (2 participants remain: still tested)
    msg = withdraw(db, "P1", "felt unwell")
    assert msg.startswith("withdrew P1 (no step was left to abort)")
    with Study.open(db) as s:
        assert withdrawn_participants(s)["P1"].reason == "felt unwell"
    out2 = write_report(db, tmp_path / "rep2")
    md2 = (out2 / "report.md").read_text()
    assert "## Withdrawn" in md2 and "| P1 | felt unwell |" in md2
    assert "Participants: 2 (2 finished)" in md2
    with open(out2 / "stats.csv", newline="") as f:
        rows2 = list(csv.DictReader(f))
    assert all(r["n"] == "2" for r in rows2 if r["test"] == "wilcoxon")
    with pytest.raises(Exception, match="already withdrawn"):
        withdraw(db, "P1", "again")


def test_a_small_p_reads_p_less_than_not_p_equals_less_than():
    # ten participants who all rank four conditions the same: Friedman chi2 = 30, p ~ 1.4e-6
    t = {f"P{i}": {"A": 30.0 + i, "B": 20.0 + i, "C": 10.0 + i, "D": float(i)} for i in range(10)}
    m = measure_stats("z", "Z", t, ["A", "B", "C", "D"])
    assert m.friedman_chi2 == pytest.approx(30.0) and m.kendall_w == pytest.approx(1.0)
    assert m.friedman_p is not None and m.friedman_p < 0.001
    assert "(Friedman χ²(3) = 30.00, p < 0.001, Kendall's W = 1.00)" in m.sentence
    assert "= <" not in m.sentence
    # every pair: all 10 differences one way -> exact p = 2/1024, Holm x6 = 0.0117 (not < 0.001)
    assert "A > B (p_Holm = 0.012, r = 1.00)" in m.sentence
    two = measure_stats("z", "Z", {k: {"A": v["A"], "D": v["D"]} for k, v in t.items()}, ["A", "D"])
    assert two.sentence == "Z: A > D (p_Holm = 0.002, r = 1.00); α = 0.05, n = 10."
