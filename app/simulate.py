"""``thrifty-study simulate``: a dry run of a study with simulated participants, no browser.

Each participant goes through the real protocol (``study.protocol``) and the real live
conditions (worker processes, realtime fleet driver, the study store), exactly as with the
browser, except that :class:`app.person.SimulatedPerson` presses the keys, flips the cards and
answers the questionnaire, and a simulated experimenter starts each next part.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.person import PersonConfig, SimulatedPerson
from app.prepare import PrepareConfig, default_cache_dir, prepare
from app.session import SessionController
from thrifty_core.errors import ThriftyError


@dataclass
class SimulateResult:
    participants: list[str]
    seconds: float
    person_errors: list[str]


def simulate_study(
    study_path: Path,
    participants: int,
    *,
    steps: int | None = None,
    speed: float = 0.0,
    cache: Path | None = None,
    prepare_config: PrepareConfig | None = None,
    person: PersonConfig | None = None,
    robots: int = 3,
    log: Callable[[str], None] = print,
) -> SimulateResult:
    from study.api import check_new_study_file, check_study_file, remove_new_study
    from study.protocol import Study
    from thrifty_core.fleet.workers import start_robots
    from thrifty_core.outpaths import check_number, check_output_dir, created_parents

    # everything is checked first: a refused run creates no study file, folder or cache
    if participants < 1:
        raise ThriftyError(f"--participants must be >= 1, got {participants}")
    if steps is not None and steps < 1:
        raise ThriftyError(f"--steps must be >= 1, got {steps}")
    speed = check_number(speed, "--speed", minimum=0, maximum=1000)
    study_path = Path(study_path)
    created = not study_path.exists()
    if created:
        check_new_study_file(study_path)
    else:
        check_study_file(study_path)
    cache = Path(cache) if cache is not None else default_cache_dir()
    check_output_dir(cache, flag="--cache")
    new_folders = [p for p in Path(study_path).absolute().parents if not p.exists()]
    if created:
        with created_parents(study_path):
            study = Study.create(study_path)
    else:
        study = Study.open(study_path)
    t0 = time.monotonic()
    done: list[str] = []
    ok = False
    try:
        t = study.config.task
        algos = {c.algorithm for c in study.config.conditions}
        algos |= {study.config.practice.robot_gated_algorithm, study.config.practice.human_gated_algorithm}
        base = prepare_config or PrepareConfig()
        pcfg = PrepareConfig(
            **{
                **base.__dict__,
                "task": t.name,
                "action_scale": float(t.action_scale),
                "noise_std": float(t.noise_std),
                "horizon": t.horizon,
                "algorithms": tuple(sorted(algos)),
            }
        )
        last = [0.0]

        def progress(stage: str, frac: float, detail: str) -> None:
            if time.monotonic() - last[0] > 5 or frac >= 1:
                last[0] = time.monotonic()
                log(f"prepare: {stage} {100 * frac:.0f}% {detail}")

        prepared = prepare(pcfg, cache, progress)
        workers = start_robots(pcfg.task, robots, pcfg.task_options())
        errors: list[str] = []
        try:
            for k in range(participants):
                pid = study.add_participant()
                log(f"participant {pid} ({k + 1}/{participants})")
                ctrl = SessionController(
                    study,
                    pid,
                    prepared,
                    workers,
                    speed=speed,
                    steps_override=steps,
                    exploration_steps=min(steps or 30, 30),
                    practice_max_steps=max(100, 4 * (steps or 30)),
                )
                bot = SimulatedPerson(
                    lambda c=ctrl: c,
                    config=person
                    or PersonConfig(
                        reaction_s=0.0 if speed == 0 else 0.8,
                        key_interval_s=0.0 if speed == 0 else 0.15,
                        flip_interval_s=0.05 if speed == 0 else 0.6,
                        seed=k,
                    ),
                ).start()
                try:
                    shown = None
                    while ctrl.activity.kind != "done":
                        ctrl.tick()
                        a = ctrl.activity
                        if a.version != shown:
                            shown = a.version
                            log(f"  {a.kind}: {a.title}")
                        if a.kind == "waiting":
                            ctrl.next()
                        if a.condition is not None and a.condition.error:
                            raise ThriftyError(f"participant {pid}: {a.condition.error}")
                        time.sleep(0.05)
                finally:
                    bot.stop()
                    errors.extend(bot.errors)
                    ctrl.close()
                done.append(pid)
        finally:
            for w in workers:
                w.close()
        ok = True
        return SimulateResult(done, time.monotonic() - t0, errors)
    finally:
        study.close()
        if created and not ok and not done:
            remove_new_study(study_path, new_folders)


if __name__ == "__main__":  # pragma: no cover
    simulate_study(Path(sys.argv[1]), int(sys.argv[2]))
