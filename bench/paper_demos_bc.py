"""How does BC trained on the paper's 30 human demos (robosuite 1.2) do in our robosuite 1.5 env?

Three BC policies (the ensemble, paper hyperparameters), each evaluated on the same seeded
episodes:

* ``paper-raw``: trained on the converted paper demos, fed our observations as they are;
* ``paper-mapped``: the same policy, fed our observations mapped into the demos' frames
  (robosuite 1.5's UR5e gripper frame is rotated -90 deg about z relative to 1.2, its last wrist
  joint starts pi/2 further, the gripper joints read slightly differently; actions are in the
  base frame and need no change);
* ``ours``: trained on 30 demos of our key-press supervisor (runs/peg_demos45.hdf5).

    .venv/bin/python bench/paper_demos_bc.py --episodes 20 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

PAPER = Path(__file__).resolve().parents[2] / "shared" / "data" / "robosuite-30-human-demos.npz"


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def qz(theta: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(theta / 2), np.cos(theta / 2)])


class ToPaperFrames:
    """Map a robosuite 1.5 peg observation into the robosuite 1.2 frames of the paper's demos."""

    def __init__(self, slices: dict[str, slice], gripper_offset: np.ndarray) -> None:
        self.s = slices
        self.gripper_offset = gripper_offset

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        s = self.s
        o = obs.copy()
        p = obs[s["RoundNut_to_robot0_eef_pos"]]
        o[s["RoundNut_to_robot0_eef_pos"]] = [p[1], -p[0], p[2]]  # rotate by -90 deg about z
        o[s["RoundNut_to_robot0_eef_quat"]] = qmul(qz(-np.pi / 2), obs[s["RoundNut_to_robot0_eef_quat"]])
        o[s["robot0_eef_quat"]] = qmul(obs[s["robot0_eef_quat"]], qz(np.pi / 2))
        cos, sin = obs[s["robot0_joint_pos_cos"]].copy(), obs[s["robot0_joint_pos_sin"]].copy()
        ang = np.arctan2(sin[5], cos[5]) + np.pi / 2
        cos[5], sin[5] = np.cos(ang), np.sin(ang)
        o[s["robot0_joint_pos_cos"]], o[s["robot0_joint_pos_sin"]] = cos, sin
        o[s["robot0_gripper_qpos"]] = obs[s["robot0_gripper_qpos"]] + self.gripper_offset
        return o


def fit_bc(obs: np.ndarray, act: np.ndarray, seed: int = 0):
    from thrifty_core.learning.agent import Agent, AgentConfig

    agent = Agent(AgentConfig(algorithm="bc", obs_dim=obs.shape[1], seed=seed))
    agent.fit_initial(obs, act)
    return agent


def evaluate(task, policy, seeds) -> tuple[int, float]:
    from thrifty_core.rollouts import autonomous_rollouts

    _, succ, lengths = autonomous_rollouts(task, policy, seeds)
    return succ, float(np.mean(lengths))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--ours", default="runs/peg_demos45.hdf5")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from thrifty_core.datasets import convert_paper_demos, load_dataset
    from thrifty_core.tasks import make_task

    if not PAPER.exists():
        raise SystemExit(f"{PAPER} is not on this machine")
    tmp = Path("/tmp/paper-demos.hdf5")
    paper = convert_paper_demos(PAPER, tmp)
    p_obs, p_act = paper.stacked()
    task = make_task("peg")
    sl = task.spec.obs_slices()
    resets = np.array([task.reset(seed=10_000 + i) for i in range(20)])
    demo_first = np.array([e.obs[0] for e in paper])
    g = sl["robot0_gripper_qpos"]
    mapper = ToPaperFrames(sl, demo_first[:, g].mean(0) - resets[:, g].mean(0))
    mapped = np.array([mapper(o) for o in resets])
    # how far our reset observations are from the demos' resets, per key, before/after mapping
    gap = {}
    for key, s in sl.items():
        if key.startswith("RoundNut_pos") or key.startswith("RoundNut_quat") or "vel" in key:
            continue  # random per episode / zero at rest
        gap[key] = (
            float(np.abs(resets[:, s].mean(0) - demo_first[:, s].mean(0)).max()),
            float(np.abs(mapped[:, s].mean(0) - demo_first[:, s].mean(0)).max()),
        )
    res: dict = {"episodes": args.episodes, "reset_gap_before_after": gap}
    for k, v in gap.items():
        print(f"{k:32s} max |mean diff| at reset: raw {v[0]:.3f} -> mapped {v[1]:.3f}", flush=True)
    seeds = list(range(args.episodes))
    t0 = time.time()
    bc_paper = fit_bc(p_obs, p_act)
    res["paper_raw"] = evaluate(task, lambda o: bc_paper.evaluate(o).action, seeds)
    print("BC(paper demos), raw obs:", res["paper_raw"], flush=True)
    res["paper_mapped"] = evaluate(task, lambda o: bc_paper.evaluate(mapper(o)).action, seeds)
    print("BC(paper demos), mapped obs:", res["paper_mapped"], flush=True)
    if Path(args.ours).exists():
        ours = load_dataset(args.ours)
        ours.episodes = ours.episodes[:30]
        o_obs, o_act = ours.stacked()
        bc_ours = fit_bc(o_obs, o_act)
        res["ours"] = evaluate(task, lambda o: bc_ours.evaluate(o).action, seeds)
        res["ours_transitions"] = int(len(o_obs))
        print("BC(our 30 key-press demos):", res["ours"], flush=True)
    res["paper_transitions"] = int(len(p_obs))
    res["seconds"] = time.time() - t0
    task.close()
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
