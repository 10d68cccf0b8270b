"""Batched MLPs: K independent networks stored as (K, in, out) weight tensors.

Training uses :class:`BatchedMLP` (torch, one autograd graph and one optimizer for all K
members). Decisions use :class:`NumpyMLP`, a float32 numpy snapshot of the same weights: for
one observation it is as fast as ``torch.inference_mode`` here (~0.2 ms for ensemble + Q,
see ``docs/notes/learning.md``), has no per-call dispatch overhead, and does not depend on
torch's thread pool, which the simulator shares.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import nn

from thrifty_core.learning.errors import LearningError

ACTIVATIONS = ("relu", "tanh", "sigmoid", "identity")


def _torch_act(name: str, x: torch.Tensor) -> torch.Tensor:
    # in place: x is a fresh baddbmm output that nothing else holds (saves an allocation)
    if name == "relu":
        return torch.relu_(x)
    if name == "tanh":
        return torch.tanh_(x)
    if name == "sigmoid":
        return torch.sigmoid_(x)
    return x


def _np_act(name: str, x: np.ndarray) -> np.ndarray:
    if name == "relu":
        return np.maximum(x, 0.0, out=x)
    if name == "tanh":
        return np.tanh(x, out=x)
    if name == "sigmoid":
        # numerically safe logistic without overflow warnings
        out = np.empty_like(x)
        pos = x >= 0
        out[pos] = 1.0 / (1.0 + np.exp(-x[pos]))
        ex = np.exp(x[~pos])
        out[~pos] = ex / (1.0 + ex)
        return out
    return x


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run a block with ``torch.set_num_threads(n)`` and restore the old value afterwards.

    ``None`` leaves torch's setting alone. (torch's thread count is process-wide.)
    """
    if n is None:
        yield
        return
    if int(n) < 1:
        raise LearningError(f"torch thread count must be >= 1, got {n}")
    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)


def make_adam(params: Iterator[nn.Parameter] | list[nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam with the fused CPU kernel where available: on this machine the default
    (foreach) Adam step costs ~3x more than the fused one for these nets (measured)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr)


class BatchedMLP(nn.Module):
    """``n_members`` MLPs of identical shape evaluated in one batched matmul per layer.

    ``weights[l]`` has shape (K, in_l, out_l), except for narrowing layers (out_l < in_l, e.g.
    the 256 -> 5 output layer), which are stored transposed as (K, out_l, in_l) like
    ``nn.Linear``: MKL's batched GEMM with a 5-wide output runs ~3x faster in that layout
    (forward and weight gradient; measured, see docs/notes/learning.md). ``biases[l]`` is
    (K, 1, out_l). Initialization matches ``nn.Linear``'s default (uniform in +-1/sqrt(fan_in)
    for weights and biases), drawn from the numpy generator passed in so the whole agent has
    one seedable RNG.
    """

    def __init__(
        self,
        n_members: int,
        sizes: Sequence[int],
        hidden_activation: str = "relu",
        output_activation: str = "identity",
        rng: np.random.Generator | None = None,
    ) -> None:
        super().__init__()
        if n_members < 1:
            raise LearningError(f"need at least one network, got n_members={n_members}")
        if len(sizes) < 2 or any(int(s) < 1 for s in sizes):
            raise LearningError(f"layer sizes must be >= 1 and at least (in, out), got {sizes}")
        for a in (hidden_activation, output_activation):
            if a not in ACTIVATIONS:
                raise LearningError(f"unknown activation {a!r}; valid: {', '.join(ACTIVATIONS)}")
        self.n_members = int(n_members)
        self.sizes = tuple(int(s) for s in sizes)
        self.hidden_activation = hidden_activation
        self.output_activation = output_activation
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.transposed = tuple(fo < fi for fi, fo in zip(self.sizes[:-1], self.sizes[1:]))
        for (fan_in, fan_out), tr in zip(zip(self.sizes[:-1], self.sizes[1:]), self.transposed):
            shape = (self.n_members, fan_out, fan_in) if tr else (self.n_members, fan_in, fan_out)
            self.weights.append(nn.Parameter(torch.empty(shape)))
            self.biases.append(nn.Parameter(torch.empty(self.n_members, 1, fan_out)))
        self.reset_parameters(rng if rng is not None else np.random.default_rng())

    def reset_parameters(self, rng: np.random.Generator) -> None:
        with torch.no_grad():
            for w, b, fan_in in zip(self.weights, self.biases, self.sizes[:-1]):
                bound = 1.0 / np.sqrt(fan_in)
                w.copy_(torch.from_numpy(rng.uniform(-bound, bound, size=w.shape).astype(np.float32)))
                b.copy_(torch.from_numpy(rng.uniform(-bound, bound, size=b.shape).astype(np.float32)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: (K, B, in) per-member inputs, or (B, in) shared by all members -> (K, B, out)."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.n_members, -1, -1)
        n = len(self.weights)
        h = x
        for i, (w, b, tr) in enumerate(zip(self.weights, self.biases, self.transposed)):
            h = torch.baddbmm(b, h, w.transpose(1, 2) if tr else w)
            h = _torch_act(self.hidden_activation if i < n - 1 else self.output_activation, h)
        return h

    def in_out_weights(self) -> list[torch.Tensor]:
        """The weights as (K, in, out) tensors whatever their storage layout (detached views)."""
        return [
            w.detach().transpose(1, 2) if tr else w.detach() for w, tr in zip(self.weights, self.transposed)
        ]

    def snapshot(self) -> NumpyMLP:
        return NumpyMLP(
            [np.array(w.cpu().numpy(), order="C", copy=True) for w in self.in_out_weights()],
            [b.detach().cpu().numpy().copy() for b in self.biases],
            self.hidden_activation,
            self.output_activation,
        )


class NumpyMLP:
    """Read-only float32 numpy copy of a :class:`BatchedMLP` for fast inference."""

    def __init__(
        self,
        weights: list[np.ndarray],
        biases: list[np.ndarray],
        hidden_activation: str,
        output_activation: str,
    ) -> None:
        self.k = weights[0].shape[0]
        self.in_dim = weights[0].shape[1]
        self.hidden_activation = hidden_activation
        self.output_activation = output_activation
        # First layer: all members read the same input, so fuse it into one (in, K*h) matmul.
        w0 = weights[0]
        self._h0 = w0.shape[2]
        self._w0 = np.ascontiguousarray(w0.transpose(1, 0, 2).reshape(self.in_dim, self.k * self._h0))
        self._b0 = np.ascontiguousarray(biases[0].reshape(1, self.k * self._h0))
        self._rest = [
            (np.ascontiguousarray(w), np.ascontiguousarray(b)) for w, b in zip(weights[1:], biases[1:])
        ]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``x``: (B, in) float32 shared by all members -> (K, B, out) float32."""
        bsz = x.shape[0]
        n = 1 + len(self._rest)
        h = x @ self._w0
        h += self._b0
        h = _np_act(self.hidden_activation if n > 1 else self.output_activation, h)
        h = h.reshape(bsz, self.k, self._h0).transpose(1, 0, 2)
        for i, (w, b) in enumerate(self._rest, start=1):
            h = np.matmul(h, w)
            h += b
            h = _np_act(self.hidden_activation if i < n - 1 else self.output_activation, h)
        return h


def as_obs_batch(obs: object, dim: int, what: str = "obs") -> tuple[np.ndarray, bool]:
    """Return ``(float32 array of shape (B, dim), was_single)``; raise LearningError if bad."""
    try:
        arr = np.asarray(obs, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise LearningError(f"{what} must be numbers, got {type(obs).__name__}") from exc
    given = arr.shape
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise LearningError(f"{what} must have shape ({dim},) or (B, {dim}), got {given}")
    if not np.all(np.isfinite(arr)):
        raise LearningError(f"{what} contains NaN or infinity")
    return arr, single


def check_pairs(
    obs: object, act: object, obs_dim: int, act_dim: int, what: str
) -> tuple[np.ndarray, np.ndarray]:
    """Validate a supervised dataset: (N, obs_dim) and (N, act_dim), N >= 1, finite."""
    o, _ = as_obs_batch(obs, obs_dim, f"{what} observations")
    a, _ = as_obs_batch(act, act_dim, f"{what} actions")
    if o.shape[0] != a.shape[0]:
        raise LearningError(f"{what}: {o.shape[0]} observations but {a.shape[0]} actions")
    if o.shape[0] == 0:
        raise LearningError(f"{what} is empty")
    return o, a
