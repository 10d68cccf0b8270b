"""N robots x M operators in the study layer (issue 14): the config keys and their one-line
errors, the plan's params, and the per-operator export and report. The runs are the real
``Fleet`` (two operators, FIFO and C.U.R., robot- and human-gated) on fake tasks and a fake
clock, its events stored in a real study file and exported."""

from __future__ import annotations

import csv
import json
import random
from collections import defaultdict
from pathlib import Path

import pytest
from fake_session import fake_tlx_answers, small_config
from fakes import ExpertResponder, FakeTask, NeverAsk, ScriptedController

from app.cli import main
from study.config import MAX_ROBOTS, ConditionConfig, config_from_dict, load_config
from study.errors import ConfigError
from study.export import export_study
from study.protocol import Study
from study.report import write_report
from thrifty_core.events import FakeClock
from thrifty_core.fleet import Fleet, LocalBackend, Mode

STEPS = 40
TICK_S = 0.5  # fake seconds per fleet step

CONDITIONS = [
    {"name": "FIFO2", "algorithm": "thrifty"},  # operators and robots from [defaults]
    {"name": "CUR2", "algorithm": "thrifty", "allocation": "cur", "min_intervention_steps": 2},
    {"name": "HG2", "algorithm": "hgdagger"},
    {"name": "ONE", "algorithm": "thrifty", "robots": 3, "operators": 1},
]


def fleet_config(**defaults):
    return {
        "study": {"name": "fleet", "seed": 3},
        "defaults": {"fleet_steps": STEPS, "robots": 4, "operators": 2, **defaults},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
        },
        "conditions": [dict(c) for c in CONDITIONS],
    }


def read_csv(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- the config
def test_defaults_are_one_operator_fifo_and_leave_the_stored_config_as_it_was():
    c = load_config()
    assert all((x.operators, x.allocation) == (1, "fifo") for x in c.conditions)
    assert all((x.min_intervention_steps, x.hard_reset_steps) == (3, 5) for x in c.conditions)
    stored = c.to_dict()["conditions"]
    assert all(
        set(x) == {"name", "algorithm", "gating", "fleet_steps", "robots", "online_learning", "cards"}
        for x in stored
    )
    assert config_from_dict(c.to_dict()).conditions == c.conditions


def test_defaults_table_and_per_condition_keys():
    cfg = config_from_dict(fleet_config(allocation="fifo"), source="f.toml")
    by = {c.name: c for c in cfg.conditions}
    assert (by["FIFO2"].robots, by["FIFO2"].operators, by["FIFO2"].allocation) == (4, 2, "fifo")
    assert (by["CUR2"].allocation, by["CUR2"].min_intervention_steps, by["CUR2"].hard_reset_steps) == (
        "cur",
        2,
        5,
    )
    assert (by["HG2"].gating, by["HG2"].operators) == ("human", 2)
    assert (by["ONE"].robots, by["ONE"].operators) == (3, 1)
    # what is not at its default is stored, and read back the same
    stored = {c["name"]: c for c in cfg.to_dict()["conditions"]}
    assert stored["CUR2"]["allocation"] == "cur" and stored["CUR2"]["operators"] == 2
    assert "operators" not in stored["ONE"] and "allocation" not in stored["FIFO2"]
    assert config_from_dict(cfg.to_dict(), source="f.toml") == cfg


@pytest.mark.parametrize(
    "change, field, words",
    [
        (
            {"conditions": [{"algorithm": "thrifty", "robots": 2, "operators": 3}]},
            "conditions[0].operators",
            "operators = 3 is more than robots = 2",
        ),
        ({"defaults": {"operators": 5}}, "defaults.operators", "operators = 5 is more than robots = 4"),
        (
            {"conditions": [{"algorithm": "thrifty", "operators": 0}]},
            "conditions[0].operators",
            "must be >= 1",
        ),
        (
            {"conditions": [{"algorithm": "thrifty", "robots": MAX_ROBOTS + 1}]},
            "conditions[0].robots",
            f"robots = {MAX_ROBOTS + 1} is above the server's maximum of {MAX_ROBOTS}",
        ),
        ({"defaults": {"robots": 40}}, "defaults.robots", "above the server's maximum"),
        ({"practice": {"robots": MAX_ROBOTS + 1}}, "practice.robots", "above the server's maximum"),
        (
            {"conditions": [{"algorithm": "thrifty", "allocation": "lifo"}]},
            "conditions[0].allocation",
            "'lifo' is not one of fifo, fleet-thrifty, cur, random",
        ),
        ({"defaults": {"allocation": "FIFO"}}, "defaults.allocation", "is not one of"),
        (
            {"conditions": [{"algorithm": "hgdagger", "allocation": "cur"}]},
            "conditions[0].allocation",
            "allocation 'cur' needs a robot-gated condition",
        ),
        (
            {"defaults": {"allocation": "random"}, "conditions": [{"algorithm": "hgdagger"}]},
            "defaults.allocation",
            "allocation 'random' needs a robot-gated condition",
        ),
        (
            {"conditions": [{"algorithm": "thrifty", "min_intervention_steps": -1}]},
            "conditions[0].min_intervention_steps",
            "must be >= 0",
        ),
        ({"defaults": {"hard_reset_steps": -2}}, "defaults.hard_reset_steps", "must be >= 0, got -2"),
        (
            {"conditions": [{"algorithm": "thrifty", "operators": "2"}]},
            "conditions[0].operators",
            "must be an integer",
        ),
        ({"conditions": [{"algorithm": "thrifty", "operator": 2}]}, "conditions[0].operator", "unknown key"),
    ],
)
def test_bad_fleet_keys_name_the_file_and_the_key(change, field, words):
    raw = {"study": {"name": "t"}, "defaults": {"robots": 4}, "conditions": [{"algorithm": "thrifty"}]}
    for k, v in change.items():
        raw[k] = {**raw.get(k, {}), **v} if isinstance(v, dict) else v
    with pytest.raises(ConfigError) as ei:
        config_from_dict(raw, source="my.toml")
    msg = str(ei.value)
    assert msg.startswith(f"my.toml: field {field}: "), msg
    assert words in msg and "\n" not in msg


def test_study_create_refuses_a_bad_fleet_in_one_line_and_creates_nothing(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[study]\nname = "t"\n[[conditions]]\nalgorithm = "thrifty"\nrobots = 2\noperators = 3\n')
    db = tmp_path / "new" / "s.db"
    capsys.readouterr()
    assert main(["study", "create", "--study", str(db), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"thrifty-study: error: {cfg}: field conditions[0].operators: operators = 3 is more than "
        "robots = 2 (each operator holds at most one robot)"
    ]
    assert not db.exists() and not db.parent.exists()


# ----------------------------------------------------------------------------- the plan
def test_condition_steps_carry_the_fleet_and_say_so_in_their_title(tmp_path):
    with Study.create(tmp_path / "s.db", config_from_dict(fleet_config(), source="f")) as s:
        pid = s.add_participant("A")
        steps = {x.condition: x for x in s.steps(pid) if x.kind == "condition"}
    p = steps["CUR2"].params
    assert {
        k: p[k] for k in ("robots", "operators", "allocation", "min_intervention_steps", "hard_reset_steps")
    } == {
        "robots": 4,
        "operators": 2,
        "allocation": "cur",
        "min_intervention_steps": 2,
        "hard_reset_steps": 5,
    }
    assert steps["CUR2"].title.endswith("40 fleet steps, 4 robots, 2 operators, cur)")
    one = steps["ONE"]
    assert (one.params["operators"], one.params["allocation"]) == (1, "fifo")
    assert one.title.endswith("(thrifty, robot-gated, 40 fleet steps)")  # as before the keys


# ----------------------------------------------------------------------------- real fleets
def _run_condition(study: Study, pid: str, step, clock: FakeClock) -> None:
    """The live app's rhythm on fake tasks: each fleet step every robot not waiting steps, then
    every operator who holds a robot gives it one action (human-gated: a free operator first
    takes over a robot its gate picks, a holding one may hand back), and the clock moves on."""
    p = step.params
    human = step.gating == "human"
    n = p["robots"]
    emit = study.emitter(pid)
    emit(
        "condition_start",
        algorithm=step.algorithm,
        name=step.condition,
        planned_steps=p["fleet_steps"],
        robots=n,
    )
    fleet = Fleet(
        n,
        NeverAsk() if human else ScriptedController(cede_after=4),
        emit,
        steps=p["fleet_steps"],
        operators=p["operators"],
        allocation=p["allocation"],
        min_intervention_steps=p["min_intervention_steps"],
    )
    backend = LocalBackend([FakeTask(horizon=30, start=0.05 * i) for i in range(n)])
    person = ExpertResponder(take_over_at=0.5, hand_back_after=3)
    backend.execute(fleet, fleet.start())
    while not fleet.finished:
        if human:
            for op in fleet.allocator.free_operators():
                for r in fleet.robots:
                    if (
                        r.mode is Mode.AUTONOMOUS
                        and fleet.operator_of(r.id) is None
                        and person.wants_take_over(fleet, r.id)
                    ):
                        backend.execute(fleet, fleet.take_over(r.id, source="simulated", operator=op))
                        break
        backend.execute(fleet, fleet.tick())
        for op in range(fleet.operators):
            robot = fleet.robot_of(op)
            if fleet.finished or robot is None or fleet.robots[robot].mode is not Mode.HUMAN:
                continue
            if human and person.wants_hand_back(fleet, robot):
                backend.execute(fleet, fleet.hand_back(robot))
                continue
            cmds, outcome = fleet.human_action(robot, person.act(fleet, robot), operator=op)
            assert outcome == "ok", outcome
            backend.execute(fleet, cmds)
        clock.advance(TICK_S)


@pytest.fixture(scope="module")
def fleet_study(tmp_path_factory):
    db = tmp_path_factory.mktemp("ops") / "s.db"
    clock = FakeClock()
    rng = random.Random(4)
    with Study.create(db, config_from_dict(fleet_config(), source="f"), clock) as s:
        for pid in ("P0", "P1"):
            s.add_participant(pid)
            step = s.start(pid)
            while step is not None:
                if step.kind == "condition":
                    _run_condition(s, pid, step, clock)
                    s.complete(pid)
                else:  # the TLX after all conditions
                    ratings, pairwise = fake_tlx_answers(step, rng)
                    s.submit_tlx(pid, ratings, pairwise)
                clock.advance(5.0)
                step = s.next(pid)
    return db


@pytest.fixture(scope="module")
def exported(fleet_study, tmp_path_factory):
    return export_study(fleet_study, tmp_path_factory.mktemp("x") / "export")


def test_operators_csv_agrees_with_the_events_and_the_interventions(exported):
    conds = {r["run_id"]: r for r in read_csv(exported / "conditions.csv")}
    ops = read_csv(exported / "operators.csv")
    events = read_csv(exported / "events.csv")
    inter = read_csv(exported / "interventions.csv")
    assert len(conds) == 8 and len(ops) == 2 * (
        3 * 2 + 1
    )  # 2 participants: three 2-operator conditions, one 1-operator
    # from the raw event rows, independently of study.metrics
    started = defaultdict(int)
    acted = defaultdict(int)
    robots = defaultdict(set)
    for e in events:
        d = json.loads(e["data"])
        if e["type"] in ("help_served", "takeover"):
            started[e["run_id"], d["operator"]] += 1
            robots[e["run_id"], d["operator"]].add(e["robot"])
        elif e["type"] == "human_action":
            acted[e["run_id"], d["operator"]] += 1
    seconds = defaultdict(float)
    for r in inter:
        assert r["end_event_id"], "every period ends (condition_end at the latest)"
        seconds[r["run_id"], int(r["operator"])] += float(r["duration_s"])
    for o in ops:
        c = conds[o["run_id"]]
        key = (o["run_id"], int(o["operator"]))
        assert (o["condition"], o["operators"], o["allocation"]) == (
            c["condition"],
            c["operators"],
            c["allocation"],
        )
        assert int(o["interventions"]) == started[key]
        assert int(o["human_actions"]) == acted[key]
        assert int(o["robots_served"]) == len(robots[key])
        assert float(o["human_seconds"]) == pytest.approx(seconds[key], abs=1e-6)
    for run_id, c in conds.items():
        mine = [o for o in ops if o["run_id"] == run_id]
        assert [int(o["operator"]) for o in mine] == list(range(int(c["operators"])))
        assert sum(int(o["interventions"]) for o in mine) == int(c["interventions"]) > 0
        assert sum(int(o["human_actions"]) for o in mine) == int(c["human_actions"]) > 0
        total = sum(float(o["human_seconds"]) for o in mine)
        assert total >= float(c["human_teleop_s"]) - 1e-6  # the union counts overlaps once
        if c["operators"] == "2":  # both seats worked, on robots of their own
            assert all(int(o["interventions"]) > 0 for o in mine), (c["condition"], mine)
            assert total > float(c["human_teleop_s"])  # they held robots at the same time


def test_conditions_and_interventions_name_the_fleet(exported):
    conds = read_csv(exported / "conditions.csv")
    shape = {(c["condition"], c["robots"], c["operators"], c["allocation"]) for c in conds}
    assert shape == {
        ("FIFO2", "4", "2", "fifo"),
        ("CUR2", "4", "2", "cur"),
        ("HG2", "4", "2", "fifo"),
        ("ONE", "3", "1", "fifo"),
    }
    inter = read_csv(exported / "interventions.csv")
    by = defaultdict(set)
    for r in inter:
        by[r["condition"]].add(r["operator"])
    assert by["FIFO2"] == by["CUR2"] == by["HG2"] == {"0", "1"} and by["ONE"] == {"0"}
    # C.U.R. also gives operators to robots that did not ask (the reason is the policy's name)
    assert {r["reason"] for r in inter if r["condition"] == "CUR2"} == {"cur", "novelty"}
    assert {r["reason"] for r in inter if r["condition"] == "FIFO2"} == {"novelty"}
    assert {r["reason"] for r in inter if r["condition"] == "HG2"} == {"takeover (simulated)"}


def test_the_report_has_the_operator_and_policy_tables(fleet_study, exported, tmp_path):
    md = (write_report(fleet_study, tmp_path / "rep") / "report.md").read_text()
    ops = read_csv(exported / "operators.csv")
    head = "| Condition | Operator | Interventions | Human actions | Human time (s) | Robots served |"
    assert head in md
    table = md[md.index(head) :].split("\n\n")[0].splitlines()[2:]
    assert len(table) == 3 * 2 + 1
    for name in ("FIFO2", "CUR2", "HG2", "ONE"):
        for k in range({"ONE": 1}.get(name, 2)):
            mine = [o for o in ops if o["condition"] == name and o["operator"] == str(k)]
            vals = [
                [float(o[m]) for o in mine]
                for m in ("interventions", "human_actions", "human_seconds", "robots_served")
            ]
            assert len(mine) == 2
            cells = []
            for v in vals:
                m = sum(v) / 2
                sd = (sum((x - m) ** 2 for x in v)) ** 0.5  # n - 1 = 1
                cells.append(f"{m:.1f} ± {sd:.1f}")
            assert f"| {name} | {k} | " + " | ".join(cells) + " |" in table
    pol = md[md.index("## Allocation policies") :]
    assert "| Gating | Allocation | Operators | Conditions | Runs | Robot successes |" in pol
    for row in (
        "| robot | fifo | 2 | FIFO2 | 2 |",
        "| robot | cur | 2 | CUR2 | 2 |",
        "| human | fifo | 2 | HG2 | 2 |",
    ):
        assert row in pol, row
    assert "| robot | fifo | 1 | ONE | 2 |" in pol
    # its numbers are the runs' conditions.csv values: robot successes, interventions, human actions
    cur = [c for c in read_csv(exported / "conditions.csv") if c["condition"] == "CUR2"]
    cells = []
    for k in ("robot_successes", "interventions", "human_actions"):
        a, b = (float(c[k]) for c in cur)
        cells.append(f"{(a + b) / 2:.1f} ± {abs(a - b) / 2**0.5:.1f}")
    assert "| robot | cur | 2 | CUR2 | 2 | " + " | ".join(cells) + " |" in pol
    assert "| ONE | thrifty | robot | 40 | 3 | 1 | fifo |" in md  # the Conditions table


def test_a_one_operator_study_exports_as_before_plus_the_new_columns(tmp_path):
    """The paper's design: operators 1 and fifo everywhere, operator 0, the config as stored."""
    from fake_session import drive_session

    db = tmp_path / "s.db"
    clock = FakeClock()
    with Study.create(db, small_config(8), clock) as s:
        drive_session(s, s.add_participant("A"), clock, seed=2)
        stored = json.loads(s.store.study_row()["config_json"])
    out = export_study(db, tmp_path / "x")
    conds = read_csv(out / "conditions.csv")
    assert conds and {(c["operators"], c["allocation"]) for c in conds} == {("1", "fifo")}
    assert list(conds[0])[-2:] == ["operators", "allocation"]  # added at the end
    assert {r["operator"] for r in read_csv(out / "interventions.csv")} == {"0"}
    ops = read_csv(out / "operators.csv")
    assert [(o["condition"], o["operator"]) for o in ops] == [(c["condition"], "0") for c in conds]
    for o, c in zip(ops, conds):
        assert (o["interventions"], o["human_actions"]) == (c["interventions"], c["human_actions"])
        assert float(o["human_seconds"]) == pytest.approx(float(c["human_teleop_s"]), abs=1e-6)
    assert json.loads((out / "study_config.json").read_text()) == stored == small_config(8).to_dict()
    assert not any(k in c for c in stored["conditions"] for k in ("operators", "allocation"))


def test_simulate_gives_every_operator_seat_a_simulated_person(tmp_path):
    """``simulate`` with two operators: the real protocol, live conditions, worker processes and
    store on a virtual clock, a simulated person per seat. Every robot asks at every step and
    cedes after one key, so both seats serve robots at once."""
    import os
    import tempfile
    from dataclasses import replace

    from app.prepare import PrepareConfig
    from app.simulate import simulate_study
    from study.person import DEFAULT_PARAMS, PersonModel

    raw = {
        "study": {"name": "seats"},
        "defaults": {"fleet_steps": 16, "robots": 2, "operators": 2},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
        },
        "conditions": [{"name": "T2", "algorithm": "thrifty"}, {"name": "HG2", "algorithm": "hgdagger"}],
    }
    db = tmp_path / "s.db"
    Study.create(db, config_from_dict(raw, source="seats")).close()
    person = PersonModel(
        median=replace(
            DEFAULT_PARAMS, chime_reaction_s=0.5, first_key_s=1.0, key_interval_s=0.5, trial_sigma=0.0
        )
    )
    res = simulate_study(
        db,
        1,
        clock="virtual",
        cache=Path(os.environ.get("THRIFTY_TEST_CACHE", Path(tempfile.gettempdir()) / "thrifty-test-cache")),
        prepare_config=PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60, workers=1),
        person_model=person,
        log=lambda m: None,
        threshold_overrides={"thrifty": {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}},
    )
    assert res.person_errors == [] and len(res.participants) == 1
    with Study.open(db, readonly=True) as st:
        assert st.progress(res.participants[0]).state == "finished"
    out = export_study(db, tmp_path / "x")
    conds = {c["condition"]: c for c in read_csv(out / "conditions.csv")}
    assert {(c["status"], c["operators"]) for c in conds.values()} == {("completed", "2")}
    ops = [o for o in read_csv(out / "operators.csv") if o["condition"] == "T2"]
    assert [o["operator"] for o in ops] == ["0", "1"]
    assert all(int(o["interventions"]) > 0 and int(o["human_actions"]) > 0 for o in ops), ops
    events = read_csv(out / "events.csv")
    run = conds["T2"]["run_id"]
    acted = defaultdict(set)
    for e in events:
        if e["run_id"] == run and e["type"] == "human_action":
            acted[json.loads(e["data"])["operator"]].add(e["robot"])
    assert set(acted) == {0, 1}  # each seat's keys moved the robot that seat held
    # human-gated: each seat took over a robot of its own choosing (the tiny policies err a lot)
    took = {
        json.loads(e["data"])["operator"]
        for e in events
        if e["run_id"] == conds["HG2"]["run_id"] and e["type"] == "takeover"
    }
    assert took == {0, 1}


def test_condition_config_fields_keep_their_positions():
    c = ConditionConfig("X", "thrifty", "robot", 10, 2, False, 12)
    assert (c.operators, c.allocation, c.min_intervention_steps, c.hard_reset_steps) == (1, "fifo", 3, 5)


def test_each_seat_s_concentration_pairs_are_its_own():
    """Seats 2..M play their own games (app.session): their game_match events carry `operator`;
    conditions.csv's pairs_found stays the participant's, operators.csv counts each seat's."""
    from study.metrics import condition_metrics, operator_metrics
    from thrifty_core.events import ConditionEnd, ConditionStart, Emitter, GameMatch, ListSink

    sink = ListSink()
    emit = Emitter(sink, FakeClock())
    emit(ConditionStart(algorithm="thrifty", name="X", planned_steps=2, robots=2))
    for op, n in ((None, 2), (1, 3), (2, 1)):
        for k in range(n):
            emit(GameMatch(face=k, pairs=k + 1, game=0, operator=op))
    emit(ConditionEnd(steps=2, reason="complete"))
    per = {m.operator: m.pairs_found for m in operator_metrics(sink.events, operators=3)}
    assert per == {0: 2, 1: 3, 2: 1}
    assert condition_metrics(sink.events).pairs_found == 2
