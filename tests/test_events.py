"""Typed events (issue 11): the catalogue is derived from the classes, every stored type decodes
to its class, and study files written by earlier versions still load and export the same."""

from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import shutil
from pathlib import Path

import numpy as np
import pytest

from study.export import export_study
from study.metrics import condition_metrics
from study.protocol import Study
from study.store import StudyStore
from thrifty_core import events as ev
from thrifty_core.counters import COUNTER_NAMES
from thrifty_core.events import EVENT_CLASSES, EVENT_TYPES, Emitter, FakeClock, ListSink

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"

# one instance of every event class, with the fields its emitters fill (a new class needs one)
SAMPLES: list[ev.Event] = [
    ev.ConditionStart(
        algorithm="thrifty",
        name="ThriftyDAgger",
        planned_steps=350,
        robots=3,
        human_gated=False,
        speed=1.0,
        nominal_step_s=0.55,
        env_kwargs={"env_name": "NutAssemblyRound", "horizon": 175},
        obs_layout=[["nut_pos", 3]],
    ),
    ev.ConditionEnd(reason="done", steps=350, **{f"total_{k}": 1 for k in COUNTER_NAMES}),
    ev.HelpRequest(
        robot=1, fleet_step=3, reason="novelty", queue_position=1, novelty=0.5, risk=None, chime=True
    ),
    ev.HelpServed(robot=1, fleet_step=3, wait_s=0.25, reason="novelty", queue_left=0),
    ev.HelpEnded(
        robot=1,
        how="cede",
        why="risk",
        duration_s=2.0,
        human_actions=3,
        served=True,
        first_action_delay_s=None,
    ),
    ev.Takeover(robot=0, source="key"),
    ev.Handback(robot=0, how="hand_back", why="human", duration_s=1.0, human_actions=2, served=True),
    ev.RobotAction(robot=0, fleet_step=1, key=None, episode=0, t=1, success=False, done=False),
    ev.HumanAction(robot=0, fleet_step=2, key="w", episode=0, t=2, success=False, done=False),
    ev.KeyPress(robot=0, key="w", accepted=True, queued=False, shown=0),
    ev.KeyDropped(robot=1, key="a", shown=1, served=2, why="robot not shown", view=4),
    ev.EpisodeEnd(robot=0, episode=0, success=True, steps=40, human_actions=3, robot_actions=37),
    ev.Reset(robot=0, seed=1000, episode=1),
    ev.Success(robot=0, episode=0, t=40),
    ev.PolicySwap(version=2, swaps=1),
    ev.GameFlip(card=3, face=1, game=0),
    ev.GameMatch(face=1, pairs=1, total_pairs=4, game=0),
    ev.GameMatch(face=2, pairs=1, game=0, operator=1),
    ev.GameMiss(cards=[3, 5], game=0),
    ev.GameNew(cards=12, game=1),
    ev.Chime(robot=2),
    ev.ConstraintViolation(robot=1, constraint="object_off_table", episode=2, t=30, hard_reset_steps=5),
    ev.OperatorAway(fleet_step=7, operator=1, away=True),
    ev.Note(text="hello"),
    ev.Error(message="RuntimeError: boom"),
    ev.WorkerRestarted(
        robot=1,
        cause="simulator worker died",
        exit_code=-9,
        seconds=1.5,
        pid=42,
        restarts=1,
        t=7,
        resumed="step",
    ),
]


def test_the_catalogue_is_derived_from_the_classes():
    assert list(EVENT_TYPES) == list(EVENT_CLASSES)
    assert {type(s) for s in SAMPLES} == set(EVENT_CLASSES.values())  # a sample for every class
    for name, cls in EVENT_CLASSES.items():
        assert cls.type == name and dataclasses.is_dataclass(cls)
        assert cls.__dataclass_params__.frozen  # type: ignore[attr-defined]  # the dataclass's own record
        assert EVENT_TYPES[name] and not EVENT_TYPES[name].startswith(cls.__name__ + "(")  # a docstring
    with pytest.raises(dataclasses.FrozenInstanceError):
        SAMPLES[0].robot = 3  # type: ignore[misc]  # frozen: the assignment is what is tested
    # condition_end carries one total per counter of thrifty_core.counters
    totals = [f.name for f in ev.ConditionEnd.data_fields() if f.name.startswith("total_")]
    assert totals == [f"total_{k}" for k in COUNTER_NAMES]


def test_docs_data_md_holds_the_generated_event_table():
    text = (ROOT / "docs" / "DATA.md").read_text(encoding="utf-8")
    assert ev.catalogue_markdown() in text, "regenerate the table: thrifty_core.events.catalogue_markdown()"
    for cls in EVENT_CLASSES.values():
        assert f"| `{cls.type}` | `{cls.__name__}` |" in text


def test_the_emitter_takes_event_objects_and_names():
    sink = ListSink()
    em = Emitter(sink, FakeClock(2.0))
    a = em(ev.Reset(robot=1, seed=7))
    b = em("reset", robot=1, seed=8)  # by name: the same class
    assert type(a) is type(b) is ev.Reset and (a.t_mono, a.seed, b.seed) == (2.0, 7, 8)
    assert sink.of_type(ev.Reset) == sink.of_type("reset") == [a, b]
    with pytest.raises(ev.UnknownEventType):
        em("bogus")
    with pytest.raises(TypeError):
        em("reset", robot=1, seed=1, colour="red")  # an unknown field
    with pytest.raises(TypeError):
        em(ev.Reset(seed=1), robot=2)


def test_every_stored_type_decodes_to_its_class(tmp_path):
    from fake_session import small_config

    s = Study.create(tmp_path / "s.sqlite", small_config(2))
    em = Emitter(s.store, FakeClock(5.0))
    arrays = {"obs": np.arange(4.0), "action": np.ones(5)}
    for sample in SAMPLES:
        em(dataclasses.replace(sample, arrays=arrays) if isinstance(sample, ev.RobotAction) else sample)
    stored = list(s.store.iter_events(arrays=True))
    assert [e.type for e in stored] == [x.type for x in SAMPLES]
    for row, sample in zip(stored, SAMPLES):
        typed = row.event
        assert type(typed) is type(sample)
        assert typed.data == row.data  # what is stored is the class's data, nothing else
        assert typed.data == sample.data
        assert (typed.robot, typed.fleet_step, typed.t_mono) == (sample.robot, sample.fleet_step, 5.0)
    # optional fields are left out while None; the others are stored as null
    assert stored[[x.type for x in SAMPLES].index("help_ended")].data["first_action_delay_s"] is None
    assert "why" not in ev.KeyPress(key="w", accepted=True).data
    np.testing.assert_array_equal(stored[7].event.arrays["obs"], np.arange(4.0))
    s.close()


def test_old_field_names_are_read_in_one_place():
    old_start = {"algorithm": "hg", "condition": "HG-DAgger", "condition_index": 2, "fleet_steps": 20}
    start = ev.decode_event("condition_start", {**old_start, "env_args": {"env_name": "X"}})
    assert isinstance(start, ev.ConditionStart)
    assert (start.name, start.planned_steps, start.env_kwargs) == ("HG-DAgger", 20, {"env_name": "X"})
    end = ev.decode_event("condition_end", {"reason": "done", "fleet_steps": 19})
    assert isinstance(end, ev.ConditionEnd) and end.steps == 19
    # today's name wins when a row has both; unknown keys are ignored; a missing field is None
    both = ev.decode_event("condition_end", {"reason": "done", "steps": 5, "fleet_steps": 9, "x": 1})
    assert isinstance(both, ev.ConditionEnd) and both.steps == 5
    bare = ev.decode_event("help_ended", {})
    assert isinstance(bare, ev.HelpEnded) and bare.how is None
    # the fold reads them: planned and run steps of an old fake run
    m = condition_metrics(
        [
            ev.decode_event("condition_start", old_start, t_mono=0.0),
            ev.decode_event("robot_action", {"mode": 0}, robot=0, fleet_step=0, t_mono=1.0),
            ev.decode_event("condition_end", {"reason": "done", "fleet_steps": 19}, t_mono=2.0),
        ]
    )
    assert (m.steps_planned, m.fleet_steps, m.robot_actions, m.total_s) == (20, 19, 1, 2.0)


def _csv(path: Path) -> list[dict[str, str]]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8", newline="") as f:  # type: ignore[operator]  # gzip.open and open take the same arguments here
        return list(csv.DictReader(io.StringIO(f.read())))


def test_an_old_study_file_loads_and_exports_the_same(tmp_path):
    """tests/data/old_study_v3.sqlite.gz was written by the version before the typed events
    (its fake session wrote condition_start condition/condition_index/fleet_steps, condition_end
    fleet_steps, and one condition_start env_args); old_study_v3_export/ is that version's
    export of it. Today's export gives the same rows in every column both have."""
    db = tmp_path / "old.sqlite"
    with gzip.open(DATA / "old_study_v3.sqlite.gz", "rb") as src, open(db, "wb") as dst:
        shutil.copyfileobj(src, dst)
    with StudyStore.open(db, readonly=True) as st:
        rows = list(st.iter_events())
        starts = [r for r in rows if r.type == "condition_start"]
        assert any("fleet_steps" in r.data and "condition" in r.data for r in starts)  # really old names
        for r in starts:
            typed = r.event
            assert isinstance(typed, ev.ConditionStart)
            if "fleet_steps" in r.data:
                assert typed.planned_steps == r.data["fleet_steps"] and typed.name == r.data["condition"]
        (legacy,) = [r.event for r in starts if "env_args" in r.data]
        assert isinstance(legacy, ev.ConditionStart) and legacy.env_kwargs == {
            "env_name": "NutAssemblyRound",
            "from": "env_args",
        }
        assert all(type(r.event).type == r.type for r in rows)
    out = tmp_path / "export"
    export_study(db, out)
    old = DATA / "old_study_v3_export"
    for name in ("participants.csv", "conditions.csv", "steps.csv", "tlx.csv", "events.csv"):
        before = _csv(old / (name + ".gz" if name == "events.csv" else name))
        after = _csv(out / name)
        assert len(after) == len(before) > 0, name
        shared = [c for c in before[0] if c in after[0]]
        assert shared == list(before[0]), (name, set(before[0]) - set(after[0]))  # no column lost
        for b, a in zip(before, after):
            if name == "conditions.csv" and b["gating"] == "human" and b["pairs_found"] == "0":
                # since 2026-12-18 a condition without a Concentration game has no pairs found
                # (empty), where that version wrote 0: the one intended difference
                assert a["pairs_found"] == "", a
                b = {**b, "pairs_found": ""}
            assert {c: a[c] for c in shared} == {c: b[c] for c in shared}, name
