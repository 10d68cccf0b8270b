"""Study config: the paper's default design, and one clear error per malformed field."""

import json

import pytest

from study.config import DEFAULT_CONFIG_PATH, config_from_dict, load_config
from study.errors import ConfigError
from thrifty_core.errors import ThriftyError


def test_default_is_the_papers_design():
    c = load_config()
    assert c.source == str(DEFAULT_CONFIG_PATH)
    assert [x.algorithm for x in c.conditions] == ["safedagger", "lazydagger", "thrifty", "hgdagger"]
    assert [x.gating for x in c.conditions] == ["robot", "robot", "robot", "human"]
    assert all(x.fleet_steps == 350 and x.robots == 3 for x in c.conditions)
    assert all(x.cards == 24 for x in c.conditions)
    assert c.concentration.practice_cards == 12 and c.concentration.study_cards == 24
    assert c.tlx.mode == "paper" and not c.tlx.pairwise_weights
    assert c.ordering == "latin"
    assert c.task.action_scale == 2.0 and c.task.name == "peg"
    assert c.practice.concentration and c.practice.robot_gated_episode
    assert c.practice.human_gated_exploration


def test_round_trip_through_dict():
    c = load_config()
    again = config_from_dict(c.to_dict(), source="x")
    assert again.to_dict() == c.to_dict()
    assert again.conditions == c.conditions


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = '[study]\nname = "t"\n'


@pytest.mark.parametrize(
    "body, field",
    [
        ('[[conditions]]\nalgorithm = "thrify"\n', "conditions[0].algorithm"),
        ('[[conditions]]\nalgorithm = "thrifty"\nfleet_steps = 0\n', "conditions[0].fleet_steps"),
        ('[[conditions]]\nalgorithm = "thrifty"\nfleet_steps = "350"\n', "conditions[0].fleet_steps"),
        ('[[conditions]]\nalgorithm = "thrifty"\ngating = "human"\n', "conditions[0].gating"),
        ('[[conditions]]\nalgorithm = "hgdagger"\ngating = "robot"\n', "conditions[0].gating"),
        (
            '[[conditions]]\nalgorithm = "thrifty"\n[[conditions]]\nalgorithm = "thrifty"\n',
            "conditions[1].name",
        ),
        ('[[conditions]]\nalgorithm = "thrifty"\nonline_learning = 1\n', "conditions[0].online_learning"),
        ('[[conditions]]\nalgorithm = "thrifty"\nrobtos = 3\n', "conditions[0].robtos"),
        ('[[conditions]]\nname = "x"\n', "conditions[0].algorithm"),
        ('[tlx]\nmode = "long"\n[[conditions]]\nalgorithm = "thrifty"\n', "tlx.mode"),
        ('[tlx]\npairwise_weights = true\n[[conditions]]\nalgorithm = "thrifty"\n', "tlx.pairwise_weights"),
        (
            '[concentration]\nstudy_cards = 23\n[[conditions]]\nalgorithm = "thrifty"\n',
            "concentration.study_cards",
        ),
        (
            '[practice]\nrobot_gated_algorithm = "hgdagger"\n[[conditions]]\nalgorithm = "bc"\n',
            "practice.robot_gated_algorithm",
        ),
        ("", "conditions"),
        # participants.csv separates the condition order with ';'
        ('[[conditions]]\nalgorithm = "thrifty"\nname = "A;B"\n', "conditions[0].name"),
    ],
)
def test_malformed_field_is_named(tmp_path, body, field):
    p = _write(tmp_path, BASE + body)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert msg.startswith(f"{p}: field {field}:"), msg
    assert isinstance(ei.value, ThriftyError)


def test_study_name_required(tmp_path):
    p = _write(tmp_path, '[[conditions]]\nalgorithm = "bc"\n')
    with pytest.raises(ConfigError, match=r"field study\.name: missing"):
        load_config(p)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")
    p = _write(tmp_path, "[study\nname=")
    with pytest.raises(ConfigError, match=r"s\.toml: not valid TOML"):
        load_config(p)


def test_json_config_and_defaults(tmp_path):
    p = tmp_path / "s.json"
    p.write_text(
        json.dumps(
            {
                "study": {"name": "j", "ordering": "random", "seed": 7},
                "defaults": {"fleet_steps": 100, "robots": 2},
                "conditions": [
                    {"algorithm": "thrifty-no-risk"},
                    {"name": "BC", "algorithm": "bc", "gating": "human", "robots": 5},
                ],
            }
        )
    )
    c = load_config(p)
    assert c.ordering == "random" and c.seed == 7
    a, b = c.conditions
    assert (a.name, a.gating, a.fleet_steps, a.robots) == ("thrifty-no-risk", "robot", 100, 2)
    assert (b.name, b.gating, b.fleet_steps, b.robots) == ("BC", "human", 100, 5)
    bad = tmp_path / "b.json"
    bad.write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(bad)


def test_a_stored_name_with_a_semicolon_still_opens_and_exports_unambiguously(tmp_path):
    """A study created before ';' was refused in condition names: its stored config still
    loads, and participants.csv's condition_order is then a JSON list (never ambiguous)."""
    import csv

    from study.export import condition_order_cell, export_study
    from study.protocol import Study

    d = load_config().to_dict()
    d["conditions"][0]["name"] = "A, B;C"
    d["conditions"][1]["name"] = "A/B"
    with pytest.raises(ConfigError, match=r"conditions\[0\]\.name: must not contain ';'"):
        config_from_dict(d)
    cfg = config_from_dict(d, stored=True)
    db = tmp_path / "s.db"
    Study.create(db, cfg).close()
    with Study.open(db) as st:  # the stored config is read back with stored=True
        pid = st.add_participant("P1")
        order = st.participant(pid).order
    out = export_study(db, tmp_path / "x")
    row = next(csv.DictReader((out / "participants.csv").open()))
    assert json.loads(row["condition_order"]) == list(order) and "A, B;C" in order
    assert condition_order_cell(["A", "B"]) == "A;B"
