"""Ensemble policy: novelty, fitting, bootstrap per member, batched vs loop variant."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from thrifty_core.learning import EnsembleConfig, EnsemblePolicy, LearningError, LoopEnsemble


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # the app trains with 1 thread next to the simulator; oversubscribing 2 shared cores is slow
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


SMALL = EnsembleConfig(hidden=(64, 64), epochs=1, steps_per_epoch=500, batch_size=100)


def _target(x: np.ndarray) -> np.ndarray:
    return np.stack(
        [0.6 * np.sin(2 * x[:, 0]), 0.5 * x[:, 1] * x[:, 2], 0.7 * x[:, 3], -0.4 * x[:, 0] + 0.3 * x[:, 1]], 1
    )


def test_novelty_zero_for_identical_members_and_positive_for_different() -> None:
    rng = np.random.default_rng(0)
    pol = EnsemblePolicy(6, 3, EnsembleConfig(hidden=(16, 16)), rng)
    obs = rng.standard_normal((40, 6))
    # freshly initialized members differ
    assert np.all(np.asarray(pol.novelty(obs)) > 1e-5)
    with torch.no_grad():
        for p in list(pol.net.weights) + list(pol.net.biases):
            p[:] = p[0:1].clone()
    pol.invalidate_cache()
    nov = np.asarray(pol.novelty(obs))
    assert nov.shape == (40,)
    assert np.max(nov) < 1e-12
    # perturb one member: novelty becomes positive and equals the population variance formula
    with torch.no_grad():
        pol.net.biases[-1][2] += 0.3
    pol.invalidate_cache()
    m = pol.members(obs).astype(np.float64)
    expected = m.var(axis=0).mean(axis=-1)  # np.var is the population variance (ddof=0)
    nov = np.asarray(pol.novelty(obs))
    assert np.all(nov > 1e-4)
    np.testing.assert_allclose(nov, expected, rtol=1e-9, atol=1e-12)
    # the action is the members' mean; single observations give a vector and a float
    np.testing.assert_allclose(pol.act(obs), m.mean(axis=0), rtol=1e-12)
    a1, n1 = pol.act_and_novelty(obs[3])
    assert a1.shape == (3,) and isinstance(n1, float)
    np.testing.assert_allclose(a1, m.mean(axis=0)[3], atol=1e-6)  # float32: single vs batch


def test_ensemble_fits_a_known_function() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, size=(2000, 4))
    y = _target(x)
    pol = EnsemblePolicy(4, 4, SMALL, rng)
    rep = pol.fit(x, y, rng)
    xt = rng.uniform(-1, 1, size=(1000, 4))
    yt = _target(xt)
    mse = float(np.mean(np.sum((pol.act(xt) - yt) ** 2, axis=1)))
    baseline = float(np.mean(np.sum((yt - yt.mean(0)) ** 2, axis=1)))
    assert baseline > 0.3
    assert mse < 0.01, f"test MSE {mse:.4f} (baseline {baseline:.3f})"
    assert rep.steps == 500 and len(rep.train_loss) == 1
    assert pol.fitted
    # in-distribution novelty is small compared with far away inputs
    far = rng.uniform(4, 6, size=(200, 4))
    assert np.median(pol.novelty(far)) > 10 * np.median(pol.novelty(xt))


def test_each_member_trains_on_its_own_bootstrap_resample() -> None:
    # One-hot inputs with random +-0.5 labels: a member can only fit the rows it saw.
    n = 24
    rng = np.random.default_rng(2)
    x = np.eye(n)
    y = rng.choice([-0.5, 0.5], size=(n, 1))
    pol = EnsemblePolicy(
        n, 1, EnsembleConfig(hidden=(64, 64), epochs=1, steps_per_epoch=400, batch_size=24), rng
    )
    pol.fit(x, y, rng)
    boot = pol.last_bootstrap
    assert boot.shape == (5, n)
    bags = [frozenset(b.tolist()) for b in boot]
    assert len(set(bags)) == 5, "members got identical resamples"
    for b in boot:  # a resample with replacement repeats rows and misses some
        assert 0.4 * n < len(set(b.tolist())) < n
    m = pol.members(x)[:, :, 0]  # (K, n)
    for k in range(5):
        inbag = np.array(sorted(bags[k]))
        oob = np.array(sorted(set(range(n)) - bags[k]))
        err_in = np.mean(np.abs(m[k, inbag] - y[inbag, 0]))
        err_oob = np.mean(np.abs(m[k, oob] - y[oob, 0]))
        assert err_in < 0.1, f"member {k} did not fit its own rows ({err_in:.3f})"
        assert err_oob > 0.25, f"member {k} fits rows outside its resample ({err_oob:.3f})"


def test_loop_variant_fits_like_the_batched_one() -> None:
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(1000, 4))
    y = _target(x)
    cfg = EnsembleConfig(n_members=3, hidden=(32, 32), epochs=1, steps_per_epoch=400)
    b = EnsemblePolicy(4, 4, cfg, rng)
    b.fit(x, y, rng)
    loop = LoopEnsemble(4, 4, cfg, seed=0)
    loop.fit(x, y, rng)
    xt = rng.uniform(-1, 1, size=(500, 4))
    mse_b = float(np.mean(np.sum((b.act(xt) - _target(xt)) ** 2, 1)))
    mse_l = float(np.mean(np.sum((loop.act(xt) - _target(xt)) ** 2, 1)))
    assert mse_b < 0.03 and mse_l < 0.03
    assert 0.33 < mse_b / mse_l < 3.0
    assert loop.members(xt).shape == (3, 500, 4)


@pytest.mark.parametrize(
    "obs, act, msg",
    [
        (np.zeros((5, 3)), np.zeros((5, 2)), "shape"),
        (np.zeros((5, 4)), np.zeros((4, 2)), "5 observations but 4"),
        (np.zeros((0, 4)), np.zeros((0, 2)), "empty"),
        (np.full((5, 4), np.nan), np.zeros((5, 2)), "NaN"),
    ],
)
def test_bad_training_data_is_rejected(obs: np.ndarray, act: np.ndarray, msg: str) -> None:
    pol = EnsemblePolicy(4, 2, EnsembleConfig(hidden=(8,)))
    with pytest.raises(LearningError, match=msg):
        pol.fit(obs, act, np.random.default_rng(0), steps=1)
    with pytest.raises(LearningError, match="shape"):
        pol.act(np.zeros(3))


def test_bad_config_is_rejected() -> None:
    with pytest.raises(LearningError, match="n_members"):
        EnsembleConfig(n_members=0)
    with pytest.raises(LearningError, match="lr"):
        EnsembleConfig(lr=0.0)
