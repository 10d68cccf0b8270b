"""The experimenter's page: its own viser server (another port), apart from the participant's.

Lists the study's participants and their progress; adds participants (typed or random IDs);
starts or resumes a participant's session on the participant page; starts the next part,
completes or aborts the current one; exports the study. Buttons that cannot act are disabled
(e.g. "Start next part" while no session runs or a part is running). Ending a condition before
its fleet steps ("Complete current part") and "Abort current part" ask for confirmation in a
modal that names the consequence (ended early / aborted, left out of Table 7); an abort needs a
reason. The page shows the live counters (the export's definitions), the robot-gated practice's
progress and the pace, with a warning below 0.9x real time. Everything it does goes through the
study protocol (``study.protocol.Study``), so the CLI (``thrifty-study study ...``) sees the same
state.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from app.session import SessionController
from app.snapshot import AppSnapshot, ConditionSnapshot, PracticeProgress
from app.ui import counters_md, operators_md
from study.protocol import Study
from thrifty_core.counters import SLOW_REALTIME_FACTOR
from thrifty_core.errors import ThriftyError

log = logging.getLogger(__name__)


class SessionHost(Protocol):
    """What the experimenter page needs of the app (app.server.ThriftyApp)."""

    def session(self) -> SessionController | None:
        """The participant session running now, if any."""
        ...

    def start_participant(self, pid: str) -> None:
        """Start or resume ``pid``'s session on the participant page."""
        ...


class ExperimenterPage:
    """The page; :meth:`refresh` (the UI loop) shows an :class:`~app.snapshot.AppSnapshot`."""

    def __init__(
        self, host: SessionHost, study_path: Path, study: Study, addr: str, port: int, participant_port: int
    ) -> None:
        import viser

        self.host = host
        self.study_path = Path(study_path)
        self.study = study
        self.server = viser.ViserServer(
            host=addr, port=port, label="thrifty-study experimenter", verbose=False
        )
        self.server.gui.configure_theme(
            control_width="large", show_share_button=False, show_logo=False, dark_mode=True
        )
        g = self.server.gui
        g.add_markdown(f"## Experimenter · {study.name}\n\nParticipant page: port {participant_port}")
        self.progress_md = g.add_markdown("")
        with g.add_folder("Participants"):
            self.pid_input: Any = g.add_text("New participant ID", "", hint="empty: a random ID")
            add = g.add_button("Add participant", icon=None)
            add.on_click(lambda _e: self._guard(self._add))
            self.select: Any = g.add_dropdown("Participant", self._pids() or ["(none)"])
            start = g.add_button("Start / resume on the participant page", color="blue")
            start.on_click(lambda _e: self._guard(self._start))
        with g.add_folder("Current session"):
            self.session_md = g.add_markdown("No session running.")
            self.next_btn = g.add_button("Start next part", color="green", disabled=True)
            self.next_btn.on_click(lambda _e: self._guard(lambda: self._session().next()))
            self.complete_btn = g.add_button("Complete current part", disabled=True)
            self.complete_btn.on_click(lambda e: self._guard(lambda: self._on_complete(e)))
            self.reason: Any = g.add_text("Abort reason", "", hint="required to abort; stored with the data")
            self.abort_btn = g.add_button("Abort current part", color="red", disabled=True)
            self.abort_btn.on_click(lambda e: self._guard(lambda: self._on_abort(e)))
        with g.add_folder("Data"):
            exp = g.add_button("Export study (CSV + HDF5)")
            exp.on_click(lambda _e: self._guard(self._export))
        self.message = g.add_markdown("")
        self._last: str | None = None
        self._last_progress_at = 0.0
        self._last_buttons_at = 0.0
        self._modal: Any = None

    def _pids(self) -> list[str]:
        return [p.participant_id for p in self.study.participants()]

    def _guard(self, fn: Callable[[], Any]) -> None:
        try:
            fn()
            self.message.content = ""
        except ThriftyError as exc:
            self.message.content = f"⚠️ {exc}"
        except Exception as exc:  # show it, keep the page
            log.exception("experimenter action failed")
            self.message.content = f"⚠️ {type(exc).__name__}: {exc}"

    # ------------------------------------------------------------ destructive actions
    @staticmethod
    def _part_name(st: dict[str, Any]) -> str:
        return f"Part {st['position']}" if st["kind"] == "condition" else st["title"]

    def _on_complete(self, event: Any) -> None:
        c = self._session()
        st = c.running_status()
        if st is None:
            raise ThriftyError("no part is running: start the next part first")
        if st["kind"] == "tlx":
            raise ThriftyError("the questionnaire completes when the participant submits it (or abort it)")
        if not st["ended_early"]:
            c.complete()
            return
        name = self._part_name(st)
        self._confirm(
            event,
            f"End {name} now?",
            f"**End {name} now?** It has run {st['steps_run']} of {st['steps_planned']} fleet steps; "
            "it will be stored as **ended early** and left out of Table 7 and the statistics.",
            "Confirm",
            lambda: c.complete(note=self.reason.value.strip() or "ended early by the experimenter"),
        )

    def _on_abort(self, event: Any) -> None:
        c = self._session()
        reason = self.reason.value.strip()
        if not reason:
            raise ThriftyError("type a reason in 'Abort reason' first: an abort needs one (it is stored)")
        st = c.running_status()
        if st is None:
            raise ThriftyError("no part is running: nothing to abort")
        name = self._part_name(st)
        ran = (
            f" It has run {st['steps_run']} of {st['steps_planned']} fleet steps."
            if st["kind"] == "condition" and st["steps_run"] is not None
            else ""
        )
        left = " and left out of Table 7 and the statistics" if st["kind"] == "condition" else ""
        self._confirm(
            event,
            f"Abort {name}?",
            f"**Abort {name}?**{ran} It will be stored as **aborted** (reason: “{reason}”){left}. "
            "This cannot be undone.",
            "Confirm",
            lambda: self._abort_now(c, reason),
        )

    def _abort_now(self, c: SessionController, reason: str) -> None:
        c.abort(reason)
        self.reason.value = ""

    def _confirm(self, event: Any, title: str, text: str, label: str, action: Callable[[], Any]) -> None:
        """A modal on the clicking page: ``text``, then Confirm (runs ``action``) or Cancel."""
        client = getattr(event, "client", None)
        if client is None:  # pragma: no cover - viser always says who clicked
            raise ThriftyError("cannot ask for confirmation: no page")
        if self._modal is not None and not self._modal.closed:
            self._modal.close()
        gui = client.gui
        modal = gui.add_modal(title)
        with modal:
            gui.add_markdown(text)
            ok = gui.add_button(label, color="red")
            cancel = gui.add_button("Cancel")
        self._modal = modal

        def confirmed(_e: Any) -> None:
            if not modal.closed:
                modal.close()
            self._guard(action)

        ok.on_click(confirmed)
        cancel.on_click(lambda _e: None if modal.closed else modal.close())

    def _session(self) -> SessionController:
        c = self.host.session()
        if c is None:
            raise ThriftyError("no participant session is running: start one first")
        return c

    def _add(self) -> None:
        pid = self.study.add_participant(self.pid_input.value.strip() or None)
        self.pid_input.value = ""
        self.select.options = self._pids()
        self.select.value = pid
        self.message.content = f"added participant **{pid}**"

    def _start(self) -> None:
        pid = self.select.value
        if pid not in self._pids():
            raise ThriftyError("add or select a participant first")
        self.host.start_participant(pid)

    def _export(self) -> None:
        from study.export import export_study

        base = self.study_path
        out = base.with_name(f"{base.stem}-export-{time.strftime('%Y%m%d-%H%M%S')}")
        path = export_study(base, out)
        self.message.content = f"exported to `{path}`"

    def _buttons(self, c: SessionController | None) -> None:
        """Enable only what can act now (checked a few times a second)."""
        nxt = done = abort = False
        if c is not None:
            kind = c.activity.kind
            active = c.study.current_step(c.pid) is not None
            nxt = kind == "waiting" and not active and c.study.upcoming_step(c.pid) is not None
            done = active and kind in ("concentration", "condition")
            abort = active
        for btn, on in ((self.next_btn, nxt), (self.complete_btn, done), (self.abort_btn, abort)):
            if btn.disabled == on:
                btn.disabled = not on

    def refresh(self, snap: AppSnapshot) -> None:
        now = time.monotonic()
        if now - self._last_buttons_at > 0.25:
            self._last_buttons_at = now
            try:
                self._buttons(self.host.session())
            except Exception:  # the store may be failing: keep the page
                log.debug("button refresh failed", exc_info=True)
        a, cond = snap.activity, snap.condition
        if snap.participant_id is not None and a is not None:
            text = f"**{snap.participant_id}** · {a.title} ({a.kind})"
            if cond is not None:
                text += "\n\n" + counters_md(cond.counters, cond.fleet_step, cond.steps)
                if cond.operators > 1:  # every operator seat: the robot it holds, its tab there or not
                    text += "\n\n" + operators_md(cond.holding, cond.away, cond.allocation)
                    text += f"; queue: {[r + 1 for r in cond.queue]}"
                elif cond.serving is not None:
                    text += f"\n\nRobot {cond.serving + 1} under human control; queue: {[r + 1 for r in cond.queue]}"
                text += "\n\n" + pace_md(cond)
            if snap.practice is not None:
                text += "\n\n" + practice_md(snap.practice)
            if snap.controller_message:
                text += f"\n\n⚠️ {snap.controller_message}"
        else:
            text = "No session running."
        if text != self._last:
            self._last = text
            self.session_md.content = text
        if now - self._last_progress_at > 2.0:
            self._last_progress_at = now
            try:
                lines = [p.format().splitlines()[0] for p in self.study.study_progress()]
                self.progress_md.content = (
                    "\n\n".join(f"- {line}" for line in lines) or "No participants yet."
                )
            except Exception:
                log.debug("progress refresh failed", exc_info=True)

    def close(self) -> None:
        self.server.stop()


def pace_md(snap: ConditionSnapshot) -> str:
    """The condition's pace (thrifty_core.counters.realtime_factor), with a warning below 0.9x."""
    if snap.nominal_step_s is None:
        return "Pace: unpaced (speed 0): no real-time factor"
    f = snap.realtime_factor if snap.finished else snap.recent_realtime_factor
    if f is None:
        return f"Pace: starting (nominal {snap.nominal_step_s:.2f} s per fleet step)"
    overall = (
        ""
        if snap.finished or snap.realtime_factor is None
        else f"; {snap.realtime_factor:.2f}x since the start"
    )
    text = f"Pace: {f:.2f}x real time (nominal {snap.nominal_step_s:.2f} s per fleet step{overall})"
    if snap.slow:
        text = (
            f"⚠️ **Running at {f:.2f}x real time** (below {SLOW_REALTIME_FACTOR}x): this machine is "
            "too slow for the fleet clock; wall clock times will be inflated"
        )
    return text


def practice_md(prog: PracticeProgress) -> str:
    """The robot-gated practice's progress against its rule."""
    state = "✅ done" if prog.met else "goes on until both are met (or Complete current part)"
    return (
        f"**Practice progress:** {prog.interventions}/{prog.min_interventions} help requests "
        f"served and handed back · {prog.human_actions}/{prog.min_human_actions} human actions "
        f"· {state}"
    )
