"""Paired comparison of experiment runs on their autonomous evaluation episodes.

Every run evaluates on the same start states (evaluation seeds ``0 .. eval_episodes - 1``,
``thrifty_core.experiment.SEED_EVAL``), and its ``state.json`` keeps each episode's seed and
success (``eval_outcomes``). Two runs of the same task and run seed are therefore paired episode
by episode, and the right test of "A succeeds more often than B" is **McNemar's exact test**: of
the episodes where exactly one of the two succeeds (the discordant pairs, ``only_a + only_b``),
under no difference each is A's with probability 1/2, so the two-sided p value is the binomial
test of ``only_a`` in ``only_a + only_b`` trials (1 when there are none). Over several run seeds
the discordant pairs are pooled (each (run seed, episode) is one pair; a conditional test whose
null hypothesis is "no difference at any seed"). Holm's correction runs over all comparisons
printed together.

Unpaired Wilson intervals (``thrifty-study table``) ignore that the same start states are hard
for every algorithm; the paired test does not, so it can tell two rates apart that overlapping
intervals cannot - and the other way round, it says when a difference in counts is carried by a
handful of episodes.

A condition is an algorithm with its settings, as the rows of ``thrifty-study table`` are
(``thrifty_core.tables.setting``: the config fields that depart from the protocol), so an
ablation (``refit_schedule=growing``) is a condition of its own. Runs without outcomes
(written before state.json kept them) are listed as not paired, never silently left out.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Any

from study.stats import _fmt_p, holm
from thrifty_core.errors import ThriftyError
from thrifty_core.tables import NAMES, ORDER


@dataclass(frozen=True)
class RunOutcomes:
    """One finished run's evaluation: success per evaluation seed."""

    folder: str
    label: str  # the condition: the algorithm's table name, with its settings when not the protocol's
    task: str
    algo: str
    seed: int  # the run's seed
    success: dict[int, bool]  # evaluation seed -> success
    episodes: int  # the run's evaluation episodes (summary.json auto_episodes)


@dataclass(frozen=True)
class Unpaired:
    """A run that cannot be paired, and why."""

    folder: str
    reason: str


@dataclass(frozen=True)
class PairedComparison:
    """Two conditions of one task over the run seeds both have, paired per evaluation episode."""

    task: str
    a: str  # condition labels
    b: str
    seeds: tuple[int, ...]
    pairs: int  # (run seed, evaluation episode) pairs
    a_success: int
    b_success: int
    only_a: int  # A succeeded, B failed
    only_b: int
    p: float  # exact two-sided McNemar
    p_holm: float | None = None


def _outcomes(path: Path, raw: Any) -> dict[int, bool]:
    if not isinstance(raw, list):
        raise ThriftyError(f"{path}: eval_outcomes is not a list")
    out: dict[int, bool] = {}
    for i, e in enumerate(raw):
        seed = e.get("seed") if isinstance(e, dict) else None
        ok = e.get("success") if isinstance(e, dict) else None
        if type(seed) is not int or type(ok) is not bool:
            raise ThriftyError(f"{path}: eval_outcomes[{i}] is not {{seed: int, success: bool}}")
        if seed in out:
            raise ThriftyError(f"{path}: eval_outcomes has evaluation seed {seed} twice")
        out[seed] = ok
    return out


def load_outcomes(summaries: list[dict[str, Any]]) -> tuple[list[RunOutcomes], list[Unpaired]]:
    """The runs of ``summaries`` (from :func:`thrifty_core.tables.load_summaries`, each with its
    ``_dir``) that have per-episode outcomes, and those that cannot be paired with the reason."""
    runs: list[RunOutcomes] = []
    unpaired: list[Unpaired] = []
    for s in summaries:
        folder = Path(s["_dir"])
        state = folder / "state.json"
        if not state.exists():
            unpaired.append(Unpaired(str(folder), "no state.json"))
            continue
        try:
            st = json.loads(state.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ThriftyError(f"{state} is not valid JSON ({exc})") from None
        if not isinstance(st, dict):
            raise ThriftyError(f"{state} is not an experiment state")
        n = s.get("auto_episodes") or 0  # a count: load_summaries checked it
        if not n:
            unpaired.append(Unpaired(str(folder), "no autonomous evaluation"))
            continue
        success = _outcomes(state, st.get("eval_outcomes", []))
        if not success:
            unpaired.append(
                Unpaired(str(folder), "no per-episode outcomes in state.json (run predates them)")
            )
            continue
        if len(success) == n and sum(success.values()) != s.get("auto_success"):
            raise ThriftyError(
                f"{state}: its {n} episode outcomes count {sum(success.values())} successes, "
                f"summary.json says {s.get('auto_success')}"
            )
        seed, task = s.get("seed"), s.get("task")
        if type(seed) is not int or not isinstance(task, str):
            raise ThriftyError(f"{folder / 'summary.json'} has no run seed or task")
        how = s.get("_setting", "")
        label = NAMES.get(str(s["algo"]), str(s["algo"])) + (f" ({how})" if how else "")
        runs.append(RunOutcomes(str(folder), label, task, str(s["algo"]), seed, success, int(n)))
    return runs, unpaired


def _mcnemar_exact(only_a: int, only_b: int) -> float:
    from scipy.stats import binomtest

    n = only_a + only_b
    return 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)


def _order(runs: list[RunOutcomes]) -> list[str]:
    """Condition labels in the appendix's row order (then by label)."""
    algo = {r.label: r.algo for r in runs}
    rank = {name: i for i, name in enumerate(ORDER)}
    return sorted(algo, key=lambda lab: (rank.get(algo[lab], len(rank)), lab))


def compare(runs: list[RunOutcomes]) -> list[PairedComparison]:
    """Every pair of conditions of a task that share at least one run seed and one evaluation
    seed; Holm over all of them."""
    out: list[PairedComparison] = []
    for task in sorted({r.task for r in runs}):
        mine = [r for r in runs if r.task == task]
        by = {(r.label, r.seed): r for r in mine}
        for a, b in combinations(_order(mine), 2):
            seeds = sorted(s for (lab, s) in by if lab == a and (b, s) in by)
            pairs = a_succ = b_succ = only_a = only_b = 0
            used: list[int] = []
            for s in seeds:
                ra, rb = by[(a, s)], by[(b, s)]
                shared = ra.success.keys() & rb.success.keys()
                if not shared:
                    continue
                used.append(s)
                pairs += len(shared)
                for e in shared:
                    x, y = ra.success[e], rb.success[e]
                    a_succ += x
                    b_succ += y
                    only_a += x and not y
                    only_b += y and not x
            if used:
                out.append(
                    PairedComparison(
                        task,
                        a,
                        b,
                        tuple(used),
                        pairs,
                        a_succ,
                        b_succ,
                        only_a,
                        only_b,
                        _mcnemar_exact(only_a, only_b),
                    )
                )
    adjusted = holm([c.p for c in out])
    return [PairedComparison(**{**c.__dict__, "p_holm": q}) for c, q in zip(out, adjusted)]


def markdown(comparisons: list[PairedComparison], runs: list[RunOutcomes], unpaired: list[Unpaired]) -> str:
    """The paired comparisons as a Markdown table, then the runs that were not paired."""
    lines = [
        "Paired on the autonomous evaluation episodes (the same start states): exact McNemar test on "
        f"the episodes only one of the two solved, pooled over the run seeds both have; Holm over "
        f"{len(comparisons)} comparison(s).",
        "",
        "| Task | A | B | Seeds | Pairs | A succ. | B succ. | Only A | Only B | p | p (Holm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in comparisons:
        lines.append(
            f"| {c.task} | {c.a} | {c.b} | {','.join(map(str, c.seeds))} | "
            f"{c.pairs} | {c.a_success} | {c.b_success} | {c.only_a} | {c.only_b} | "
            f"{_fmt_p(c.p)} | {_fmt_p(c.p_holm)} |"
        )
    notes = [
        f"{r.folder}: outcomes of {len(r.success)} of its {r.episodes} evaluation episodes only"
        for r in runs
        if len(r.success) < r.episodes
    ]
    notes += [f"not paired: {u.folder} ({u.reason})" for u in unpaired]
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def paired_report(summaries: list[dict[str, Any]]) -> str:
    """Load, compare and format; one :class:`ThriftyError` when nothing can be paired."""
    runs, unpaired = load_outcomes(summaries)
    comparisons = compare(runs)
    if not comparisons:
        by_reason: dict[str, list[str]] = {}
        for u in unpaired:
            by_reason.setdefault(u.reason, []).append(u.folder)
        why = [f"of the {len(runs)} run(s) with outcomes no two are of one task and run seed"] if runs else []
        why += [f"{reason}: {', '.join(folders)}" for reason, folders in by_reason.items()]
        raise ThriftyError(f"--paired: no two runs can be paired ({'; '.join(why)})")
    return markdown(comparisons, runs, unpaired)
