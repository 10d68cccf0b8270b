"""Gating: a truth table per algorithm (every branch), errors, and the simulated human."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from thrifty_core.errors import ThriftyError, UnknownNameError
from thrifty_core.learning import (
    ALGORITHM_NAMES,
    HUMAN,
    REASONS,
    ROBOT,
    GateSignals,
    LearningError,
    Thresholds,
    get_algorithm,
    make_gate,
    scaled_discrepancy_threshold,
)
from thrifty_core.simulated_human import SimulatedHuman, SimulatedHumanConfig, SimulatedHumanError

TH = Thresholds(
    delta_h=0.1, delta_r=0.2, beta_h=0.5, beta_r=0.3, unsafe_discrepancy=0.16, lazy_cede_discrepancy=0.04
)
# values just above / below each threshold (and exactly at it: strict comparisons)
NOV = {"hi": 0.1001, "at": 0.1, "lo": 0.05}
RISK_H = {"hi": 0.51, "at": 0.5, "lo": 0.4}


def test_algorithm_names_and_unknown_name() -> None:
    assert ALGORITHM_NAMES == (
        "thrifty",
        "thrifty-no-novelty",
        "thrifty-no-risk",
        "safedagger",
        "lazydagger",
        "hgdagger",
        "bc",
    )
    with pytest.raises(UnknownNameError) as exc:
        make_gate("thriftydagger")
    msg = str(exc.value)
    assert "'thriftydagger'" in msg
    for name in ALGORITHM_NAMES:
        assert name in msg
    assert isinstance(exc.value, ThriftyError)
    with pytest.raises(UnknownNameError):
        get_algorithm("")


@pytest.mark.parametrize("nov_key, risk_key", list(itertools.product(NOV, RISK_H)))
def test_thrifty_robot_mode_truth_table(nov_key: str, risk_key: str) -> None:
    nov, risk = NOV[nov_key], RISK_H[risk_key]
    s = GateSignals(novelty=nov, risk=risk)
    nov_hit, risk_hit = nov_key == "hi", risk_key == "hi"
    full = make_gate("thrifty").decide(ROBOT, s, TH)
    if nov_hit:
        assert full == (HUMAN, "novelty")  # novelty is checked first
    elif risk_hit:
        assert full == (HUMAN, "risk")
    else:
        assert full == (ROBOT, "ok")
    no_nov = make_gate("thrifty-no-novelty").decide(ROBOT, s, TH)
    assert no_nov == ((HUMAN, "risk") if risk_hit else (ROBOT, "ok"))
    no_risk = make_gate("thrifty-no-risk").decide(ROBOT, s, TH)
    assert no_risk == ((HUMAN, "novelty") if nov_hit else (ROBOT, "ok"))


@pytest.mark.parametrize("disc, risk", list(itertools.product([0.1, 0.2, 0.3], [0.2, 0.3, 0.4])))
def test_thrifty_human_mode_truth_table(disc: float, risk: float) -> None:
    s = GateSignals(novelty=0.0, risk=risk, discrepancy=disc)
    disc_ok, risk_ok = disc < 0.2, risk < 0.3
    full = make_gate("thrifty").decide(HUMAN, s, TH)
    assert full == ((ROBOT, "cede") if disc_ok and risk_ok else (HUMAN, "hold"))
    assert make_gate("thrifty-no-novelty").decide(HUMAN, s, TH) == (
        (ROBOT, "cede") if risk_ok else (HUMAN, "hold")
    )
    assert make_gate("thrifty-no-risk").decide(HUMAN, s, TH) == (
        (ROBOT, "cede") if disc_ok else (HUMAN, "hold")
    )


def test_ablations_do_not_need_the_dropped_signal() -> None:
    # -Risk never looks at risk (it may be missing); -Novelty never looks at novelty/discrepancy
    assert make_gate("thrifty-no-risk").decide(ROBOT, GateSignals(novelty=0.0), TH) == (ROBOT, "ok")
    assert make_gate("thrifty-no-risk").decide(HUMAN, GateSignals(discrepancy=0.0), TH) == (ROBOT, "cede")
    assert make_gate("thrifty-no-novelty").decide(ROBOT, GateSignals(risk=0.0), TH) == (ROBOT, "ok")
    assert make_gate("thrifty-no-novelty").decide(HUMAN, GateSignals(risk=0.0), TH) == (ROBOT, "cede")
    # but the full gate needs all of them
    with pytest.raises(LearningError, match="risk"):
        make_gate("thrifty").decide(ROBOT, GateSignals(novelty=0.0), TH)
    with pytest.raises(LearningError, match="discrepancy"):
        make_gate("thrifty").decide(HUMAN, GateSignals(novelty=0.0, risk=0.0), TH)
    with pytest.raises(LearningError, match="novelty"):
        make_gate("thrifty").decide(ROBOT, GateSignals(novelty=math.nan, risk=0.0), TH)


def test_unset_threshold_is_an_error() -> None:
    with pytest.raises(LearningError, match="delta_h"):
        make_gate("thrifty").decide(ROBOT, GateSignals(novelty=0.0, risk=0.0), Thresholds())
    with pytest.raises(LearningError, match="lazy_cede_discrepancy"):
        make_gate("lazydagger").decide(HUMAN, GateSignals(unsafe=True, discrepancy=0.0), Thresholds())
    with pytest.raises(LearningError, match="mode"):
        make_gate("bc").decide("autonomous", GateSignals(), TH)


@pytest.mark.parametrize("unsafe", [True, False])
def test_safedagger_truth_table(unsafe: bool) -> None:
    g = make_gate("safedagger")
    s = GateSignals(unsafe=unsafe, discrepancy=0.0, novelty=99.0, risk=1.0)
    assert g.decide(ROBOT, s, TH) == ((HUMAN, "unsafe") if unsafe else (ROBOT, "ok"))
    # hands back as soon as the classifier says safe, whatever the true discrepancy
    assert g.decide(HUMAN, GateSignals(unsafe=unsafe, discrepancy=99.0), TH) == (
        (HUMAN, "hold") if unsafe else (ROBOT, "safe")
    )
    with pytest.raises(LearningError, match="unsafe"):
        g.decide(ROBOT, GateSignals(novelty=1.0), TH)


@pytest.mark.parametrize("unsafe, disc", list(itertools.product([True, False], [0.01, 0.04, 0.1])))
def test_lazydagger_truth_table(unsafe: bool, disc: float) -> None:
    g = make_gate("lazydagger")
    assert g.decide(ROBOT, GateSignals(unsafe=unsafe), TH) == ((HUMAN, "unsafe") if unsafe else (ROBOT, "ok"))
    # in human mode only the TRUE discrepancy counts, not the classifier
    assert g.decide(HUMAN, GateSignals(unsafe=unsafe, discrepancy=disc), TH) == (
        (ROBOT, "cede") if disc < 0.04 else (HUMAN, "hold")
    )


@pytest.mark.parametrize("wants", [True, False])
def test_hgdagger_truth_table(wants: bool) -> None:
    g = make_gate("hgdagger")
    s = GateSignals(human_wants_control=wants, novelty=99.0, risk=1.0, unsafe=True)
    assert g.decide(ROBOT, s, TH) == ((HUMAN, "human") if wants else (ROBOT, "ok"))
    assert g.decide(HUMAN, s, TH) == ((HUMAN, "hold") if wants else (ROBOT, "handback"))
    with pytest.raises(LearningError, match="human_wants_control"):
        g.decide(ROBOT, GateSignals(), TH)


def test_bc_never_asks() -> None:
    g = make_gate("bc")
    for s in (GateSignals(), GateSignals(novelty=99.0, risk=1.0, unsafe=True, human_wants_control=True)):
        assert g.decide(ROBOT, s, TH) == (ROBOT, "ok")
        assert g.decide(HUMAN, s, TH) == (ROBOT, "cede")


def test_reasons_are_from_the_documented_set() -> None:
    seen = set()
    sigs = [
        GateSignals(novelty=n, risk=r, unsafe=u, discrepancy=d, human_wants_control=w)
        for n in (0.0, 1.0)
        for r in (0.0, 1.0)
        for u in (False, True)
        for d in (0.0, 1.0)
        for w in (False, True)
    ]
    for name in ALGORITHM_NAMES:
        g = make_gate(name)
        for mode in (ROBOT, HUMAN):
            for s in sigs:
                d = g.decide(mode, s, TH)
                assert d.mode in (ROBOT, HUMAN) and d.reason in REASONS
                seen.add(d.reason)
    assert seen == set(REASONS)


def test_algorithm_specs() -> None:
    lazy = get_algorithm("lazydagger")
    assert lazy.discrepancy_beta_h == 0.015 and lazy.lazy_beta_r_ratio == 0.25
    assert lazy.supervisor_noise_var == 0.02 and lazy.supervisor_noise_std == pytest.approx(math.sqrt(0.02))
    assert get_algorithm("safedagger").discrepancy_beta_h == 0.008
    assert get_algorithm("safedagger").supervisor_noise_var == 0.0
    assert not get_algorithm("hgdagger").robot_gated
    assert not get_algorithm("bc").learns_online
    assert get_algorithm("thrifty-no-risk").uses_novelty and not get_algorithm("thrifty-no-risk").uses_risk
    # 0.008 * sum((high - low)^2) over a 5-D [-1, 1] box = 0.008 * 5 * 4
    assert scaled_discrepancy_threshold(0.008, 5) == pytest.approx(0.16)
    assert scaled_discrepancy_threshold(0.015, 5) == pytest.approx(0.3)
    assert scaled_discrepancy_threshold(0.008, 5, scale=False) == 0.008


def test_thresholds_json_round_trip() -> None:
    d = TH.to_dict()
    assert Thresholds.from_dict(d) == TH
    unset = Thresholds().to_dict()
    assert unset["delta_h"] is None
    assert math.isnan(Thresholds.from_dict(unset).delta_h)
    with pytest.raises(LearningError, match="unknown threshold"):
        Thresholds.from_dict({"delta": 1.0})


# ---- simulated human -------------------------------------------------------------------


def _run_sim(sim: SimulatedHuman, discrepancies: list[float]) -> list[str]:
    """Drive the simulated human + HG gate; return the mode before each step."""
    gate = make_gate("hgdagger")
    mode = ROBOT
    modes = []
    for d in discrepancies:
        modes.append(mode)
        a_r = np.zeros(5)
        a_e = np.array([math.sqrt(d), 0, 0, 0, 0])
        wants = sim.wants_control(a_e, a_r, human_in_control=(mode == HUMAN))
        mode = gate.decide(mode, GateSignals(human_wants_control=wants), TH).mode
    return modes


def test_simulated_human_takes_over_after_consecutive_disagreement() -> None:
    sim = SimulatedHuman()  # takeover: > 0.5 for 3 steps; handback: < 0.2 for 5 steps
    c = sim.config
    assert (c.takeover_threshold, c.takeover_patience, c.handback_threshold, c.handback_patience) == (
        0.5,
        3,
        0.2,
        5,
    )
    # two bad steps, one good one, then three bad ones: takes over on the 3rd consecutive bad step
    seq = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0] + [0.0] * 4 + [0.3] + [0.0] * 5 + [0.0]
    modes = _run_sim(sim, seq)
    assert modes[:6] == [ROBOT] * 6
    # from the decision at step 5 on the human is in control; 4 agreeing steps, one 0.3
    # (not < 0.2) restarts the streak, 5 agreeing steps (11..15) -> hand back after step 15
    assert modes[6:16] == [HUMAN] * 10
    assert modes[16] == ROBOT


def test_simulated_human_boundaries_and_reset() -> None:
    sim = SimulatedHuman(
        SimulatedHumanConfig(
            takeover_threshold=0.5, takeover_patience=2, handback_threshold=0.2, handback_patience=1
        )
    )
    z = np.zeros(5)
    at = np.array([0.5, 0.5, 0, 0, 0])  # ||at||^2 == 0.5 exactly
    # exactly at the threshold is not "strong disagreement"
    assert not sim.wants_control(at, z, False) and not sim.wants_control(at, z, False)
    big = np.ones(5)
    assert not sim.wants_control(big, z, False)
    sim.reset()  # the streak is forgotten
    assert not sim.wants_control(big, z, False)
    assert sim.wants_control(big, z, False)
    # in control: one agreeing step (patience 1) hands back; disagreement keeps control
    assert sim.wants_control(big, z, True)
    assert not sim.wants_control(z, z, True)
    with pytest.raises(SimulatedHumanError):
        sim.wants_control(np.full(5, np.nan), z, False)
    with pytest.raises(SimulatedHumanError):
        SimulatedHumanConfig(takeover_patience=0)
    with pytest.raises(SimulatedHumanError):
        SimulatedHumanConfig(takeover_threshold=-0.1)
    assert issubclass(SimulatedHumanError, ThriftyError)


def test_simulated_human_imports_no_torch() -> None:
    import subprocess
    import sys

    code = "import sys, thrifty_core.simulated_human; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
