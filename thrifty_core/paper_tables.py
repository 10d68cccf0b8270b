"""The paper's simulation tables (appendix Tables 4 and 5), for ``thrifty-study table --paper``.

Numbers as printed in the appendix (../shared/seed/thriftydagger-appendix.txt, sections 7.3.1
and 7.3.2), keyed by our algorithm names. Peg insertion: Table 4 only (totals, training
success, execution half); its per-episode columns and autonomous success are in the main
text's Table 1, which we do not have, so they stay empty. Block stacking: Table 5 (training
half and autonomous success; no execution half).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperRow:
    """One algorithm's row of the paper's table; None where the paper gives no number."""

    table: str  # "Table 4" or "Table 5"
    ints: str | None = None  # per successful training episode, "mean ± sd" as printed
    acts_h: str | None = None
    acts_r: str | None = None
    auto_succ: str | None = None  # "k/100"
    t_ints: int | None = None
    t_acts_h: int | None = None  # offline + online
    t_acts_r: int | None = None
    train_succ: str | None = None  # "k/n"
    exec_t_ints: int | None = None
    exec_t_acts_h: int | None = None  # online only
    exec_t_acts_r: int | None = None


def _t4(t_ints: int, t_acts_h: int, t_acts_r: int, train: str, e_ints: int, e_h: int, e_r: int) -> PaperRow:
    return PaperRow("Table 4", None, None, None, None, t_ints, t_acts_h, t_acts_r, train, e_ints, e_h, e_r)


def _t5(
    ints: str, acts_h: str, acts_r: str, auto: str, t_ints: int, t_acts_h: int, t_acts_r: int, train: str
) -> PaperRow:
    return PaperRow("Table 5", ints, acts_h, acts_r, auto, t_ints, t_acts_h, t_acts_r, train)


PAPER: dict[str, dict[str, PaperRow]] = {
    "peg": {
        "bc": PaperRow("Table 4", t_acts_h=4004),
        "safedagger": _t4(334, 4227, 8460, "48/73", 81, 396, 1781),
        "lazydagger": _t4(82, 3683, 9004, "37/67", 30, 290, 2422),
        "hgdagger": _t4(124, 4392, 8295, "83/83", 23, 342, 2071),
        "thrifty-no-novelty": _t4(60, 5242, 7445, "62/80", 12, 157, 2649),
        "thrifty-no-risk": _t4(87, 3623, 9064, "72/81", 30, 237, 2255),
        "thrifty": _t4(84, 6840, 5847, "76/86", 27, 426, 1696),
    },
    "stack": {
        "bc": PaperRow("Table 5", acts_r="68.0 ± 11.4", auto_succ="5/100", t_acts_h=3532),
        "safedagger": _t5("5.00 ± 3.41", "40.5 ± 14.1", "44.3 ± 25.6", "3/100", 574, 4387, 7290, "27/68"),
        "lazydagger": _t5("1.81 ± 1.02", "25.8 ± 17.8", "56.6 ± 28.3", "40/100", 85, 2940, 8737, "36/75"),
        "hgdagger": _t5("1.62 ± 0.91", "22.5 ± 16.5", "54.6 ± 14.2", "56/100", 201, 4535, 7142, "124/125"),
        "thrifty-no-novelty": _t5(
            "0.65 ± 0.70", "43.7 ± 13.3", "28.6 ± 28.5", "8/100", 37, 3599, 8078, "23/69"
        ),
        "thrifty-no-risk": _t5(
            "1.89 ± 0.72", "12.9 ± 7.7", "72.4 ± 25.5", "31/100", 109, 2518, 9159, "47/79"
        ),
        "thrifty": _t5("1.33 ± 0.76", "35.4 ± 15.8", "37.2 ± 27.5", "52/100", 153, 5873, 5804, "111/120"),
    },
}


def paper_row(task: str, algo: str) -> PaperRow | None:
    return PAPER.get(task, {}).get(algo)


def _cell(v: object) -> str:
    if v is None:
        return ""
    return f"*{v}*"


def paper_training_line(task: str, algo: str, name: str) -> str | None:
    """The paper's row under ours in the training table (11 columns), or None."""
    p = paper_row(task, algo)
    if p is None:
        return None
    cells = [p.ints, p.acts_h, p.acts_r, p.auto_succ, p.t_ints, p.t_acts_h, p.t_acts_r, p.train_succ]
    return f"| *paper, {name} ({p.table})* | " + " | ".join(_cell(c) for c in cells) + " | | |"


def paper_execution_line(task: str, algo: str, name: str) -> str | None:
    """The paper's row under ours in the execution table (8 columns), or None (no numbers)."""
    p = paper_row(task, algo)
    if p is None or p.exec_t_ints is None:
        return None
    cells = [p.exec_t_ints, p.exec_t_acts_h, p.exec_t_acts_r]
    return (
        f"| *paper, {name} ({p.table}; episodes not given)* | "
        + " | ".join(_cell(c) for c in cells)
        + " | | | | |"
    )
