"""The key bridge's typed wire messages (app/wire.py): the JSON the page's bridge.js reads, and
the validation of what it sends."""

from __future__ import annotations

import json
import re
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from app import wire

JS = (Path(__file__).resolve().parents[1] / "web_assets" / "bridge.js").read_text()


def test_every_message_to_the_page_is_a_type_bridge_js_handles_with_its_fields():
    msgs = [
        wire.Hello(client_id=3, keys=["w"], armed=True, prompt=False, camera_locked=True),
        wire.Arm(True),
        wire.View(1, 7),
        wire.Ready(7),
        wire.Dropped(2, None),
        wire.Chime(0.35),
        wire.Prompt(False),
        wire.PageMsg({"a": 1}),
        wire.Close(),
    ]
    handled = set(re.findall(r'msg\.t === "(\w+)"', JS))
    for m in msgs:
        frame = json.loads(wire.encode(m))
        assert frame["t"] in handled, frame
        for key in frame:
            if key != "t" and m.T != "dropped":  # bridge.js reads only `served` of dropped
                assert f"msg.{key}" in JS, (m.T, key)
    assert json.loads(wire.encode(wire.View(None, 2))) == {"t": "view", "robot": None, "v": 2}
    assert json.loads(wire.encode(wire.Hello(1, ["w", "a"], False, True, False))) == {
        "t": "hello",
        "client_id": 1,
        "keys": ["w", "a"],
        "armed": False,
        "prompt": True,
        "camera_locked": False,
    }


def test_page_messages_are_parsed_into_their_types_or_refused():
    assert wire.parse_page_message({"t": "ui", "n": "card", "v": 5}) == wire.UiInput("card", 5)
    assert wire.parse_page_message({"t": "ui", "n": "", "v": 5}) is None
    assert wire.parse_page_message({"t": "ui", "n": "x", "v": True}) is None
    assert wire.parse_page_message({"t": "ui", "n": "x", "v": "y" * 65}) is None
    assert wire.parse_page_message({"t": "audio", "unlocked": 1}) == wire.AudioState(True)
    assert wire.parse_page_message({"t": "view_ack", "v": 4, "rb": 1}) == wire.ViewAck(4, 1)
    assert wire.parse_page_message({"t": "view_ack", "v": 4, "rb": -1}) == wire.ViewAck(4, None)
    assert wire.parse_page_message({"t": "view_ack", "v": "4", "rb": 1}) is None
    assert wire.parse_page_message({"t": "view_ack", "v": 4, "rb": False}) is None
    assert wire.parse_page_message({"t": "chime_ack", "played": 1}) == wire.ChimeAck(True)
    assert wire.parse_page_message({"t": "chime_ack", "played": 0}) == wire.ChimeAck(False)
    assert wire.parse_page_message({"t": "chime_ack", "played": "yes"}) == wire.ChimeAck(False)
    assert wire.parse_page_message({"t": "nope"}) is None
    # the messages bridge.js sends use these names
    for kind in ("audio", "chime_ack", "view_ack", "ui"):
        assert f't: "{kind}"' in JS, kind


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=80),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=8,
)


@settings(max_examples=300, deadline=None)
@given(
    st.fixed_dictionaries(
        {"t": st.sampled_from(["ui", "audio", "view_ack", "chime_ack", "key", "x"])},
        optional={
            "n": json_values,
            "v": json_values,
            "rb": json_values,
            "played": json_values,
            "unlocked": json_values,
        },
    )
)
def test_no_page_frame_makes_the_parser_raise(msg):
    out = wire.parse_page_message(msg)
    assert out is None or isinstance(out, (wire.UiInput, wire.AudioState, wire.ViewAck, wire.ChimeAck))
