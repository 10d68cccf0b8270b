"""Prepare what the live app needs once: offline demos and a base policy per algorithm.

The paper's user study starts every condition from the same kind of base policy: behaviour
cloning on 30 demonstrations of the study's task setting (doubled action magnitude, injected
noise), plus each algorithm's own gate (ThriftyDAgger's thresholds and Q-risk, the discrepancy
classifier of SafeDAgger/LazyDAgger). We collect the demos with the key-press supervisor (it
acts like a person at the keyboard), fit one agent per algorithm, and cache everything under a
key of the settings, so a second ``serve`` starts in seconds.

Cache layout: ``<cache>/<key>/{demos.hdf5, agents/<algo>/ (checkpoint), manifest.json}``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable

from thrifty_core.errors import ThriftyError

CACHE_VERSION = 1
DEFAULT_ALGORITHMS = ("thrifty", "lazydagger", "safedagger", "hgdagger")
Progress = Callable[[str, float, str], None]  # (stage, fraction 0..1, detail)


def default_cache_dir() -> Path:
    env = os.environ.get("THRIFTY_CACHE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "cache"


@dataclass(frozen=True)
class PrepareConfig:
    task: str = "peg"
    action_scale: float = 2.0
    noise_std: float = 0.1414
    horizon: int | None = None
    demos: int = 30
    demo_mode: str = "keys"
    seed: int = 0
    q_rollouts: int = 10
    algorithms: tuple[str, ...] = DEFAULT_ALGORITHMS
    workers: int = 2
    policy_steps: int | None = None  # None: the paper's 5 x 500 (tests and quick demos use fewer)
    q_steps: int | None = None

    def task_options(self) -> dict[str, Any]:
        opts: dict[str, Any] = {"action_scale": self.action_scale, "noise_std": self.noise_std}
        if self.horizon is not None:
            opts["horizon"] = self.horizon
        return opts

    def key(self) -> str:
        d = asdict(self)
        d.pop("workers")
        d.pop("algorithms")
        d["cache_version"] = CACHE_VERSION
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


@dataclass
class Prepared:
    folder: Path
    config: PrepareConfig
    agents: dict[str, Path] = field(default_factory=dict)
    demos: Path | None = None

    def load_agent(self, algorithm: str):
        from thrifty_core.learning.checkpoint import load_agent

        if algorithm not in self.agents:
            raise ThriftyError(f"no prepared policy for {algorithm!r}; prepared: {', '.join(self.agents)}")
        return load_agent(self.agents[algorithm])


def _collect_chunk(task: str, n: int, seed: int, mode: str, options: dict[str, Any]):
    from thrifty_core.demos import collect_demos

    eps, stats, t = collect_demos(task, n, mode=mode, seed=seed, task_options=options)
    t.close()
    return eps, stats


def _rollout_chunk(task: str, options: dict[str, Any], agent_bytes: bytes, seeds: list[int]):
    from thrifty_core.learning.agent import Agent
    from thrifty_core.rollouts import autonomous_rollouts
    from thrifty_core.tasks import make_task

    agent = Agent.from_bytes(agent_bytes)
    env = make_task(task, **options)
    try:
        return autonomous_rollouts(env, lambda obs: agent.evaluate(obs).action, seeds)[0]
    finally:
        env.close()


def is_prepared(config: PrepareConfig, cache_dir: Path | None = None) -> Prepared | None:
    folder = (cache_dir or default_cache_dir()) / config.key()
    manifest = folder / "manifest.json"
    if not manifest.exists():
        return None
    try:
        m = json.loads(manifest.read_text())
    except json.JSONDecodeError:
        return None
    agents = {a: folder / p for a, p in m.get("agents", {}).items()}
    if not all(a in agents and agents[a].exists() for a in config.algorithms):
        return None
    return Prepared(folder, config, agents, folder / "demos.hdf5")


def prepare(config: PrepareConfig, cache_dir: Path | None = None, progress: Progress | None = None) -> Prepared:
    """Build (or reuse) the demos and one checkpoint per algorithm."""
    import numpy as np

    from thrifty_core.datasets import load_dataset, write_dataset
    from thrifty_core.demos import SEED_DEMOS
    from thrifty_core.learning.agent import Agent, AgentConfig
    from thrifty_core.learning.checkpoint import save_agent
    from thrifty_core.learning.qrisk import Transitions
    from thrifty_core.rollouts import TRANSITION_KEYS, concat_transitions, episode_transitions
    from thrifty_core.tasks import make_task

    say = progress or (lambda stage, frac, detail: None)
    done = is_prepared(config, cache_dir)
    if done is not None:
        say("ready", 1.0, f"cached in {done.folder}")
        return done
    folder = (cache_dir or default_cache_dir()) / config.key()
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(asdict(config), indent=2))
    ctx = get_context("spawn")
    t_start = time.time()
    # ---------------------------------------------------------------- demos
    demos_path = folder / "demos.hdf5"
    if demos_path.exists():
        demo_eps = load_dataset(demos_path).episodes
    else:
        chunks = max(1, min(config.workers * 3, config.demos))
        sizes = [config.demos // chunks + (1 if i < config.demos % chunks else 0) for i in range(chunks)]
        demo_eps = []
        got = 0
        say("demos", 0.0, f"collecting {config.demos} demonstrations with the scripted supervisor")
        with ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx) as pool:
            futs = [pool.submit(_collect_chunk, config.task, n, SEED_DEMOS + 1000 * config.seed + 100 * i,
                                config.demo_mode, config.task_options()) for i, n in enumerate(sizes) if n]
            results = {}
            for fut in as_completed(futs):
                eps, _ = fut.result()
                results[futs.index(fut)] = eps
                got += len(eps)
                say("demos", got / config.demos, f"{got}/{config.demos} demonstrations")
        for i in sorted(results):
            demo_eps.extend(results[i])
        probe = make_task(config.task, **config.task_options())
        env_args = dict(probe.spec.env_kwargs, task=config.task, supervisor_mode=config.demo_mode)
        layout = probe.spec.obs_layout
        probe.close()
        write_dataset(demos_path, demo_eps, env_args=env_args, obs_layout=layout, source="serve:prepare")
    obs = np.concatenate([e.obs for e in demo_eps])
    act = np.concatenate([e.actions for e in demo_eps])
    # ---------------------------------------------------------------- agents
    agents: dict[str, Path] = {}
    n_alg = len(config.algorithms)
    for k, algo in enumerate(config.algorithms):
        target = folder / "agents" / algo
        if (target / "meta.json").exists() or (target.exists() and any(target.iterdir())):
            agents[algo] = target
            continue
        base = k / n_alg

        def fit_progress(stage: str, d: int, n: int, _base=base, _algo=algo) -> None:
            say("policies", _base + (d / max(n, 1)) / n_alg * 0.5, f"{_algo}: {stage} {d}/{n}")

        agent = Agent(AgentConfig(algorithm=algo, obs_dim=obs.shape[1], act_dim=5, seed=config.seed))
        agent.fit_initial(obs, act, fit_progress, steps=config.policy_steps)
        if agent.spec.uses_risk:
            say("policies", base + 0.5 / n_alg, f"{algo}: {config.q_rollouts} autonomous rollouts for Q-risk")
            seeds = [400_000 + i for i in range(config.q_rollouts)]
            halves = [seeds[i :: config.workers] for i in range(config.workers)]
            blob = agent.to_bytes()
            with ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx) as pool:
                parts = [f.result() for f in [pool.submit(_rollout_chunk, config.task, config.task_options(), blob, h)
                                              for h in halves if h]]
            both = concat_transitions(*parts, episode_transitions(demo_eps))
            agent.fit_q(Transitions(*(both[k] for k in TRANSITION_KEYS)), fit_progress, steps=config.q_steps)
        tmp = folder / "agents" / f".{algo}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        save_agent(agent, tmp)
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
        agents[algo] = target
        say("policies", (k + 1) / n_alg, f"{algo} ready")
    manifest = {"agents": {a: str(p.relative_to(folder)) for a, p in agents.items()},
                "demos": "demos.hdf5", "transitions": int(len(obs)), "seconds": time.time() - t_start,
                "created": time.time()}
    tmp = folder / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, folder / "manifest.json")
    say("ready", 1.0, f"prepared in {time.time() - t_start:.0f} s")
    return Prepared(folder, config, agents, demos_path)
