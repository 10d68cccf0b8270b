"""One algorithm registry (issue 11): the study config, the CLI's choices, the preparation, the
appendix tables and the demo menu all read thrifty_core.learning.gating.ALGORITHMS."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from app.cli import main
from study.config import ALGORITHMS as CONFIG_ALGORITHMS
from study.config import config_from_dict, load_config
from study.errors import ConfigError
from thrifty_core import tables
from thrifty_core.learning.gating import (
    ALGORITHM_NAMES,
    ALGORITHMS,
    HUMAN_GATED_ALGORITHMS,
    ROBOT_GATED_ALGORITHMS,
    USER_STUDY_ALGORITHMS,
    make_gate,
)

ROOT = Path(__file__).resolve().parents[1]


def test_everything_reads_the_registry():
    assert CONFIG_ALGORITHMS == ALGORITHM_NAMES
    assert ROBOT_GATED_ALGORITHMS == {
        "thrifty",
        "thrifty-no-novelty",
        "thrifty-no-risk",
        "safedagger",
        "lazydagger",
    }
    assert HUMAN_GATED_ALGORITHMS == {"hgdagger"}  # BC is neither: robot-gated, but it never asks
    assert set(USER_STUDY_ALGORITHMS) == {"thrifty", "lazydagger", "safedagger", "hgdagger"}
    assert tables.ORDER == [
        "bc",
        "safedagger",
        "lazydagger",
        "hgdagger",
        "thrifty-no-novelty",
        "thrifty-no-risk",
        "thrifty",
    ]
    assert tables.NAMES["thrifty"] == "Ours: ThriftyDAgger"
    for name, spec in ALGORITHMS.items():
        gate = make_gate(name)
        assert gate is not make_gate(name) and gate.name in (name, "")  # a new gate each time
        assert spec.gating == ("robot" if spec.robot_gated else "human")
    from app.prepare import DEFAULT_ALGORITHMS
    from app.session import DEMO_ALGORITHMS

    assert DEFAULT_ALGORITHMS == USER_STUDY_ALGORITHMS
    assert DEMO_ALGORITHMS["HG-DAgger (human-gated)"] == "hgdagger"
    assert sorted(DEMO_ALGORITHMS.values()) == sorted(USER_STUDY_ALGORITHMS)


def test_cli_choices_are_the_registry(capsys):
    assert main(["experiment", "--help"]) == 0
    text = "".join(capsys.readouterr().out.split()).replace("│", "")
    assert "--algo{" + ",".join(ALGORITHM_NAMES) + "}" in text
    assert main(["experiment", "--algo", "nope", "--out", "/tmp/x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("thrifty-study: error:") and "'nope'" in err and "lazydagger" in err


def test_config_gating_rules_come_from_the_registry():
    d = load_config().to_dict()
    d["conditions"][0].update(algorithm="hgdagger", gating="robot")
    with pytest.raises(ConfigError, match="hgdagger is a human-gated algorithm"):
        config_from_dict(d)
    d["conditions"][0].update(algorithm="bc", gating="human")  # BC may be either
    d["conditions"][0].pop("name", None)
    assert config_from_dict(d).conditions[0].gating == "human"
    d = load_config().to_dict()
    d["practice"]["robot_gated_algorithm"] = "bc"
    with pytest.raises(ConfigError, match="'bc' is not robot-gated"):
        config_from_dict(d)


def test_a_new_algorithm_is_one_registry_entry_and_its_gate():
    """Register an algorithm (with its gate) before anything else is imported, as a new entry
    in gating.py would: the config, the CLI, the tables and the demo menu offer it."""
    code = textwrap.dedent(
        """
        import dataclasses
        from thrifty_core.learning import gating

        class AlwaysAsk(gating.SafeDAggerGate):
            name = "always"

        spec = dataclasses.replace(
            gating.ALGORITHMS["safedagger"], name="always", gate=AlwaysAsk, label="Always",
            table_name="Always asks", table_rank=9, in_user_study=True,
        )
        gating.ALGORITHMS["always"] = spec
        gating.ALGORITHM_NAMES += ("always",)
        gating.ROBOT_GATED_ALGORITHMS |= {"always"}
        gating.USER_STUDY_ALGORITHMS += ("always",)

        import io, contextlib
        from study.config import config_from_dict, load_config
        from thrifty_core import tables
        from app.cli import main
        from app.session import DEMO_ALGORITHMS

        d = load_config().to_dict()
        d["conditions"][0].update(algorithm="always", name="A")
        assert config_from_dict(d).conditions[0].gating == "robot"
        assert tables.ORDER[-1] == "always" and tables.NAMES["always"] == "Always asks"
        assert DEMO_ALGORITHMS["Always (robot-gated)"] == "always"
        assert gating.make_gate("always").name == "always"
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["experiment", "--help"]) == 0
        assert ",bc,always}" in "".join(out.getvalue().split()).replace("│", ""), out.getvalue()
        print("OK")
        """
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stdout.strip().endswith("OK"), res.stderr[-2000:]
