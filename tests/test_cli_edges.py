"""The CLI at its edges (issue 9): one error line and exit 2 for every user error, nothing left
behind by a refused command, and ``--overwrite`` that never destroys what the tool did not write.

"Unwritable" places are paths *under a regular file* (``afile/out``) and ``/proc/...``: both
refuse writes even as root (CI runs as root, where chmod-based tests cannot fail).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main, tyro_one_line

ROOT = Path(__file__).resolve().parents[1]


def run(argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def refused(argv, capsys, needle: str = "") -> str:
    rc, out, err = run(argv, capsys)
    lines = err.splitlines()
    assert rc == 2, (rc, out, err)
    assert len(lines) == 1, err
    assert lines[0].startswith("thrifty-study: error: "), err
    assert "Traceback" not in out + err and "\u2502" not in err  # no tyro box
    assert needle in lines[0], lines[0]
    return lines[0]


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.fixture()
def study(tmp_path, capsys) -> Path:
    db = tmp_path / "sub" / "sim.db"
    rc, out, err = run(["study", "create", "--study", db], capsys)  # missing folder: created
    assert rc == 0, err
    rc, out, err = run(["study", "add", "--db", db, "--id", "P1"], capsys)  # --db: the old name
    assert rc == 0 and out.strip() == "P1", err
    return db


@pytest.fixture()
def afile(tmp_path) -> Path:
    f = tmp_path / "afile"
    f.write_text("not a folder\n")
    return f


# ----------------------------------------------------------------------------- one error path
@pytest.mark.parametrize(
    "argv,needle",
    [
        (["demos"], "--out"),  # a missing required flag
        (["demos", "--out", "x.hdf5", "--episodes", "abc"], "--episodes"),
        (["demos", "--out", "x.hdf5", "--task", "nope"], "'nope'"),  # an unknown choice
        (["nosuch"], "nosuch"),  # an unknown subcommand
        ([], "missing subcommand"),
        (["study"], "missing subcommand"),
        (["serve", "--port"], "--port"),
        (["export", "--study", "x.db", "--out", "o", "--bogus"], "--bogus"),
    ],
)
def test_parse_errors_are_one_line(argv, needle, capsys):
    line = refused(argv, capsys, needle)
    assert "--help" in line  # says where the full help is


def test_tyro_box_to_one_line():
    box = (
        "\u256d\u2500 Required options \u2500\u2500\u256e\n"
        "\u2502 Missing from thrifty-study demos:  \u2502\n"
        "\u2502     --out PATH                     \u2502\n"
        "\u2502         Output HDF5 file. (required)\u2502\n"
        "\u2502 \u2500\u2500\u2500\u2500\u2500\u2500\u2500\u2500\u2500\u2500 \u2502\n"
        "\u2502     thrifty-study demos --help      \u2502\n"
        "\u2570\u2500\u2500\u2500\u2500\u256f\n"
    )
    assert tyro_one_line(box) == (
        "Missing from thrifty-study demos: --out PATH (see `thrifty-study demos --help`)"
    )
    assert tyro_one_line("") == "invalid command line"


def test_help_and_version(capsys):
    rc, out, err = run(["--version"], capsys)
    assert rc == 0 and out.startswith("thrifty-study ") and out.split()[1][0].isdigit()
    rc, out, err = run(["export", "--help"], capsys)
    assert rc == 0 and "usage: thrifty-study export" in out and "--overwrite" in out
    assert "thrifty-study-output.json" in out.replace("\u2502", "").replace("\n", "")


def test_help_has_text_on_every_option(capsys):
    """Every option of every subcommand has a help text (the docstring under its field, which
    tyro shows in --help), and --help lists it."""
    import dataclasses
    import inspect
    import re

    from app import cli
    from app.bot import BotConfig

    subs = {
        "serve": [cli.Serve],
        "demos": [cli.Demos],
        "convert-demos": [cli.ConvertDemos],
        "experiment": [cli.Experiment],
        "table": [cli.Table],
        "sweep": [cli.Sweep],
        "fleet-bench": [cli.FleetBench],
        "export": [cli.Export],
        "report": [cli.Report],
        "simulate": [cli.Simulate],
        "bot": [cli.Bot, BotConfig],
        "study create": [cli.StudyCreate],
        "study add": [cli.StudyAdd],
        "study progress": [cli.StudyProgress],
        "study abort": [cli.StudyAbort],
        "study withdraw": [cli.StudyWithdraw],
        "replay": [cli.Replay],
    }
    for sub, classes in subs.items():
        documented: set[str] = set()
        for cls in classes:
            lines = inspect.getsource(cls).splitlines()
            for i, ln in enumerate(lines):
                m = re.match(r"^    (\w+): ", ln)
                if m and i + 1 < len(lines) and lines[i + 1].strip().startswith('"""'):
                    if len(lines[i + 1].strip().strip('"')) > 8:
                        documented.add(m.group(1))
        rc, out, _ = run([*sub.split(), "--help"], capsys)
        assert rc == 0
        for f in dataclasses.fields(classes[0]):
            flag = f.name.replace("_", "-")
            assert f.name in documented, f"{sub} --{flag} has no help text"
            if (sub, f.name) not in (("table", "dirs"), ("sweep", "config")):  # positionals
                assert f"--{flag}" in out, f"{sub} --help does not list --{flag}"


def test_internal_error_names_the_traceback_file(monkeypatch, capsys, study):
    import study.api as api

    def bug(*a, **k):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(api, "show_progress", bug)  # a stand-in for any internal bug
    rc, out, err = run(["study", "progress", "--study", study], capsys)
    lines = err.splitlines()
    assert rc == 1 and len(lines) == 1 and "internal error" in lines[0], err
    path = Path(lines[0].split("the full traceback is in ")[1].split(" ")[0])
    try:
        text = path.read_text()
        assert "Traceback" in text and "ZeroDivisionError: a bug" in text
    finally:
        path.unlink()
    rc, out, err = run(["--debug", "study", "progress", "--study", study], capsys)
    assert rc == 1 and "Traceback" in err and "ZeroDivisionError" in err


def test_toml_and_sqlite_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("this is [not toml\n")
    refused(["study", "create", "--study", tmp_path / "n" / "s.db", "--config", bad], capsys)
    assert not (tmp_path / "n").exists()  # the missing folder was not left behind
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"SQLite format 3\x00" + b"\x07" * 2000)  # a SQLite header, then garbage
    before = sha(junk)
    refused(["study", "progress", "--study", junk], capsys)
    assert sha(junk) == before


# ----------------------------------------------------------------------------- overwrite is safe
def test_export_into_the_study_folder_is_refused_and_loses_nothing(study, capsys, monkeypatch):
    sub = study.parent
    (sub / "other.txt").write_text("mine\n")
    before = (sha(study), tree(sub))
    for cmd in ("export", "report"):
        refused([cmd, "--study", study, "--out", sub, "--overwrite"], capsys, "study file")
        refused([cmd, "--study", study, "--out", sub.parent, "--overwrite"], capsys, "study file")
        monkeypatch.chdir(sub)
        refused([cmd, "--study", "sim.db", "--out", ".", "--overwrite"], capsys, "study file")
        refused([cmd, "--study", "sim.db", "--out", "..", "--overwrite"], capsys, "study file")
        monkeypatch.chdir(sub.parent)
        refused([cmd, "--study", "sub/sim.db", "--out", "sub/../sub", "--overwrite"], capsys)
    assert (sha(study), tree(sub)) == before
    assert (sub / "other.txt").read_text() == "mine\n"


def test_overwrite_replaces_only_an_earlier_export(study, tmp_path, capsys):
    out = tmp_path / "deep" / "exp"  # missing parents: created
    rc, o, err = run(["export", "--study", study, "--out", out], capsys)
    assert rc == 0, err
    manifest = out / ".thrifty-study-output.json"
    assert manifest.is_file()
    # the HDF5 file has the mode of the CSVs (0644 under the usual umask), not mkstemp's 0600
    assert stat.S_IMODE((out / "transitions.hdf5").stat().st_mode) == stat.S_IMODE(
        (out / "events.csv").stat().st_mode
    )
    refused(["export", "--study", study, "--out", out], capsys, "--overwrite")
    ino = (out / "events.csv").stat().st_ino
    rc, o, err = run(["export", "--study", study, "--out", out, "--overwrite"], capsys)
    assert rc == 0 and (out / "events.csv").stat().st_ino != ino, err
    # a report may not replace an export, nor an export a folder holding a file of someone else
    refused(["report", "--study", study, "--out", out, "--overwrite"], capsys, "'export'")
    (out / "notes.txt").write_text("keep me")
    before = tree(out)
    refused(["export", "--study", study, "--out", out, "--overwrite"], capsys, "notes.txt")
    assert tree(out) == before and (out / "notes.txt").read_text() == "keep me"
    # a folder without the manifest: never replaced
    other = tmp_path / "theirs"
    other.mkdir()
    (other / "data.csv").write_text("1,2\n")
    refused(["export", "--study", study, "--out", other, "--overwrite"], capsys, "not a folder written")
    assert tree(other) == ["data.csv"]
    # a study hard-linked in under a listed name: refused too
    (out / "notes.txt").unlink()
    (out / "tlx.csv").unlink()
    os.link(study, out / "tlx.csv")
    refused(["export", "--study", study, "--out", out, "--overwrite"], capsys, "hard link")
    assert (out / "tlx.csv").samefile(study)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_export_out_edges(study, afile, tmp_path, capsys):
    before = sha(study)
    refused(["export", "--study", study, "--out", afile], capsys, "not a folder")
    refused(["export", "--study", study, "--out", afile / "x"], capsys, "not a folder")
    refused(["export", "--study", study, "--out", "/proc/thrifty-x"], capsys, "cannot write")
    refused(["export", "--study", afile, "--out", tmp_path / "e"], capsys, "not a thrifty-study")
    refused(["export", "--study", tmp_path / "none.db", "--out", tmp_path / "e"], capsys, "no study database")
    assert not (tmp_path / "e").exists() and afile.read_text() == "not a folder\n"
    assert sha(study) == before


# ----------------------------------------------------------------------------- validate first
def test_experiment_refuses_before_making_its_folder(tmp_path, afile, capsys):
    e = tmp_path / "e"
    base = ["experiment", "--algo", "thrifty", "--out", e]
    refused(base + ["--horizon", "0"], capsys, "--horizon")
    refused(base + ["--policy-steps", "-1"], capsys, "--policy-steps")
    refused(base + ["--q-steps", "0"], capsys, "--q-steps")
    refused(base + ["--exec-episodes", "-1"], capsys, "--exec-episodes")
    refused(base + ["--seed", "-1"], capsys, "--seed")
    refused(base + ["--alpha-h", "nan"], capsys, "--alpha-h")
    refused(base + ["--demos-file", afile], capsys, "not an HDF5")
    refused(base + ["--demos-file", tmp_path / "none.hdf5"], capsys, "no such file")
    refused(base + ["--demos-file", tmp_path], capsys, "a folder, not a file")
    assert not e.exists()
    refused(["experiment", "--algo", "bc", "--out", afile], capsys, "not a folder")
    refused(["experiment", "--algo", "bc", "--out", afile / "e"], capsys, "not a folder")
    refused(["experiment", "--algo", "bc", "--out", "/proc/thrifty-e"], capsys, "cannot write")
    assert afile.read_text() == "not a folder\n"


def test_demos_and_convert_refuse_before_work(tmp_path, afile, capsys):
    out = tmp_path / "d.hdf5"
    refused(["demos", "--out", out, "--seed", "-5"], capsys, "--seed")
    refused(["demos", "--out", out, "--episodes", "0"], capsys, "--episodes")
    refused(["demos", "--out", out, "--noise-std", "nan"], capsys, "--noise-std")
    refused(["demos", "--out", out, "--action-scale", "-1"], capsys, "--action-scale")
    refused(["demos", "--out", tmp_path / "d.txt"], capsys, ".hdf5")
    refused(["demos", "--out", afile / "d.hdf5"], capsys, "not a folder")
    refused(["demos", "--out", "/proc/d.hdf5"], capsys, "cannot write")
    (tmp_path / "dir.hdf5").mkdir()
    refused(["demos", "--out", tmp_path / "dir.hdf5", "--overwrite"], capsys, "is a folder")
    out.write_bytes(b"old")
    refused(["demos", "--out", out], capsys, "--overwrite")
    # --force is still accepted (the old name): this refusal is about --episodes, not the file
    refused(["demos", "--out", out, "--force", "--episodes", "0"], capsys, "--episodes")
    assert out.read_bytes() == b"old"
    refused(
        ["convert-demos", "--src", tmp_path / "none.npz", "--out", tmp_path / "c.hdf5"],
        capsys,
        "no such file",
    )
    refused(["convert-demos", "--src", out, "--out", out, "--overwrite"], capsys, "input file")
    refused(["convert-demos", "--src", out, "--out", afile / "c.hdf5"], capsys, "not a folder")
    other = tmp_path / "c.hdf5"
    other.write_bytes(b"mine")
    refused(["convert-demos", "--src", out, "--out", other], capsys, "--overwrite")
    assert out.read_bytes() == b"old" and other.read_bytes() == b"mine"
    refused(
        ["convert-demos", "--src", tmp_path, "--out", tmp_path / "c2.hdf5"], capsys, "a folder, not a file"
    )
    (tmp_path / "gone").symlink_to(tmp_path / "nowhere.npz")
    refused(
        ["convert-demos", "--src", tmp_path / "gone", "--out", tmp_path / "c2.hdf5"], capsys, "broken link"
    )
    (tmp_path / "gone").unlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "c.hdf5", "d.hdf5", "dir.hdf5"]


def test_overwrite_of_a_file_is_atomic_and_keeps_the_mode(tmp_path):
    import numpy as np

    from thrifty_core.datasets import Episode, load_dataset, write_dataset

    ep = Episode(
        obs=np.zeros((3, 4)),
        actions=np.zeros((3, 5)),
        next_obs=np.zeros((3, 4)),
        action_mode=np.full(3, -1, np.int8),
        success=True,
    )
    p = tmp_path / "new" / "d.hdf5"  # missing folder: created
    write_dataset(p, [ep], env_args={})
    csv = tmp_path / "x.csv"
    csv.write_text("a\n")
    assert stat.S_IMODE(p.stat().st_mode) == stat.S_IMODE(csv.stat().st_mode)
    write_dataset(p, [ep, ep], env_args={})
    assert len(load_dataset(p)) == 2 and sorted(x.name for x in p.parent.iterdir()) == ["d.hdf5"]


def test_study_commands(study, tmp_path, afile, capsys):
    before = sha(study)
    refused(["study", "abort", "--study", study, "--participant", "P1", "--reason", ""], capsys, "--reason")
    refused(["study", "abort", "--study", study, "--participant", "P1", "--reason", "  "], capsys)
    refused(["study", "add", "--study", study, "--id", "bad id!"], capsys, "invalid")
    refused(["study", "progress", "--study", afile], capsys, "not a thrifty-study")
    empty = tmp_path / "empty.db"
    empty.write_bytes(b"")
    refused(["study", "add", "--study", empty], capsys, "not a thrifty-study")
    assert empty.read_bytes() == b"" and not Path(f"{empty}-wal").exists()  # SQLite never ran
    assert sha(study) == before
    refused(["study", "create", "--study", study], capsys, "already exists")
    refused(["study", "create", "--study", afile / "s.db"], capsys, "not a folder")
    refused(
        ["study", "create", "--study", tmp_path / "s.db", "--config", tmp_path / "no.toml"],
        capsys,
        "no such file",
    )
    refused(
        ["study", "create", "--study", tmp_path / "s.db", "--config", tmp_path],
        capsys,
        "a folder, not a file",
    )
    refused(["sweep", tmp_path], capsys, "a folder, not a file")
    assert not (tmp_path / "s.db").exists()
    rc, out, err = run(
        ["study", "abort", "--study", study, "--participant", "P1", "--reason", "declined"], capsys
    )
    assert rc == 0 and "aborted step 1" in out, err


def test_simulate_refuses_before_creating_the_study(tmp_path, afile, capsys):
    db = tmp_path / "new.db"
    refused(["simulate", "--study", db, "--speed", "-1"], capsys, "--speed")
    refused(["simulate", "--study", db, "--speed", "nan"], capsys, "--speed")
    refused(["simulate", "--study", db, "--speed", "inf"], capsys, "--speed")
    refused(["simulate", "--study", db, "--participants", "0"], capsys, "--participants")
    refused(["simulate", "--study", db, "--steps", "0"], capsys, "--steps")
    refused(["simulate", "--study", db, "--cache", afile], capsys, "--cache")
    refused(["simulate", "--study", db, "--cache", afile / "c"], capsys, "not a folder")
    refused(["simulate", "--study", db, "--cache", "/proc/thrifty-cache"], capsys, "cannot write")
    refused(["simulate", "--study", afile], capsys, "not a thrifty-study")
    refused(["simulate", "--study", afile / "s.db"], capsys, "not a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_table_and_bot_outputs(tmp_path, afile, capsys):
    refused(["table", tmp_path, "--csv", afile / "t.csv"], capsys, "not a folder")
    refused(["bot", "--url", "http://127.0.0.1:1", "--report", afile / "r.json"], capsys, "not a folder")
    refused(["bot", "--url", "http://127.0.0.1:1", "--report", tmp_path], capsys, "is a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_table_csv_never_replaces_a_file_it_was_not_told_to(tmp_path, capsys):
    """`table --csv` once replaced any file it was given, a run's own summary.json or a study
    file included: now a new .csv only, an existing one with --overwrite, never inside a run."""
    run_dir = tmp_path / "run"
    shutil.copytree(
        ROOT / "bench/results/protocol/peg-bc-seed1", run_dir, ignore=shutil.ignore_patterns("*.tar.gz")
    )
    (run_dir / "episodes.csv").write_text("stage\n")
    (run_dir / "steps").mkdir()
    (run_dir / "steps" / "iter1.csv").write_text("t\n")
    study = tmp_path / "study.db"
    study.write_bytes(b"SQLite format 3\x00" + bytes(100))
    old = tmp_path / "old.csv"
    old.write_text("mine\n")
    before = {p: sha(p) for p in tmp_path.rglob("*") if p.is_file()}
    refused(["table", run_dir, "--csv", run_dir / "summary.json"], capsys, "must end in .csv")
    refused(["table", run_dir, "--csv", run_dir / "summary.json", "--overwrite"], capsys, "must end in .csv")
    refused(["table", run_dir, "--csv", study, "--overwrite"], capsys, "must end in .csv")
    refused(["table", run_dir, "--csv", old], capsys, "exists; pass --overwrite")
    refused(
        ["table", run_dir, "--csv", run_dir / "episodes.csv", "--overwrite"],
        capsys,
        "inside the experiment folder",
    )
    refused(
        ["table", run_dir, "--csv", run_dir / "steps" / "iter1.csv", "--overwrite"],
        capsys,
        "inside the experiment folder",
    )
    refused(["table", run_dir, "--csv", run_dir / "new.csv"], capsys, "inside the experiment folder")
    refused(["bot", "--url", "http://127.0.0.1:1", "--report", old], capsys, "must end in .json")
    refused(
        ["bot", "--url", "http://127.0.0.1:1", "--report", run_dir / "summary.json"],
        capsys,
        "exists; pass --overwrite",
    )
    assert {p: sha(p) for p in tmp_path.rglob("*") if p.is_file()} == before
    rc, out, err = run(["table", run_dir, "--csv", old, "--overwrite"], capsys)
    assert rc == 0, err
    assert old.read_text().splitlines()[1].startswith("bc,peg,1,")
    rc, out, err = run(["table", run_dir, "--csv", tmp_path / "t" / "t.csv"], capsys)
    assert rc == 0 and (tmp_path / "t" / "t.csv").read_text() == old.read_text(), err
    assert all(sha(p) == h for p, h in before.items() if p != old)


# ----------------------------------------------------------------------------- serve
def test_serve_refuses_bad_input_before_preparing(tmp_path, afile, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    new = tmp_path / "runs" / "s.db"
    refused(["serve", "--study", new, "--participant", "bad id!"], capsys, "participant ID")
    refused(["serve", "--demo", "--participant", "P1"], capsys, "--participant needs --study")
    refused(
        ["serve", "--study", new, "--participant", "P1"],
        capsys,
        "does not exist yet, so it has no participants",
    )
    assert main(["study", "create", "--study", str(tmp_path / "real.db")]) == 0
    assert main(["study", "add", "--study", str(tmp_path / "real.db"), "--id", "P1"]) == 0
    real = (tmp_path / "real.db").read_bytes()
    refused(["serve", "--study", tmp_path / "real.db", "--participant", "P2"], capsys, "no participant 'P2'")
    assert (tmp_path / "real.db").read_bytes() == real
    for side in ("", "-wal", "-shm"):  # a read-only check leaves SQLite's WAL side files
        (tmp_path / f"real.db{side}").unlink(missing_ok=True)
    refused(["serve", "--study", notes], capsys, "not a thrifty-study")
    refused(["serve", "--study", new, "--cache", afile / "c"], capsys, "--cache")
    refused(["serve", "--study", new, "--cache", afile], capsys, "--cache")
    refused(["serve", "--study", new, "--speed", "nan"], capsys, "--speed")
    refused(["serve", "--study", afile / "s.db"], capsys, "not a folder")
    refused(["serve", "--study", new, "--key-lockout-s", "-1"], capsys, "--key-lockout-s must be 0..5")
    for token in ["", "a b", "a&b", "a#b", "ü", "x" * 257]:  # empty, or not URL-safe as it is
        refused(["serve", "--study", new, "--token", token], capsys, "--token must be")
        refused(["serve", "--demo", "--host", "0.0.0.0", "--token", token], capsys, "--token must be")
    assert notes.read_text() == "my notes\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "notes.txt"]


def test_serve_refuses_a_taken_port_naming_the_flag(tmp_path, capsys):
    from waiting import free_port

    new = tmp_path / "s.db"
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        ports = {"--port": free_port(), "--experimenter-port": free_port(), "--bridge-port": free_port()}
        for flag in ports:
            argv = ["serve", "--study", new, "--cache", tmp_path / "cache"]
            for f, p in ports.items():
                argv += [f, taken if f == flag else p]
            line = refused(argv, capsys, f"port {taken}")
            assert f"with {flag} PORT" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no study file, no cache


def test_serve_exits_when_start_up_fails(tmp_path, capsys):
    """A start-up failure ends the process (non-zero, one line), after printing both URLs."""
    from waiting import free_port

    from app.prepare import PrepareConfig
    from app.server import ServeConfig, ThriftyApp
    from app.startup import study_task_options
    from thrifty_core.errors import ThriftyError

    cache = tmp_path / "cache"
    cfg = ServeConfig(
        study=tmp_path / "s.db",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=cache,
        robots=1,
        prepare=PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60, workers=1),
    )
    app = ThriftyApp(cfg)
    pcfg = PrepareConfig(**{**cfg.prepare.__dict__, **(study_task_options(cfg.study) or {})})
    cache.mkdir()
    (cache / pcfg.key()).write_text("a file where the prepared policies go")  # a real failure
    capsys.readouterr()
    with pytest.raises(ThriftyError, match="start-up failed"):
        app.run()
    out = capsys.readouterr().out
    assert f"participant page http://127.0.0.1:{cfg.port}" in out
    assert f"experimenter page http://127.0.0.1:{cfg.experimenter_port}" in out
    assert app.startup_error is not None and app.stopping.is_set()
    assert not cfg.study.exists()  # the study this start created (still empty) is removed


def test_console_script_one_line_and_status(tmp_path):
    """The installed entry point, end to end (a subprocess: real stderr, real exit status)."""
    exe = Path(sys.executable).with_name("thrifty-study")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "app.cli"]
    p = subprocess.run(
        cmd + ["demos", "--out", str(tmp_path / "d.hdf5"), "--episodes", "abc"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--episodes" in p.stderr
    p = subprocess.run(
        cmd + ["export", "--study", str(tmp_path / "x.db"), "--out", "."],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert p.returncode == 2 and p.stderr.startswith("thrifty-study: error: ")
    assert "Traceback" not in p.stderr and p.stderr.count("\n") == 1


def test_simulate_that_fails_later_removes_the_study_it_created(tmp_path, capsys):
    """A failure after the checks (here: the cache entry is a file, so preparing fails) leaves
    no new study file behind; an existing study is never removed."""
    from app.prepare import PrepareConfig
    from study.config import load_config

    t = load_config(None).task
    key = PrepareConfig(
        task=t.name, action_scale=float(t.action_scale), noise_std=float(t.noise_std), horizon=t.horizon
    ).key()
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / key).write_text("in the way")
    db = tmp_path / "runs" / "new.db"
    refused(["simulate", "--study", db, "--cache", cache, "--steps", "2"], capsys)
    assert not db.exists() and not Path(f"{db}-wal").exists() and not db.parent.exists()
    rc, out, err = run(["study", "create", "--study", db], capsys)
    assert rc == 0, err
    before = sha(db)
    refused(["simulate", "--study", db, "--cache", cache, "--steps", "2"], capsys)
    assert db.exists() and sha(db) == before
