"""The NASA-TLX form in real headless Chromium (study mode, ``[tlx] mode = "full"`` with pairwise
weights asked once per session): a participant completes it with the mouse, another with the
keyboard only; a form with an unanswered scale or an unanswered comparison is refused and the
page names what is missing; Performance shows its standard anchors; nothing is pre-set.

To reach the questionnaires fast, each participant's first condition is run by the fake driver
(plausible events, no simulator) before the app starts; the second condition runs live (a few
fleet steps of one real robot) or is aborted (then its questionnaire is not asked).
"""

from __future__ import annotations

import os
import random
import shutil
import sqlite3
import time
from pathlib import Path

import pytest
from waiting import (
    free_port,
    headless_chromium,
    policy_cache,
    running_app,
    tiny_prepare,
    wait_for,
    wait_participant_bridge,
)

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
SCALES6 = ["mental_demand", "physical_demand", "temporal_demand", "performance", "effort", "frustration"]
MARKS = {
    "mental_demand": 35,
    "physical_demand": 0,
    "temporal_demand": 100,
    "performance": 10,
    "effort": 55,
    "frustration": 70,
}
FORM = "[data-testid=tlx-form]"


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from fake_session import run_step

    from app.server import ServeConfig
    from study.config import config_from_dict
    from study.protocol import Study
    from thrifty_core.events import FakeClock

    db = tmp_path_factory.mktemp("tlx") / "study.db"
    raw = {
        "study": {"name": "tlx-form", "seed": 7},
        "defaults": {"fleet_steps": 4, "robots": 1},
        "practice": {
            "concentration": False,
            "operator_demo": False,
            "robot_gated_episode": False,
            "human_gated_exploration": False,
            "robots": 1,
        },
        "tlx": {"mode": "full", "pairwise_weights": True},
        "conditions": [
            {"name": "Kestrel", "algorithm": "hgdagger"},
            {"name": "Osprey", "algorithm": "hgdagger"},
        ],
    }
    rng = random.Random(0)
    with Study.create(db, config_from_dict(raw), FakeClock(wall_offset=time.time() - 600)) as st:
        for pid in ("M1", "K1", "B1"):
            st.add_participant(pid)
            step = st.next(pid)  # the first condition, run by the fake driver
            run_step(st, pid, step, st.clock, rng)
            st.complete(pid)
    cfg = ServeConfig(
        study=db,
        participant="M1",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        robots=1,
        prepare=tiny_prepare(),
    )
    yield from running_app(cfg)


@pytest.fixture(scope="module")
def browser(app):
    from app.bot import CHROMIUM_ARGS

    yield from headless_chromium(CHROMIUM_ARGS)


def rows(app, sql: str, args: tuple = ()) -> list[tuple]:
    con = sqlite3.connect(f"file:{app.cfg.study}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def open_participant_page(app, browser):
    pg = browser.new_page(viewport={"width": 1400, "height": 850})
    pg.goto(f"http://127.0.0.1:{app.cfg.port}", timeout=60_000)
    wait_participant_bridge(app)
    return pg


def start_next(app, kind: str):
    ctrl = app.controller
    wait_for(lambda: ctrl.activity.kind in ("waiting", "done"), 60, "the page to wait")
    ctrl.next()
    return wait_for(lambda: ctrl.activity.kind == kind and ctrl.activity, 30, f"the {kind} activity")


def open_form(page, version_text: str | None = None):
    page.wait_for_selector(FORM, timeout=30_000)
    if version_text:
        page.get_by_text(version_text, exact=False).first.wait_for(timeout=30_000)
    return page.locator(FORM)


def status(page) -> str:
    return page.inner_text("[data-testid=tlx-status]")


def submit_and_expect_refusal(page, app, needle: str) -> str:
    n0 = rows(app, "SELECT COUNT(*) FROM tlx")[0][0]
    page.click("[data-testid=tlx-submit]")
    page.locator("[data-testid=tlx-refused]").wait_for(timeout=20_000)
    text = page.inner_text("[data-testid=tlx-refused]")
    assert needle in text, text
    assert rows(app, "SELECT COUNT(*) FROM tlx")[0][0] == n0  # nothing stored
    return text


def test_full_tlx_with_weights_by_mouse_refuses_gaps_and_stores_exactly(app, browser):
    from study.tlx import pair_order, weights_from_pairwise

    page = open_participant_page(app, browser)
    a = start_next(app, "tlx")
    assert [p.label for p in a.questionnaire.parts] == ["Part 1 of 2"]
    form = open_form(page)
    text = form.inner_text()
    # parts named by their place with a neutral reminder; never the condition or algorithm name
    assert "Part 1 of 2" in text and "watched the robots" in text
    assert "Kestrel" not in page.content() and "dagger" not in text.lower()
    # every scale with its question and anchors; Performance: Perfect (0) - Failure (100)
    assert form.locator("fieldset[data-scale]").count() == 6
    assert form.locator("input[type=radio][name^='tlx-0-']").count() == 6 * 21
    perf = form.locator("fieldset[data-scale=performance]")
    assert "How successful were you in accomplishing what you were asked to do?" in perf.inner_text()
    assert perf.locator("[data-anchor=low]").inner_text() == "Perfect"
    assert perf.locator("[data-anchor=high]").inner_text() == "Failure"
    assert perf.locator("input[value='0']").get_attribute("aria-label") == "Performance 0"
    md = form.locator("fieldset[data-scale=mental_demand]")
    assert "How mentally demanding was the task?" in md.inner_text()
    assert (md.locator("[data-anchor=low]").inner_text(), md.locator("[data-anchor=high]").inner_text()) == (
        "Very low",
        "Very high",
    )
    assert form.locator("input:checked").count() == 0  # no pre-set value
    # an untouched form is refused, and so is one with a single scale unanswered
    submit_and_expect_refusal(page, app, "Part 1 of 2: Mental demand")
    for s in SCALES6[:-2] + SCALES6[-1:]:  # all but effort, by mouse
        form.locator(f"input[name='tlx-0-{s}'][value='{MARKS[s]}']").click()
    wait_for(lambda: len(a.questionnaire.ratings.get(0, {})) == 5, 10, "the marks at the server")
    msg = submit_and_expect_refusal(page, app, "Part 1 of 2: Effort")
    assert "Mental demand" not in msg
    effort = form.locator("fieldset[data-scale=effort]")
    assert effort.get_attribute("data-answered") == "0" and "Not answered yet" in effort.inner_text()
    assert form.locator("input:checked").count() == 5  # the re-drawn form keeps the marks made
    shot_path = os.environ.get("THRIFTY_ARTIFACTS")
    effort.locator("input[value='55']").click()
    wait_for(
        lambda: "Not answered yet" not in status(page) and "scales 6 of 6" in status(page),
        10,
        "the status to follow the marks",
    )
    if shot_path:  # docs/img/app_tlx_full.png: the full form, every scale marked, at 1400x850
        page.evaluate("document.querySelector('[data-testid=tlx-form]').scrollIntoView()")
        close = page.locator(".mantine-Notification-root button")  # viser's "software WebGL" note
        if close.count():
            close.first.click()
            page.wait_for_timeout(500)
        Path(shot_path).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(shot_path) / "app_tlx_full.png"))
    page.click("[data-testid=tlx-submit]")
    wait_for(lambda: app.controller.activity.kind == "waiting", 20, "the answers to be stored")
    assert dict(rows(app, "SELECT scale, value FROM tlx WHERE condition = 'Kestrel'")) == MARKS
    assert rows(app, "SELECT COUNT(*) FROM tlx WHERE weight IS NOT NULL") == [(0,)]  # weights come last
    # the second part runs live (a few fleet steps of one real robot), then its questionnaire
    start_next(app, "condition")
    wait_for(lambda: app.controller.activity.kind == "waiting", 90, "the live part to finish")
    assert rows(
        app,
        "SELECT status FROM condition_run WHERE condition = 'Osprey' AND kind = 'condition' "
        "AND participant = (SELECT id FROM participant WHERE participant_id = 'M1')",
    ) == [("completed",)]
    a = start_next(app, "tlx")
    form = open_form(page, "Part 2 of 2")
    assert form.locator("input:checked").count() == 0
    second = {s: (v + 25) % 105 for s, v in MARKS.items()}
    for s in SCALES6:
        form.locator(f"input[name='tlx-0-{s}'][value='{second[s]}']").click()
    page.click("[data-testid=tlx-submit]")
    wait_for(lambda: app.controller.activity.kind == "waiting", 20, "part 2's answers")
    assert dict(rows(app, "SELECT scale, value FROM tlx WHERE condition = 'Osprey'")) == second
    # the 15 comparisons, once for the session, in this participant's seeded order
    a = start_next(app, "tlx")
    assert a.questionnaire.weights_step
    form = open_form(page, "Which of the two contributed more")
    shown = page.evaluate(
        "() => [...document.querySelectorAll('[data-testid=tlx-form] fieldset[data-pair]')]"
        ".map(f => [...f.querySelectorAll('input')].map(i => i.value))"
    )
    assert [tuple(x) for x in shown] == pair_order(7, "M1", "session")
    assert form.locator("input:checked").count() == 0
    assert page.inner_text("[data-testid=tlx-progress]") == "0 of 15"
    choice = {}
    for i, (left, right) in enumerate(shown[:14]):
        side = left if i % 3 else right
        form.locator(f"input[name='tlx-pair-{i}'][value='{side}']").click()
        choice[f"{left}|{right}"] = side
    assert page.inner_text("[data-testid=tlx-progress]") == "14 of 15"
    wait_for(lambda: len(a.questionnaire.choices) == 14, 10, "the choices at the server")
    submit_and_expect_refusal(page, app, "comparison 15 of 15")
    assert rows(app, "SELECT COUNT(*) FROM tlx_pairwise") == [(0,)]
    last = form.locator("fieldset[data-pair='14']")
    assert "Not answered yet" in last.inner_text()
    last.locator("input").first.click()
    choice["|".join(shown[14])] = shown[14][0]
    wait_for(lambda: "comparisons 15 of 15" in status(page), 10, "the status to follow")
    if shot_path:
        page.screenshot(path=str(Path(shot_path) / "app_tlx_pairs.png"))
    page.click("[data-testid=tlx-submit]")
    wait_for(lambda: app.controller.activity.kind == "done", 20, "the comparisons to be stored")
    w = weights_from_pairwise(choice)
    stored = rows(app, "SELECT scale_a, scale_b, chosen FROM tlx_pairwise WHERE condition = ''")
    assert {frozenset((x, y)): c for x, y, c in stored} == {
        frozenset(k.split("|")): c for k, c in choice.items()
    }
    for cond in ("Kestrel", "Osprey"):
        assert (
            dict(
                rows(
                    app,
                    "SELECT scale, weight FROM tlx WHERE condition = ? AND participant = "
                    "(SELECT id FROM participant WHERE participant_id = 'M1')",
                    (cond,),
                )
            )
            == w
        )
    page.close()


def test_keyboard_only_and_an_aborted_part_is_not_asked(app, browser):
    from study.tlx import weights_from_pairwise

    wait_for(lambda: app.controller.activity.kind == "done", 60, "the first participant to finish")
    wait_for(lambda: app.participant is None, 30, "the first page to leave")
    app.start_participant("K1")
    page = open_participant_page(app, browser)
    a = start_next(app, "tlx")
    form = open_form(page, "Part 1 of 2")
    assert form.locator("input:checked").count() == 0
    # a keyboard-only participant: Tab into a scale, Space marks the first mark, arrows move it
    form.locator("input[name='tlx-0-mental_demand']").first.focus()
    want = {}
    for i, s in enumerate(SCALES6):
        k = (3 * i + 2) % 21
        page.keyboard.press("Space")
        for _ in range(k):
            page.keyboard.press("ArrowRight")
        want[s] = 5 * k
        page.keyboard.press("Tab")  # to the next scale (after the last: the Submit button)
    assert page.evaluate("document.activeElement.dataset.testid") == "tlx-submit"
    assert form.locator("input:checked").count() == 6
    page.keyboard.press("Enter")
    wait_for(lambda: app.controller.activity.kind == "waiting", 20, "the keyboard answers")
    got = dict(
        rows(
            app,
            "SELECT t.scale, t.value FROM tlx t JOIN participant p ON p.id = t.participant "
            "WHERE p.participant_id = 'K1'",
        )
    )
    assert got == want
    # the second part is aborted: its questionnaire is not asked (the step completes at once)
    start_next(app, "condition")
    app.controller.abort("stopped by the test")
    wait_for(lambda: app.controller.activity.kind == "waiting", 30, "the abort")
    app.controller.next()
    wait_for(
        lambda: (
            app.controller.activity.kind == "waiting"
            and app.controller.study.steps("K1")[3].status == "completed"
        ),
        20,
        "the TLX step of the aborted part to complete unasked",
    )
    assert app.controller.study.steps("K1")[3].reason.startswith("not asked")
    # the comparisons by keyboard: Space picks the left one, ArrowRight the right one
    a = start_next(app, "tlx")
    form = open_form(page, "Which of the two contributed more")
    form.locator("input[name='tlx-pair-0']").first.focus()
    choice = {}
    for i, (left, right) in enumerate(a.questionnaire.pairs):
        if i % 2:
            page.keyboard.press("ArrowRight")
            choice[f"{left}|{right}"] = right
        else:
            page.keyboard.press("Space")
            choice[f"{left}|{right}"] = left
        page.keyboard.press("Tab")
    assert page.inner_text("[data-testid=tlx-progress]") == "15 of 15"
    page.keyboard.press("Enter")
    wait_for(lambda: app.controller.activity.kind == "done", 20, "the keyboard comparisons")
    w = weights_from_pairwise(choice)
    assert (
        dict(
            rows(
                app,
                "SELECT t.scale, t.weight FROM tlx t JOIN participant p ON p.id = t.participant "
                "WHERE p.participant_id = 'K1'",
            )
        )
        == w
    )
    assert rows(
        app,
        "SELECT COUNT(DISTINCT condition) FROM tlx t JOIN participant p ON p.id = t.participant "
        "WHERE p.participant_id = 'K1'",
    ) == [(1,)]
    page.close()


def test_the_bot_completes_the_full_tlx_with_weights(app, browser):
    from app.bot import BotConfig, BrowserBot
    from app.snapshot import ActivityView
    from study.tlx import weights_from_pairwise

    wait_for(lambda: app.controller.activity.kind == "done", 60, "the previous participant to finish")
    wait_for(lambda: app.participant is None, 30, "the previous page to leave")
    app.start_participant("B1")
    page = open_participant_page(app, browser)
    bot = BrowserBot(BotConfig(url=f"http://127.0.0.1:{app.cfg.port}", seed=3), page=page, say=lambda m: None)
    a = start_next(app, "tlx")
    open_form(page, "Part 1 of 2")
    bot._tlx(ActivityView("tlx", "", version=a.version), 10.0)
    wait_for(lambda: app.controller.activity.kind == "waiting", 20, "the bot's ratings")
    start_next(app, "condition")
    app.controller.abort("stopped by the test")
    wait_for(lambda: app.controller.activity.kind == "waiting", 30, "the abort")
    app.controller.next()  # part 2's questionnaire: not asked
    a = start_next(app, "tlx")
    open_form(page, "Which of the two contributed more")
    pairs = list(a.questionnaire.pairs)
    bot._tlx(ActivityView("tlx", "", version=a.version), 20.0)
    wait_for(lambda: app.controller.activity.kind == "done", 20, "the bot's comparisons")
    rep = bot.report
    assert (
        rep.tlx_submitted == 2
        and len(rep.tlx_answers[0]["values"]) == 6
        and rep.tlx_answers[1]["values"] == []
    )
    got = rows(
        app,
        "SELECT t.value, t.weight FROM tlx t JOIN participant p ON p.id = t.participant "
        "WHERE p.participant_id = 'B1' ORDER BY t.id",
    )
    assert [v for v, _ in got] == [int(v) for v in rep.tlx_answers[0]["values"]]
    choices = {f"{x}|{y}": c for (x, y), c in zip(pairs, rep.tlx_answers[1]["choices"])}
    assert [w for _, w in got] == list(weights_from_pairwise(choices).values())
    page.close()
