"""The robot policy pi_r: an ensemble of K MLPs, each fit to its own bootstrap resample of D_h.

All K members live in one :class:`~thrifty_core.learning._nets.BatchedMLP` (weights of shape
(K, in, out)) and train with ONE Adam optimizer. Adam's update is element-wise, so one
optimizer over the stacked tensors is exactly K independent Adams with the same settings; the
loss is the sum of the members' losses, so each member's gradient is its own loss's gradient.

- ``act(obs)``: mean of the members' outputs (tanh, so in [-1, 1]).
- ``novelty(obs)``: mean over action dims of the population variance across members.

Loss per member: mean over the batch of the squared error summed over action dims (the
authors' code). :class:`LoopEnsemble` trains K separate ``nn.Sequential`` nets one after
the other, as the authors' code did; it exists only for the benchmark and the tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from thrifty_core.learning._config import ProgressFn, call_progress, check_positive_int, check_range
from thrifty_core.learning._nets import BatchedMLP, NumpyMLP, as_obs_batch, check_pairs, make_adam
from thrifty_core.learning.errors import NotFittedError


@dataclass(frozen=True)
class EnsembleConfig:
    """Paper defaults (appendix 7.2.1): K=5, 2x256 ReLU, tanh, Adam 1e-3, batch 100, 5x500 steps."""

    n_members: int = 5
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    batch_size: int = 100
    epochs: int = 5
    steps_per_epoch: int = 500
    # False: every member samples batches from the whole dataset (for ablations/tests only).
    bootstrap: bool = True
    progress_every: int = 50

    def __post_init__(self) -> None:
        for name in ("n_members", "batch_size", "epochs", "steps_per_epoch", "progress_every"):
            check_positive_int(f"ensemble.{name}", getattr(self, name))
        object.__setattr__(self, "hidden", tuple(self.hidden))
        for h in self.hidden:
            check_positive_int("ensemble.hidden sizes", h)
        check_range("ensemble.lr", self.lr, 0.0, 1.0, lo_open=True)

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch


@dataclass
class FitReport:
    """What a training call did: steps run, mean training loss per epoch, optional validation."""

    steps: int
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    extra: dict[str, float] = field(default_factory=dict)


def bootstrap_indices(n: int, n_members: int, rng: np.random.Generator) -> np.ndarray:
    """(K, n) row indices: member k's resample of ``n`` rows drawn with replacement."""
    return rng.integers(0, n, size=(n_members, n))


class EnsemblePolicy:
    """K-member bootstrap ensemble trained as one batched network."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: EnsembleConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        check_positive_int("obs_dim", obs_dim)
        check_positive_int("act_dim", act_dim)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.config = config or EnsembleConfig()
        self.net = BatchedMLP(
            self.config.n_members, (self.obs_dim, *self.config.hidden, self.act_dim), "relu", "tanh", rng
        )
        self.fitted = False
        self.last_bootstrap: np.ndarray | None = None
        self._snap: NumpyMLP | None = None

    # ---- training -------------------------------------------------------------------------
    def fit(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        rng: np.random.Generator,
        *,
        steps: int | None = None,
        reinit: bool = True,
        progress: ProgressFn | None = None,
        val_obs: np.ndarray | None = None,
        val_act: np.ndarray | None = None,
    ) -> FitReport:
        """Train all members on (obs, act). ``reinit`` starts from fresh weights (the authors
        retrained from scratch every iteration). Returns per-epoch mean losses."""
        o, a = check_pairs(obs, act, self.obs_dim, self.act_dim, "policy training data")
        cfg = self.config
        total = cfg.total_steps if steps is None else int(steps)
        check_positive_int("steps", total)
        if reinit:
            self.net.reset_parameters(rng)
        n, k, bsz = o.shape[0], cfg.n_members, cfg.batch_size
        boot = bootstrap_indices(n, k, rng) if cfg.bootstrap else np.tile(np.arange(n), (k, 1))
        self.last_bootstrap = boot
        oa_t = torch.from_numpy(np.concatenate([o, a], axis=1))  # one gather per step for both
        d_obs = self.obs_dim
        opt = make_adam(self.net.parameters(), cfg.lr)
        report = FitReport(steps=total)
        epoch_len = cfg.steps_per_epoch
        running: list[float] = []
        self.net.train()
        for step in range(1, total + 1):
            pos = rng.integers(0, n, size=(k, bsz))
            batch = oa_t[torch.from_numpy(np.take_along_axis(boot, pos, axis=1))]  # (K, B, D + A)
            pred = self.net(batch[:, :, :d_obs])  # (K, B, A)
            loss = ((pred - batch[:, :, d_obs:]) ** 2).sum(-1).mean(-1).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running.append(float(loss.detach()) / k)
            if step % epoch_len == 0 or step == total:
                report.train_loss.append(float(np.mean(running)))
                running = []
                if val_obs is not None and val_act is not None:
                    self._snap = None
                    report.val_loss.append(self.validation_loss(val_obs, val_act))
            call_progress(progress, "policy", step, total, cfg.progress_every)
        self.net.eval()
        self._snap = None
        self.fitted = True
        return report

    def validation_loss(self, obs: np.ndarray, act: np.ndarray) -> float:
        """Mean over rows of ||pi_r(s) - a||^2 (the ensemble mean's loss)."""
        o, a = check_pairs(obs, act, self.obs_dim, self.act_dim, "validation data")
        pred = self.members(o).mean(0)
        return float(np.mean(np.sum((pred - a) ** 2, axis=-1)))

    # ---- inference --------------------------------------------------------------------------
    def _snapshot(self) -> NumpyMLP:
        if self._snap is None:
            self._snap = self.net.snapshot()
        return self._snap

    def invalidate_cache(self) -> None:
        """Call after changing ``net`` weights by hand (loading does this for you)."""
        self._snap = None

    def members(self, obs: np.ndarray) -> np.ndarray:
        """Each member's action: (K, B, A) float32 for obs (B, D) or (D,) (then B=1)."""
        x, _ = as_obs_batch(obs, self.obs_dim)
        return self._snapshot()(x)

    def act_and_novelty(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | float]:
        """``(pi_r(obs), novelty(obs))`` from one forward pass; shapes follow ``obs``."""
        x, single = as_obs_batch(obs, self.obs_dim)
        mean, nov = self.stats_batch(x)
        if single:
            return mean[0], float(nov[0])
        return mean, nov

    def stats_batch(self, x32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean (B, A), novelty (B,)) float64 for validated float32 (B, D). No validation."""
        m = self._snapshot()(x32).astype(np.float64)  # (K, B, A)
        mean = m.mean(axis=0)
        nov = ((m - mean) ** 2).mean(axis=0).mean(axis=-1)  # population variance, then dim-mean
        return mean, nov

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.act_and_novelty(obs)[0]

    def novelty(self, obs: np.ndarray) -> np.ndarray | float:
        return self.act_and_novelty(obs)[1]

    def require_fitted(self) -> None:
        if not self.fitted:
            raise NotFittedError(
                "the robot policy has not been trained yet: call fit_policy/fit_initial first"
            )

    # ---- state --------------------------------------------------------------------------
    def state_tensors(self, prefix: str = "policy.") -> dict[str, torch.Tensor]:
        return {prefix + k: v.detach().clone() for k, v in self.net.state_dict().items()}

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], prefix: str = "policy.") -> None:
        sub = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        self.net.load_state_dict(sub, strict=True)
        self._snap = None


class LoopEnsemble:
    """K separate ``nn.Sequential`` MLPs, each with its own Adam, trained one after another.

    Same data handling as :class:`EnsemblePolicy` (bootstrap per member, same batch size and
    step count per member). Benchmark/test comparison only; the app uses EnsemblePolicy.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: EnsembleConfig | None = None,
        seed: int = 0,
        fused_adam: bool = True,
    ) -> None:
        """``fused_adam=False`` uses torch's default Adam, as the authors' code did."""
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.fused_adam = fused_adam
        self.config = config or EnsembleConfig()
        torch.manual_seed(seed)
        self.nets: list[nn.Sequential] = []
        for _ in range(self.config.n_members):
            sizes = (obs_dim, *self.config.hidden, act_dim)
            layers: list[nn.Module] = []
            for i, (fi, fo) in enumerate(zip(sizes[:-1], sizes[1:])):
                layers.append(nn.Linear(fi, fo))
                layers.append(nn.ReLU() if i < len(sizes) - 2 else nn.Tanh())
            self.nets.append(nn.Sequential(*layers))

    def fit(
        self, obs: np.ndarray, act: np.ndarray, rng: np.random.Generator, steps: int | None = None
    ) -> list[float]:
        o, a = check_pairs(obs, act, self.obs_dim, self.act_dim, "policy training data")
        total = self.config.total_steps if steps is None else int(steps)
        n, bsz = o.shape[0], self.config.batch_size
        o_t, a_t = torch.from_numpy(o), torch.from_numpy(a)
        final: list[float] = []
        for net in self.nets:
            boot = rng.integers(0, n, size=n) if self.config.bootstrap else np.arange(n)
            opt = (
                make_adam(net.parameters(), self.config.lr)
                if self.fused_adam
                else torch.optim.Adam(net.parameters(), lr=self.config.lr)
            )
            last = 0.0
            for _ in range(total):
                idx = torch.from_numpy(boot[rng.integers(0, n, size=bsz)])
                loss = ((net(o_t[idx]) - a_t[idx]) ** 2).sum(-1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                last = float(loss.detach())
            final.append(last)
        return final

    def members(self, obs: np.ndarray) -> np.ndarray:
        x, _ = as_obs_batch(obs, self.obs_dim)
        with torch.inference_mode():
            xt = torch.from_numpy(x)
            return np.stack([net(xt).numpy() for net in self.nets])

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.members(obs).mean(0)
