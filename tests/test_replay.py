"""Replay (issue 15): a logged condition's timeline from the study file (study/timeline.py), and
the replay page in real headless Chromium (app/replay.py): moving the timeline moves the robots
to the logged states.

The study is logged here with real simulator states: one peg task steps every robot in turn
(set_state / step / get_state), and the events go through the study's emitter as the live fleet
writes them. The first attempt of the condition is cut short (the program "crashes"), then the
condition is restarted: the replay lists both attempts.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from fake_session import small_config

import thrifty_core.events as ev
from study.protocol import Study
from study.timeline import attempts, load_timeline
from thrifty_core.events import FakeClock

CHROMIUM = shutil.which("chromium")
PID = "R1"
STEPS = 10


def _log_condition(study, clock, task, steps, robots, *, help_at=3, help_robot=1, human_steps=2):
    """Emit a condition's events with real states (no condition_end when it 'crashes')."""
    emit = study.emitter(PID)
    step = study.current_step(PID)
    emit(ev.ConditionStart(algorithm=step.algorithm, name=step.condition, planned_steps=steps, robots=robots))
    states = []
    for r in range(robots):
        task.reset(seed=100 + r)
        states.append(task.get_state())
        emit(ev.Reset(robot=r, fleet_step=0, seed=100 + r))
    logged = {}
    waiting = on = None
    left = 0
    for t in range(steps):
        for r in range(robots):
            if r == waiting:
                continue
            obs = task.set_state(states[r], t=t)
            a = np.array([0.5 * (r + 1) - 0.2, -0.4, 0.3, 0.0, 1.0]) * (1 if t % 4 < 2 else -1)
            arrays = {"obs": obs, "action": a, "executed": a, "state": states[r]}
            if r == on:
                emit(ev.HumanAction(robot=r, fleet_step=t, key="w", arrays=arrays))
                left -= 1
            else:
                emit(ev.RobotAction(robot=r, fleet_step=t, arrays=arrays))
            logged[(r, t)] = states[r].copy()
            task.step(a)
            states[r] = task.get_state()
            if r == on and left == 0:
                emit(ev.HelpEnded(robot=r, fleet_step=t, how="cede", human_actions=human_steps))
                on = None
        if t == help_at:
            emit(ev.HelpRequest(robot=help_robot, fleet_step=t, reason="risk", queue_position=0, risk=0.83))
            waiting = help_robot
        elif waiting is not None and t == help_at + 1:
            emit(ev.HelpServed(robot=waiting, fleet_step=t, wait_s=0.2))
            on, waiting, left = waiting, None, human_steps
        clock.advance(0.05)
        if t in (2, 6):
            emit(ev.GameMatch(face=t, pairs=1, game=0))
    return logged


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    from thrifty_core.tasks import make_task

    db = tmp_path_factory.mktemp("replay") / "study.db"
    clock = FakeClock()
    cfg = small_config(
        STEPS,
        concentration=False,
        operator_demo=False,
        robot_gated_episode=False,
        human_gated_exploration=False,
    )
    task = make_task("peg")
    try:
        with Study.create(db, cfg, clock) as s:
            s.add_participant(PID)
            step = s.next(PID)
            assert step.kind == "condition" and step.gating == "robot", step
            robots = 2
            _log_condition(s, clock, task, 4, robots)  # attempt 1: the program stops here
        with Study.open(db, clock) as s:
            step = s.resume(PID)
            assert step.attempt == 2
            logged = _log_condition(s, clock, task, STEPS, robots)
            s.emitter(PID)(ev.ConditionEnd(reason="done", steps=STEPS))
            s.complete(PID)
    finally:
        task.close()
    return db, step.condition, logged


def test_timeline_from_the_study_file(logged):
    db, cond, states = logged
    with Study.open(db, readonly=True) as st:
        found = attempts(st)
        assert [(a.condition, a.attempt, a.status) for a in found] == [
            (cond, 1, "interrupted"),
            (cond, 2, "completed"),
        ]
        tl = load_timeline(st, found[1])
        first = load_timeline(st, found[0])
    assert first.steps == 4 and tl.steps == STEPS and len(tl.states) == 2
    for (r, t), s in states.items():
        np.testing.assert_array_equal(tl.state(r, t), s)
    # robot 2 waits at step 4 (asked at 3, served after step 4's actions): it shows the state
    # of its next action (it has not moved since its last one)
    assert (1, 4) not in states
    np.testing.assert_array_equal(tl.state(1, 4), states[(1, 5)])
    assert tl.queue.tolist() == [0, 0, 0, 1] + [0] * (STEPS - 4)
    # served at step 4, two human steps (5, 6), handed back at 6
    assert tl.human.tolist() == [-1] * 4 + [1, 1] + [-1] * (STEPS - 6)
    assert tl.pairs.tolist()[-1] == 2 and tl.pairs[0] == 0
    kinds = [(m.step, m.robot, m.kind) for m in tl.marks]
    assert kinds == [(3, 1, "help_request"), (4, 1, "help_served"), (6, 1, "help_ended")]
    assert "Robot 2 asks for help" in tl.marks[0].text and "risk" in tl.marks[0].text


def shot(page, name: str) -> None:
    """Screenshots go to $THRIFTY_ARTIFACTS (e.g. docs/img when refreshing the docs)."""
    folder = os.environ.get("THRIFTY_ARTIFACTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(folder) / f"{name}.png"))


def _frames_match(app, step):
    """Every body frame of every robot in the scene is where the logged state puts it."""
    import mujoco

    tl = app.timeline
    model = app.task.model
    data = mujoco.MjData(model)
    for r, robot in enumerate(app.scene.robots):
        st = tl.state(r, step)
        data.qpos[:] = st[1 : 1 + model.nq]
        mujoco.mj_kinematics(model, data)
        for k, frame in enumerate(robot._frames):
            if robot._visible[k]:
                # the scene sends a pose once it moved more than POS_TOL (2e-5 m)
                np.testing.assert_allclose(frame.position, data.xpos[robot._body_ids[k]], atol=robot.POS_TOL)


@pytest.mark.browser
def test_replay_page_moves_the_robots_to_the_logged_states(logged):
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from waiting import free_port, headless_chromium, wait_for

    from app.bot import CHROMIUM_ARGS
    from app.replay import ReplayApp

    db, cond, states = logged
    app = ReplayApp(db, port=free_port(), participant=PID, condition=cond)
    app.start()
    try:
        assert app.current.attempt == 2 and app.step == 0
        _frames_match(app, 0)
        for b in headless_chromium(CHROMIUM_ARGS):
            page = b.new_page(viewport={"width": 1280, "height": 800})
            page.goto(app.url, timeout=60_000)
            thumb = page.get_by_role("slider").first  # the timeline's thumb
            page.get_by_text("Robot 2 asks for help").wait_for(timeout=60_000)
            try:  # the "software WebGL" notice would hide part of the screenshot
                page.locator(".mantine-Notification-root button").first.click(timeout=5000)
            except Exception:  # noqa: BLE001 - no notice on this machine
                pass
            thumb.press("End", timeout=60_000)  # scrub to the end
            wait_for(lambda: app.step == STEPS - 1, what="the last step")
            _frames_match(app, STEPS - 1)
            page.get_by_text(f"Step {STEPS - 1} of {STEPS - 1}").wait_for(timeout=60_000)
            shot(page, "app_replay")
            thumb.press("Home", timeout=60_000)
            for _ in range(4):
                thumb.press("ArrowRight", timeout=60_000)
            wait_for(lambda: app.step == 4, what="step 4")
            _frames_match(app, 4)
            page.get_by_text("in control: Robot 2 (human)").wait_for(timeout=60_000)
            # both attempts are offered
            assert [x for x in app.w_attempt.options] == ["attempt 1 (interrupted)", "attempt 2 (completed)"]
            # play runs the timeline on to its end
            page.get_by_role("button", name="Play", exact=True).click()
            wait_for(lambda: app.step == STEPS - 1 and not app.playing, timeout=60, what="play to the end")
            _frames_match(app, STEPS - 1)
            # the interrupted first attempt (what picking it in the Attempt list does)
            app.select(app.attempts[0])
            page.get_by_text("attempt 1 (interrupted) of 2").wait_for(timeout=60_000)
            assert app.timeline.steps == 4
            _frames_match(app, 0)
    finally:
        app.stop()


def test_replay_refuses_bad_selection(logged, capsys):
    from app.cli import main

    db, cond, _ = logged
    assert main(["replay", "--study", str(db), "--participant", "nobody"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--participant nobody: no logged condition" in err[0]
    assert main(["replay", "--study", str(db), "--condition", "Nope"]) == 2
    assert "--condition Nope: not logged here" in capsys.readouterr().err
