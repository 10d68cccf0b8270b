"""Q-risk: Q(s, a) ~ discounted probability of reaching the goal set G from s taking a, then
following pi_r. ``risk(s) = 1 - Q(s, pi_r(s))``.

- Network on concat(s, a), 2x256 ReLU, sigmoid output; ``n_heads`` (2) independent heads
  stored as one batched network; Q = min over heads.
- Target ``y = 1[s' in G] + gamma * (1 - d) * min_k Qtarget_k(s', pi_r(s'))`` with d = 1 when
  s' is in G or the episode ended at the horizon. Loss: squared error, mean over the batch,
  summed over heads. Adam lr 1e-3, batch 50, gamma 0.9999, Polyak target nets (0.995).
- Goal-balanced batches: when the data holds both goal and non-goal transitions, each batch
  has ``int(batch * goal_fraction)`` (5 of 50) goal transitions, the rest non-goal ones,
  each drawn uniformly with replacement. NOTE: this reweights the data; Q is unbiased only
  where the data's own goal fraction equals ``goal_fraction`` (the paper's choice, kept).
- pi_r is fixed while Q trains, so pi_r(s') is computed once per fit (the caller passes
  ``next_actions``) instead of once per batch.
- From the authors' code: the target nets are Polyak-updated every 2nd step, and a Q fit ran
  5 x 500 x 5 = 12,500 steps; both are the defaults here (configurable). The authors' code
  skipped horizon-end transitions entirely; here they are kept with d = 1 (reference rule).
- Unlike the policy, Q is warm-started across fits by default (``reinit=False``); its target
  nets carry over with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from thrifty_core.learning._config import ProgressFn, call_progress, check_positive_int, check_range
from thrifty_core.learning._nets import BatchedMLP, NumpyMLP, as_obs_batch, make_adam
from thrifty_core.learning.ensemble import FitReport
from thrifty_core.learning.errors import LearningError, NotFittedError


@dataclass(frozen=True)
class QConfig:
    n_heads: int = 2
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    batch_size: int = 50
    goal_fraction: float = 0.1
    gamma: float = 0.9999
    polyak: float = 0.995
    target_update_every: int = 2
    steps: int = 12_500
    progress_every: int = 100

    def __post_init__(self) -> None:
        for name in ("n_heads", "batch_size", "target_update_every", "steps", "progress_every"):
            check_positive_int(f"q.{name}", getattr(self, name))
        object.__setattr__(self, "hidden", tuple(self.hidden))
        for h in self.hidden:
            check_positive_int("q.hidden sizes", h)
        check_range("q.lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("q.goal_fraction", self.goal_fraction, 0.0, 1.0, hi_open=True)
        check_range("q.gamma", self.gamma, 0.0, 1.0)
        check_range("q.polyak", self.polyak, 0.0, 1.0)


@dataclass
class Transitions:
    """(s, a, s', 1[s' in G], d) rows. ``done`` is forced true wherever ``goal`` is true."""

    obs: np.ndarray
    act: np.ndarray
    next_obs: np.ndarray
    goal: np.ndarray
    done: np.ndarray

    def __post_init__(self) -> None:
        self.obs = np.asarray(self.obs, dtype=np.float32)
        self.act = np.asarray(self.act, dtype=np.float32)
        self.next_obs = np.asarray(self.next_obs, dtype=np.float32)
        self.goal = np.asarray(self.goal, dtype=bool).reshape(-1)
        self.done = np.asarray(self.done, dtype=bool).reshape(-1) | self.goal
        n = self.obs.shape[0] if self.obs.ndim == 2 else -1
        if self.obs.ndim != 2 or self.next_obs.shape != self.obs.shape:
            raise LearningError(
                f"transitions: obs {self.obs.shape} and next_obs {self.next_obs.shape} must both be (N, D)"
            )
        if self.act.ndim != 2 or self.act.shape[0] != n or self.goal.shape != (n,) or self.done.shape != (n,):
            raise LearningError(
                f"transitions: lengths differ (obs {n}, act {self.act.shape}, goal {self.goal.shape}, done {self.done.shape})"
            )
        for name in ("obs", "act", "next_obs"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise LearningError(f"transitions: {name} contains NaN or infinity")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @classmethod
    def empty(cls, obs_dim: int, act_dim: int) -> Transitions:
        return cls(
            np.zeros((0, obs_dim)), np.zeros((0, act_dim)), np.zeros((0, obs_dim)), np.zeros(0), np.zeros(0)
        )

    @classmethod
    def from_trajectory(
        cls, obs: np.ndarray, act: np.ndarray, success: bool, ended: bool = True
    ) -> Transitions:
        """One episode: ``obs`` (T+1, D) including the final observation, ``act`` (T, A).

        The last transition is a goal transition if ``success``; it is terminal (d=1) if
        ``success`` or ``ended`` (the horizon was hit). Pass ``ended=False`` for an episode
        cut short for another reason (e.g. the iteration's step budget ran out).
        """
        o = np.asarray(obs, dtype=np.float32)
        a = np.asarray(act, dtype=np.float32)
        if o.ndim != 2 or a.ndim != 2 or o.shape[0] != a.shape[0] + 1:
            raise LearningError(f"trajectory needs obs (T+1, D) and act (T, A), got {o.shape} and {a.shape}")
        t = a.shape[0]
        goal = np.zeros(t, dtype=bool)
        done = np.zeros(t, dtype=bool)
        if t:
            goal[-1] = bool(success)
            done[-1] = bool(success) or bool(ended)
        return cls(o[:-1], a, o[1:], goal, done)

    @classmethod
    def from_demo(cls, obs: np.ndarray, act: np.ndarray, success: bool = True) -> Transitions:
        """One offline demo episode with T observations and T actions (no final observation):
        the last transition is terminal (a goal one if ``success``); its next_obs is zeros,
        which the target never reads (d = 1)."""
        o = np.asarray(obs, dtype=np.float32)
        a = np.asarray(act, dtype=np.float32)
        if o.ndim != 2 or a.ndim != 2 or o.shape[0] != a.shape[0] or o.shape[0] == 0:
            raise LearningError(
                f"demo needs obs (T, D) and act (T, A) with T >= 1, got {o.shape} and {a.shape}"
            )
        nxt = np.concatenate([o[1:], np.zeros((1, o.shape[1]), np.float32)])
        goal = np.zeros(o.shape[0], dtype=bool)
        goal[-1] = bool(success)
        done = np.zeros(o.shape[0], dtype=bool)
        done[-1] = True
        return cls(o, a, nxt, goal, done)

    @classmethod
    def concat(cls, parts: Sequence[Transitions]) -> Transitions:
        if not parts:
            raise LearningError("no transitions to concatenate")
        return cls(
            np.concatenate([p.obs for p in parts]),
            np.concatenate([p.act for p in parts]),
            np.concatenate([p.next_obs for p in parts]),
            np.concatenate([p.goal for p in parts]),
            np.concatenate([p.done for p in parts]),
        )


class GoalBalancedSampler:
    """Batches with ``int(batch * goal_fraction)`` goal rows when both kinds exist."""

    def __init__(self, goal: np.ndarray, batch_size: int, goal_fraction: float) -> None:
        self.goal_idx = np.flatnonzero(goal)
        self.other_idx = np.flatnonzero(~goal)
        self.n = goal.shape[0]
        self.batch_size = batch_size
        self.n_goal = int(batch_size * goal_fraction)
        self.balanced = self.goal_idx.size > 0 and self.other_idx.size > 0 and self.n_goal > 0

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        if not self.balanced:
            return rng.integers(0, self.n, size=self.batch_size)
        g = self.goal_idx[rng.integers(0, self.goal_idx.size, size=self.n_goal)]
        o = self.other_idx[rng.integers(0, self.other_idx.size, size=self.batch_size - self.n_goal)]
        return np.concatenate([g, o])


class QRisk:
    """Goal-reaching Q with ``n_heads`` heads (min) and Polyak target heads."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: QConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.config = config or QConfig()
        sizes = (self.obs_dim + self.act_dim, *self.config.hidden, 1)
        self.net = BatchedMLP(self.config.n_heads, sizes, "relu", "sigmoid", rng)
        self.target = BatchedMLP(self.config.n_heads, sizes, "relu", "sigmoid", rng)
        self._sync_target()
        self.fitted = False
        self._snap: NumpyMLP | None = None

    def _sync_target(self) -> None:
        self.target.load_state_dict(self.net.state_dict())
        for p in self.target.parameters():
            p.requires_grad_(False)

    def fit(
        self,
        data: Transitions,
        next_actions: np.ndarray,
        rng: np.random.Generator,
        *,
        steps: int | None = None,
        reinit: bool = False,
        progress: ProgressFn | None = None,
    ) -> FitReport:
        """Fit on ``data``; ``next_actions`` = pi_r(data.next_obs), shape (N, A)."""
        if not isinstance(data, Transitions):
            raise LearningError(f"fit_q needs Transitions, got {type(data).__name__}")
        n = len(data)
        if n == 0:
            raise LearningError("Q training data is empty")
        if data.obs.shape[1] != self.obs_dim or data.act.shape[1] != self.act_dim:
            raise LearningError(
                f"transitions have obs dim {data.obs.shape[1]} / act dim {data.act.shape[1]}, "
                f"expected {self.obs_dim} / {self.act_dim}"
            )
        a2 = np.asarray(next_actions, dtype=np.float32)
        if a2.shape != (n, self.act_dim):
            raise LearningError(f"next_actions must have shape {(n, self.act_dim)}, got {a2.shape}")
        cfg = self.config
        total = cfg.steps if steps is None else int(steps)
        check_positive_int("steps", total)
        if reinit:
            self.net.reset_parameters(rng)
            self._sync_target()
        x = torch.from_numpy(np.concatenate([data.obs, data.act], axis=1))
        x2 = torch.from_numpy(np.concatenate([data.next_obs, a2], axis=1))
        goal = torch.from_numpy(data.goal.astype(np.float32))
        notdone = torch.from_numpy((~data.done).astype(np.float32))
        sampler = GoalBalancedSampler(data.goal, cfg.batch_size, cfg.goal_fraction)
        opt = make_adam(self.net.parameters(), cfg.lr)
        params = list(self.net.parameters())
        tparams = list(self.target.parameters())
        report = FitReport(
            steps=total,
            extra={
                "goal_transitions": float(data.goal.sum()),
                "transitions": float(n),
                "balanced": float(sampler.balanced),
            },
        )
        running: list[float] = []
        chunk = max(1, min(500, total))
        for step in range(1, total + 1):
            idx = torch.from_numpy(sampler.sample(rng))
            with torch.no_grad():
                qt = self.target(x2[idx]).squeeze(-1).min(dim=0).values  # (B,)
                y = goal[idx] + cfg.gamma * notdone[idx] * qt
            q = self.net(x[idx]).squeeze(-1)  # (H, B)
            loss = ((q - y) ** 2).mean(dim=1).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % cfg.target_update_every == 0:
                with torch.no_grad():
                    for p, pt in zip(params, tparams):
                        pt.lerp_(p, 1.0 - cfg.polyak)
            running.append(float(loss.detach()))
            if step % chunk == 0 or step == total:
                report.train_loss.append(float(np.mean(running)))
                running = []
            call_progress(progress, "q", step, total, cfg.progress_every)
        self._snap = None
        self.fitted = True
        return report

    # ---- inference --------------------------------------------------------------------------
    def _snapshot(self) -> NumpyMLP:
        if self._snap is None:
            self._snap = self.net.snapshot()
        return self._snap

    def invalidate_cache(self) -> None:
        self._snap = None

    def q_batch(self, obs32: np.ndarray, act32: np.ndarray) -> np.ndarray:
        """min-over-heads Q for float32 (B, D), (B, A) arrays -> (B,) float64. No validation."""
        out = self._snapshot()(np.concatenate([obs32, act32], axis=1))  # (H, B, 1)
        return out[:, :, 0].min(axis=0).astype(np.float64)

    def q(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray | float:
        o, single = as_obs_batch(obs, self.obs_dim)
        a, _ = as_obs_batch(act, self.act_dim, "action")
        if a.shape[0] != o.shape[0]:
            raise LearningError(f"{o.shape[0]} observations but {a.shape[0]} actions")
        v = self.q_batch(o, a)
        return float(v[0]) if single else v

    def risk(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray | float:
        """1 - Q(s, a); call with a = pi_r(s) for the paper's risk."""
        v = self.q(obs, act)
        return 1.0 - v

    def require_fitted(self) -> None:
        if not self.fitted:
            raise NotFittedError("the risk Q-function has not been trained yet: call fit_q first")

    # ---- state --------------------------------------------------------------------------
    def state_tensors(self, prefix: str = "q.") -> dict[str, torch.Tensor]:
        out = {prefix + "net." + k: v.detach().clone() for k, v in self.net.state_dict().items()}
        out.update({prefix + "target." + k: v.detach().clone() for k, v in self.target.state_dict().items()})
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], prefix: str = "q.") -> None:
        for name, module in (("net.", self.net), ("target.", self.target)):
            pre = prefix + name
            module.load_state_dict(
                {k[len(pre) :]: v for k, v in tensors.items() if k.startswith(pre)}, strict=True
            )
        for param in self.target.parameters():
            param.requires_grad_(False)
        self._snap = None
