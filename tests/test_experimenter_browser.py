"""The experimenter page's guards in real headless Chromium (issue 10), and the robot-gated
practice rule:

* buttons that cannot act are disabled (no session; a part running; between parts);
* the robot-gated practice shows its progress and ends only once the participant has served a
  help request (a real key press on the participant page) and handed it back;
* "Complete current part" on a condition that has not run its fleet steps asks in a modal that
  names the consequence; Cancel keeps it running, Confirm stores it as ``ended_early``;
* "Abort current part" needs a reason (refused without one) and a confirmation.

One app (study mode, 2 robots, the tiny cached prepared policy). ThriftyDAgger is forced to ask
at every step and cede after one human step, so a request is served on cue.
"""

from __future__ import annotations

import shutil
import time

import pytest
from waiting import free_port, headless_chromium, policy_cache, running_app, shot, tiny_prepare, wait_for

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}
PID = "E1"


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from app.server import ServeConfig
    from study.config import config_from_dict
    from study.protocol import Study

    db = tmp_path_factory.mktemp("experimenter") / "study.db"
    raw = {
        "study": {"name": "experimenter-guards", "ordering": "latin"},
        "defaults": {"fleet_steps": 5000, "robots": 2},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": True,
            "human_gated_exploration": False,
            "robots": 2,
        },
        "concentration": {"study_cards": 12},
        "tlx": {"mode": "paper"},
        "conditions": [
            {"name": "ThriftyDAgger", "algorithm": "thrifty"},
            {"name": "HG-DAgger", "algorithm": "hgdagger"},
        ],
    }
    with Study.create(db, config_from_dict(raw)) as st:
        st.add_participant(PID)
    cfg = ServeConfig(
        study=db,
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        robots=2,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ALWAYS_ASK_CEDE},
    )
    yield from running_app(cfg)


@pytest.fixture(scope="module")
def pages(app):
    from app.bot import CHROMIUM_ARGS

    for b in headless_chromium(CHROMIUM_ARGS):
        part = b.new_page(viewport={"width": 900, "height": 560})  # software 3D: a small window
        part.goto(f"http://127.0.0.1:{app.cfg.port}/", timeout=60_000)
        ex = b.new_page(viewport={"width": 1000, "height": 900})
        ex.goto(f"http://127.0.0.1:{app.cfg.experimenter_port}/", timeout=60_000)
        ex.get_by_role("button", name="Start next part", exact=True).wait_for(timeout=60_000)
        try:  # the "software WebGL" notice would hide part of the screenshot
            ex.locator(".mantine-Notification-root button").first.click(timeout=5000)
        except Exception:  # noqa: BLE001 - no notice on this machine
            pass
        yield part, ex


def button(ex, name):
    return ex.get_by_role("button", name=name, exact=True)


def enabled(ex) -> dict[str, bool]:
    return {
        n: button(ex, n).is_enabled()
        for n in ("Start next part", "Complete current part", "Abort current part")
    }


def step_of(app, index):
    return app.study.steps(PID)[index]


def test_buttons_disabled_and_the_practice_rule(app, pages):
    part, ex = pages
    # no session runs: nothing of the session can act
    wait_for(
        lambda: (
            enabled(ex)
            == {"Start next part": False, "Complete current part": False, "Abort current part": False}
        ),
        20,
        "all session buttons disabled",
    )
    ex.get_by_role("button", name="Start / resume on the participant page", exact=True).click()
    # the robot-gated practice runs: "Start next part" cannot act, complete and abort can
    wait_for(
        lambda: (
            enabled(ex)
            == {"Start next part": False, "Complete current part": True, "Abort current part": True}
        ),
        30,
        "buttons of a running part",
    )
    assert step_of(app, 0).kind == "practice_robot_gated" and step_of(app, 0).status == "active"
    ex.get_by_text("0/1 help requests served and handed back · 0/1 human actions", exact=False).wait_for(
        timeout=30_000
    )
    cond = app.controller.activity.condition
    wait_for(lambda: cond.snapshot().serving is not None, 30, "a served request")
    time.sleep(2.0)  # served and waiting: the practice does not end without the participant
    assert step_of(app, 0).status == "active" and not cond.finished
    wait_for(
        lambda: (
            app.participant is not None
            and app.bridge.page(app.participant)
            and app.bridge.page(app.participant).connected
        ),
        30,
        "the participant page's key channel",
    )

    def press():
        if step_of(app, 0).status == "active":
            part.keyboard.press("s")  # one teleop step; the forced rule cedes after it
        return step_of(app, 0).status != "active"

    wait_for(press, 60, "the practice to end after a served and handed-back request", every=0.7)
    s0 = step_of(app, 0)
    assert s0.status == "completed" and "practice_rule_not_met" not in s0.flags
    evs = list(app.study.store.iter_events(s0.run_id, types=("human_action", "help_ended")))
    assert any(e.type == "human_action" for e in evs)
    assert any(e.type == "help_ended" and e.data.get("how") == "cede" for e in evs)
    # between parts: only "Start next part" can act
    wait_for(
        lambda: (
            enabled(ex)
            == {"Start next part": True, "Complete current part": False, "Abort current part": False}
        ),
        20,
        "buttons between parts",
    )


def test_ending_a_condition_early_asks_and_is_stored_as_ended_early(app, pages):
    part, ex = pages
    button(ex, "Start next part").click()
    wait_for(
        lambda: step_of(app, 1).status == "active" and app.controller.activity.condition is not None,
        30,
        "the first condition",
    )
    cond = app.controller.activity.condition
    wait_for(lambda: cond.snapshot().fleet_step >= 3, 60, "a few fleet steps")
    wait_for(lambda: not button(ex, "Start next part").is_enabled(), 10, "next disabled while it runs")
    # Cancel: nothing happens
    button(ex, "Complete current part").click()
    dialog = ex.get_by_role("dialog")
    dialog.wait_for(timeout=20_000)
    text = dialog.inner_text()
    assert "End Part 1 now?" in text and "of 5000 fleet steps" in text
    assert "ended early" in text and "left out of Table 7" in text
    dialog.get_by_role("button", name="Cancel", exact=True).click()
    dialog.wait_for(state="detached", timeout=20_000)
    time.sleep(1.0)
    assert step_of(app, 1).status == "active" and not cond.finished
    # Confirm: stopped, stored as ended early with the steps it ran
    button(ex, "Complete current part").click()
    dialog = ex.get_by_role("dialog")
    dialog.wait_for(timeout=20_000)
    time.sleep(0.5)
    shot(ex, "app_experimenter")
    dialog.get_by_role("button", name="Confirm", exact=True).click()
    s1 = wait_for(lambda: step_of(app, 1) if step_of(app, 1).status != "active" else None, 30, "the end")
    assert s1.status == "ended_early" and s1.ended_by == "experimenter"
    assert s1.steps_planned == 5000 and 3 <= s1.steps_run < 5000
    assert "ended_early" in s1.flags


def test_abort_needs_a_reason_and_a_confirmation(app, pages):
    part, ex = pages
    wait_for(lambda: button(ex, "Start next part").is_enabled(), 20, "next enabled")
    button(ex, "Start next part").click()
    wait_for(lambda: step_of(app, 2).status == "active", 30, "the second condition")
    wait_for(lambda: button(ex, "Abort current part").is_enabled(), 10, "abort enabled")
    # no reason: refused, with a message; no modal, the part runs on
    button(ex, "Abort current part").click()
    ex.get_by_text("an abort needs one", exact=False).wait_for(timeout=20_000)
    assert ex.get_by_role("dialog").count() == 0
    assert step_of(app, 2).status == "active"
    # a reason: the modal names the consequence; Confirm aborts with the reason stored
    # (viser does not tie the label to its input: find the input next to the label)
    ex.locator("xpath=//label[normalize-space(.)='Abort reason']/ancestor::*[.//input][1]//input").first.fill(
        "participant asked to stop"
    )
    wait_for(lambda: app.experimenter.reason.value == "participant asked to stop", 10, "the reason")
    button(ex, "Abort current part").click()
    dialog = ex.get_by_role("dialog")
    dialog.wait_for(timeout=20_000)
    text = dialog.inner_text()
    assert "Abort Part 2?" in text and "participant asked to stop" in text and "aborted" in text
    dialog.get_by_role("button", name="Confirm", exact=True).click()
    s2 = wait_for(lambda: step_of(app, 2) if step_of(app, 2).status != "active" else None, 30, "the abort")
    assert (
        s2.status == "aborted" and s2.reason == "participant asked to stop" and s2.ended_by == "experimenter"
    )
    assert s2.steps_planned == 5000 and s2.steps_run is not None and s2.steps_run < 5000
