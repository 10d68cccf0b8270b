"""Checkpoints: exact round trips of decisions, safe loading, clear errors on bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from thrifty_core.errors import ThriftyError
from thrifty_core.learning import (
    Agent,
    CheckpointError,
    ClassifierConfig,
    EnsembleConfig,
    QConfig,
    Transitions,
    load_agent,
    read_checkpoint_meta,
    save_agent,
)
from thrifty_core.learning.checkpoint import META_FILE, WEIGHTS_FILE

TINY = dict(
    obs_dim=6,
    act_dim=3,
    ensemble=EnsembleConfig(hidden=(16, 16), epochs=1, steps_per_epoch=80),
    q=QConfig(hidden=(16, 16), steps=80),
    classifier=ClassifierConfig(hidden=(16, 16), steps=80),
)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _agent(name: str) -> Agent:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, size=(200, 6))
    act = np.tanh(obs[:, :3])
    a = Agent(algorithm=name, **TINY)
    a.fit_initial(obs, act)
    if a.spec.uses_risk:
        a.fit_q(Transitions.from_trajectory(obs[:101], act[:100], success=True))
    return a


def _decisions(a: Agent, obs: np.ndarray) -> list:
    out = []
    for i, o in enumerate(obs):
        kw = {"human_wants_control": bool(i % 2)} if a.spec.name == "hgdagger" else {}
        d = a.decide_robot(o, **kw)
        h = a.decide_human(o, d.action + 0.05, **kw)
        out.append((d.ask_help, d.reason, d.action.tobytes(), d.novelty, repr(d.risk), h.cede, h.reason))
    return out


@pytest.mark.parametrize("name", ["thrifty", "lazydagger", "hgdagger"])
def test_round_trip_is_bit_exact(tmp_path: Path, name: str) -> None:
    a = _agent(name)
    probe = np.random.default_rng(1).uniform(-1, 1, size=(40, 6))
    for o in probe[:30]:  # some tuner samples to carry over
        a.decide_robot(o, **({"human_wants_control": False} if name == "hgdagger" else {}))
    a.end_episode()
    save_agent(a, tmp_path / "ck")
    b = load_agent(tmp_path / "ck")
    ea, eb = a.evaluate(probe), b.evaluate(probe)
    for x, y in zip(ea, eb):
        np.testing.assert_array_equal(x, y)  # NaNs (no classifier) compare equal too
    assert b.thresholds == a.thresholds
    assert b.tuner.state_dict() == a.tuner.state_dict()
    assert b.version == a.version and b.config == a.config
    assert _decisions(a, probe) == _decisions(b, probe)
    # the RNG stream continues identically: the next fit gives identical weights
    o, ac = probe, np.tanh(probe[:, :3])
    a.fit_policy(o, ac, steps=10)
    b.fit_policy(o, ac, steps=10)
    np.testing.assert_array_equal(a.evaluate(probe).action, b.evaluate(probe).action)
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == [META_FILE, WEIGHTS_FILE]  # no temp files


def test_files_hold_only_tensors_and_json(tmp_path: Path) -> None:
    a = _agent("safedagger")
    save_agent(a, tmp_path)
    tensors = torch.load(tmp_path / WEIGHTS_FILE, weights_only=True)
    assert isinstance(tensors, dict) and all(isinstance(v, torch.Tensor) for v in tensors.values())
    assert any(k.startswith("classifier.") for k in tensors) and any(
        k.startswith("q.target.") for k in tensors
    )
    meta = read_checkpoint_meta(tmp_path)
    assert meta["config"]["algorithm"] == "safedagger" and meta["format"] == 1
    assert set(meta["versions"]) >= {"torch", "numpy", "thrifty-study"}
    assert meta["tuner"]["thresholds"]["unsafe_discrepancy"] == pytest.approx(0.008 * 3 * 2**2)  # act_dim 3
    # saving again over an existing checkpoint replaces it
    a.set_thresholds(unsafe_prob=0.7)
    save_agent(a, tmp_path)
    assert load_agent(tmp_path).thresholds.unsafe_prob == 0.7


def _saved(tmp_path: Path) -> Path:
    d = tmp_path / "ck"
    save_agent(_agent("thrifty-no-risk"), d)
    return d


def test_missing_checkpoint_parts(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        load_agent(tmp_path / "nope")
    assert issubclass(CheckpointError, ThriftyError)
    d = _saved(tmp_path)
    (d / WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointError, match=f"no {WEIGHTS_FILE}"):
        load_agent(d)
    (d / META_FILE).unlink()
    with pytest.raises(CheckpointError, match=f"no {META_FILE}"):
        load_agent(d)


def test_corrupt_weights_are_detected(tmp_path: Path) -> None:
    d = _saved(tmp_path)
    w = d / WEIGHTS_FILE
    raw = bytearray(w.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    w.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="does not match"):
        load_agent(d)
    w.write_bytes(b"")
    with pytest.raises(CheckpointError, match="does not match"):
        load_agent(d)


def test_bad_json_and_inconsistent_meta(tmp_path: Path) -> None:
    d = _saved(tmp_path)
    m = d / META_FILE
    good = m.read_text()
    m.write_text(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_agent(d)
    meta = json.loads(good)
    meta["format"] = 99
    m.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format 99"):
        load_agent(d)
    meta = json.loads(good)
    meta["config"]["ensemble"]["hidden"] = [32, 32]  # weights no longer fit the config
    m.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="inconsistent"):
        load_agent(d)
    meta = json.loads(good)
    meta["config"]["algorithm"] = "nonsense"
    m.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="nonsense"):
        load_agent(d)
    m.write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="JSON object"):
        load_agent(d)


def test_weights_that_are_not_a_tensor_dict(tmp_path: Path) -> None:
    import hashlib

    d = _saved(tmp_path)
    torch.save([torch.zeros(2)], d / WEIGHTS_FILE)
    meta = json.loads((d / META_FILE).read_text())
    meta["weights_sha256"] = hashlib.sha256((d / WEIGHTS_FILE).read_bytes()).hexdigest()
    (d / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="dict of named tensors"):
        load_agent(d)
