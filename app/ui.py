"""HTML pieces of the participant page (pure functions of state; tested without a browser).

Card clicks reach Python through the key bridge's UI channel: an inline ``onclick`` calls
``window.__thriftyBridge.ui('flip', i)`` (viser's ``add_html`` runs inline handlers). Card art is
the project's own SVGs in ``web_assets/cards/``, inlined as data URIs (viser serves no files).
"""

from __future__ import annotations

import base64
import html
from functools import cache
from pathlib import Path

from study.concentration import Card, Concentration
from thrifty_core.keys import KEY_HELP

WEB_ASSETS = Path(__file__).resolve().parents[1] / "web_assets"
CARDS = WEB_ASSETS / "cards"

MODE_TEXT = {
    "autonomous": "autonomous",
    "waiting": "needs help",
    "human": "human control",
    "resetting": "resetting",
    "stopped": "stopped",
}
MODE_COLOR = {
    "autonomous": (64, 192, 87),
    "waiting": (250, 82, 82),
    "human": (34, 139, 230),
    "resetting": (173, 181, 189),
    "stopped": (134, 142, 150),
}


@cache
def card_uri(name: str) -> str:
    path = CARDS / f"{name}.svg"
    data = path.read_bytes()
    return "data:image/svg+xml;base64," + base64.b64encode(data).decode()


def cards_html(
    game: Concentration, *, enabled: bool = True, columns: int | None = None, card_px: int = 52
) -> str:
    """The table of cards plus the counters."""
    n = game.n_cards
    cols = columns or (6 if n > 12 else 4)
    faces = game.visible_faces()
    cells = []
    for i, (face, state) in enumerate(zip(faces, game.cards)):
        src = card_uri(face) if face else card_uri("back")
        click = (
            f"window.__thriftyBridge&&window.__thriftyBridge.ui('flip',{i})"
            if enabled and state is Card.DOWN
            else ""
        )
        style = "cursor:pointer;" if click else "cursor:default;"
        if state is Card.MATCHED:
            style += "opacity:0.55;"
        cells.append(
            f'<img data-card="{i}" data-state="{state.value}" data-face="{face or ""}" src="{src}" '
            f'width="{card_px}" height="{int(card_px * 1.4)}" alt="card {i + 1}" draggable="false" '
            f'style="{style}border-radius:6px;user-select:none" onclick="{click}">'
        )
    grid = (
        f'<div data-testid="concentration" style="display:grid;grid-template-columns:repeat({cols},'
        f'{card_px}px);gap:6px;justify-content:center;padding:4px 0">' + "".join(cells) + "</div>"
    )
    s = game.stats
    counters = (
        f'<div style="text-align:center;font:13px sans-serif;color:#495057" data-testid="pairs">'
        f"Pairs this game: <b>{game.pairs}</b> / {n // 2} &nbsp;·&nbsp; moves: {game.moves}"
        f' &nbsp;·&nbsp; total pairs: <b data-total-pairs="{s.total_pairs}">{s.total_pairs}</b></div>'
    )
    return grid + counters


def keymap_html(compact: bool = False) -> str:
    rows = "".join(
        f"<tr><td style='padding:1px 8px 1px 0'><kbd style='font:600 12px monospace;background:#f1f3f5;"
        f"border:1px solid #ced4da;border-radius:4px;padding:1px 5px'>{html.escape(k)}</kbd></td>"
        f"<td style='font:12px sans-serif;color:#343a40'>{html.escape(v)}</td></tr>"
        for k, v in KEY_HELP
    )
    head = (
        ""
        if compact
        else "<div style='font:600 13px sans-serif;margin-bottom:2px'>Keyboard (one press = one step)</div>"
    )
    return f"<div data-testid='keymap'>{head}<table>{rows}</table></div>"


def teleop_banner_html(
    serving: int | None, queue: list[int], human_gated: bool, finished: bool = False
) -> str:
    """The teleop status box: black and 'No robot currently needs help' when nobody waits."""
    if finished:
        return _banner("#343a40", "#f8f9fa", "This part is over", "Please wait for the experimenter.", "over")
    if human_gated:
        if serving is None:
            return _banner(
                "#e7f5ff",
                "#1864ab",
                "Watching all robots",
                "Take over a robot with its button or its number key (1, 2, 3...).",
                "watching",
            )
        return _banner(
            "#1c7ed6",
            "#ffffff",
            f"You control Robot {serving + 1}",
            "Use the keys below. Hand it back when it can continue on its own.",
            "control",
        )
    if serving is None:
        return _banner(
            "#000000",
            "#f8f9fa",
            "No robot currently needs help",
            "Play Concentration until you hear the chime.",
            "idle",
        )
    waiting = f" · {len(queue)} more waiting" if queue else ""
    return _banner(
        "#e03131",
        "#ffffff",
        f"Robot {serving + 1} needs your help{waiting}",
        "Use the keys below; the robot continues on its own when it is confident again.",
        "help",
    )


def _banner(bg: str, fg: str, title: str, text: str, state: str) -> str:
    return (
        f'<div data-testid="teleop-banner" data-state="{state}" style="background:{bg};color:{fg};'
        f'border-radius:8px;padding:14px 12px;text-align:center;min-height:64px">'
        f'<div style="font:700 17px sans-serif">{html.escape(title)}</div>'
        f'<div style="font:13px sans-serif;opacity:0.9;margin-top:4px">{html.escape(text)}</div></div>'
    )


def robot_label(i: int, mode: str, successes: int, queue_position: int | None) -> str:
    text = MODE_TEXT.get(mode, mode)
    if mode == "waiting" and queue_position is not None:
        text = f"needs help (#{queue_position} in queue)"
    return f"Robot {i + 1} · {text} · ✓{successes}"


def counters_md(counters: dict[str, int | None], fleet_step: int, steps: int) -> str:
    """The live counters (thrifty_core.counters: the one definition the export uses), labelled
    with the export's column names. In human-gated mode take-overs are interventions, not help
    requests (help requests stay 0, as in conditions.csv)."""
    from thrifty_core.counters import COUNTER_LABELS

    c = counters
    step = f"Step {fleet_step}" if steps >= 10**8 else f"Step {min(fleet_step, steps)} / {steps}"
    shown = (
        "help_requests",
        "interventions",
        "context_switches",
        "human_actions",
        "robot_actions",
        "robot_successes",
        "pairs_found",
    )
    return f"**{step}** · " + " · ".join(
        f"{COUNTER_LABELS[k]} {'—' if c.get(k, 0) is None else c.get(k, 0)}" for k in shown
    )


def operators_md(holding: list[int | None], away: list[int], allocation: str) -> str:
    """Every operator seat of a condition with M > 1 operators (the experimenter page): which
    robot each holds and whether its tab is there. Seats are numbered from 1 (``?seat=K``)."""
    parts = []
    for op, robot in enumerate(holding):
        what = f"Robot {robot + 1}" if robot is not None else "no robot"
        parts.append(f"Seat {op + 1}: {what}" + (" (away: no tab)" if op in away else ""))
    return f"**Operators ({len(holding)}, {allocation})** · " + " · ".join(parts)


def seat_md(seat: int | None, operators: int, note: str | None = None) -> str:
    """The seat line of a page in a fleet with several operator seats (empty with one)."""
    if note:
        return f"*{note}*"
    if seat is None or (operators <= 1 and seat == 0):
        return ""
    if seat >= operators:
        return f"*Operator seat {seat + 1}: this part needs {operators} operator(s); please wait.*"
    return f"**Operator seat {seat + 1} of {operators}**"
