"""Prepare what the live app needs once: offline demos and a base policy per algorithm.

The paper's user study starts every condition from the same kind of base policy: behaviour
cloning on 30 demonstrations of the study's task setting (doubled action magnitude, injected
noise), plus each algorithm's own gate (ThriftyDAgger's thresholds and Q-risk, the discrepancy
classifier of SafeDAgger/LazyDAgger). We collect the demos with the key-press supervisor (it
acts like a person at the keyboard), fit one agent per algorithm, and cache everything under a
key of the settings, so a second ``serve`` starts in seconds.

Cache layout: ``<cache>/<key>/{demos.hdf5, agents/<algo>/ (checkpoint), manifest.json}``.

Progress is one bar over the whole preparation (:class:`ProgressPlan`): each part that still has
to run (the demos, then per algorithm its policy, classifier, Q-risk rollouts and Q fit) gets a
share, and the bar never goes back. The demo workers report every env step, so the bar moves
within seconds of the start rather than only when a demonstration is finished.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import shutil
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from thrifty_core.errors import ThriftyError
from thrifty_core.learning.gating import USER_STUDY_ALGORITHMS

CACHE_VERSION = 1
DEFAULT_ALGORITHMS = USER_STUDY_ALGORITHMS  # the paper's user study conditions (the registry says which)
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


class ProgressPlan:
    """One progress bar over several parts: ``(part, weight)`` in order; never goes back.

    ``plan(part, frac, stage, detail)`` reports ``frac`` (0..1) of ``part``; the overall value is
    the finished parts' weights plus ``frac`` of this one's, at least the last value reported
    (a part that starts over, or a part reported out of order, holds the bar still). Parts not
    in the plan (already cached) only update the text.
    """

    def __init__(self, say: Progress, parts: list[tuple[str, float]]) -> None:
        self.say = say
        total = sum(w for _, w in parts) or 1.0
        self.start: dict[str, float] = {}
        self.weight: dict[str, float] = {}
        at = 0.0
        for name, w in parts:
            self.start[name] = at / total
            self.weight[name] = w / total
            at += w
        self.value = 0.0

    def __call__(self, part: str, frac: float, stage: str, detail: str) -> float:
        if part in self.start:
            f = min(1.0, max(0.0, float(frac))) if frac == frac else 0.0
            self.value = max(self.value, min(1.0, self.start[part] + self.weight[part] * f))
        self.say(stage, self.value, detail)
        return self.value

    def through(self, prefix: str, stage: str, detail: str) -> float:
        """Every part whose name starts with ``prefix`` is done."""
        ends = [self.start[p] + self.weight[p] for p in self.start if p.startswith(prefix)]
        self.value = max([self.value, *ends])
        self.say(stage, self.value, detail)
        return self.value

    def done(self, stage: str, detail: str) -> float:
        self.value = 1.0
        self.say(stage, 1.0, detail)
        return 1.0


def plan_parts(config: PrepareConfig, collect_demos: bool, algorithms: list[str]) -> list[tuple[str, float]]:
    """The parts of a preparation and their rough relative durations (seconds on one core)."""
    from thrifty_core.learning.gating import ALGORITHMS

    policy = 0.02 * (config.policy_steps if config.policy_steps is not None else 2500)
    q_fit = 0.02 * (config.q_steps if config.q_steps is not None else 2500)
    workers = max(1, config.workers)
    parts: list[tuple[str, float]] = []
    if collect_demos:
        parts.append(("demos", 10.0 + 4.0 * config.demos / min(workers, config.demos)))
    for algo in algorithms:
        spec = ALGORITHMS[algo]
        parts.append((f"{algo}:policy", policy))
        if spec.uses_classifier:
            parts.append((f"{algo}:classifier", 0.5 * policy))
        if spec.uses_risk:
            parts.append((f"{algo}:rollouts", 10.0 + 8.0 * config.q_rollouts / workers))
            parts.append((f"{algo}:q", q_fit))
    return parts


# demo workers report their progress through this queue (set in each pool process)
_PROGRESS_QUEUE = None


def _init_progress(q) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = q


def _collect_chunk(task: str, n: int, seed: int, mode: str, options: dict[str, Any], chunk: int = 0):
    from thrifty_core.demos import collect_demos

    q = _PROGRESS_QUEUE
    kept = [0, 0]  # successes, transitions

    def attempt(successes: int, attempts: int, transitions: int) -> None:
        kept[:] = [successes, transitions]
        if q is not None:
            q.put((chunk, successes, 0, transitions))

    def step(t: int) -> None:
        if q is not None:
            q.put((chunk, kept[0], t, kept[1]))

    eps, stats, t = collect_demos(
        task, n, mode=mode, seed=seed, task_options=options, progress=attempt, on_step=step
    )
    t.close()
    return eps, stats


class _DemoProgress:
    """Demonstrations so far, counting the running attempts by their env steps."""

    GUESS_STEPS = 60  # a demo's length before the first one is known (peg: about 50)

    def __init__(self, sizes: list[int]) -> None:
        self.sizes = sizes
        self.chunks = {i: (0, 0, 0) for i in range(len(sizes))}  # successes, steps, transitions

    def update(self, chunk: int, successes: int, steps: int, transitions: int) -> None:
        self.chunks[chunk] = (successes, steps, transitions)

    def finished(self, chunk: int) -> None:
        s, _, tr = self.chunks[chunk]
        self.chunks[chunk] = (self.sizes[chunk], 0, tr)

    @property
    def demos(self) -> int:
        return sum(min(s, self.sizes[i]) for i, (s, _, _) in self.chunks.items())

    @property
    def fraction(self) -> float:
        succ = sum(s for s, _, _ in self.chunks.values())
        trans = sum(tr for _, _, tr in self.chunks.values())
        length = trans / succ if succ else self.GUESS_STEPS
        done = 0.0
        for i, (s, steps, _) in self.chunks.items():
            part = min(0.95, steps / max(length, 1.0)) if s < self.sizes[i] else 0.0
            done += min(self.sizes[i], s + part)
        return done / max(1, sum(self.sizes))


def _rollout_chunk(task: str, options: dict[str, Any], agent_bytes: bytes, seeds: list[int], chunk: int = 0):
    from thrifty_core.learning.agent import Agent
    from thrifty_core.rollouts import autonomous_rollouts
    from thrifty_core.tasks import make_task

    agent = Agent.from_bytes(agent_bytes)
    env = make_task(task, **options)
    q = _PROGRESS_QUEUE
    most = len(seeds) * env.spec.horizon  # an episode that fails runs to the horizon
    steps = [0]

    def policy(obs):
        steps[0] += 1
        if q is not None:
            q.put((chunk, steps[0], most))
        return agent.evaluate(obs).action

    try:
        return autonomous_rollouts(env, policy, seeds)[0]
    finally:
        env.close()


def _wait_reporting(
    futs: list,
    reports,
    on_report: Callable[..., None],
    show: Callable[[], None],
    on_done: Callable[[int], None] | None = None,
    every: float = 0.5,
) -> None:
    """Wait for the pool's futures: pass each worker report to ``on_report`` as it comes, and
    call ``show`` (the progress bar) at most every ``every`` seconds and when a future ends."""
    pending = set(futs)
    while pending:
        finished, pending = wait(pending, timeout=every, return_when=FIRST_COMPLETED)
        while True:
            try:
                on_report(*reports.get_nowait())
            except queue.Empty:
                break
        for fut in finished:
            fut.result()  # raise a worker's error here
            if on_done is not None:
                on_done(futs.index(fut))
        show()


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


@contextlib.contextmanager
def _worker_pool(workers: int, ctx: Any, reports: Any) -> Iterator[ProcessPoolExecutor]:
    """A process pool for the collection and rollout chunks that, when the block fails or is
    interrupted (Ctrl-C, ``kill`` = SIGTERM: app.cli), cancels what has not started and ends
    its worker processes at once: the executor's own exit would wait for every submitted chunk
    (minutes), and a SIGTERM reaches only this process, so its workers would go on alone."""
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_init_progress, initargs=(reports,)
    )
    try:
        yield pool
    except BaseException:
        procs = list((getattr(pool, "_processes", None) or {}).values())  # no public API in 3.11
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(5)
        raise
    pool.shutdown(wait=True)


def prepare(
    config: PrepareConfig, cache_dir: Path | None = None, progress: Progress | None = None
) -> Prepared:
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

    def _agent_ready(algo: str) -> bool:
        target = folder / "agents" / algo
        return (target / "meta.json").exists() or (target.exists() and any(target.iterdir()))

    plan = ProgressPlan(
        say,
        plan_parts(config, not demos_path.exists(), [a for a in config.algorithms if not _agent_ready(a)]),
    )
    if demos_path.exists():
        demo_eps = load_dataset(demos_path).episodes
    else:
        chunks = max(1, min(config.workers * 3, config.demos))
        sizes = [config.demos // chunks + (1 if i < config.demos % chunks else 0) for i in range(chunks)]
        demo_eps = []
        sizes = [n for n in sizes if n]
        tally = _DemoProgress(sizes)
        plan("demos", 0.0, "demos", f"collecting {config.demos} demonstrations with the scripted supervisor")
        reports = ctx.Queue()
        with _worker_pool(config.workers, ctx, reports) as pool:
            futs = [
                pool.submit(
                    _collect_chunk,
                    config.task,
                    n,
                    SEED_DEMOS + 1000 * config.seed + 100 * i,
                    config.demo_mode,
                    config.task_options(),
                    i,
                )
                for i, n in enumerate(sizes)
            ]

            def show() -> None:
                plan("demos", tally.fraction, "demos", f"{tally.demos}/{config.demos} demonstrations")

            _wait_reporting(futs, reports, tally.update, show, tally.finished)
        reports.close()
        for fut in futs:
            demo_eps.extend(fut.result()[0])
        probe = make_task(config.task, **config.task_options())
        env_args = dict(probe.spec.env_kwargs, task=config.task, supervisor_mode=config.demo_mode)
        layout = probe.spec.obs_layout
        probe.close()
        write_dataset(demos_path, demo_eps, env_args=env_args, obs_layout=layout, source="serve:prepare")
    obs = np.concatenate([e.obs for e in demo_eps])
    act = np.concatenate([e.actions for e in demo_eps])
    # ---------------------------------------------------------------- agents
    agents: dict[str, Path] = {}
    for algo in config.algorithms:
        target = folder / "agents" / algo
        if _agent_ready(algo):
            agents[algo] = target
            continue

        def fit_progress(stage: str, d: int, n: int, _algo=algo) -> None:
            # stage: policy | classifier | q (thrifty_core.learning), each its own part of the bar
            plan(f"{_algo}:{stage}", d / max(n, 1), "policies", f"{_algo}: {stage} {d}/{n}")

        agent = Agent(AgentConfig(algorithm=algo, obs_dim=obs.shape[1], act_dim=5, seed=config.seed))
        agent.fit_initial(obs, act, fit_progress, steps=config.policy_steps)
        if agent.spec.uses_risk:
            plan(
                f"{algo}:rollouts",
                0.0,
                "policies",
                f"{algo}: {config.q_rollouts} autonomous rollouts for Q-risk",
            )
            seeds = [400_000 + i for i in range(config.q_rollouts)]
            halves = [seeds[i :: config.workers] for i in range(config.workers)]
            blob = agent.to_bytes()
            halves = [h for h in halves if h]
            counts: dict[int, tuple[int, int]] = {}  # chunk -> (env steps so far, at most)

            def rollout_report(
                chunk: int, steps: int, most: int, _counts: dict[int, tuple[int, int]] = counts
            ) -> None:
                _counts[chunk] = (steps, most)

            n_halves = len(halves)

            def show_rollouts(_algo=algo, _counts=counts, _n=n_halves) -> None:
                if not _counts:
                    return
                done_steps = sum(c[0] for c in _counts.values())
                most_steps = sum(c[1] for c in _counts.values()) * _n / len(_counts)
                plan(
                    f"{_algo}:rollouts",
                    min(0.95, done_steps / max(most_steps, 1)),
                    "policies",
                    f"{_algo}: Q-risk rollouts, {done_steps} env steps",
                )

            reports = ctx.Queue()
            with _worker_pool(config.workers, ctx, reports) as pool:
                futs = [
                    pool.submit(_rollout_chunk, config.task, config.task_options(), blob, h, i)
                    for i, h in enumerate(halves)
                ]
                _wait_reporting(futs, reports, rollout_report, show_rollouts)
                parts = [f.result() for f in futs]
            reports.close()
            plan(f"{algo}:rollouts", 1.0, "policies", f"{algo}: rollouts done")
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
        plan.through(f"{algo}:", "policies", f"{algo} ready")
    manifest = {
        "agents": {a: str(p.relative_to(folder)) for a, p in agents.items()},
        "demos": "demos.hdf5",
        "transitions": int(len(obs)),
        "seconds": time.time() - t_start,
        "created": time.time(),
    }
    tmp = folder / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, folder / "manifest.json")
    plan.done("ready", f"prepared in {time.time() - t_start:.0f} s")
    return Prepared(folder, config, agents, demos_path)
