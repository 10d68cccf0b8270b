"""The key bridge's wire messages, typed: every JSON frame between a page's ``bridge.js`` and
:class:`app.bridge.KeyBridge` is one of these frozen dataclasses (keys: :class:`app.bridge.KeyEvent`).

A frame is ``{"t": <type>, <field>: <value>, ...}``; the field names below are the JSON keys
``web_assets/bridge.js`` reads and writes, so renaming one is a protocol change.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, TypeGuard

# ------------------------------------------------------------------ Python -> page


@dataclass(frozen=True)
class Hello:
    """First frame on a new socket: who the page is and its current state."""

    T: ClassVar[str] = "hello"
    client_id: int
    keys: list[str]
    armed: bool
    prompt: bool  # show the "click to enable sound" button
    camera_locked: bool  # W/A/S/D never reach viser's camera


@dataclass(frozen=True)
class Arm:
    T: ClassVar[str] = "arm"
    armed: bool


@dataclass(frozen=True)
class View:
    """The teleop view now shows ``robot`` (None: no robot); the page answers :class:`ViewAck`."""

    T: ClassVar[str] = "view"
    robot: int | None
    v: int  # view number


@dataclass(frozen=True)
class Ready:
    """View ``v`` passed its lockout: keys now count."""

    T: ClassVar[str] = "ready"
    v: int


@dataclass(frozen=True)
class Dropped:
    """A key the page sent was not applied."""

    T: ClassVar[str] = "dropped"
    served: int | None
    shown: int | None


@dataclass(frozen=True)
class Chime:
    T: ClassVar[str] = "chime"
    volume: float


@dataclass(frozen=True)
class Prompt:
    T: ClassVar[str] = "prompt"
    show: bool


@dataclass(frozen=True)
class PageMsg:
    """Anything for page code (a ``thrifty-bridge-message`` DOM event)."""

    T: ClassVar[str] = "msg"
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Close:
    T: ClassVar[str] = "close"


ToPage = Hello | Arm | View | Ready | Dropped | Chime | Prompt | PageMsg | Close


def encode(msg: ToPage) -> str:
    """The JSON text frame for ``msg``."""
    return json.dumps({"t": msg.T, **asdict(msg)})


# ------------------------------------------------------------------ page -> Python


@dataclass(frozen=True)
class UiInput:
    """A control on the page (a button, a card) was used."""

    name: str
    value: int | str | None


@dataclass(frozen=True)
class AudioState:
    unlocked: bool


@dataclass(frozen=True)
class ViewAck:
    """The page shows view ``view`` (robot ``robot``; None: no robot)."""

    view: int
    robot: int | None


@dataclass(frozen=True)
class ChimeAck:
    played: bool


FromPage = UiInput | AudioState | ViewAck | ChimeAck


def _int(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_page_message(msg: Mapping[str, Any]) -> FromPage | None:
    """A page frame other than a key (``t`` = ui, audio, view_ack, chime_ack), validated;
    None if its type is unknown or a field is wrong (the bridge counts and drops it)."""
    kind = msg.get("t")
    if kind == "ui":
        name, value = msg.get("n"), msg.get("v")
        ok_value = (
            value is None
            or (_int(value) and abs(value) < 1_000_000)
            or (isinstance(value, str) and len(value) <= 64)
        )
        if isinstance(name, str) and 0 < len(name) <= 32 and ok_value:
            return UiInput(name, value)
        return None
    if kind == "audio":
        return AudioState(bool(msg.get("unlocked")))
    if kind == "view_ack":
        v, rb = msg.get("v"), msg.get("rb", -1)
        if not (_int(v) and (rb is None or _int(rb))):
            return None
        return ViewAck(v, None if rb is None or rb < 0 else rb)
    if kind == "chime_ack":
        played = msg.get("played")
        return ChimeAck(played is True or (_int(played) and played == 1))
    return None
