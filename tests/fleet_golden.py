"""Seeded headless fleet runs on fake tasks, recorded as plain JSON (the FIFO, M = 1 golden file).

``tests/data/fleet_golden.json`` holds the events these runs gave at commit b16baf9, before the
fleet took an allocator (recorded by running this file in a checkout of b16baf9);
``tests/test_fleet_allocator.py`` checks that today's fleet gives the same sequence. Arrays are
kept as one SHA-256 (first 16 hex digits) of every array's name, shape and float64 bytes per
event, and the wall time as its offset from the monotonic one (exact; the file stays text).
Regenerate only on purpose: ``python tests/fleet_golden.py --write``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from fakes import ExpertResponder, FakeTask, NeverAsk, ScriptedController

from thrifty_core.events import Emitter, Event, FakeClock, ListSink
from thrifty_core.fleet import Fleet, LocalBackend, run_headless

GOLDEN = Path(__file__).parent / "data" / "fleet_golden.json"


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return [float(x) for x in v.reshape(-1)]
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _digest(arrays: Any) -> str:
    h = hashlib.sha256()
    for k, v in sorted(arrays.items()):
        a = np.ascontiguousarray(v, dtype=np.float64)
        h.update(f"{k}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def record(e: Event) -> dict[str, Any]:
    return {
        "type": e.type,
        "robot": e.robot,
        "fleet_step": e.fleet_step,
        "t_mono": e.t_mono,
        "wall_offset": e.t_wall - e.t_mono,
        "data": _plain(e.data),
        "arrays": _digest(e.arrays),
    }


def run(kind: str, **fleet_kw: Any) -> list[dict[str, Any]]:
    """One seeded run: ``robot-gated`` (3 robots asking at different places, noisy human
    actions) or ``human-gated`` (take-overs and hand-backs by the simulated gate)."""
    clock = FakeClock()
    sink = ListSink()
    if kind == "robot-gated":
        ctrl: ScriptedController = ScriptedController(ask_from=0.3, ask_to=0.6, cede_after=3, action=0.5)
        responder = ExpertResponder()
        starts = (0.0, 0.1, 0.25)
    else:
        ctrl = NeverAsk(action=0.5)
        responder = ExpertResponder(take_over_at=0.5, hand_back_after=3)
        starts = (0.0, 0.2, 0.05)
    fleet = Fleet(
        3,
        ctrl,
        Emitter(sink, clock),
        steps=60,
        human_noise_std=0.05,
        rng=np.random.default_rng(7),
        **fleet_kw,
    )
    tasks = [FakeTask(horizon=25, start=s) for s in starts]
    run_headless(fleet, LocalBackend(tasks), responder, on_tick=lambda f: clock.advance(0.55))
    return [record(e) for e in sink.events]


def runs(**fleet_kw: Any) -> dict[str, list[dict[str, Any]]]:
    return {k: run(k, **fleet_kw) for k in ("robot-gated", "human-gated")}


if __name__ == "__main__":
    if "--write" not in sys.argv:
        sys.exit("usage: python tests/fleet_golden.py --write")
    GOLDEN.write_text(json.dumps(runs(), separators=(",", ":")) + "\n", encoding="utf-8")
    print(GOLDEN, GOLDEN.stat().st_size)
