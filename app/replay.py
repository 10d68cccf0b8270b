"""``thrifty-study replay``: watch a logged condition again in the browser (a viser page).

The page replays one condition attempt from the study file (``study.timeline``): the simulator
states recorded with every action event are set into the task (``task.set_state``: no
re-simulation) and the robots' body poses are sent to the scene, all robots side by side as on
the participant's page. Controls: a participant / condition / attempt picker (a condition that
was interrupted and restarted lists both attempts), a timeline slider (scrub; help requests and
the start of each intervention are marked on it), Play / Pause, a speed (1x = the run's nominal
fleet step), the queue length and the Concentration pairs found over time (a plot), and, at the
current step, who is in control, the queue, and the list of help requests and interventions
(who, when, why) with the ones so far in bold.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from study.protocol import Study
from study.timeline import Attempt, Timeline, attempts, load_timeline
from thrifty_core.errors import ThriftyError

SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x", "8x", "16x")
MAX_MARKS = 24  # marks on the slider (more would be unreadable); the list below names them all


class ReplayError(ThriftyError):
    """A replay cannot be shown (no conditions logged, a bad --participant / --condition)."""


def pick(found: list[Attempt], participant: str | None, condition: str | None) -> Attempt:
    """The attempt to show first: the latest attempt of the first (participant, condition)
    that matches; a participant or condition that has no logged attempt is refused."""
    if not found:
        raise ReplayError("the study has no condition that started: nothing to replay")
    sel = found
    if participant is not None:
        sel = [a for a in sel if a.participant_id.lower() == participant.lower()]
        if not sel:
            known = sorted({a.participant_id for a in found})
            raise ReplayError(
                f"--participant {participant}: no logged condition of that participant "
                f"(with one: {', '.join(known)})"
            )
    if condition is not None:
        by = [a for a in sel if a.condition.lower() == condition.lower()]
        if not by:
            known = sorted({a.condition for a in sel})
            raise ReplayError(f"--condition {condition}: not logged here (logged: {', '.join(known)})")
        sel = by
    first = sel[0]
    return [a for a in sel if (a.participant_id, a.condition) == (first.participant_id, first.condition)][-1]


class ReplayApp:
    """The replay page for one study file (``start()``, then ``stop()``)."""

    def __init__(
        self,
        db_path: str | Path,
        *,
        host: str = "127.0.0.1",
        port: int = 8090,
        participant: str | None = None,
        condition: str | None = None,
    ) -> None:
        from study.api import check_study_file

        check_study_file(db_path)
        self.db_path = Path(db_path)
        self.host, self.port = host, port
        with Study.open(self.db_path, readonly=True) as st:
            self.attempts = attempts(st)
            self.task_name = st.config.task.name
        self.current = pick(self.attempts, participant, condition)
        self.timeline: Timeline | None = None
        self.step = 0
        self.playing = False
        self.speed = 1.0
        self.message = ""
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.server: Any = None
        self.scene: Any = None
        self.task: Any = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        import viser

        from thrifty_core.tasks import make_task

        self.task = make_task(self.task_name)
        self.server = viser.ViserServer(
            host=self.host, port=self.port, label="thrifty-study replay", verbose=False
        )
        if self.port and self.server.get_port() != self.port:
            got = self.server.get_port()
            self.server.stop()
            raise ReplayError(
                f"port {self.port} on {self.host} is not free (viser moved to {got}); choose --port"
            )
        self._build_gui()
        self.select(self.current)
        self._thread = threading.Thread(target=self._play_loop, name="replay-play", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.server is not None:
            self.server.stop()
        if self.task is not None:
            self.task.close()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.server.get_port() if self.server else self.port}/"

    # ------------------------------------------------------------------ the page
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.title = gui.add_markdown("## Replay", order=0)
        parts = sorted(
            {a.participant_id for a in self.attempts}, key=[a.participant_id for a in self.attempts].index
        )
        self.w_participant = gui.add_dropdown(
            "Participant", tuple(parts), initial_value=self.current.participant_id, order=1
        )
        self.w_condition = gui.add_dropdown("Condition", ("-",), order=2)
        self.w_attempt = gui.add_dropdown("Attempt", ("-",), order=3)
        self.w_step: Any = None
        self._syncing = False
        self._make_slider(1, None)
        self.w_play = gui.add_button("Play", order=5)
        self.w_speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1x", order=6)
        self.w_status = gui.add_markdown("", order=7)
        import viser.uplot as uplot

        self.w_plot = gui.add_uplot(
            (np.zeros(1), np.zeros(1), np.zeros(1)),
            (
                uplot.Series(label="fleet step"),
                uplot.Series(label="queue", stroke="#d9480f", width=2),
                uplot.Series(label="pairs found", stroke="#1971c2", width=2),
            ),
            title="Help queue and Concentration pairs (x: fleet step)",
            scales={"x": uplot.Scale(time=False)},
            aspect=2.2,
            order=8,
        )
        self.w_marks = gui.add_markdown("", order=9)

        @self.w_participant.on_update
        def _(_: Any) -> None:
            if not self._syncing:
                mine = [a for a in self.attempts if a.participant_id == self.w_participant.value]
                self.select(mine[-1] if mine else self.current, keep_participant=True)

        @self.w_condition.on_update
        def _(_: Any) -> None:
            if not self._syncing:
                mine = [
                    a
                    for a in self.attempts
                    if a.participant_id == self.w_participant.value and a.condition == self.w_condition.value
                ]
                if mine:
                    self.select(mine[-1])

        @self.w_attempt.on_update
        def _(_: Any) -> None:
            if not self._syncing:
                for a in self.attempts:
                    if (
                        a.participant_id == self.current.participant_id
                        and a.condition == self.current.condition
                        and a.label == self.w_attempt.value
                    ):
                        self.select(a)

        @self.w_play.on_click
        def _(_: Any) -> None:
            self.set_playing(not self.playing)

        @self.w_speed.on_update
        def _(_: Any) -> None:
            self.speed = float(str(self.w_speed.value).rstrip("x"))

    def _make_slider(self, top: int, marks: tuple[tuple[int, str], ...] | None) -> None:
        """(Re)make the timeline slider: its marks are fixed when it is made."""
        if self.w_step is not None:
            self.w_step.remove()
        self.w_step = self.server.gui.add_slider(
            "Fleet step", min=0, max=max(1, top), step=1, initial_value=0, marks=marks, order=4
        )

        @self.w_step.on_update
        def _(_: Any) -> None:
            if not self._syncing:
                self.show(int(self.w_step.value))

    def set_playing(self, on: bool) -> None:
        with self._lock:
            if on and self.timeline is not None and self.step >= self.timeline.steps - 1:
                self.show(0)  # play again from the start
            self.playing = on
            self.w_play.label = "Pause" if on else "Play"

    def _play_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(0.02):
            now = time.monotonic()
            with self._lock:
                tl = self.timeline
                if not self.playing or tl is None:
                    last = now
                    continue
                dt = tl.step_s / max(self.speed, 1e-6)
                if now - last < dt:
                    continue
                n = max(1, int((now - last) / dt))
                last = now
                nxt = min(self.step + n, tl.steps - 1)
                self.show(nxt, from_play=True)
                if nxt >= tl.steps - 1:
                    self.set_playing(False)

    def select(self, attempt: Attempt, keep_participant: bool = False) -> None:
        """Show ``attempt`` from its first step (rebuilding the robots if their number changes)."""
        from app.scene import PEG_TASK_COLORS, FleetScene, SceneOptions

        with self._lock:
            self.playing = False
            self.w_play.label = "Play"
            with Study.open(self.db_path, readonly=True) as st:
                tl = load_timeline(st, attempt)
            self.current, self.timeline = attempt, tl
            robots = len(tl.states)
            if self.scene is None or len(self.scene.robots) != robots:
                if self.scene is not None:
                    for r in self.scene.robots:
                        r.remove()
                opts = SceneOptions(color_overrides=PEG_TASK_COLORS) if self.task_name == "peg" else None
                self.scene = FleetScene(self.server, [self.task.model] * robots, options=opts, root="/replay")
                self.scene.set_initial_camera()
            self.message = ""
            width = self.task.get_state().shape[0]
            bad = [i for i, s in enumerate(tl.states) if s.shape[1] not in (0, width)]
            if bad:
                self.message = (
                    f"the recorded states ({tl.states[bad[0]].shape[1]} numbers) do not fit the "
                    f"{self.task_name} task's model ({width}): the robots are not moved"
                )
            self._syncing = True
            try:
                self.w_participant.value = attempt.participant_id
                conds = [a.condition for a in self.attempts if a.participant_id == attempt.participant_id]
                self.w_condition.options = tuple(dict.fromkeys(conds))
                self.w_condition.value = attempt.condition
                same = [
                    a
                    for a in self.attempts
                    if (a.participant_id, a.condition) == (attempt.participant_id, attempt.condition)
                ]
                self.w_attempt.options = tuple(a.label for a in same)
                self.w_attempt.value = attempt.label
                marks = [m for m in tl.marks if m.kind in ("help_request", "help_served", "takeover")]
                if len(marks) > MAX_MARKS:
                    marks = marks[:: int(np.ceil(len(marks) / MAX_MARKS))]
                # R2? = robot 2 asks for help; R2! = the participant takes robot 2
                labels = {
                    m.step: f"R{(m.robot or 0) + 1}{'?' if m.kind == 'help_request' else '!'}" for m in marks
                }
                self._make_slider(tl.steps - 1, tuple(sorted(labels.items())) or None)
                self.w_plot.data = (
                    np.arange(tl.steps, dtype=float),
                    tl.queue.astype(float),
                    tl.pairs.astype(float),
                )
            finally:
                self._syncing = False
            n_att = len(
                [
                    a
                    for a in self.attempts
                    if (a.participant_id, a.condition) == (attempt.participant_id, attempt.condition)
                ]
            )
            self.title.content = (
                f"## Replay: {attempt.participant_id}, {attempt.condition} ({attempt.algorithm}, "
                f"{attempt.gating}-gated)\n{attempt.label}"
                + (f" of {n_att}: the condition was restarted, pick an attempt above" if n_att > 1 else "")
                + f" · {tl.steps} fleet steps · {robots} robots"
                + (f"\n\n⚠️ {self.message}" if self.message else "")
            )
            self.show(0)

    def show(self, step: int, from_play: bool = False) -> None:
        """Move every robot to its recorded state at fleet step ``step`` and update the panels."""
        with self._lock:
            tl = self.timeline
            if tl is None:
                return
            step = int(np.clip(step, 0, tl.steps - 1))
            self.step = step
            if not self.message:
                with self.server.atomic():
                    for r, robot in enumerate(self.scene.robots):
                        st = tl.state(r, step) if tl.states[r].shape[1] else None
                        if st is None:
                            continue
                        self.task.set_state(st)
                        robot.update(self.task.data)
                        who = tl.human[step] == r
                        robot.set_label(f"Robot {r + 1}" + (" · human" if who else ""))
            if int(self.w_step.value) != step:
                self._syncing = True
                try:
                    self.w_step.value = step
                finally:
                    self._syncing = False
            h = tl.human[step]
            t = tl.t[step]
            self.w_status.content = (
                f"**Step {step} of {tl.steps - 1}** · t = {t:.1f} s · "
                f"in control: {'Robot ' + str(h + 1) + ' (human)' if h >= 0 else 'the robots'} · "
                f"queue: {tl.queue[step]} · pairs found: {tl.pairs[step]}"
            )
            if not from_play or step % 5 == 0 or any(m.step == step for m in tl.marks):
                lines = [
                    f"**{m.text}** (step {m.step})" if m.step <= step else f"{m.text} (step {m.step})"
                    for m in tl.marks
                ]
                self.w_marks.content = (
                    "#### Help requests and interventions\n" + "\n".join(f"- {x}" for x in lines)
                    if lines
                    else "#### Help requests and interventions\nnone in this attempt"
                )


def serve_replay(
    db_path: str | Path,
    *,
    participant: str | None = None,
    condition: str | None = None,
    host: str = "127.0.0.1",
    port: int = 8090,
) -> int:
    """Run the replay page until Ctrl-C (the CLI's ``replay``)."""
    app = ReplayApp(db_path, host=host, port=port, participant=participant, condition=condition)
    app.start()
    print(f"replay of {db_path}: open {app.url}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
