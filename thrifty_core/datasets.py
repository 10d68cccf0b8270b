"""HDF5 datasets of (obs, action) transitions in robomimic's layout, and their loader.

Layout written by :func:`write_dataset` (and by the study export; format "thrifty-study/2",
robomimic's dataset structure, docs/DATA.md)::

    data/                      attrs: env_args (JSON: robomimic's {env_name, type: 1 (robosuite),
                                      env_kwargs}), total (int), num_demos, obs_layout (JSON),
                                      thrifty_env_args (JSON: the task's settings as given),
                                      format ("thrifty-study/2"), source (str)
      demo_0/                  attrs: num_samples, success, seed (or -1), robot (or -1)
        obs/<key>  (N, w)      float64, one dataset per observation key, in obs_layout's order
                               (without a layout: one key "flat" holding the whole vector)
        next_obs/<key> (N, w)  float64, the observation after each step
        actions    (N, 5)      float64, the actor's 5-D action (the label: what the supervisor or
                                        the robot chose, before any injected noise)
        executed_actions (N, 5) float64, optional: what the simulator executed (after noise)
        rewards    (N,)        float64, 1.0 on the step that reaches the goal, else 0
        dones      (N,)        uint8,   1 on the episode's last step
        action_mode (N,)       int8,    -1 offline demo, 0 robot (autonomous), 1 human intervention
        states     (N, S)      float64, flat simulator state before each step (S may be 0 when
                                        the source has no simulator states, e.g. converted demos)
      demo_1/ ...

    mask/<filter key>          names of demos (bytes), robomimic's filter keys; always ``human``
                               (demos with a human step) and ``human_only`` (every step human),
                               plus the caller's (the study export: per condition and participant)

:func:`load_dataset` reads this layout, the older "thrifty-study/1" one (``obs``/``next_obs`` as
flat (N, D) arrays, ``env_args`` the flat settings), and gives the flat vectors either way
(:func:`obs_by_key` splits them by the layout).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from thrifty_core.errors import DatasetError

FORMAT = "thrifty-study/2"
ROBOSUITE_ENV_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE
FLAT_KEY = "flat"  # the one obs key when no layout is given
# our settings in env_args that robosuite.make does not take (kept in thrifty_env_args)
NOT_ROBOSUITE_KWARGS = frozenset(
    {
        "env_name",
        "task",
        "action_scale",
        "noise_std",
        "horizon",
        "settle_steps",
        "supervisor_mode",
        "seed_start",
        "source_robosuite",
        "note",
        "physics",
    }
)
TASK_ENV_NAMES = {"peg": "NutAssemblyRound", "stack": "Stack"}


def robomimic_env_args(env_args: dict[str, Any]) -> dict[str, Any]:
    """robomimic's ``env_args`` ({env_name, type, env_kwargs}) from our flat task settings."""
    name = env_args.get("env_name") or TASK_ENV_NAMES.get(str(env_args.get("task")), "")
    return {
        "env_name": str(name),
        "type": ROBOSUITE_ENV_TYPE,
        "env_kwargs": {k: v for k, v in env_args.items() if k not in NOT_ROBOSUITE_KWARGS},
    }


def _obs_keys(width: int, layout: list[tuple[str, int]]) -> list[tuple[str, int, int]]:
    """(key, start, end) of each observation key; one ``flat`` key if the layout does not fit."""
    if layout and sum(w for _, w in layout) == width and len({k for k, _ in layout}) == len(layout):
        out, start = [], 0
        for k, w in layout:
            out.append((k, start, start + w))
            start += w
        return out
    return [(FLAT_KEY, 0, width)]


MODE_OFFLINE = -1
MODE_ROBOT = 0
MODE_HUMAN = 1


@dataclass
class Episode:
    """One episode's arrays (all with the same first dimension N)."""

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    action_mode: np.ndarray
    success: bool
    states: np.ndarray | None = None
    seed: int = -1
    robot: int = -1
    attrs: dict[str, Any] = field(default_factory=dict)
    executed: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.obs = np.asarray(self.obs, dtype=np.float64)
        self.actions = np.asarray(self.actions, dtype=np.float64)
        self.next_obs = np.asarray(self.next_obs, dtype=np.float64)
        self.action_mode = np.asarray(self.action_mode, dtype=np.int8).reshape(-1)
        n = len(self.obs)
        if self.states is None:
            self.states = np.zeros((n, 0))
        self.states = np.asarray(self.states, dtype=np.float64)
        if self.executed is not None:
            self.executed = np.asarray(self.executed, dtype=np.float64)
        for name in ("actions", "next_obs", "action_mode", "states") + (
            ("executed",) if self.executed is not None else ()
        ):
            if len(getattr(self, name)) != n:
                raise DatasetError(
                    f"episode arrays disagree in length: obs has {n} rows, {name} has "
                    f"{len(getattr(self, name))}"
                )

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def rewards(self) -> np.ndarray:
        r = np.zeros(len(self))
        if self.success and len(self):
            r[-1] = 1.0
        return r

    @property
    def dones(self) -> np.ndarray:
        d = np.zeros(len(self), dtype=np.uint8)
        if len(self):
            d[-1] = 1
        return d


class EpisodeRecorder:
    """Accumulates one episode step by step (obs before the step, state before the step)."""

    def __init__(self, seed: int = -1, robot: int = -1) -> None:
        self.seed = seed
        self.robot = robot
        self._obs: list[np.ndarray] = []
        self._act: list[np.ndarray] = []
        self._next: list[np.ndarray] = []
        self._mode: list[int] = []
        self._states: list[np.ndarray] = []
        self._executed: list[np.ndarray] = []

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        next_obs: np.ndarray,
        mode: int,
        state: np.ndarray | None = None,
        executed: np.ndarray | None = None,
    ) -> None:
        self._obs.append(np.asarray(obs, dtype=np.float64))
        self._act.append(np.asarray(action, dtype=np.float64))
        self._next.append(np.asarray(next_obs, dtype=np.float64))
        self._mode.append(int(mode))
        if state is not None:
            self._states.append(np.asarray(state, dtype=np.float64))
        if executed is not None:
            self._executed.append(np.asarray(executed, dtype=np.float64))

    def __len__(self) -> int:
        return len(self._obs)

    def finish(self, success: bool) -> Episode:
        if not self._obs:
            raise DatasetError("cannot finish an empty episode")
        states = np.stack(self._states) if len(self._states) == len(self._obs) else None
        return Episode(
            obs=np.stack(self._obs),
            actions=np.stack(self._act),
            next_obs=np.stack(self._next),
            action_mode=np.array(self._mode, dtype=np.int8),
            success=bool(success),
            states=states,
            seed=self.seed,
            robot=self.robot,
            executed=np.stack(self._executed) if len(self._executed) == len(self._obs) else None,
        )


def _atomic_target(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def write_dataset(
    path: str | os.PathLike[str],
    episodes: Iterable[Episode],
    *,
    env_args: dict[str, Any],
    obs_layout: Iterable[tuple[str, int]] | None = None,
    source: str = "",
    masks: Mapping[str, Sequence[int]] | None = None,
    extras: Iterable[dict[str, np.ndarray]] | None = None,
) -> Path:
    """Write episodes to ``path`` atomically (temp file in the same folder, then rename), in
    robomimic's layout (module docstring). ``masks``: filter key -> indices of its demos (written
    beside ``human`` and ``human_only``); ``extras``: per demo, more arrays to store in it."""
    import h5py

    path = Path(path)
    layout = [(str(k), int(w)) for k, w in (obs_layout or [])]
    extra_list = list(extras or [])
    tmp = _atomic_target(path)
    try:
        total = 0
        human: list[int] = []
        human_only: list[int] = []
        with h5py.File(tmp, "w") as f:
            grp = f.create_group("data")
            grp.attrs["format"] = FORMAT
            grp.attrs["env_args"] = json.dumps(robomimic_env_args(env_args), sort_keys=True)
            grp.attrs["thrifty_env_args"] = json.dumps(env_args, sort_keys=True)
            grp.attrs["obs_layout"] = json.dumps([list(x) for x in layout])
            grp.attrs["source"] = source
            count = 0
            for i, ep in enumerate(episodes):
                g = grp.create_group(f"demo_{i}")
                keys = _obs_keys(ep.obs.shape[1] if ep.obs.ndim == 2 else 0, layout)
                for name, arr in (("obs", ep.obs), ("next_obs", ep.next_obs)):
                    og = g.create_group(name, track_order=True)
                    for k, a, b in keys:
                        og.create_dataset(k, data=arr[:, a:b])
                g.create_dataset("actions", data=ep.actions)
                g.create_dataset("rewards", data=ep.rewards)
                g.create_dataset("dones", data=ep.dones)
                g.create_dataset("action_mode", data=ep.action_mode)
                g.create_dataset("states", data=ep.states)
                if ep.executed is not None:
                    g.create_dataset("executed_actions", data=ep.executed)
                g.attrs["num_samples"] = len(ep)
                g.attrs["success"] = bool(ep.success)
                g.attrs["seed"] = int(ep.seed)
                g.attrs["robot"] = int(ep.robot)
                for k, v in ep.attrs.items():
                    g.attrs[k] = v
                if i < len(extra_list):
                    for k, v in extra_list[i].items():
                        g.create_dataset(k, data=v)
                if np.any(ep.action_mode == MODE_HUMAN):
                    human.append(i)
                    if len(ep) and np.all(ep.action_mode == MODE_HUMAN):
                        human_only.append(i)
                total += len(ep)
                count += 1
            grp.attrs["total"] = total
            grp.attrs["num_demos"] = count
            mg = f.create_group("mask")
            for key, idx in {"human": human, "human_only": human_only, **(masks or {})}.items():
                names = [f"demo_{j}" for j in idx]
                mg.create_dataset(key.replace("/", "_"), data=np.array(names, dtype="S"))
        from thrifty_core.outpaths import file_mode

        os.chmod(tmp, file_mode())  # mkstemp made it 0600; a CSV beside it gets 0644 (umask)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


@dataclass
class Dataset:
    """A loaded dataset: episodes plus the file-level metadata."""

    episodes: list[Episode]
    env_args: dict[str, Any]
    obs_layout: list[tuple[str, int]]
    source: str = ""

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def num_transitions(self) -> int:
        return sum(len(e) for e in self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return iter(self.episodes)

    def stacked(self, modes: Iterable[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """All (obs, action) pairs, optionally only those with an action_mode in ``modes``."""
        if not self.episodes:
            return np.zeros((0, 0)), np.zeros((0, 5))
        obs = np.concatenate([e.obs for e in self.episodes])
        act = np.concatenate([e.actions for e in self.episodes])
        if modes is not None:
            keep = np.isin(np.concatenate([e.action_mode for e in self.episodes]), list(modes))
            obs, act = obs[keep], act[keep]
        return obs, act


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Load a dataset written by :func:`write_dataset`; raise DatasetError on any problem."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset file not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"cannot read dataset {path}: not an HDF5 file or corrupt ({exc})") from None
    with f:
        if "data" not in f:
            raise DatasetError(f"dataset {path} has no 'data' group (not a robomimic-layout file)")
        grp = f["data"]
        try:
            env_args = json.loads(grp.attrs.get("env_args", "{}"))
            if "thrifty_env_args" in grp.attrs:  # ours, robomimic layout: the settings as given
                env_args = json.loads(grp.attrs["thrifty_env_args"])
            elif set(env_args) >= {"env_name", "type", "env_kwargs"}:  # a robomimic file
                env_args = {"env_name": env_args["env_name"], **dict(env_args["env_kwargs"] or {})}
            layout = [tuple(x) for x in json.loads(grp.attrs.get("obs_layout", "[]"))]
        except (json.JSONDecodeError, TypeError, ValueError) as exc:
            raise DatasetError(f"dataset {path} has malformed metadata: {exc}") from None
        names = sorted((k for k in grp.keys() if k.startswith("demo_")), key=lambda k: int(k[5:]))
        episodes = []
        for name in names:
            g = grp[name]
            try:
                obs = _flat_obs(g["obs"], layout)
                next_obs = _flat_obs(g["next_obs"], layout) if "next_obs" in g else _shift(obs)
                ep = Episode(
                    obs=obs,
                    actions=g["actions"][()],
                    next_obs=next_obs,
                    action_mode=g["action_mode"][()]
                    if "action_mode" in g
                    else np.full(len(obs), MODE_OFFLINE),
                    success=bool(g.attrs.get("success", bool(np.any(g["rewards"][()] > 0)))),
                    states=g["states"][()] if "states" in g else None,
                    seed=int(g.attrs.get("seed", -1)),
                    robot=int(g.attrs.get("robot", -1)),
                    executed=g["executed_actions"][()] if "executed_actions" in g else None,
                )
            except KeyError as exc:
                raise DatasetError(f"dataset {path}: {name} lacks a required array ({exc})") from None
            episodes.append(ep)
        return Dataset(
            episodes=episodes,
            env_args=env_args,
            obs_layout=[(str(k), int(w)) for k, w in layout],
            source=str(grp.attrs.get("source", "")),
        )


def _flat_obs(node: Any, layout: list[tuple[Any, ...]]) -> np.ndarray:
    """A demo's observations as one (N, D) array: the old flat dataset, or the robomimic
    ``obs/<key>`` group concatenated in the layout's order (else the group's stored order)."""
    import h5py

    if not isinstance(node, h5py.Group):
        return np.asarray(node[()])
    keys = [str(k) for k, *_ in layout] if layout and all(str(k) in node for k, *_ in layout) else list(node)
    if not keys:
        raise KeyError(f"{node.name} has no observation keys")
    parts = [np.asarray(node[k][()], dtype=np.float64) for k in keys]
    parts = [p.reshape(len(p), -1) for p in parts]
    return np.concatenate(parts, axis=1)


def _shift(obs: np.ndarray) -> np.ndarray:
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    nxt[-1] = obs[-1]
    return nxt


def obs_by_key(obs: np.ndarray, layout: Iterable[tuple[str, int]]) -> dict[str, np.ndarray]:
    """Split flat observations (..., D) into a dict by the layout's keys."""
    out = {}
    start = 0
    for key, width in layout:
        out[key] = obs[..., start : start + width]
        start += width
    return out


# --------------------------------------------------------------------------- paper's demos
PAPER_DEMOS_NAME = "robosuite-30-human-demos.npz"
NUT_JUMP_M = 0.1  # the nut moves < 4 cm within an episode; resets teleport it > 30 cm


def split_paper_demos(obs: np.ndarray, act: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split the paper's concatenated demos at the jumps of the nut position (resets)."""
    jumps = np.linalg.norm(np.diff(obs[:, :3], axis=0), axis=1)
    cuts = np.where(jumps > NUT_JUMP_M)[0] + 1
    bounds = np.concatenate([[0], cuts, [len(obs)]])
    return [(obs[a:b], act[a:b]) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def convert_paper_demos(npz_path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> Dataset:
    """Convert the paper's 30 keyboard demos (robosuite 1.2 layout) to our HDF5 layout.

    The source has ``obs`` (N, 51) in the paper's order and ``act`` (N, 7) robosuite actions
    (dx, dy, dz, 0, 0, dyaw, gripper); no episode ids (split at nut jumps) and no simulator
    states (``states`` has width 0). Each demo ends in success (they are the paper's successful
    demonstrations). Their robosuite 1.2 / MuJoCo 2.0 frames differ from ours (see
    docs/RESULTS.md), so they are human-action statistics, not default training data.
    """
    npz_path = Path(npz_path)
    if not npz_path.exists():
        raise DatasetError(f"paper demo file not found: {npz_path}")
    try:
        with np.load(npz_path) as z:
            obs = np.asarray(z["obs"], dtype=np.float64)
            act7 = np.asarray(z["act"], dtype=np.float64)
    except (OSError, ValueError, KeyError) as exc:
        raise DatasetError(f"cannot read {npz_path}: expected arrays 'obs' and 'act' ({exc})") from None
    if obs.ndim != 2 or obs.shape[1] != 51 or act7.shape != (len(obs), 7):
        raise DatasetError(
            f"{npz_path}: expected obs (N, 51) and act (N, 7), got {obs.shape} and {act7.shape}"
        )
    act5 = act7[:, [0, 1, 2, 5, 6]]
    episodes = []
    for o, a in split_paper_demos(obs, act5):
        episodes.append(
            Episode(
                obs=o,
                actions=np.clip(a, -1.0, 1.0),
                next_obs=_shift(o),
                action_mode=np.full(len(o), MODE_OFFLINE),
                success=True,
                attrs={"raw_yaw_max": float(np.max(np.abs(a[:, 3])))},
            )
        )
    from thrifty_core.tasks.peg import PegInsertionTask

    layout = PegInsertionTask.OBJECT_LAYOUT
    from thrifty_core.tasks.robosuite_task import PROPRIO_LAYOUT

    env_args = {
        "env_name": "NutAssemblyRound",
        "task": "peg",
        "source_robosuite": "1.2",
        "note": "converted from the ThriftyDAgger authors' 30 keyboard demos; no sim states",
    }
    write_dataset(
        out_path,
        episodes,
        env_args=env_args,
        obs_layout=layout + PROPRIO_LAYOUT,
        source=f"converted:{npz_path.name}",
    )
    return load_dataset(out_path)
