"""``thrifty-study bot`` takes part in a whole (short) study through the real page: the four
practice parts, every condition, the TLX; it also plays the experimenter. What it did is checked
against what the study file holds.

The app runs in-process (study mode, 2 robots, the tiny cached prepared policy of
tests/test_app_browser.py); conditions are 8 fleet steps at speed 2 (ThriftyDAgger and HG-DAgger 24); it is forced to ask
for help at every step and cede after one human step, so requests happen on cue.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter

import pytest
from waiting import free_port, new_study, policy_cache, running_app, tiny_prepare

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")
ALWAYS_ASK_CEDE = {"delta_h": -1.0, "beta_h": 2.0, "delta_r": 1e9, "beta_r": 2.0}
TOKEN = "bot-test-token"


def study_config(fleet_steps: int, robots: int, *, practice: bool = True) -> dict:
    return {
        "study": {"name": "bot-dry-run", "ordering": "latin"},
        "defaults": {"fleet_steps": fleet_steps, "robots": robots},
        "practice": {
            "concentration": practice,
            "operator_demo": practice,
            "robot_gated_episode": practice,
            "human_gated_exploration": practice,
            "robots": robots,
        },
        "concentration": {"practice_cards": 12, "study_cards": 12},
        "tlx": {"mode": "paper"},
        "conditions": [
            {"name": "SafeDAgger", "algorithm": "safedagger"},
            {"name": "LazyDAgger", "algorithm": "lazydagger"},
            {"name": "ThriftyDAgger", "algorithm": "thrifty", "fleet_steps": 3 * fleet_steps},
            {"name": "HG-DAgger", "algorithm": "hgdagger", "fleet_steps": 3 * fleet_steps},
        ],
    }


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from app.server import ServeConfig

    db = new_study(tmp_path_factory.mktemp("bot") / "study.db", study_config(8, 2), "B1")
    cfg = ServeConfig(
        study=db,
        participant="B1",
        port=free_port(),
        experimenter_port=free_port(),
        bridge_port=free_port(),
        cache=policy_cache(),
        speed=2.0,
        robots=2,
        debug_endpoint=True,
        token=TOKEN,
        prepare=tiny_prepare(),
        threshold_overrides={"thrifty": ALWAYS_ASK_CEDE},
    )
    yield from running_app(cfg)


def test_the_bot_does_a_whole_study_and_the_study_file_shows_it(app, tmp_path):
    from app.bot import BotConfig, BrowserBot
    from study.protocol import Study

    cfg = BotConfig(
        url=f"http://127.0.0.1:{app.cfg.port}/?token={TOKEN}",
        experimenter_url=f"http://127.0.0.1:{app.cfg.experimenter_port}",
        reaction_s=0.2,
        key_interval_s=0.05,
        flip_interval_s=0.25,
        memory=0.9,
        next_delay_s=0.3,
        practice_timeout_s=3.0,
        exploration_s=5.0,
        max_minutes=8,
        takeover_patience=1,
        max_hold_steps=4,
        sample_s=2.0,
        seed=3,
    )
    bot = BrowserBot(cfg, say=lambda m: None)
    try:
        bot.open()
        # the bot's page renders its 3D view at a quarter of the resolution (viser's ?fixedDpr=),
        # its own ?token= kept: the 3D canvas (the page's largest) gets a quarter as many pixels
        # across as it is wide on the page (at full scale it never does: the wait times out)
        width, css, query = bot.page.wait_for_function(
            "() => { const c = [...document.querySelectorAll('canvas')]"
            ".sort((a, b) => b.clientWidth * b.clientHeight - a.clientWidth * a.clientHeight)[0];"
            " return c && c.clientWidth > 0 && Math.abs(c.width - c.clientWidth * 0.25) <= 1"
            " ? [c.width, c.clientWidth, location.search] : null; }",
            timeout=60_000,
        ).json_value()
        assert cfg.render_dpr == 0.25 and abs(width - css * 0.25) <= 1, (width, css)
        assert f"token={TOKEN}" in query and "fixedDpr=0.25" in query
        rep = bot.run()
    finally:
        bot.close()
    rep.write(tmp_path / "report.json")
    print(
        "bot parts:",
        [
            (p["step_kind"] or p["kind"], round((p["t_end"] or rep.seconds) - p["t_start"], 1))
            for p in rep.parts
        ],
        "errors:",
        rep.errors,
    )
    assert rep.finished, rep.errors
    kinds = [p["step_kind"] for p in rep.parts if p["kind"] not in ("waiting", "none", "done")]
    assert kinds == [
        "practice_concentration",
        "practice_operator_demo",
        "practice_robot_gated",
        "practice_human_gated",
        "condition",
        "condition",
        "condition",
        "condition",
        "tlx",
    ]
    assert len(rep.errors) <= 6, rep.errors  # page hiccups the bot retried (a loaded machine)
    # its timings are its own: never a key before the configured reaction time
    assert rep.reaction_s and min(rep.reaction_s) >= cfg.reaction_s

    with Study.open(app.cfg.study, readonly=True) as st:
        steps = st.steps("B1")
        assert [s.status for s in steps] == ["completed"] * 9
        q = st.store.query
        run_of = {s.condition: s.run_id for s in steps if s.kind == "condition"}

        def count(type_: str, run: int | None = None, **where) -> int:
            rows = q(
                "SELECT data FROM events WHERE type = ?" + (" AND condition_run = ?" if run else ""),
                [type_] + ([run] if run else []),
            )
            return sum(all(json.loads(r["data"]).get(k) == v for k, v in where.items()) for r in rows)

        # every condition ran its fleet steps; the events written are what the fleet counted
        for name, run in run_of.items():
            end = q("SELECT id, data FROM events WHERE type = 'condition_end' AND condition_run = ?", [run])
            assert len(end) == 1, name
            d = json.loads(end[0]["data"])
            assert d["reason"] == "done" and d["steps"] == (
                24 if name in ("ThriftyDAgger", "HG-DAgger") else 8
            ), (name, d)
            for kind in ("robot_action", "human_action"):
                before = q(
                    "SELECT COUNT(*) AS n FROM events WHERE type = ? AND condition_run = ? AND id < ?",
                    [kind, run, end[0]["id"]],
                )[0]["n"]
                after = count(kind, run) - before  # steps in flight when the condition ended
                assert before == d[f"total_{kind}s"], (name, kind)
                assert 0 <= after <= 2, (name, kind)
        # ThriftyDAgger asks at every step: the bot answered with keys that moved the robots
        thrifty = run_of["ThriftyDAgger"]
        assert count("help_served", thrifty) >= 1
        assert count("human_action", thrifty) >= 1
        acked = rep.presses_acknowledged
        assert acked >= 1
        n_human = count("human_action")
        assert acked <= n_human <= len(rep.presses)  # each step came from one of the bot's presses
        assert count("key_press", accepted=True) >= acked
        # the HG condition: the bot's take-overs and hand-backs are the ones recorded
        hg = run_of["HG-DAgger"]
        assert 1 <= count("takeover") <= rep.takeovers, (count("takeover"), rep.takeovers, rep.errors)
        assert count("handback", how="hand_back") <= rep.handbacks
        assert count("takeover", hg) + count(
            "takeover", [s.run_id for s in steps if s.kind == "practice_human_gated"][0]
        ) == count("takeover")
        # Concentration: the practice game was finished; every flip the page showed is recorded
        flips = count("game_flip")
        assert rep.flips_seen <= flips <= rep.flips
        assert count("game_match", [s.run_id for s in steps if s.kind == "practice_concentration"][0]) == 6
        # the TLX: two scales for each of the four conditions, the values the bot set
        tlx = q("SELECT condition, scale, value FROM tlx")
        assert len(tlx) == 8 and rep.tlx_submitted == 1
        assert Counter(r["value"] for r in tlx) == Counter(int(v) for v in rep.tlx_answers[0]["values"])
    assert rep.experimenter_clicks.get("Start next part", 0) >= 8
    assert rep.samples and all(s["server_pid"] == os.getpid() for s in rep.samples)
