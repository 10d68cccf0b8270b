"""bench/user_study/run.py in parts (--first-participant) and bench/user_study/table7.py: a
study simulated as two one-person parts is the study simulated at once (the same Latin-square
rows, person draws and base policies), and parts that are not one study are refused.

Real robosuite simulators on the virtual clock, test-size base policies, 3 fleet steps per
condition and no practice: ~15 s per run.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMON = ["--config", str(ROOT / "study" / "default_study.toml"), "--steps", "3", "--prepare", "tiny"]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / "user_study" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    run = _load("run")
    out = tmp_path_factory.mktemp("us")
    for k in (0, 1):
        assert run.main(["--name", "parts", *COMMON, "--no-practice", "--first-participant", str(k),
                         "--participants", "1", "--out", str(out)]) == 0  # fmt: skip
    assert (
        run.main(["--name", "whole", *COMMON, "--no-practice", "--participants", "2", "--out", str(out)]) == 0
    )
    return out, run


def test_two_parts_are_the_study_run_at_once(runs, capsys) -> None:
    out, run = runs
    parts = out / "parts"
    assert sorted(p.name for p in parts.iterdir()) == ["p00-00", "p01-01"]
    whole = json.loads((out / "whole" / "run.json").read_text())
    people_whole = list(whole["people"].values())
    for k in (0, 1):
        info = json.loads((parts / f"p{k:02d}-{k:02d}" / "run.json").read_text())
        assert info["participant_indices"] == [k]
        assert info["base_policies_sha256"] and len(info["base_policies_sha256"]) == 64
        # the part's one person is the whole study's person k (drawn by index)
        assert list(info["people"].values()) == [people_whole[k]]
        # and its conditions came in the order of Latin-square row k
        import csv

        prow = next(csv.DictReader((parts / f"p{k:02d}-{k:02d}" / "participants.csv").open()))
        wrow = [r for r in csv.DictReader((out / "whole" / "participants.csv").open())][k]
        assert int(prow["participant_index"]) == k and prow["condition_order"] == wrow["condition_order"]
        rows = list(csv.DictReader((parts / f"p{k:02d}-{k:02d}" / "conditions.csv").open()))
        assert len(rows) == 4 and {r["participant_id"] for r in rows} == {prow["participant_id"]}
    # a finished part is not run again
    capsys.readouterr()
    assert run.main(["--name", "parts", *COMMON, "--no-practice", "--first-participant", "1",
                     "--participants", "1", "--out", str(out)]) == 0  # fmt: skip
    assert "is finished" in capsys.readouterr().out

    table7 = _load("table7")
    assert table7.main([str(parts)]) == 0
    text = (parts / "table7.md").read_text()
    assert text.startswith("2 simulated participants (indices 0, 1) of the design's 10")
    assert "| ThriftyDAgger | 365.4 ± 88.1 / 625.5 ± 52.3 |" in text
    assert sum(1 for _ in (parts / "conditions_all.csv").open()) == 1 + 8
    # the report's within-subject tests over the two participants, 4 measures x (Friedman + 6 pairs)
    assert "## Statistics (within-subject)" in text and text.count("n = 2.") == 4
    stats = list(csv.DictReader((parts / "stats.csv").open()))
    # per measure a Friedman test and 6 pairs of the 4 conditions; pairs found only among the 3
    # conditions with a Concentration game (not the human-gated one): 1 + 3
    assert [r["test"] for r in stats].count("friedman") == 4 and len(stats) == 3 * 7 + 4
    assert {r["conditions"] for r in stats if r["measure"] == "pairs_found" and r["test"] == "wilcoxon"} == {
        "SafeDAgger;LazyDAgger",
        "SafeDAgger;ThriftyDAgger",
        "LazyDAgger;ThriftyDAgger",
    }
    assert {r["n"] for r in stats} == {"2"}


def test_parts_of_different_studies_are_refused(runs, tmp_path, capsys) -> None:
    out, _ = runs
    table7 = _load("table7")

    def refused(mutate, match: str) -> None:
        folder = tmp_path / match.replace(" ", "_")
        shutil.copytree(out / "parts", folder)
        mutate(folder)
        capsys.readouterr()
        assert table7.main([str(folder)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("table7: error: ") and match in err and err.count("\n") == 1

    def other_policies(f: Path) -> None:
        p = f / "p01-01" / "run.json"
        info = json.loads(p.read_text())
        info["base_policies_sha256"] = "0" * 64
        p.write_text(json.dumps(info))

    def other_design(f: Path) -> None:
        p = f / "p01-01" / "study_config.json"
        cfg = json.loads(p.read_text())
        cfg["study"]["pace_s"] = 1.75
        p.write_text(json.dumps(cfg))

    def twice(f: Path) -> None:
        shutil.copytree(f / "p01-01", f / "p01-01b")

    refused(other_policies, "base_policies_sha256")
    refused(other_design, "study_config.json differs")
    refused(twice, "participant index 1 is in both")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert table7.main([str(empty)]) == 2


@pytest.mark.parametrize(
    "args, match",
    [
        (["--participants", "0"], "--participants must be 1..1000"),
        (["--first-participant", "-1"], "--first-participant must be 0..999"),
        (["--steps", "0"], "--steps must be 1..100000"),
        (["--name", "../up"], "--name must be a folder name"),
        (["--name", ".."], "--name must be a folder name"),
        (["--name", ""], "--name must be a folder name"),
        (["--config", "no-such.toml"], "--config no-such.toml: no such file"),
        (["--config", "."], "a folder, not a file"),
        (["--config", "pyproject.toml"], "unknown key"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_creates_nothing(tmp_path, capsys, monkeypatch, args, match) -> None:
    monkeypatch.chdir(ROOT)
    run = _load("run")
    base = ["--name", "x", "--config", str(ROOT / "study" / "default_study.toml"), "--prepare", "tiny"]
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        run.main([*base, *args, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("run.py: error: ") and match in err and err.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize("which", ["out", "name"])
def test_an_out_or_name_that_is_a_file_is_one_line_and_left_alone(tmp_path, capsys, which) -> None:
    run = _load("run")
    out = tmp_path / "out"
    target = out if which == "out" else out / "x"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text("keep me")
    with pytest.raises(SystemExit) as exc:
        run.main(["--name", "x", "--config", str(ROOT / "study" / "default_study.toml"), "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err == f"run.py: error: {target} exists and is not a folder\n"
    assert target.read_text() == "keep me"


def test_a_whole_run_never_replaces_a_folder_of_parts_nor_a_part_a_whole_run(runs, capsys) -> None:
    out, run = runs
    before = sorted(p.name for p in (out / "parts").iterdir())
    for name, extra, match in (
        ("parts", [], "is not a finished run (parts of a study?)"),
        ("whole", ["--first-participant", "0", "--participants", "1"], "holds a whole run"),
    ):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            run.main(["--name", name, *COMMON, "--no-practice", *extra, "--out", str(out)])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1
    assert sorted(p.name for p in (out / "parts").iterdir()) == before
    assert (out / "whole" / "run.json").exists() and not (out / "whole" / "p00-00").exists()


def test_table7_of_a_whole_run_equals_that_of_its_parts(runs) -> None:
    out, _ = runs
    table7 = _load("table7")
    assert table7.main([str(out / "whole")]) == 0
    assert table7.main([str(out / "parts")]) == 0
    whole = (out / "whole" / "table7.md").read_text().split("\n")
    parts = (out / "parts" / "table7.md").read_text().split("\n")
    assert (
        whole[0].startswith("2 simulated participants (indices 0, 1) of the design's 10")
        and "1 part(s)" in whole[0]
    )
    assert whole[1:] == parts[1:]  # every table and test, only the header's part count and CPU differ
