"""A property test over the whole CLI (issue 9): every subcommand with generated arguments and
paths — bad numbers (nan, inf, negatives, junk), unwritable places (a path under a regular file,
/proc), existing files, the study's own folder (``.``, ``..``) as ``--out`` with
``--overwrite``, non-study files as ``--study``. Whatever is generated:

* the exit status is 0 or 2, and a 2 comes with exactly one stderr line
  ``thrifty-study: error: ...``; no traceback, ever;
* the sentinel files (one in every folder an output could land in) are untouched and the study
  file's sha256 is unchanged.

No generated case may start slow work: the commands that would (demos, experiment, simulate,
serve, bot) always get at least one argument that validation refuses, drawn from a list of
values that must be refused; the others (export, report, study, table, convert-demos) are fast
whatever they get. Runs in-process through ``app.cli.main``; deterministic (derandomized).
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402 - after the sys.path set-up above
from hypothesis import strategies as st  # noqa: E402 - after the sys.path set-up above

from app.cli import main  # noqa: E402 - after the sys.path set-up above

ROOT = Path(__file__).resolve().parents[1]

SETTINGS = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


class Workspace:
    """ws/sub/sim.db (the protected study) beside sub/other.txt; sentinels everywhere."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.sub = root / "sub"
        self.study = self.sub / "sim.db"
        self.scratch = root / "scratch.db"  # a study that add/abort may change
        assert main(["study", "create", "--study", str(self.study)]) == 0
        assert main(["study", "add", "--study", str(self.study), "--id", "P1"]) == 0
        assert main(["study", "create", "--study", str(self.scratch)]) == 0
        self.afile = root / "afile"  # a regular file: nothing can be created under it
        self.notes = root / "notes.txt"
        self.outdir = root / "outdir"
        self.outdir.mkdir()
        self.existing = root / "existing.hdf5"
        self.cache = root / "cache"
        self.cache.mkdir()
        self.sentinels = {
            self.afile: "a file\n",
            self.notes: "my notes\n",
            self.sub / "other.txt": "other\n",
            self.outdir / "keep.txt": "keep\n",
            self.existing: "not really hdf5\n",
            self.root / "keep.txt": "root\n",
            self.cache / "keep.txt": "cache\n",
        }
        for p, text in self.sentinels.items():
            p.write_text(text)
        # a real experiment folder: `table` succeeds on it, and may never replace its files
        self.run = root / "exp-run"
        shutil.copytree(
            ROOT / "bench/results/protocol/peg-bc-seed1", self.run, ignore=shutil.ignore_patterns("*.tar.gz")
        )
        (self.run / "episodes.csv").write_text("stage\n")
        self.run_sha = {p: sha(p) for p in self.run.iterdir()}
        self.study_sha = sha(self.study)
        # relative paths are taken from the study's own folder: "." and ".." hold the study
        self.paths = [
            str(self.study),
            "sim.db",
            ".",
            "..",
            "",
            str(self.sub),
            str(root),
            str(self.afile),
            str(self.afile / "x"),
            "/proc/thrifty-x",
            str(self.notes),
            str(self.outdir),
            str(self.outdir / "new"),
            str(root / "fresh" / "deeper"),
            "fresh2",
            str(self.existing),
            "sim.db/x",
            " spaced name",
            "\u00fcn\u00efcode",
            "-",
            str(self.cache),
            str(self.run),
            str(self.run / "summary.json"),
            str(self.run / "episodes.csv"),
            "t.csv",
        ]

    def check(self) -> None:
        for p, text in self.sentinels.items():
            assert p.read_text() == text, f"{p} changed"
        assert sha(self.study) == self.study_sha, "the study file changed"
        assert {p: sha(p) for p in self.run_sha} == self.run_sha, "a run's file changed"


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    w = Workspace(tmp_path_factory.mktemp("cli-property"))
    old = os.getcwd()
    os.chdir(w.sub)
    try:
        yield w
    finally:
        os.chdir(old)


def invoke(ws: Workspace, capsys, argv: list[str]) -> None:
    capsys.readouterr()
    os.chdir(ws.sub)
    rc = main(argv)
    out, err = capsys.readouterr()
    known = ("export", "report", "study", "table", "convert-demos", "serve", "demos")
    hypothesis.event(f"{argv[0] if argv and argv[0] in known else 'junk'} exit {rc}")
    assert rc in (0, 2), (argv, rc, out, err)
    assert "Traceback" not in out + err, (argv, err)
    if rc == 2:
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("thrifty-study: error: "), (argv, err)
    ws.check()


# ----------------------------------------------------------------------------- strategies
JUNK = st.text(alphabet=st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=12)
NUMBER = st.one_of(
    st.integers(-(10**12), 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(lambda x: "nan" if math.isnan(x) else str(x)),
    JUNK,
)


def path_of(ws: Workspace):
    return st.one_of(st.sampled_from(ws.paths), JUNK)


def with_one_bad(good: dict, bad: dict, flags: dict | None = None):
    """Options in any order: one drawn from ``bad`` (values validation must refuse), any of the
    others from ``good`` (or junk: refused or not, no matter), plus optional bare flags."""

    @st.composite
    def build(draw):
        name = draw(st.sampled_from(sorted(bad)))
        pairs = [(name, draw(st.sampled_from(bad[name])))]
        for opt, values in good.items():
            if opt != name and draw(st.booleans()):
                pairs.append((opt, draw(st.one_of(values, values, NUMBER))))
        argv = [x for kv in draw(st.permutations(pairs)) for x in kv]
        for flag, allowed in (flags or {}).items():
            if allowed(name) and draw(st.booleans()):
                argv.append(flag)
        return argv

    return build()


# ----------------------------------------------------------------------------- fast commands
@SETTINGS
@given(data=st.data())
def test_export_and_report(ws, capsys, data):
    cmd = data.draw(st.sampled_from(["export", "report"]))
    argv = [cmd]
    if data.draw(st.integers(0, 9)) > 0:  # mostly the protected study
        argv += ["--study", data.draw(st.one_of(st.just(str(ws.study)), st.just("sim.db"), path_of(ws)))]
    if data.draw(st.integers(0, 9)) > 0:
        argv += ["--out", data.draw(path_of(ws))]
    if data.draw(st.booleans()):
        argv.append("--overwrite")
    invoke(ws, capsys, argv)


@SETTINGS
@given(data=st.data())
def test_study_subcommands(ws, capsys, data):
    sub = data.draw(st.sampled_from(["create", "add", "progress", "abort"]))
    # add/abort may change a study: they get the scratch study, never the protected one
    study_paths = [p for p in ws.paths if p not in (str(ws.study), "sim.db")]
    pool = study_paths + [str(ws.scratch)] if sub in ("add", "abort") else ws.paths
    argv = ["study", sub]
    if data.draw(st.integers(0, 9)) > 0:
        flag = data.draw(st.sampled_from(["--study", "--db"]))
        argv += [flag, data.draw(st.one_of(st.sampled_from(pool), JUNK))]
    if sub == "create" and data.draw(st.booleans()):
        argv += ["--config", data.draw(path_of(ws))]
    if sub == "add":
        if data.draw(st.booleans()):
            argv += [
                "--id",
                data.draw(st.one_of(st.sampled_from(["P2", "bad id!", "", "../x", "x" * 40]), JUNK)),
            ]
        if data.draw(st.booleans()):
            argv += ["--note", data.draw(JUNK)]
    if sub in ("progress", "abort") and data.draw(st.booleans()):
        argv += ["--participant", data.draw(st.one_of(st.sampled_from(["P1", "nobody"]), JUNK))]
    if sub == "abort" and data.draw(st.booleans()):
        argv += ["--reason", data.draw(st.one_of(st.sampled_from(["", "   ", "declined"]), JUNK))]
    invoke(ws, capsys, argv)


@SETTINGS
@given(data=st.data())
def test_table(ws, capsys, data):
    """Mostly a table that can be printed (the real run folder), so that only --csv decides:
    a run's own files, the study and other files must never be replaced."""
    good = st.just([str(ws.run)])
    argv = ["table"] + data.draw(
        st.one_of(good, good, st.lists(st.one_of(st.just(str(ws.run)), path_of(ws)), max_size=3))
    )
    if data.draw(st.integers(0, 4)) > 0:  # often a file that must never be replaced
        protected = [str(ws.run / "summary.json"), str(ws.run / "episodes.csv"), str(ws.notes), str(ws.study)]
        argv += ["--csv", data.draw(st.one_of(st.sampled_from(protected), path_of(ws)))]
    if data.draw(st.integers(0, 3)) == 0:
        argv.append("--overwrite")
    invoke(ws, capsys, argv)


@SETTINGS
@given(data=st.data())
def test_convert_demos(ws, capsys, data):
    # no source in the pool is the paper's .npz: conversion never gets to write
    argv = ["convert-demos"]
    for flag in ("--src", "--out"):
        if data.draw(st.integers(0, 9)) > 0:
            argv += [flag, data.draw(path_of(ws))]
    if data.draw(st.booleans()):
        argv.append(data.draw(st.sampled_from(["--overwrite", "--force"])))
    invoke(ws, capsys, argv)


@SETTINGS
@given(
    argv=st.lists(
        st.one_of(
            JUNK,
            st.sampled_from(
                [
                    "serve",
                    "demos",
                    "export",
                    "study",
                    "add",
                    "--study",
                    "--out",
                    "--help-me",
                    "--overwrite",
                    "--episodes",
                    "--seed",
                    "--db",
                    "-1",
                    "nan",
                    "--",
                    "=",
                ]
            ),
        ),
        max_size=5,
    )
)
def test_junk_command_lines(ws, capsys, argv):
    if argv and argv[0] in ("serve", "demos", "experiment", "simulate", "bot"):
        argv = argv + ["--no-such-flag"]  # never a valid (slow) command
    if "--help" in argv or "-h" in argv or "--version" in argv:
        return
    invoke(ws, capsys, argv)


# ----------------------------------------------------------------------------- slow commands
def slow_groups(ws: Workspace) -> dict:
    """demos, experiment, simulate, serve and bot: each with one refused argument."""
    good_path_file = st.sampled_from([str(ws.root / "d.hdf5"), "fresh.h5"])
    groups = {
        "demos": with_one_bad(
            {
                "--out": good_path_file,
                "--episodes": st.sampled_from(["1", "30"]),
                "--seed": st.sampled_from(["0", "100000"]),
                "--task": st.sampled_from(["peg", "stack"]),
                "--noise-std": st.sampled_from(["0", "0.1414"]),
                "--action-scale": st.sampled_from(["1", "2"]),
            },
            {
                "--seed": ["-5", "-1", str(2**33)],
                "--episodes": ["0", "-3"],
                "--noise-std": ["nan", "-1", "inf", "1e6"],
                "--action-scale": ["0", "-1", "nan", "inf"],
                "--out": [
                    str(ws.afile),
                    str(ws.afile / "x.hdf5"),
                    "/proc/x.hdf5",
                    str(ws.notes),
                    str(ws.sub),
                    str(ws.existing),
                    "sim.db",
                    ".",
                    "",
                ],
            },
            {"--overwrite": lambda bad: bad != "--out"},
        ),
        "experiment": with_one_bad(
            {
                "--algo": st.sampled_from(["thrifty", "bc", "hgdagger"]),
                "--out": st.sampled_from([str(ws.root / "run"), "run2"]),
                "--seed": st.sampled_from(["0", "7"]),
                "--horizon": st.sampled_from(["5", "175"]),
            },
            {
                "--horizon": ["0", "-3"],
                "--policy-steps": ["0", "-1"],
                "--q-steps": ["0"],
                "--seed": ["-1", str(10**6)],
                "--alpha-h": ["nan", "0", "1", "inf", "-0.5"],
                "--eval-episodes": ["0"],
                "--iteration-steps": ["0", "-2"],
                "--demos": ["0"],
                "--q-rollouts": ["-1"],
                "--out": [
                    str(ws.afile),
                    str(ws.afile / "x"),
                    "/proc/thrifty-x",
                    str(ws.study),
                    str(ws.notes),
                ],
                "--demos-file": [str(ws.notes), str(ws.root / "none.hdf5"), str(ws.sub)],
            },
        ),
        "simulate": with_one_bad(
            {
                "--study": st.sampled_from([str(ws.root / "sim2.db"), str(ws.study)]),
                "--participants": st.sampled_from(["1", "4"]),
                "--steps": st.sampled_from(["10"]),
                "--speed": st.sampled_from(["0", "1"]),
                "--cache": st.just(str(ws.cache)),
            },
            {
                "--speed": ["-1", "nan", "inf", "-inf", "1e9"],
                "--participants": ["0", "-1"],
                "--steps": ["0", "-5"],
                "--cache": [str(ws.afile), str(ws.afile / "c"), "/proc/thrifty-c", str(ws.study)],
                "--study": [
                    str(ws.notes),
                    str(ws.afile),
                    str(ws.afile / "s.db"),
                    str(ws.sub),
                    str(ws.existing),
                ],
            },
        ),
        "serve": with_one_bad(
            {
                "--study": st.sampled_from([str(ws.root / "serve.db"), str(ws.study)]),
                "--participant": st.sampled_from(["P1", "S2"]),
                "--cache": st.just(str(ws.cache)),
                "--speed": st.sampled_from(["0", "1"]),
                "--robots": st.sampled_from(["1", "3"]),
            },
            {
                "--participant": ["bad id!", "", "../x", "x" * 40],
                "--study": [
                    str(ws.notes),
                    str(ws.afile),
                    str(ws.afile / "s.db"),
                    str(ws.sub),
                    str(ws.existing),
                ],
                "--cache": [str(ws.afile), str(ws.afile / "c"), "/proc/thrifty-c"],
                "--speed": ["nan", "-1", "inf"],
                "--port": ["-1", "70000"],
                "--robots": ["0", "7"],
                "--host": ["0.0.0.0"],
            },
        ),
        "bot": with_one_bad(
            {
                "--url": st.just("http://127.0.0.1:1"),
                "--memory": st.sampled_from(["0.5"]),
                "--report": st.sampled_from([str(ws.root / "r.json")]),
            },
            {
                "--memory": ["2", "-0.1", "nan"],
                "--reaction-s": ["-1", "1e9"],
                "--url": ["ftp://x", "http://", "http://127.0.0.1:99999"],
                "--report": [str(ws.afile / "r.json"), str(ws.sub), "/proc/version/r.json"],
                "--max-minutes": ["0", "-1"],
            },
        ),
    }

    return groups


_GROUPS: dict = {}


@pytest.mark.parametrize("cmd", ["demos", "experiment", "simulate", "serve", "bot"])
@settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_slow_commands_always_refused(ws, capsys, cmd, data):
    groups = _GROUPS.setdefault(id(ws), slow_groups(ws))
    argv = [cmd, *data.draw(groups[cmd], label="args")]
    capsys.readouterr()
    os.chdir(ws.sub)
    rc = main(argv)
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert rc == 2, (argv, rc, out, err)  # refused, always, before any slow work
    assert len(lines) == 1 and lines[0].startswith("thrifty-study: error: "), (argv, err)
    assert "Traceback" not in out + err
    ws.check()
    for made in (
        ws.root / "run",
        ws.sub / "run2",
        ws.root / "sim2.db",
        ws.root / "serve.db",
        ws.root / "d.hdf5",
        ws.sub / "fresh.h5",
    ):
        assert not made.exists(), f"{argv} made {made}"
