"""The participant page's HTML pieces (pure functions of state)."""

from __future__ import annotations

import re

import numpy as np

from app.ui import cards_html, counters_md, keymap_html, robot_label, teleop_banner_html
from study.concentration import Concentration


def test_banner_states():
    idle = teleop_banner_html(None, [], human_gated=False)
    assert 'data-state="idle"' in idle and "No robot currently needs help" in idle and "#000000" in idle
    help_ = teleop_banner_html(1, [2, 0], human_gated=False)
    assert 'data-state="help"' in help_ and "Robot 2 needs your help" in help_ and "2 more waiting" in help_
    assert 'data-state="watching"' in teleop_banner_html(None, [], human_gated=True)
    ctl = teleop_banner_html(0, [], human_gated=True)
    assert 'data-state="control"' in ctl and "You control Robot 1" in ctl
    assert 'data-state="over"' in teleop_banner_html(0, [1], human_gated=False, finished=True)


def test_cards_html_shows_faces_only_when_up_and_wires_clicks():
    g = Concentration(12, rng=np.random.default_rng(0), clock=lambda: 0.0)
    html = cards_html(g)
    assert html.count("data-card=") == 12
    assert html.count("__thriftyBridge.ui('flip',") == 12  # every face-down card is clickable
    assert 'data-face=""' in html and 'data-state="down"' in html
    a, b = [i for i, f in enumerate(g.faces) if f == g.faces[0]]
    g.flip(a)
    g.flip(b)
    html = cards_html(g)
    assert html.count("__thriftyBridge.ui('flip',") == 10  # matched cards are not clickable
    assert f'data-card="{a}" data-state="matched" data-face="{g.faces[a]}"' in html
    assert "total pairs: <b" in html and 'data-total-pairs="1"' in html
    observer = cards_html(g, enabled=False)
    assert "__thriftyBridge" not in observer


def test_keymap_lists_the_papers_keys():
    html = keymap_html()
    for key in ("W / S", "A / D", "R / F", "C / V", "Space"):
        assert key in html


def test_robot_labels_and_counters():
    assert robot_label(0, "waiting", 2, 3) == "Robot 1 · needs help (#3 in queue) · ✓2"
    assert robot_label(2, "human", 0, None) == "Robot 3 · human control · ✓0"
    md = counters_md(
        {
            "help_requests": 4,
            "interventions": 3,
            "context_switches": 7,
            "human_actions": 9,
            "robot_actions": 20,
            "robot_successes": 1,
            "pairs_found": 2,
        },
        12,
        350,
    )
    assert "Step 12 / 350" in md and "help requests 4" in md and "robot successes 1" in md
    assert "interventions 3" in md and "context switches 7" in md and "pairs found 2" in md
    assert re.search(r"\*\*Step 5\*\*", counters_md({}, 5, 10**9))  # endless demo: no total
