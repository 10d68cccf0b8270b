"""`thrifty-study table --paper`: the appendix's rows under ours; one table per task."""

from __future__ import annotations

from pathlib import Path

from app.cli import main
from thrifty_core.experiment import EpisodeRecord, ExperimentConfig, RunState, summarize
from thrifty_core.paper_tables import PAPER
from thrifty_core.tables import aggregate, load_summaries, markdown

PROTOCOL = Path(__file__).resolve().parents[1] / "bench" / "results" / "protocol"


def _ep(success: bool, human: int, robot: int, ints: int) -> dict:
    """An episode as RunState stores it (EpisodeRecord's fields)."""
    return vars(
        EpisodeRecord(
            iteration=1,
            episode=0,
            seed=0,
            success=success,
            steps=human + robot,
            human_actions=human,
            robot_actions=robot,
            interventions=ints,
        )
    )


def _stack_summary(algo: str) -> dict:
    st = RunState(
        iteration=5,
        env_steps=10_000,
        offline_human_actions=1944,
        auto_success=30,
        auto_episodes=100,
        robot_mode_steps=6000,
        phase="complete",
        episodes=[_ep(True, 30, 40, 1), _ep(False, 10, 165, 2)],
    )
    return summarize(ExperimentConfig(task="stack", algo=algo), st)


def test_paper_rows_sit_under_ours_with_the_appendix_numbers(capsys):
    folders = sorted(str(p) for p in PROTOCOL.glob("peg-*-seed0") if (p / "summary.json").exists())
    assert len(folders) >= 4  # BC, ThriftyDAgger, HG-DAgger, LazyDAgger at least
    assert main(["table", *folders, "--paper"]) == 0
    lines = capsys.readouterr().out.splitlines()
    lazy = next(i for i, line in enumerate(lines) if line.startswith("| LazyDAgger | 2.87"))
    assert (
        lines[lazy + 1]
        == "| *paper, LazyDAgger (Table 4)* |  |  |  |  | *82* | *3683* | *9004* | *37/67* | | |"
    )
    lazy_exec = next(i for i, line in enumerate(lines) if line.startswith("| LazyDAgger | 47 |"))
    assert lines[lazy_exec + 1].startswith(
        "| *paper, LazyDAgger (Table 4; episodes not given)* | *30* | *290* | *2422* |"
    )
    bc = next(
        i for i, line in enumerate(lines) if line.startswith("| Behavior Cloning | N/A | N/A | N/A | 37/100")
    )
    assert "*4004*" in lines[bc + 1]
    # every row of a Markdown table has the header's column count
    for line in lines:
        if line.startswith("| *paper"):
            header = next(h for h in reversed(lines[: lines.index(line)]) if h.startswith("| Algorithm"))
            assert line.count("|") == header.count("|"), line
    # without --paper: ours only
    assert main(["table", *folders]) == 0
    assert "paper" not in capsys.readouterr().out


def test_stack_rows_get_table_5_and_no_execution_row():
    md = markdown(aggregate([_stack_summary("thrifty")]), paper=True)
    assert (
        "| *paper, Ours: ThriftyDAgger (Table 5)* | *1.33 ± 0.76* | *35.4 ± 15.8* | *37.2 ± 27.5* | *52/100* | *153* | *5873* | *5804* | *111/120* | | |"
        in md
    )
    assert "episodes not given" not in md  # Table 5 has no execution half
    assert "**Task:" not in md  # one task: no heading


def test_folders_of_two_tasks_give_one_table_pair_per_task():
    peg = load_summaries([PROTOCOL / "peg-hgdagger-seed0"])
    md = markdown(aggregate(peg + [_stack_summary("hgdagger")]), paper=True)
    peg_part, stack_part = md.split("**Task: stack**")
    assert peg_part.startswith("**Task: peg**")
    assert peg_part.count("| HG-DAgger |") == 2 and stack_part.count("| HG-DAgger |") == 2  # training + exec
    assert "*124*" in peg_part and "*124*" not in stack_part  # each under its own task's paper row
    assert "*201*" in stack_part and "*201*" not in peg_part


def test_every_algorithm_has_a_paper_row_on_both_tasks():
    from thrifty_core.learning.gating import ALGORITHMS

    for task in ("peg", "stack"):
        assert set(PAPER[task]) == set(ALGORITHMS), task
