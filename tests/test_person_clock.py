"""The person model (study.person), the virtual clock (thrifty_core.fleet.clock), the study's
pace, and `simulate --clock virtual` against real time (issue 16)."""

from __future__ import annotations

import csv
import math
import os
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from study.config import config_from_dict
from study.person import DEFAULT_PARAMS, TIMES, CardMemory, PersonError, PersonModel, PersonParams
from thrifty_core.errors import ThriftyError
from thrifty_core.fleet.clock import VirtualClock, make_clock

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402 - after the sys.path set-up above
from hypothesis import strategies as st  # noqa: E402 - after the sys.path set-up above

CACHE = Path(os.environ.get("THRIFTY_TEST_CACHE", Path(tempfile.gettempdir()) / "thrifty-test-cache"))


# ----------------------------------------------------------------------------- virtual clock
def _thread(clock: VirtualClock, delays: list[float], log: list[tuple[str, float]], name: str):
    started = threading.Event()

    def run() -> None:
        clock.attach()
        started.set()
        try:
            for d in delays:
                clock.sleep(d)
                log.append((name, clock.monotonic()))
        finally:
            clock.detach()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    started.wait(5)
    return t


def test_virtual_clock_jumps_to_each_deadline_in_order() -> None:
    clock = VirtualClock(start=0.0, wall_offset=1000.0)
    log: list[tuple[str, float]] = []
    clock.attach()  # hold time still until both threads are attached
    a = _thread(clock, [1.0, 1.0], log, "a")
    b = _thread(clock, [0.3, 0.3, 0.3], log, "b")
    clock.detach()
    a.join(10)
    b.join(10)
    assert [n for n, _ in log] == ["b", "b", "b", "a", "a"]
    assert [round(t, 9) for _, t in log] == [0.3, 0.6, 0.9, 1.0, 2.0]
    assert clock.wall() == pytest.approx(1002.0)


def test_virtual_time_waits_for_a_running_thread_and_wake_ends_a_wait() -> None:
    clock = VirtualClock()
    log: list[tuple[str, float]] = []
    clock.attach()  # this thread "computes": time may not move
    t = _thread(clock, [0.5], log, "a")
    time.sleep(0.3)  # real time passes; virtual time must not
    assert clock.monotonic() == 0.0 and log == []
    clock.sleep(0.2)  # now this thread waits too: time jumps to its deadline (the earlier one)
    assert clock.monotonic() == pytest.approx(0.2) and log == []
    clock.detach()
    t.join(10)
    assert log == [("a", pytest.approx(0.5))]

    woken: list[bool] = []
    ident: list[int] = []

    def waiter() -> None:
        clock.attach()
        ident.append(threading.get_ident())
        woken.append(clock.wait(None))  # only a wake() ends this wait
        clock.detach()

    clock.attach()
    w = threading.Thread(target=waiter, daemon=True)
    w.start()
    while not ident:
        time.sleep(0.01)
    clock.wake(ident[0])
    clock.detach()
    w.join(10)
    assert woken == [True]
    with pytest.raises(ValueError, match="'real' or 'virtual'"):
        make_clock("fast")


# ----------------------------------------------------------------------------- the person model
def test_defaults_and_per_participant_draws() -> None:
    p = DEFAULT_PARAMS
    assert (p.chime_reaction_s, p.first_key_s, p.key_interval_s, p.flip_interval_s) == (
        0.64,
        1.35,
        0.28,
        1.30,
    )
    assert (p.memory, p.memory_capacity, p.takeover_patience, p.handback_patience) == (0.8, 4, 3, 5)
    model = PersonModel()
    assert model.draw(3, seed=7) == model.draw(3, seed=7)  # seeded: the same participant every run
    draws = [model.draw(i, seed=7) for i in range(801)]
    assert len({d.key_interval_s for d in draws}) == 801 and len({d.seed for d in draws}) > 790
    for name in TIMES:  # the population median is the default (lognormal around it)
        med = float(np.median([getattr(d, name) for d in draws]))
        assert med == pytest.approx(getattr(p, name), rel=0.06), name
    mem = [d.memory for d in draws]
    assert min(mem) >= 0 and max(mem) <= 1 and float(np.mean(mem)) == pytest.approx(0.8, abs=0.02)
    same = PersonModel(spread=0.0, memory_sd=0.0).draw(5)
    assert replace(same, seed=0) == p  # no spread: everyone is the default person


@pytest.mark.parametrize(
    "bad",
    [
        {"chime_reaction_s": -0.1},
        {"key_interval_s": math.nan},
        {"first_key_s": math.inf},
        {"flip_interval_s": 61.0},
        {"memory": 1.5},
        {"memory": -0.01},
        {"memory_capacity": -1},
        {"takeover_patience": 0},
        {"trial_sigma": -1.0},
        {"glance_s": "fast"},
        {"tlx_value": 101},
    ],
)
def test_out_of_range_person_parameters_are_refused(bad) -> None:
    with pytest.raises(PersonError, match="person parameter") as e:
        PersonParams(**bad)
    assert isinstance(e.value, ThriftyError)


def test_card_memory_holds_at_most_its_capacity() -> None:
    m = CardMemory(1.0, np.random.default_rng(0), capacity=2)
    for card, face in [(0, "a"), (1, "b"), (2, "c")]:
        m.saw(card, face)
    assert dict(m.known) == {1: "b", 2: "c"}  # the oldest face is forgotten
    none = CardMemory(1.0, np.random.default_rng(0), capacity=0)
    none.saw(0, "a")
    assert not none.known


# ----------------------------------------------------------------------------- pace in the config
def test_pace_key_in_the_study_config() -> None:
    base = {"study": {"name": "p"}, "conditions": [{"algorithm": "thrifty"}]}
    assert config_from_dict(base).pace_s is None  # real time
    cfg = config_from_dict({**base, "study": {"name": "p", "pace_s": 1.75}})
    assert cfg.pace_s == 1.75 and cfg.to_dict()["study"]["pace_s"] == 1.75
    assert config_from_dict(cfg.to_dict()) == cfg
    assert "pace_s" not in config_from_dict(base).to_dict()["study"]
    for bad in (0, -1.0, math.nan, math.inf, "1.75", True, 61):
        with pytest.raises(ThriftyError, match="study.pace_s"):
            config_from_dict({**base, "study": {"name": "p", "pace_s": bad}})


# ----------------------------------------------------------------------------- bad input, CLI
def _one_error_line(capsys, argv: list[str], root: Path) -> str:
    before = sorted(p.name for p in root.iterdir())
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 2, (argv, out, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("thrifty-study: error: "), err
    assert sorted(p.name for p in root.iterdir()) == before, "something was created"
    return lines[0]


def test_bad_simulate_input_one_line_exit_2_nothing_created(tmp_path, capsys) -> None:
    db = str(tmp_path / "new" / "s.db")
    sim = ["simulate", "--study", db, "--cache", str(tmp_path / "cache")]
    assert "--clock must be real or virtual" in _one_error_line(capsys, [*sim, "--clock", "fast"], tmp_path)
    assert "speed must be > 0" in _one_error_line(
        capsys, [*sim, "--clock", "virtual", "--speed", "0"], tmp_path
    )
    assert "memory" in _one_error_line(capsys, [*sim, "--memory", "1.5"], tmp_path)
    assert "key_interval_s" in _one_error_line(capsys, [*sim, "--key-interval-s", "-1"], tmp_path)
    assert "chime_reaction_s" in _one_error_line(capsys, [*sim, "--chime-reaction-s", "nan"], tmp_path)
    assert "spread" in _one_error_line(capsys, [*sim, "--spread", "-0.5"], tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text('[study]\nname = "x"\npace_s = 0\n[[conditions]]\nalgorithm = "thrifty"\n')
    before = bad.read_text()
    line = _one_error_line(capsys, ["study", "create", "--study", db, "--config", str(bad)], tmp_path)
    assert "study.pace_s" in line and bad.read_text() == before


BAD_NUMBERS = st.one_of(
    st.floats(max_value=-1e-6, allow_nan=False, allow_infinity=True),
    st.just(math.nan),
    st.just(math.inf),
)


@settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    case=st.one_of(
        st.tuples(
            st.just("clock"),
            st.text(max_size=10).filter(lambda s: s not in ("real", "virtual") and s[:1] != "-"),
        ),
        st.tuples(
            st.sampled_from(
                ["chime-reaction-s", "first-key-s", "key-interval-s", "flip-interval-s", "spread"]
            ),
            BAD_NUMBERS.map(repr),
        ),
        st.tuples(
            st.just("memory"),
            st.one_of(st.floats(min_value=1.0001, allow_nan=False), BAD_NUMBERS).map(repr),
        ),
        st.tuples(
            st.just("pace_s"), st.one_of(st.floats(max_value=0.0), st.just(math.nan), st.just(math.inf))
        ),
    )
)
def test_property_bad_clock_person_or_pace_exit_2_nothing_created(tmp_path_factory, capsys, case) -> None:
    root = tmp_path_factory.mktemp("bad")
    flag, value = case
    db = str(root / "sub" / "s.db")
    if flag == "pace_s":
        cfg = root / "c.toml"
        v = "nan" if math.isnan(value) else ("inf" if math.isinf(value) else repr(value))
        cfg.write_text(f'[study]\nname = "x"\npace_s = {v}\n[[conditions]]\nalgorithm = "thrifty"\n')
        argv = ["study", "create", "--study", db, "--config", str(cfg)]
    else:
        argv = ["simulate", "--study", db, "--cache", str(root / "cache"), f"--{flag}", value]
    _one_error_line(capsys, argv, root)


# ----------------------------------------------------------------------------- both clocks
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}


def _one_condition(tmp_path: Path, clock: str) -> tuple[dict[str, str], float]:
    from app.prepare import PrepareConfig
    from app.simulate import simulate_study
    from study.export import export_study
    from study.protocol import Study

    raw = {
        "study": {"name": f"clock-{clock}", "pace_s": 1.0},
        "defaults": {"fleet_steps": 16, "robots": 2},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
            "robots": 2,
        },
        "conditions": [{"name": "ThriftyDAgger", "algorithm": "thrifty"}],
    }
    db = tmp_path / f"{clock}.db"
    Study.create(db, config_from_dict(raw)).close()
    # a deterministic person (no spread, no per-event noise) whose delays are long against a
    # human step's compute time; every robot asks at every step and cedes after one key
    person = PersonModel(
        median=replace(
            DEFAULT_PARAMS, chime_reaction_s=0.5, first_key_s=2.0, key_interval_s=0.5, trial_sigma=0.0
        ),
        spread=0.0,
        memory_sd=0.0,
    )
    t0 = time.monotonic()
    res = simulate_study(
        db,
        1,
        speed=1.0,
        clock=clock,
        cache=CACHE,
        prepare_config=PrepareConfig(demos=2, q_rollouts=1, policy_steps=60, q_steps=60, workers=1),
        person_model=person,
        robots=2,
        log=lambda m: None,
        threshold_overrides={"thrifty": ALWAYS_ASK_CEDE},
    )
    seconds = time.monotonic() - t0
    assert res.person_errors == [] and res.clock == clock
    out = export_study(db, tmp_path / f"{clock}-export")
    (row,) = list(csv.DictReader((out / "conditions.csv").open()))
    from study.report import write_report

    text = (write_report(db, tmp_path / f"{clock}-report") / "report.md").read_text()
    assert f"Pace: 1 s per fleet step (the paper's setup: about 1.75 s); clock: {clock}" in text
    return row, seconds


def test_one_condition_on_the_virtual_clock_agrees_with_real_time(tmp_path) -> None:
    """The same small condition (16 fleet steps at a pace of 1.0 s; every robot asks at every
    step and cedes after one key; a person who needs 2.0 s from a robot being served to its
    key) on both clocks. Virtual: the condition lasts exactly 16 x 1.0 s and each intervention
    2.0 s. Real: at least 16 s (paced; a loaded machine runs slower, recorded as the real-time
    factor), and each intervention 2.0 s plus the simulator's compute time for the key's step
    (~0.05 s on an idle core, up to ~1.5 s seen with 9 processes on 2 cores), which the virtual
    clock counts as zero. Stated tolerance: interventions and human actions per fleet step
    within 40% (real can only be lower: compute adds time) and the share of the condition under
    human control within 15%."""
    virtual, _ = _one_condition(tmp_path, "virtual")
    real, _ = _one_condition(tmp_path, "real")
    assert virtual["clock"] == "virtual" and real["clock"] == "real"
    assert float(virtual["pace_s"]) == float(real["pace_s"]) == 1.0
    assert float(virtual["nominal_step_s"]) == float(real["nominal_step_s"]) == pytest.approx(1.0)
    assert float(virtual["total_s"]) == pytest.approx(16.0, abs=1e-6)
    assert float(virtual["realtime_factor"]) == pytest.approx(1.0)
    assert float(real["total_s"]) >= 16.0 - 0.1 and float(real["realtime_factor"]) > 0
    # the first intervention takes 2.5 s (chime + first key), each next one 2.0 s: 7 in 16 s
    assert int(virtual["interventions"]) == 8 and int(virtual["human_actions"]) == 7, virtual
    for k in ("interventions", "human_actions"):
        v, r = int(virtual[k]) / int(virtual["fleet_steps"]), int(real[k]) / int(real["fleet_steps"])
        assert v * 0.6 <= r <= v * 1.05, (k, virtual, real)
    share_v = float(virtual["human_teleop_s"]) / float(virtual["total_s"])
    share_r = float(real["human_teleop_s"]) / float(real["total_s"])
    assert share_r == pytest.approx(share_v, rel=0.15), (virtual, real)
