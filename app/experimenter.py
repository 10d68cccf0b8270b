"""The experimenter's page: its own viser server (another port), apart from the participant's.

Lists the study's participants and their progress; adds participants (typed or random IDs);
starts or resumes a participant's session on the participant page; starts the next part,
completes or aborts the current one; exports the study. Everything it does goes through the
study protocol (``study.protocol.Study``), so the CLI (``thrifty-study study ...``) sees the same
state.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from app.session import SessionController
from app.ui import counters_md
from thrifty_core.errors import ThriftyError

log = logging.getLogger(__name__)


class ExperimenterPage:
    def __init__(self, app: Any, host: str, port: int) -> None:
        import viser

        self.app = app
        self.server = viser.ViserServer(host=host, port=port, label="thrifty-study experimenter", verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False,
                                        dark_mode=True)
        g = self.server.gui
        g.add_markdown(f"## Experimenter · {app.study.name}\n\nParticipant page: port {app.cfg.port}")
        self.progress_md = g.add_markdown("")
        with g.add_folder("Participants"):
            self.pid_input = g.add_text("New participant ID", "", hint="empty: a random ID")
            add = g.add_button("Add participant", icon=None)
            add.on_click(lambda _e: self._guard(self._add))
            self.select = g.add_dropdown("Participant", self._pids() or ["(none)"])
            start = g.add_button("Start / resume on the participant page", color="blue")
            start.on_click(lambda _e: self._guard(self._start))
        with g.add_folder("Current session"):
            self.session_md = g.add_markdown("No session running.")
            nxt = g.add_button("Start next part", color="green")
            nxt.on_click(lambda _e: self._guard(lambda: self._session().next()))
            done = g.add_button("Complete current part")
            done.on_click(lambda _e: self._guard(lambda: self._session().complete()))
            self.reason = g.add_text("Abort reason", "")
            abort = g.add_button("Abort current part", color="red")
            abort.on_click(lambda _e: self._guard(lambda: self._session().abort(self.reason.value or "aborted")))
        with g.add_folder("Data"):
            exp = g.add_button("Export study (CSV + HDF5)")
            exp.on_click(lambda _e: self._guard(self._export))
        self.message = g.add_markdown("")
        self._last = None
        self._last_progress_at = 0.0

    def _pids(self) -> list[str]:
        return [p.participant_id for p in self.app.study.participants()]

    def _guard(self, fn) -> None:
        try:
            fn()
            self.message.content = ""
        except ThriftyError as exc:
            self.message.content = f"⚠️ {exc}"
        except Exception as exc:  # noqa: BLE001 - show it, keep the page
            log.exception("experimenter action failed")
            self.message.content = f"⚠️ {type(exc).__name__}: {exc}"

    def _session(self) -> SessionController:
        c = self.app.controller
        if not isinstance(c, SessionController):
            raise ThriftyError("no participant session is running: start one first")
        return c

    def _add(self) -> None:
        pid = self.app.study.add_participant(self.pid_input.value.strip() or None)
        self.pid_input.value = ""
        self.select.options = self._pids()
        self.select.value = pid
        self.message.content = f"added participant **{pid}**"

    def _start(self) -> None:
        pid = self.select.value
        if pid not in self._pids():
            raise ThriftyError("add or select a participant first")
        self.app.start_participant(pid)

    def _export(self) -> None:
        from study.export import export_study

        base = Path(self.app.cfg.study)
        out = base.with_name(f"{base.stem}-export-{time.strftime('%Y%m%d-%H%M%S')}")
        path = export_study(base, out)
        self.message.content = f"exported to `{path}`"

    def refresh(self, activity: Any, snap: Any) -> None:
        now = time.monotonic()
        c = self.app.controller
        if isinstance(c, SessionController):
            text = f"**{c.pid}** · {activity.title} ({activity.kind})"
            if snap is not None:
                text += "\n\n" + counters_md(snap.counters, snap.fleet_step, snap.steps)
                if snap.serving is not None:
                    text += f"\n\nRobot {snap.serving + 1} under human control; queue: {[r + 1 for r in snap.queue]}"
            if c.message:
                text += f"\n\n⚠️ {c.message}"
        else:
            text = "No session running."
        if text != self._last:
            self._last = text
            self.session_md.content = text
        if now - self._last_progress_at > 2.0:
            self._last_progress_at = now
            try:
                lines = [p.format().splitlines()[0] for p in self.app.study.study_progress()]
                self.progress_md.content = "\n\n".join(f"- {line}" for line in lines) or "No participants yet."
            except Exception:  # noqa: BLE001
                log.debug("progress refresh failed", exc_info=True)

    def close(self) -> None:
        self.server.stop()
