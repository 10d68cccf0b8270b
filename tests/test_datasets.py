"""HDF5 dataset layout, loader, atomic writes, bad files, and the paper-demo converter."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from thrifty_core.datasets import (
    MODE_HUMAN,
    MODE_OFFLINE,
    MODE_ROBOT,
    Episode,
    EpisodeRecorder,
    convert_paper_demos,
    load_dataset,
    obs_by_key,
    split_paper_demos,
    write_dataset,
)
from thrifty_core.errors import DatasetError

PAPER = Path(__file__).resolve().parents[2] / "shared" / "data" / "robosuite-30-human-demos.npz"
LAYOUT = [("a", 2), ("b", 3)]


def _episode(n: int, rng: np.random.Generator, success=True, modes=None) -> Episode:
    rec = EpisodeRecorder(seed=5, robot=2)
    for i in range(n):
        mode = modes[i] if modes is not None else MODE_OFFLINE
        rec.add(rng.normal(size=5), rng.uniform(-1, 1, 5), rng.normal(size=5), mode, rng.normal(size=7))
    return rec.finish(success)


def test_round_trip_layout(tmp_path):
    rng = np.random.default_rng(0)
    eps = [_episode(4, rng), _episode(3, rng, success=False, modes=[0, 1, 1])]
    path = write_dataset(tmp_path / "d.hdf5", eps, env_args={"task": "peg"}, obs_layout=LAYOUT)
    with h5py.File(path) as f:
        g = f["data"]
        assert sorted(g.keys()) == ["demo_0", "demo_1"]
        assert g.attrs["total"] == 7
        for name in ("obs", "actions", "rewards", "dones", "states", "action_mode", "next_obs"):
            assert name in g["demo_0"], name
        np.testing.assert_array_equal(g["demo_0/rewards"][()], [0, 0, 0, 1])
        np.testing.assert_array_equal(g["demo_1/rewards"][()], [0, 0, 0])  # failed: no goal
        np.testing.assert_array_equal(g["demo_1/dones"][()], [0, 0, 1])
        np.testing.assert_array_equal(g["demo_1/action_mode"][()], [MODE_ROBOT, MODE_HUMAN, MODE_HUMAN])
    ds = load_dataset(path)
    assert ds.env_args == {"task": "peg"} and ds.obs_layout == LAYOUT
    assert ds.num_transitions == 7 and len(ds) == 2
    np.testing.assert_array_equal(ds.episodes[0].obs, eps[0].obs)
    np.testing.assert_array_equal(ds.episodes[1].states, eps[1].states)
    assert ds.episodes[0].seed == 5 and ds.episodes[0].robot == 2
    obs, act = ds.stacked(modes=[MODE_HUMAN])
    assert obs.shape == (2, 5) and act.shape == (2, 5)
    parts = obs_by_key(ds.episodes[0].obs, LAYOUT)
    np.testing.assert_array_equal(parts["b"], eps[0].obs[:, 2:5])


def test_write_is_atomic_and_keeps_the_old_file_on_failure(tmp_path):
    rng = np.random.default_rng(1)
    target = tmp_path / "d.hdf5"
    write_dataset(target, [_episode(2, rng)], env_args={}, obs_layout=LAYOUT)
    before = target.read_bytes()

    def broken():
        yield _episode(2, rng)
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        write_dataset(target, broken(), env_args={}, obs_layout=LAYOUT)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.hdf5"]  # no temp file left behind


def test_mismatched_episode_arrays_are_refused():
    with pytest.raises(DatasetError, match="disagree in length"):
        Episode(
            obs=np.zeros((3, 2)),
            actions=np.zeros((2, 5)),
            next_obs=np.zeros((3, 2)),
            action_mode=np.zeros(3),
            success=True,
        )


@pytest.mark.parametrize("content, needle", [(b"not hdf5 at all", "not an HDF5 file"), (None, "not found")])
def test_unreadable_dataset_gives_clear_error(tmp_path, content, needle):
    p = tmp_path / "bad.hdf5"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(DatasetError, match=needle):
        load_dataset(p)


def test_hdf5_without_data_group(tmp_path):
    p = tmp_path / "other.hdf5"
    with h5py.File(p, "w") as f:
        f.create_dataset("x", data=[1, 2])
    with pytest.raises(DatasetError, match="no 'data' group"):
        load_dataset(p)


def test_split_at_nut_jumps():
    obs = np.zeros((10, 51))
    obs[4:, 0] = 0.5  # a reset teleports the nut 0.5 m
    obs[7:, 1] = 0.3
    obs[2, 2] = 0.01  # small motion inside an episode: no split
    parts = split_paper_demos(obs, np.zeros((10, 5)))
    assert [len(o) for o, _ in parts] == [4, 3, 3]


@pytest.mark.skipif(not PAPER.exists(), reason="the paper's demo file is not on this machine")
def test_convert_paper_demos(tmp_path):
    ds = convert_paper_demos(PAPER, tmp_path / "paper.hdf5")
    assert len(ds) == 30
    assert ds.num_transitions == 2687
    obs, act = ds.stacked()
    assert obs.shape == (2687, 51) and act.shape == (2687, 5)
    assert set(np.unique(act[:, :3])) <= {-1.0, 0.0, 1.0}
    assert set(np.round(np.unique(np.abs(act[:, 3])), 2)) <= {0.0, 0.45, 0.9}
    assert set(np.unique(act[:, 4])) == {-1.0, 1.0}
    assert all(e.success and np.all(e.action_mode == MODE_OFFLINE) for e in ds)
    assert ds.episodes[0].states.shape == (len(ds.episodes[0]), 0)
