"""`thrifty-study table` on hand-edited or foreign summary.json files: one line, exit 2."""

from __future__ import annotations

import json
import math
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.cli import main
from thrifty_core.tables import COUNT_KEYS, MEAN_KEYS

PROTOCOL = Path(__file__).resolve().parents[1] / "bench" / "results" / "protocol"
KEYS = ["algo", "task", "seed", "timings", *MEAN_KEYS, *COUNT_KEYS]
VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-5, 150),
    st.just(10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=4),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=3), st.one_of(st.integers(), st.text(max_size=2)), max_size=2),
)


def _pairs_hold(s: dict) -> bool:
    """Each success count is at most its episode count."""
    for name in ("auto", "train", "exec"):
        k, n = s.get(f"{name}_success"), s.get(f"{name}_episodes")
        if k is not None and (n is None or k > n):
            return False
    return True


def _valid(key: str, v: object) -> bool:
    """What the table can read: names for algo/task, numbers or null for the metrics, counts."""
    if key in ("algo", "task"):
        return isinstance(v, str)
    if key == "timings":
        return isinstance(v, dict) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for k, x in v.items() if k.endswith("_s")
        )
    if v is None:
        return True
    if key in COUNT_KEYS or key == "seed":  # a seed of "0" or [1] once slipped past the copy check
        return type(v) is int and 0 <= v < 2**53
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    return v != 10**400 and math.isfinite(v)  # the one int beyond float that VALUES draws


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS), value=VALUES)
def test_a_mangled_summary_is_one_line_exit_2_and_prints_nothing(tmp_path_factory, capsys, key, value):
    run = tmp_path_factory.mktemp("t") / "peg-thrifty-seed0"
    run.mkdir()
    s = json.loads((PROTOCOL / "peg-thrifty-seed0" / "summary.json").read_text())
    s[key] = value
    (run / "summary.json").write_text(json.dumps(s))
    rc = main(["table", str(run)])
    out, err = capsys.readouterr()
    if _valid(key, value) and _pairs_hold(s):
        assert rc == 0 and "| Algorithm |" in out
    else:
        assert rc == 2, err
        assert out == "" and len(err.strip().splitlines()) == 1
        assert f"{key} is not" in err or "is not a count of its" in err


def test_a_summary_that_is_not_an_object_is_refused(tmp_path, capsys):
    run = tmp_path / "r"
    run.mkdir()
    (run / "summary.json").write_text("[1, 2]")
    assert main(["table", str(run)]) == 2
    assert "is not an experiment summary" in capsys.readouterr().err


def test_more_successes_than_episodes_is_refused(tmp_path, capsys):
    run = tmp_path / "peg-thrifty-seed0"
    run.mkdir()
    s = json.loads((PROTOCOL / "peg-thrifty-seed0" / "summary.json").read_text())
    s["auto_success"] = s["auto_episodes"] + 1
    (run / "summary.json").write_text(json.dumps(s))
    assert main(["table", str(run)]) == 2
    assert "auto_success (101) is not a count of its auto_episodes (100)" in capsys.readouterr().err


def test_runs_of_other_settings_are_rows_of_their_own_and_copies_are_refused(tmp_path, capsys):
    import shutil

    src = PROTOCOL / "peg-thrifty-seed0"
    reduced = tmp_path / "reduced"
    reduced.mkdir()
    shutil.copy(src / "summary.json", reduced / "summary.json")
    cfg = json.loads((src / "config.json").read_text())
    (reduced / "config.json").write_text(json.dumps({**cfg, "online_steps": 2000, "eval_episodes": 10}))
    assert main(["table", str(src), str(reduced)]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| Ours: ThriftyDAgger")]
    # training and execution tables: one protocol row and one reduced row each, 1 seed apiece
    assert len(rows) == 4 and all(line.endswith("| 1 |") for line in rows)
    assert sum("(eval_episodes=10, online_steps=2000)" in line for line in rows) == 2
    copy = tmp_path / "copy"
    shutil.copytree(src, copy)
    assert main(["table", str(src), str(copy)]) == 2
    err = capsys.readouterr().err
    assert "are both thrifty on peg with seed 0 and the same settings" in err
    assert len(err.strip().splitlines()) == 1


def test_a_summary_that_is_not_utf8_is_one_line(tmp_path, capsys):
    run = tmp_path / "r"
    run.mkdir()
    (run / "summary.json").write_bytes(b"\xff\xfe{")
    assert main(["table", str(run)]) == 2
    err = capsys.readouterr().err
    assert "summary.json is not valid JSON" in err and len(err.strip().splitlines()) == 1
