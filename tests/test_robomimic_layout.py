"""Datasets in robomimic's layout (issue 15): the files `export` and `demos` write follow
robomimic's documented dataset structure (docs/datasets/overview.md of ARISE-Initiative/robomimic)
and are read here the way robomimic's SequenceDataset and FileUtils read them (robomimic itself
is not installed: it pulls a CUDA torch); our loader reads the new and the old layout."""

import json
import os
import stat

import h5py
import numpy as np
import pytest

from thrifty_core.datasets import (
    MODE_HUMAN,
    MODE_ROBOT,
    Episode,
    load_dataset,
    robomimic_env_args,
    write_dataset,
)

LAYOUT = [("RoundNut_pos", 3), ("robot0_eef_pos", 3), ("robot0_gripper_qpos", 2)]
ENV = {
    "env_name": "NutAssemblyRound",
    "task": "peg",
    "robots": "UR5e",
    "control_freq": 20,
    "lite_physics": True,
    "action_scale": 2.0,
    "horizon": 175,
}


def _episodes(rng):
    eps = []
    for n, modes in ((4, [0, 0, 1, 1]), (3, [1, 1, 1]), (2, [0, 0])):
        obs = rng.normal(size=(n, 8))
        eps.append(
            Episode(
                obs=obs,
                actions=rng.uniform(-1, 1, (n, 5)),
                next_obs=np.roll(obs, -1, axis=0),
                action_mode=modes,
                success=n == 4,
                states=rng.normal(size=(n, 11)),
            )
        )
    return eps


def robomimic_read(path, obs_keys, filter_key=None):
    """What robomimic's SequenceDataset (load_demo_info / load_dataset_in_memory) and
    FileUtils.get_env_metadata_from_dataset / get_shape_metadata_from_dataset read."""
    with h5py.File(path, "r") as f:
        env_meta = json.loads(f["data"].attrs["env_args"])
        if filter_key is not None:
            demos = [elem.decode("utf-8") for elem in np.array(f[f"mask/{filter_key}"][:])]
        else:
            demos = list(f["data"].keys())
        demos = sorted(demos, key=lambda x: int(x[5:]))
        total = f["data"].attrs["total"]
        out = {}
        for ep in demos:
            n = f[f"data/{ep}"].attrs["num_samples"]
            out[ep] = {
                "num_samples": n,
                "obs": {k: f[f"data/{ep}/obs/{k}"][()] for k in obs_keys},
                "next_obs": {k: f[f"data/{ep}/next_obs/{k}"][()] for k in obs_keys},
                **{k: f[f"data/{ep}/{k}"][()] for k in ("actions", "rewards", "dones", "states")},
            }
        first = f[f"data/{demos[0]}"] if demos else None
        shapes = {k: first[f"obs/{k}"].shape[1:] for k in obs_keys} if first else {}
        action_dim = first["actions"].shape[1] if first else None
    return env_meta, total, out, shapes, action_dim


def test_written_file_follows_robomimic_layout(tmp_path):
    rng = np.random.default_rng(0)
    eps = _episodes(rng)
    path = write_dataset(
        tmp_path / "d.hdf5", eps, env_args=ENV, obs_layout=LAYOUT, masks={"condition_A": [0, 2]}
    )
    keys = [k for k, _ in LAYOUT]
    env_meta, total, demos, shapes, action_dim = robomimic_read(path, keys)
    assert set(env_meta) == {"env_name", "type", "env_kwargs"}
    assert env_meta["env_name"] == "NutAssemblyRound" and env_meta["type"] == 1  # robosuite
    assert env_meta["env_kwargs"] == {"robots": "UR5e", "control_freq": 20, "lite_physics": True}
    assert total == 9 and list(demos) == ["demo_0", "demo_1", "demo_2"]
    assert shapes == {"RoundNut_pos": (3,), "robot0_eef_pos": (3,), "robot0_gripper_qpos": (2,)}
    assert action_dim == 5
    for ep, d in zip(eps, demos.values()):
        n = len(ep)
        assert d["num_samples"] == n
        np.testing.assert_array_equal(np.concatenate([d["obs"][k] for k in keys], axis=1), ep.obs)
        np.testing.assert_array_equal(np.concatenate([d["next_obs"][k] for k in keys], axis=1), ep.next_obs)
        np.testing.assert_array_equal(d["actions"], ep.actions)
        np.testing.assert_array_equal(d["states"], ep.states)
        assert d["rewards"].shape == (n,) and d["dones"].shape == (n,) and d["dones"][-1] == 1
    # filter keys: the caller's, and human / human_only
    assert list(robomimic_read(path, keys, "condition_A")[2]) == ["demo_0", "demo_2"]
    assert list(robomimic_read(path, keys, "human")[2]) == ["demo_0", "demo_1"]
    assert list(robomimic_read(path, keys, "human_only")[2]) == ["demo_1"]
    with h5py.File(path) as f:
        assert f["data/demo_0/action_mode"][()].tolist() == [MODE_ROBOT, MODE_ROBOT, MODE_HUMAN, MODE_HUMAN]
        assert list(f["data/demo_0/obs"]) == keys  # stored in the layout's order
    # world-readable like the CSVs (0666 less the umask)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    # our loader: flat vectors and the settings as given
    ds = load_dataset(path)
    assert ds.env_args == ENV and ds.obs_layout == LAYOUT and len(ds) == 3
    for a, b in zip(ds.episodes, eps):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.next_obs, b.next_obs)
        np.testing.assert_array_equal(a.action_mode, b.action_mode)
    assert robomimic_env_args({"task": "stack"})["env_name"] == "Stack"


def test_without_a_layout_one_flat_key(tmp_path):
    rng = np.random.default_rng(1)
    path = write_dataset(tmp_path / "d.hdf5", _episodes(rng)[:1], env_args={})
    with h5py.File(path) as f:
        assert list(f["data/demo_0/obs"]) == ["flat"] and f["data/demo_0/obs/flat"].shape == (4, 8)
    assert load_dataset(path).episodes[0].obs.shape == (4, 8)


def _write_old_layout(path, eps, env_args, layout):
    """A file as the previous release ("thrifty-study/1") wrote it: flat obs, flat env_args."""
    with h5py.File(path, "w") as f:
        g = f.create_group("data")
        g.attrs["format"] = "thrifty-study/1"
        g.attrs["env_args"] = json.dumps(env_args)
        g.attrs["obs_layout"] = json.dumps([list(x) for x in layout])
        g.attrs["total"] = sum(len(e) for e in eps)
        for i, ep in enumerate(eps):
            d = g.create_group(f"demo_{i}")
            for k, v in (
                ("obs", ep.obs),
                ("next_obs", ep.next_obs),
                ("actions", ep.actions),
                ("rewards", ep.rewards),
                ("dones", ep.dones),
                ("action_mode", ep.action_mode),
                ("states", ep.states),
            ):
                d.create_dataset(k, data=v)
            d.attrs["num_samples"] = len(ep)
            d.attrs["success"] = ep.success
        m = f.create_group("mask")
        m.create_dataset("ThriftyDAgger", data=np.array(["demo_0"], dtype="S"))


def test_old_layout_still_loads(tmp_path):
    rng = np.random.default_rng(2)
    eps = _episodes(rng)
    p = tmp_path / "old.hdf5"
    _write_old_layout(p, eps, ENV, LAYOUT)
    ds = load_dataset(p)
    assert ds.env_args == ENV and ds.obs_layout == LAYOUT
    for a, b in zip(ds.episodes, eps):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.states, b.states)
        assert a.success == b.success
    obs, act = ds.stacked(modes=[MODE_HUMAN])
    assert len(obs) == 5


def test_a_robomimic_file_loads(tmp_path):
    """A file robomimic wrote (no thrifty_env_args): env_args flattened, obs keys concatenated."""
    p = tmp_path / "rm.hdf5"
    with h5py.File(p, "w") as f:
        g = f.create_group("data")
        g.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"robots": "Panda"}})
        g.attrs["total"] = 2
        d = g.create_group("demo_0")
        d.attrs["num_samples"] = 2
        for grp in ("obs", "next_obs"):
            d.create_dataset(f"{grp}/object", data=np.ones((2, 3)))
            d.create_dataset(f"{grp}/robot0_eef_pos", data=np.zeros((2, 3)))
        d.create_dataset("actions", data=np.zeros((2, 7)))
        d.create_dataset("rewards", data=[0.0, 1.0])
        d.create_dataset("dones", data=[0, 1])
        d.create_dataset("states", data=np.zeros((2, 4)))
    ds = load_dataset(p)
    assert ds.env_args == {"env_name": "Lift", "robots": "Panda"}
    assert ds.episodes[0].obs.shape == (2, 6) and ds.episodes[0].success


@pytest.fixture(scope="module")
def exported_file(tmp_path_factory):
    from fake_session import drive_session, small_config

    from study.export import export_study
    from study.protocol import Study
    from thrifty_core.events import FakeClock

    tmp = tmp_path_factory.mktemp("rm")
    db = tmp / "s.sqlite"
    clock = FakeClock()
    with Study.create(db, small_config(6), clock) as s:
        for i in range(2):
            drive_session(s, s.add_participant(f"P{i}"), clock, seed=30 + i)
    return export_study(db, tmp / "x") / "transitions.hdf5"


def test_export_follows_robomimic_layout(exported_file):
    with h5py.File(exported_file) as f:
        layout = [k for k, _ in json.loads(f["data"].attrs["obs_layout"])]
        masks = {k: [x.decode() for x in f["mask"][k][:]] for k in f["mask"]}
        conds = {f[f"data/{d}"].attrs["condition"] for d in f["data"]}
        human = [d for d in f["data"] if (f[f"data/{d}/action_mode"][()] == MODE_HUMAN).any()]
    assert len(layout) == 11 and layout[0] == "RoundNut_pos"
    env_meta, total, demos, shapes, _ = robomimic_read(exported_file, layout)
    assert env_meta["env_name"] == "NutAssemblyRound" and env_meta["type"] == 1
    # the fake session's condition_start names only our settings: none is a robosuite.make argument
    assert env_meta["env_kwargs"] == {}
    with h5py.File(exported_file) as f:
        assert json.loads(f["data"].attrs["thrifty_env_args"])["action_scale"] == 2.0
    assert total == sum(d["num_samples"] for d in demos.values())
    assert sum(int(np.prod(s)) for s in shapes.values()) == 51
    assert set(masks) == (
        {f"condition_{c}" for c in conds} | {"participant_P0", "participant_P1", "human", "human_only"}
    )
    assert sorted(masks["participant_P0"] + masks["participant_P1"]) == sorted(demos)
    assert sorted(masks["human"]) == sorted(human) and human
    for key in masks:
        robomimic_read(exported_file, layout, key)  # every filter key names real demos


def test_a_task_dataset_env_args_are_robosuite_make_arguments(tmp_path):
    """A dataset of a real task (as `demos` writes it: the task's spec.env_kwargs and layout):
    env_args' env_kwargs are arguments robosuite.make takes for env_name (what robomimic's
    EnvRobosuite calls), and the stored states restore with robomimic's set_state_from_flattened."""
    import inspect

    from robosuite.environments.base import REGISTERED_ENVS

    from thrifty_core.datasets import EpisodeRecorder
    from thrifty_core.tasks import make_task

    task = make_task("peg")
    try:
        rec = EpisodeRecorder(seed=0)
        obs = task.reset(seed=0)
        for _ in range(3):
            state = task.get_state()
            nxt, *_ = task.step(np.array([0.5, 0.0, 0.0, 0.0, 0.0]))
            rec.add(obs, np.array([0.5, 0.0, 0.0, 0.0, 0.0]), nxt, 0, state)
            obs = nxt
        env_args = dict(task.spec.env_kwargs, task="peg", supervisor_mode="keys")
        p = write_dataset(
            tmp_path / "d.hdf5", [rec.finish(False)], env_args=env_args, obs_layout=task.spec.obs_layout
        )
        layout = [k for k, _ in task.spec.obs_layout]
        env_meta, total, demos, shapes, action_dim = robomimic_read(p, layout)
        assert total == 3 and action_dim == 5 and sum(int(np.prod(s)) for s in shapes.values()) == 51
        kw = env_meta["env_kwargs"]
        assert kw["lite_physics"] is True and kw["robots"] == "UR5e" and "action_scale" not in kw
        params = {  # the keyword arguments of the env class and the classes it passes **kwargs to
            name
            for cls in REGISTERED_ENVS[env_meta["env_name"]].__mro__
            if "__init__" in vars(cls)
            for name in inspect.signature(cls.__init__).parameters
        }
        assert set(kw) <= params, set(kw) - params
        # robomimic's reset_to: sim.set_state_from_flattened(states[i]) (our extra numbers after
        # time, qpos, qvel are ignored by it); the robot is back where the demo started
        sim = task.env.sim
        sim.set_state_from_flattened(demos["demo_0"]["states"][0])
        sim.forward()
        np.testing.assert_allclose(
            task.env._get_observations(force_update=True)["robot0_eef_pos"],
            demos["demo_0"]["obs"]["robot0_eef_pos"][0],
            atol=1e-6,
        )
        assert load_dataset(p).env_args == env_args
    finally:
        task.close()
