"""Within-subject statistics for the report (docs/DATA.md, "Statistics").

For one measure (e.g. human wall clock time) and the study's conditions:

* the **Friedman test** across all conditions (``scipy.stats.friedmanchisquare``, chi-square
  with its tie correction; needs 3 or more conditions) with **Kendall's W** as its effect size,
  ``W = chi2 / (n (k - 1))`` (0: no agreement in the ranking of the conditions, 1: every
  participant ranks them the same);
* for every pair of conditions the **Wilcoxon signed-rank test** (``scipy.stats.wilcoxon``,
  two-sided, zero differences dropped; scipy picks the exact distribution for small samples
  without ties and the normal approximation otherwise) with **Holm's correction** over the
  pairs of this measure, and the **matched-pairs rank-biserial correlation**
  ``r = (T+ - T-) / (T+ + T-)`` (T+, T-: the rank sums of the positive and negative
  differences first - second; +1: the first condition is higher for every participant).

Only participants with a value in **every** condition are used (complete cases; ``n`` says how
many). Below 2 such participants nothing is tested and the result says so.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

ALPHA = 0.05
MIN_PARTICIPANTS = 2


@dataclass(frozen=True)
class Pairwise:
    """One Wilcoxon signed-rank test: ``a`` against ``b`` over the same participants."""

    a: str
    b: str
    n: int  # participants (complete cases)
    n_nonzero: int  # participants whose two values differ (the test's sample)
    t_plus: float  # rank sum of the positive differences a - b
    t_minus: float
    statistic: float | None  # scipy's: min(T+, T-); None when every difference is 0
    p: float | None  # two-sided, uncorrected
    p_holm: float | None = None
    rank_biserial: float | None = None  # (T+ - T-) / (T+ + T-)
    median_diff: float | None = None  # median of a - b

    def significant(self, alpha: float = ALPHA) -> bool:
        return self.p_holm is not None and self.p_holm < alpha


@dataclass(frozen=True)
class MeasureStats:
    """The tests of one measure across the conditions."""

    key: str
    label: str
    conditions: tuple[str, ...]
    n: int  # complete cases
    friedman_chi2: float | None = None
    friedman_df: int | None = None
    friedman_p: float | None = None
    kendall_w: float | None = None
    pairwise: tuple[Pairwise, ...] = ()
    medians: dict[str, float] = field(default_factory=dict)
    note: str = ""  # why something was not tested
    sentence: str = ""

    def tested(self) -> bool:
        return self.n >= MIN_PARTICIPANTS


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm-Bonferroni adjusted p values. None (a pair with no differences at all: nothing to
    test) stays None but counts in the family, as a p of 1 would: leaving it out would make
    the correction of the other pairs smaller than the comparisons made."""
    given = sorted((float(p), i) for i, p in enumerate(pvalues) if p is not None)
    m = len(pvalues)
    out: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for rank, (p, i) in enumerate(given):
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def wilcoxon_pair(
    a_name: str, b_name: str, a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray
) -> Pairwise:
    """The signed-rank test of ``a - b`` (same participants, same order)."""
    from scipy import stats as sps

    d = np.asarray(a, float) - np.asarray(b, float)
    nz = d[d != 0]
    med = float(np.median(d)) if len(d) else None
    if len(nz) == 0:
        return Pairwise(a_name, b_name, len(d), 0, 0.0, 0.0, None, None, median_diff=med)
    ranks = sps.rankdata(np.abs(nz))
    t_plus = float(ranks[nz > 0].sum())
    t_minus = float(ranks[nz < 0].sum())
    res = sps.wilcoxon(nz, zero_method="wilcox", alternative="two-sided")
    return Pairwise(
        a_name,
        b_name,
        n=len(d),
        n_nonzero=len(nz),
        t_plus=t_plus,
        t_minus=t_minus,
        statistic=_finite(res.statistic),
        p=_finite(res.pvalue),
        rank_biserial=(t_plus - t_minus) / (t_plus + t_minus),
        median_diff=med,
    )


def _fmt_p(p: float | None) -> str:
    """Three decimals, more where rounding would put p on the other side of α (0.0496 reads
    0.0496, never "0.050" beside a significance mark)."""
    if p is None:
        return "n/a"
    if p < 0.001:
        return "< 0.001"
    for places in range(3, 12):
        text = f"{p:.{places}f}"
        if (float(text) < ALPHA) == (p < ALPHA):
            return text
    return repr(p)


def _p_is(name: str, p: float | None) -> str:
    """``p = 0.015`` or ``p < 0.001`` (never ``p = < 0.001``) for a sentence."""
    text = _fmt_p(p)
    return f"{name} {text}" if text.startswith("<") else f"{name} = {text}"


def measure_stats(
    key: str,
    label: str,
    values: Mapping[str, Mapping[str, float]],
    conditions: Sequence[str],
    *,
    alpha: float = ALPHA,
) -> MeasureStats:
    """Test one measure. ``values``: participant -> condition -> value (missing: not used)."""
    from scipy import stats as sps

    conds = tuple(conditions)
    rows = [
        [float(v[c]) for c in conds]
        for _, v in sorted(values.items())
        if all(c in v and v[c] is not None and math.isfinite(float(v[c])) for c in conds)
    ]
    n, k = len(rows), len(conds)
    if k < 2:
        return MeasureStats(
            key,
            label,
            conds,
            n,
            note="only one condition: nothing to compare",
            sentence=f"{label}: only one condition.",
        )
    if n < MIN_PARTICIPANTS:
        note = (
            f"not tested: needs at least {MIN_PARTICIPANTS} participants with a value in every "
            f"condition (have {n})"
        )
        return MeasureStats(key, label, conds, n, note=note, sentence=f"{label}: {note}.")
    x = np.asarray(rows)
    medians = {c: float(np.median(x[:, j])) for j, c in enumerate(conds)}
    chi2 = p_f = w = None
    df = None
    if k >= 3:
        if np.all(x == x[:, :1]):  # every participant has the same value in every condition
            chi2, p_f, w, df = 0.0, 1.0, 0.0, k - 1
        else:
            res = sps.friedmanchisquare(*[x[:, j] for j in range(k)])
            chi2, p_f, df = _finite(res.statistic), _finite(res.pvalue), k - 1
            w = None if chi2 is None else chi2 / (n * (k - 1))
    pairs = [wilcoxon_pair(conds[i], conds[j], x[:, i], x[:, j]) for i, j in combinations(range(k), 2)]
    adj = holm([p.p for p in pairs])
    pairs = [dataclasses.replace(p, p_holm=a) for p, a in zip(pairs, adj)]
    out = MeasureStats(
        key,
        label,
        conds,
        n,
        friedman_chi2=chi2,
        friedman_df=df,
        friedman_p=p_f,
        kendall_w=w,
        pairwise=tuple(pairs),
        medians=medians,
    )
    return dataclasses.replace(out, sentence=sentence(out, alpha))


def sentence(m: MeasureStats, alpha: float = ALPHA) -> str:
    """One plain sentence about the measure's result."""
    if not m.tested():
        return f"{m.label}: {m.note}."

    def pair_text(p: Pairwise) -> str:
        hi, lo = (p.a, p.b) if (p.rank_biserial or 0) > 0 else (p.b, p.a)
        return f"{hi} > {lo} ({_p_is('p_Holm', p.p_holm)}, r = {abs(p.rank_biserial or 0):.2f})"

    tail = f"α = {alpha}, n = {m.n}"
    sig = [p for p in m.pairwise if p.significant(alpha)]
    if m.friedman_p is None:  # two conditions: the one Wilcoxon test
        p = m.pairwise[0]
        if sig:
            return f"{m.label}: {pair_text(p)}; {tail}."
        r = "n/a" if p.rank_biserial is None else f"{p.rank_biserial:.2f}"
        return (
            f"{m.label}: no significant difference between {p.a} and {p.b} "
            f"(Wilcoxon {_p_is('p', p.p)}, r = {r}; {tail})."
        )
    verdict = "differs significantly" if m.friedman_p < alpha else "does not differ significantly"
    head = (
        f"{m.label} {verdict} across the {len(m.conditions)} conditions (Friedman "
        f"χ²({m.friedman_df}) = {m.friedman_chi2:.2f}, {_p_is('p', m.friedman_p)}, "
        f"Kendall's W = {m.kendall_w:.2f})"
    )
    if sig:
        pw = "significant pairs (Wilcoxon, Holm-corrected): " + "; ".join(pair_text(p) for p in sig)
    else:
        pw = "no pair differs significantly (Wilcoxon, Holm-corrected)"
    return f"{head}; {pw}; {tail}."


STATS_COLUMNS = [
    "measure",
    "test",
    "conditions",
    "n",
    "statistic",
    "df",
    "p",
    "p_holm",
    "effect_size",
    "effect",
    "t_plus",
    "t_minus",
    "median_diff",
    "note",
]


def stats_rows(results: Sequence[MeasureStats]) -> list[dict[str, object]]:
    """stats.csv: per measure one ``friedman`` row (3+ conditions) and one ``wilcoxon`` row per pair."""
    rows: list[dict[str, object]] = []
    for m in results:
        if not m.tested():
            rows.append(
                {
                    "measure": m.key,
                    "test": "none",
                    "conditions": ";".join(m.conditions),
                    "n": m.n,
                    "note": m.note,
                }
            )
            continue
        if m.friedman_p is not None:
            rows.append(
                {
                    "measure": m.key,
                    "test": "friedman",
                    "conditions": ";".join(m.conditions),
                    "n": m.n,
                    "statistic": m.friedman_chi2,
                    "df": m.friedman_df,
                    "p": m.friedman_p,
                    "effect_size": m.kendall_w,
                    "effect": "kendall_w",
                }
            )
        for p in m.pairwise:
            rows.append(
                {
                    "measure": m.key,
                    "test": "wilcoxon",
                    "conditions": f"{p.a};{p.b}",
                    "n": p.n,
                    "statistic": p.statistic,
                    "p": p.p,
                    "p_holm": p.p_holm,
                    "effect_size": p.rank_biserial,
                    "effect": "rank_biserial",
                    "t_plus": p.t_plus,
                    "t_minus": p.t_minus,
                    "median_diff": p.median_diff,
                    "note": "" if p.n_nonzero else "every difference is 0",
                }
            )
    return rows


def _num(v: float | None, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def report_lines(results: Sequence[MeasureStats], n_participants: int, alpha: float = ALPHA) -> list[str]:
    """The report's "Statistics" section (Markdown lines)."""
    lines = ["## Statistics (within-subject)", ""]
    if n_participants < MIN_PARTICIPANTS:
        return lines + [
            f"Not computed: the within-subject tests need at least {MIN_PARTICIPANTS} participants "
            f"(this report has {n_participants}).",
            "",
        ]
    lines += [
        "Friedman test across the conditions (effect size Kendall's W) and pairwise Wilcoxon "
        "signed-rank tests, Holm-corrected over each measure's pairs (effect size: matched-pairs "
        "rank-biserial r, positive when the first condition is higher); participants with a "
        "value in every condition only (n; 'k differ': the participants whose two values differ, "
        f"the Wilcoxon test's sample); α = {alpha}. Full numbers in stats.csv.",
        "",
    ]
    lines += [f"- {m.sentence}" for m in results]
    lines += ["", "| Measure | n | Friedman χ² (df) | p | Kendall's W |", "|---|---|---|---|---|"]
    for m in results:
        if m.friedman_p is None:
            lines.append(f"| {m.label} | {m.n} | n/a | n/a | n/a |")
        else:
            lines.append(
                f"| {m.label} | {m.n} | {_num(m.friedman_chi2)} ({m.friedman_df}) | "
                f"{_fmt_p(m.friedman_p)} | {_num(m.kendall_w)} |"
            )
    lines += [
        "",
        "| Measure | Pair | n | W | p | p (Holm) | r (rank-biserial) |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in results:
        for p in m.pairwise:
            star = " *" if p.significant(alpha) else ""
            n = f"{p.n} ({p.n_nonzero} differ)" if p.n_nonzero < p.n else str(p.n)
            pv = _fmt_p(p.p) if p.n_nonzero else "n/a (all equal)"
            lines.append(
                f"| {m.label} | {p.a} vs {p.b} | {n} | {_num(p.statistic, 1)} | {pv} | "
                f"{_fmt_p(p.p_holm)}{star} | {_num(p.rank_biserial)} |"
            )
    return lines + ["", f"\\* significant at α = {alpha} after Holm's correction.", ""]
