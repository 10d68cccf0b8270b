"""``thrifty-study serve``: the participant page (viser), the experimenter page, and the loop
that ties the fleet, the scene, the key bridge and the study store together.

Threads: viser's (GUI callbacks), the key bridge's (keys and card clicks), one fleet driver per
running condition (see ``thrifty_core.fleet.realtime``), and the UI loop here (20 Hz: poses to
the scene, labels, banners, camera, arming). Nothing waits on the browser: robots that are not
waiting for a person keep stepping whatever the page does.

Roles: the first page to connect is the **participant** (it may teleoperate and its clicks
count); later tabs are **observers** (view only). When the participant's page goes away (a
reload or a closed tab) the role is free and the next page to connect takes it; the session's
state lives here, so the reloaded page picks up where it was (a robot under human control stays
paused and keeps its place).

Access token (``serve --token``; required when bound to a non-loopback address): a page is
**pending** (a "Checking access" modal, no GUI) until its bridge socket opens with the URL's
``?token=`` (see ``app.bridge``); then it becomes the participant or an observer. A page whose
bridge is refused gets an "Access denied" modal and never any controls. viser itself has no
authentication: what a page without the token can still receive is the broadcast 3D scene
(docs/RELIABILITY.md). The experimenter page then listens on loopback only.

Debug endpoint (``serve --debug-endpoint``, off by default): ``GET /debug/state?token=...`` on
the bridge port returns :meth:`ThriftyApp.debug_state` (robot states, the activity, counters)
for ``thrifty-study bot``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.prepare import DEFAULT_ALGORITHMS, PrepareConfig, Prepared, default_cache_dir, prepare
from app.session import DEMO_ALGORITHMS, Activity, DemoController, SessionController
from app.ui import MODE_COLOR, cards_html, counters_md, keymap_html, robot_label, teleop_banner_html
from thrifty_core.errors import ThriftyError

log = logging.getLogger(__name__)

LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclass
class ServeConfig:
    host: str = "127.0.0.1"
    port: int = 8080
    experimenter_port: int = 8081
    bridge_port: int = 8082
    study: Path | None = None
    participant: str | None = None
    demo: bool = False
    robots: int = 3
    speed: float = 1.0
    cache: Path | None = None
    token: str | None = None
    prepare_only: bool = False
    debug_endpoint: bool = False
    blackout: bool | None = None  # None: on in study mode, off in demo mode
    # after the teleop view switches robot, keys are held off until the page confirms it shows
    # the new robot, plus this many seconds (app.bridge.KeyBridge.key_hold)
    key_lockout_s: float = 0.3
    side_view: bool = True  # the teleop view adds a side view of the served robot (app.scene)
    # algorithm -> threshold values set on every agent loaded for it (demos of a rule, tests)
    threshold_overrides: dict[str, dict[str, float]] = field(default_factory=dict)
    prepare: PrepareConfig = field(default_factory=PrepareConfig)

    def validate(self) -> None:
        for name in ("port", "experimenter_port", "bridge_port"):
            v = getattr(self, name)
            if not 0 <= v <= 65535:
                raise ThriftyError(f"--{name.replace('_', '-')} must be 0..65535, got {v}")
        if len({self.port, self.experimenter_port, self.bridge_port} - {0}) < 3:
            raise ThriftyError("the participant, experimenter and bridge ports must differ")
        if not 1 <= self.robots <= 6:
            raise ThriftyError(f"--robots must be 1..6, got {self.robots}")
        if self.speed < 0:
            raise ThriftyError(f"--speed must be >= 0 (0 = as fast as possible), got {self.speed}")
        if not 0 <= self.key_lockout_s <= 5:
            raise ThriftyError(f"the key lockout must be 0..5 s, got {self.key_lockout_s}")
        if self.host not in LOOPBACK and not self.token:
            raise ThriftyError(
                f"binding to {self.host} exposes the study on the network: "
                "pass --token SECRET (clients then open the page with ?token=SECRET)"
            )
        if not self.demo and self.study is None and not self.prepare_only:
            raise ThriftyError(
                "give --study FILE.db (created with the paper's design if it does not exist) or --demo"
            )
        self._validate_inputs()

    def _validate_inputs(self) -> None:
        """Everything a start-up would refuse after minutes of preparation, refused now: the
        participant ID, the study file (a real one, or a new path), a writable cache."""
        import math

        from thrifty_core.outpaths import check_output_dir

        if not math.isfinite(self.speed):
            raise ThriftyError(f"--speed must be a finite number >= 0, got {self.speed}")
        if self.participant is not None:
            from study.protocol import validate_participant_id

            if self.study is None:
                raise ThriftyError("--participant needs --study (a participant belongs to a study)")
            validate_participant_id(self.participant)
        if self.study is not None and not self.demo:
            from study.api import check_new_study_file, check_study_file

            if os.path.lexists(self.study):
                from study.protocol import Study

                check_study_file(self.study)
                Study.open(self.study, readonly=True).close()  # a thrifty-study file, or refused
            else:
                check_new_study_file(self.study)
        check_output_dir(self.cache or default_cache_dir(), flag="--cache")

    def check_ports(self, experimenter_host: str) -> None:
        """Refuse a port that is taken, naming it and the flag that changes it (viser would
        silently move to the next free port, and the printed URL would be wrong)."""
        import socket

        wanted = [("--port", self.port, self.host)]
        if not self.prepare_only:
            wanted.append(("--bridge-port", self.bridge_port, self.host))
            if self.study is not None and not self.demo:
                wanted.append(("--experimenter-port", self.experimenter_port, experimenter_host))
        for flag, port, host in wanted:
            if port == 0:
                continue
            try:
                family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
            except socket.gaierror as e:
                raise ThriftyError(f"--host {host}: cannot resolve it ({e.strerror})") from None
            with socket.socket(family, kind, proto) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    sock.bind(addr)
                except OSError as e:
                    raise ThriftyError(
                        f"port {port} on {host} is not free ({e.strerror}); choose another with {flag} PORT"
                    ) from None


def _rss_kb() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _finite(obj: Any) -> Any:
    """JSON-safe copy: NaN and inf become None."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


class _Poses:
    """Adapter: a worker's shared-memory poses as the (xpos, xquat) the scene reads."""

    def __init__(self, robot) -> None:
        self.robot = robot
        self.xpos = None
        self.xquat = None
        self.seq = -1

    def refresh(self) -> bool:
        xpos, xquat, seq, _ = self.robot.poses.read()
        if seq == self.seq:
            return False
        self.xpos, self.xquat, self.seq = xpos, xquat, seq
        return True


class ClientUI:
    """The GUI of one page (participant or observer); rebuilt when the activity changes."""

    def __init__(self, app: ThriftyApp, client: Any, role: str) -> None:
        self.app = app
        self.client = client
        self.role = role
        self.handles: list[Any] = []
        self.version = -1
        self.banner = self.counters = self.cards = self.status = None
        self._last: dict[str, Any] = {}
        self.hg_buttons: list[Any] = []
        self.hand_back_btn = None
        self.demo_dropdown = None

    # ------------------------------------------------------------ building
    def clear(self) -> None:
        for h in self.handles:
            try:
                with warnings.catch_warnings():  # "already removed": the client went first
                    warnings.simplefilter("ignore", UserWarning)
                    if hasattr(h, "remove"):
                        h.remove()
                    else:
                        h.close()  # a modal
            except Exception:  # noqa: BLE001 - already gone with the client
                pass
        self.handles = []
        self.banner = self.counters = self.cards = self.status = None
        self.hg_buttons = []
        self.hand_back_btn = None
        self._last = {}

    def _add(self, h: Any) -> Any:
        self.handles.append(h)
        return h

    def rebuild(self, activity: Activity) -> None:
        gui = self.client.gui
        self.clear()
        self.version = activity.version
        if self.role in ("pending", "denied"):
            self._build_gate()
            return
        participant = self.role == "participant"
        head = f"### {activity.title}"
        if not participant:
            head += "\n\n*Observer view: you can watch; only the participant's page controls the robots.*"
        elif activity.instructions:
            head += f"\n\n{activity.instructions}"
        self.status = self._add(gui.add_markdown(head, order=0))
        cond = activity.condition
        if self.app.demo and participant:
            names = list(DEMO_ALGORITHMS)
            current = next(
                (k for k, v in DEMO_ALGORITHMS.items() if v == self.app.controller.algorithm), names[0]
            )
            dd = self._add(gui.add_dropdown("Algorithm", names, initial_value=current, order=1))
            dd.on_update(
                lambda ev: (
                    ev.target.value in DEMO_ALGORITHMS
                    and self.app.switch_algorithm(DEMO_ALGORITHMS[ev.target.value])
                )
            )
            self.demo_dropdown = dd
            auto = self._add(
                gui.add_checkbox(
                    "Auto-answer help requests",
                    self.app.auto_answer,
                    order=2,
                    hint="A scripted supervisor answers for you",
                )
            )
            auto.on_update(lambda ev: self.app.set_auto_answer(bool(ev.target.value)))
        if cond is not None:
            self.banner = self._add(
                gui.add_html(teleop_banner_html(None, [], cond.fleet.human_gated), order=3)
            )
            if cond.fleet.human_gated and participant:
                for i in range(len(cond.robots)):
                    b = self._add(gui.add_button(f"Take over Robot {i + 1}  [{i + 1}]", order=4 + i * 0.01))
                    b.on_click(lambda _ev, i=i: self.app.take_over(self.client.client_id, i, "button"))
                    self.hg_buttons.append(b)
                self.hand_back_btn = self._add(
                    gui.add_button("Hand back", order=4.5, color="green", disabled=True)
                )
                self.hand_back_btn.on_click(lambda _ev: self.app.hand_back(self.client.client_id))
            self.counters = self._add(gui.add_markdown("", order=5))
            if participant:
                self._add(gui.add_html(keymap_html(), order=9))
        if activity.game is not None:
            # the game on the left, like the paper's interface (game | teleop view | controls)
            panel = self._add(gui.add_panel())
            with panel.add_tab("Concentration"):
                self.cards = self._add(gui.add_html(cards_html(activity.game, enabled=participant)))
            panel.dock_left()
            panel.set_width(350)
        if activity.kind == "tlx" and participant:
            self._build_tlx(activity)
        if self.app.message and participant:
            self._add(gui.add_markdown(f"⚠️ {self.app.message}", order=20))

    def _build_gate(self) -> None:
        """No GUI for a page that has not (yet) shown the access token: only a modal."""
        gui = self.client.gui
        if self.role == "denied":
            modal = self._add(gui.add_modal("Access denied"))
            with modal:
                self.status = gui.add_markdown(
                    "**Access denied.** This study page needs its access link (the address ends "
                    "in `?token=...`). Please ask the experimenter."
                )
        else:
            modal = self._add(gui.add_modal("Checking access…"))
            with modal:
                self.status = gui.add_markdown(
                    "Connecting… If this stays, open the study link that ends in `?token=...`."
                )

    def _build_tlx(self, activity: Activity) -> None:
        from app import tlx_form  # the NASA-TLX form (radio marks, nothing pre-set)

        tlx_form.build(self, activity)

    # ------------------------------------------------------------ refreshing
    def refresh(self, activity: Activity, snap: Any) -> None:
        if self.version != activity.version:
            self.rebuild(activity)
        if snap is not None and self.banner is not None:
            self._set(
                "banner",
                self.banner,
                "content",
                teleop_banner_html(snap.serving, snap.queue, snap.human_gated, snap.finished),
            )
            extra = " · retraining…" if snap.retraining else ""
            self._set(
                "counters",
                self.counters,
                "content",
                counters_md(snap.counters, snap.fleet_step, snap.steps) + extra,
            )
            if self.hand_back_btn is not None:
                self._set("hb", self.hand_back_btn, "disabled", snap.serving is None)
                self._set(
                    "hbl",
                    self.hand_back_btn,
                    "label",
                    "Hand back" if snap.serving is None else f"Hand back Robot {snap.serving + 1}",
                )
        if activity.game is not None and self.cards is not None:
            self._set(
                "cards", self.cards, "content", cards_html(activity.game, enabled=self.role == "participant")
            )

    def _set(self, key: str, handle: Any, attr: str, value: Any) -> None:
        if self._last.get(key) != value:
            self._last[key] = value
            setattr(handle, attr, value)


class ThriftyApp:
    """The whole live app. ``run()`` blocks until interrupted."""

    def __init__(self, cfg: ServeConfig) -> None:
        cfg.validate()  # before the heavy imports: a refusal comes at once
        self.cfg = cfg
        cfg.check_ports(self.experimenter_host)
        import viser

        self.startup_error: BaseException | None = None
        self._created_study: tuple[Path, list[Path]] | None = None  # removed if start-up fails
        if cfg.study is not None and not cfg.demo and not Path(cfg.study).exists():
            from study.protocol import Study
            from thrifty_core.outpaths import created_parents

            self._created_study = (
                Path(cfg.study),
                [p for p in Path(cfg.study).absolute().parents if not p.exists()],
            )
            with created_parents(cfg.study):
                Study.create(cfg.study).close()  # the paper's design; see study/default_study.toml
            log.info("created study %s with the default design", cfg.study)
        self.demo = cfg.demo
        self.blackout = (not cfg.demo) if cfg.blackout is None else cfg.blackout
        self.server = viser.ViserServer(host=cfg.host, port=cfg.port, label="thrifty-study", verbose=False)
        if cfg.port and self.server.get_port() != cfg.port:  # taken since check_ports
            got = self.server.get_port()
            self.server.stop()
            raise ThriftyError(
                f"port {cfg.port} on {cfg.host} is not free (another program took it; "
                f"viser moved to {got}); choose another with --port PORT"
            )
        self.server.gui.configure_theme(
            control_width="large", show_share_button=False, show_logo=False, brand_color=(28, 126, 214)
        )
        self.server.gui.main_panel.dock_right()
        self.server.gui.main_panel.set_width(360)
        self.lock = threading.RLock()
        self.clients: dict[int, ClientUI] = {}
        self.participant: int | None = None
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self.message = ""
        self.auto_answer = False
        self.person = None
        self.controller: Any = None
        self.robots: list = []
        self.scene = None
        self.bridge = None
        self.prepared: Prepared | None = None
        self.study = None
        self.experimenter = None
        self._poses: list[_Poses] = []
        self._serving_shown: Any = "init"
        self._view_sent: Any = None  # (participant client, robot) last told to the page
        self._view_next: Any = None  # ... to be told on the next UI tick
        self._aspect_shown: float | None = None  # the participant canvas the view was framed for
        self._black = None
        self._idle_text = False
        self.stats = {"ui_ticks": 0, "scene_updates": 0, "pose_updates": 0, "last_scene_ms": 0.0}
        self._prep_md = self.server.gui.add_markdown("### Preparing thrifty-study…\n\nStarting.")
        self._prep_bar = self.server.gui.add_progress_bar(0.0, animated=True)
        self.access_token = cfg.token or None  # pages must show it (?token=) when set
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    # ------------------------------------------------------------ start-up
    def algorithms_needed(self) -> tuple[str, ...]:
        if self.demo or self.cfg.study is None:
            return DEFAULT_ALGORITHMS
        from study.protocol import Study

        st = Study.open(self.cfg.study, readonly=True)
        try:
            c = st.config
            algos = {x.algorithm for x in c.conditions}
            algos |= {c.practice.robot_gated_algorithm, c.practice.human_gated_algorithm}
        finally:
            st.close()
        return tuple(sorted(algos))

    def _progress(self, stage: str, frac: float, detail: str) -> None:
        self._prep_md.content = f"### Preparing thrifty-study…\n\n**{stage}**: {detail}"
        # one bar over the whole start-up: it never goes back (app.prepare.ProgressPlan)
        self._prep_bar.value = max(self._prep_bar.value, min(100.0, 100.0 * frac))
        log.info("prepare %s %.0f%% %s", stage, 100 * frac, detail)

    def start(self) -> ThriftyApp:
        threading.Thread(target=self._startup, name="thrifty-startup", daemon=True).start()
        return self

    def _startup(self) -> None:
        try:
            from app.bridge import KeyBridge
            from app.scene import PEG_TASK_COLORS, FleetScene, SceneOptions
            from thrifty_core.fleet.workers import start_robots

            study_task = self._study_task_options()
            pcfg = self.cfg.prepare
            if study_task is not None:
                pcfg = PrepareConfig(**{**pcfg.__dict__, **study_task})
            pcfg = PrepareConfig(**{**pcfg.__dict__, "algorithms": self.algorithms_needed()})
            robots_box: dict[str, Any] = {"robots": []}

            def boot() -> None:
                try:
                    robots_box["robots"] = start_robots(pcfg.task, self.cfg.robots, pcfg.task_options())
                except BaseException as exc:  # noqa: BLE001
                    robots_box["error"] = exc

            booter = threading.Thread(target=boot, daemon=True)
            self._boot = (booter, robots_box)  # joined and closed if start-up fails
            if not self.cfg.prepare_only:  # the simulators start while the policies are prepared
                self._progress("simulators", 0.0, f"starting {self.cfg.robots} robot simulators")
                booter.start()
            self.prepared = prepare(pcfg, self.cfg.cache or default_cache_dir(), self._progress)
            if booter.is_alive():
                booter.join()
            if "error" in robots_box:
                raise robots_box["error"]
            self.robots = robots_box["robots"]
            if self.cfg.prepare_only:
                self._progress("ready", 1.0, "prepared (--prepare-only)")
                self.ready.set()
                return
            self._progress("scene", 0.95, "building the 3D scene")
            model = self.robots[0].model
            self.scene = FleetScene(
                self.server,
                [model] * len(self.robots),
                options=SceneOptions(color_overrides=PEG_TASK_COLORS),
                side_view=self.cfg.side_view,
            )
            self.scene.set_initial_camera()
            self._poses = [_Poses(r) for r in self.robots]
            self.bridge = KeyBridge(
                self.server,
                host=self.cfg.host,
                port=self.cfg.bridge_port,
                on_key=self._on_key,
                on_ui=self._on_ui,
                on_page=self._on_page,
                access_token=self.access_token,
                on_denied=self._on_denied,
                debug_state=self.debug_state if self.cfg.debug_endpoint else None,
                lockout_s=self.cfg.key_lockout_s,
                lock_camera_keys=True,
            )
            for client in list(self.server.get_clients().values()):
                self.bridge.inject(client)
            if self.demo:
                self.controller = DemoController(
                    self.prepared,
                    self.robots,
                    speed=self.cfg.speed,
                    threshold_overrides=self.cfg.threshold_overrides,
                    event_hooks=[self._on_fleet_event],
                )
            elif self.cfg.study is not None:
                from study.protocol import Study

                self.study = Study.open(self.cfg.study)
                if self.cfg.participant:
                    self.start_participant(self.cfg.participant)
                from app.experimenter import ExperimenterPage

                self.experimenter = ExperimenterPage(self, self.experimenter_host, self.cfg.experimenter_port)
                got = self.experimenter.server.get_port()
                if self.cfg.experimenter_port and got != self.cfg.experimenter_port:
                    raise ThriftyError(
                        f"port {self.cfg.experimenter_port} on {self.experimenter_host} "
                        "is not free (another program took it during start-up); "
                        "choose another with --experimenter-port PORT"
                    )
            self._prep_md.remove()
            self._prep_bar.remove()
            self.ready.set()
            threading.Thread(target=self._ui_loop, name="thrifty-ui", daemon=True).start()
        except BaseException as exc:  # noqa: BLE001 - show it on the page and in the log
            if isinstance(exc, (ThriftyError, OSError)):
                log.error("start-up failed: %s", exc)  # a user's problem: one line, no traceback
            else:
                log.exception("start-up failed")
            self.startup_error = exc
            self.message = f"start-up failed: {exc}"
            booter, box = getattr(self, "_boot", (None, {}))
            if booter is not None and booter.ident is not None:
                booter.join(120)  # simulators still starting: wait, then close them
            if not self.robots:
                for r in box.get("robots") or []:
                    r.close()
            self._prep_md.content = f"### thrifty-study could not start\n\n⚠️ {exc}"
            self._prep_bar.visible = False
            self.ready.set()

    def _study_task_options(self) -> dict[str, Any] | None:
        if self.cfg.study is None:
            return None
        from study.protocol import Study

        st = Study.open(self.cfg.study, readonly=True)
        try:
            t = st.config.task
            return {
                "task": t.name,
                "action_scale": float(t.action_scale),
                "noise_std": float(t.noise_std),
                "horizon": t.horizon,
            }
        finally:
            st.close()

    # ------------------------------------------------------------ study control (experimenter)
    def start_participant(self, pid: str, resume: bool = True) -> None:
        with self.lock:
            if isinstance(self.controller, SessionController):
                a = self.controller.activity
                if self.controller.pid != pid and a.kind not in ("waiting", "done"):
                    raise ThriftyError(f"participant {self.controller.pid} is in the middle of a part")
                self.controller.close()
            self.controller = SessionController(
                self.study,
                pid,
                self.prepared,
                self.robots,
                speed=self.cfg.speed,
                resume=resume,
                threshold_overrides=self.cfg.threshold_overrides,
                event_hooks=[self._on_fleet_event],
            )

    def _on_fleet_event(self, ev: Any) -> None:
        """Every event of the live condition (fleet thread): the chime calls the participant."""
        if ev.type == "chime" and self.bridge is not None and self.participant is not None:
            self.bridge.chime(self.participant)

    # ------------------------------------------------------------ participant input
    def _is_participant(self, client_id: int) -> bool:
        return self.participant is not None and client_id == self.participant

    def _on_key(self, client_id: int, ev: Any) -> None:
        if not ev.down or ev.repeat or not self._is_participant(client_id) or self.controller is None:
            return
        ctrl = self.controller
        if ev.key in "123456789" and len(ev.key) == 1:
            self.take_over(client_id, int(ev.key) - 1, "key")  # not a teleop key: never held
            return
        # a teleop key counts only for the robot the page showed when it was pressed, once the
        # page confirmed the current view and its lockout passed (docs/DATA.md, key_dropped)
        cond = ctrl.activity.condition
        if cond is None or cond.finished:
            return
        hold = self.bridge.key_hold(client_id, ev) if self.bridge is not None else None
        cond.shown_key(
            ev.key,
            ev.shown_robot,
            hold=hold,
            view=ev.view,
            on_dropped=lambda served, shown: self.bridge.tell_dropped(client_id, served, shown),
        )

    def _on_ui(self, client_id: int, name: str, value: Any) -> None:
        if name == "flip" and self._is_participant(client_id) and self.controller is not None:
            self.controller.flip(value)
        elif name == "tlx" and self.controller is not None:
            from app import tlx_form

            tlx_form.on_ui(self, client_id, value)

    def take_over(self, client_id: int, robot: int, source: str) -> None:
        if self._is_participant(client_id) and self.controller is not None:
            self.controller.take_over(robot, source)

    def hand_back(self, client_id: int) -> None:
        if self._is_participant(client_id) and self.controller is not None:
            self.controller.hand_back()

    def submit_tlx(
        self, client_id: int, answers: dict[str, dict[str, int]] | None = None, pairwise: Any = None
    ) -> None:
        if not self._is_participant(client_id):
            raise ThriftyError("only the participant's page can answer")
        if not isinstance(self.controller, SessionController):
            raise ThriftyError("no session is running")
        self.controller.submit_tlx(answers, pairwise)

    def switch_algorithm(self, algorithm: str) -> None:
        if isinstance(self.controller, DemoController) and algorithm != self.controller.algorithm:
            threading.Thread(target=self.controller.switch, args=(algorithm,), daemon=True).start()

    def set_auto_answer(self, on: bool) -> None:
        from app.person import SimulatedPerson

        self.auto_answer = on
        if on and self.person is None:
            self.person = SimulatedPerson(lambda: self.controller, play_cards=False).start()
        elif not on and self.person is not None:
            self.person.stop()
            self.person = None

    @property
    def experimenter_host(self) -> str:
        """The experimenter page's GUI is one for all its clients (viser cannot tell them
        apart by token), so off loopback it listens on loopback only."""
        return self.cfg.host if self.cfg.host in LOOPBACK else "127.0.0.1"

    # ------------------------------------------------------------ clients and roles
    def _on_connect(self, client: Any) -> None:
        with self.lock:
            if self.access_token is not None:
                role = "pending"  # until its bridge socket shows the access token (_on_page)
            else:
                role = "participant" if self.participant is None else "observer"
            if role == "participant":
                self.participant = client.client_id
            ui = ClientUI(self, client, role)
            self.clients[client.client_id] = ui
        log.info("client %s connected as %s", client.client_id, role)
        if self.scene is not None:
            self.scene.focus_client(client, None)
        self._serving_shown = "init"  # re-apply camera/visibility for the new page

    def _on_page(self, client_id: int, connected: bool) -> None:
        # the page has loaded (its camera is live now): re-apply the view and the camera
        if connected:
            with self.lock:
                ui = self.clients.get(client_id)
                if ui is not None and ui.role in ("pending", "denied"):
                    # the bridge accepted its access token: a real page of the study
                    ui.role = "participant" if self.participant is None else "observer"
                    if ui.role == "participant":
                        self.participant = client_id
                    ui.version = -1  # rebuild with the role's GUI
                    log.info("client %s passed the access check: %s", client_id, ui.role)
            self._serving_shown = "init"

    def _on_denied(self, client_id: int) -> None:
        """The bridge refused this page: it did not show the access token."""
        with self.lock:
            ui = self.clients.get(client_id)
            if ui is not None and ui.role == "pending":
                ui.role = "denied"
                ui.version = -1
                log.warning("client %s refused: no or wrong access token", client_id)

    def _on_disconnect(self, client: Any) -> None:
        with self.lock:
            self.clients.pop(client.client_id, None)
            if self.participant == client.client_id:
                self.participant = None
                # an observer becomes the participant only by reconnecting (a reload); the
                # seat stays free until then, so nobody answers for the participant
        log.info("client %s disconnected", client.client_id)

    # ------------------------------------------------------------ the loop
    def _ui_loop(self) -> None:
        period = 1.0 / 20.0
        next_at = time.monotonic()
        while not self.stopping.is_set():
            try:
                self._tick()
            except Exception:  # noqa: BLE001 - keep the page alive; log and go on
                log.exception("UI loop error")
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_at = time.monotonic()

    def _tick(self) -> None:
        self.stats["ui_ticks"] += 1
        ctrl = self.controller
        activity = (
            ctrl.activity
            if ctrl is not None
            else Activity("waiting", "Welcome", "The experimenter will start the session.")
        )
        if ctrl is not None:
            ctrl.tick()
            activity = ctrl.activity
        cond = activity.condition
        snap = cond.snapshot() if cond is not None else None
        # scene: poses of the robots in use
        n_used = len(cond.robots) if cond is not None else 0
        datas = []
        changed = False
        for i, p in enumerate(self._poses):
            if i < n_used and p.refresh():
                datas.append(p)
                changed = True
            else:
                datas.append(None)
        if changed:
            self.scene.update(datas)
            self.stats["scene_updates"] += 1
            self.stats["last_scene_ms"] = 1000 * self.scene.last_update_seconds
        self._apply_view(activity, snap)
        self._sync_page_view(snap)
        # pages
        with self.lock:
            uis = list(self.clients.values())
        for ui in uis:
            try:
                ui.refresh(activity, snap)
            except Exception:  # noqa: BLE001 - a page that went away mid-update
                log.debug("refresh failed for client %s", ui.client.client_id, exc_info=True)
        if self.bridge is not None and self.participant is not None:
            armed = snap is not None and snap.serving is not None and not snap.finished
            if self.bridge.is_armed(self.participant) != armed:
                self.bridge.arm(self.participant, armed)
        if self.experimenter is not None:
            self.experimenter.refresh(activity, snap)

    def _apply_view(self, activity: Activity, snap: Any) -> None:
        """Labels, status plates, which robots show, the black teleop view, the camera."""
        scene = self.scene
        n_used = len(snap.robots) if snap is not None else 0
        for i, rs in enumerate(scene.robots):
            if snap is not None and i < n_used:
                rv = snap.robots[i]
                key = (rv.mode, rv.successes, rv.queue_position)
                if getattr(rs, "_shown", None) != key:
                    rs._shown = key
                    rs.set_label(robot_label(i, rv.mode, rv.successes, rv.queue_position))
                    rs.set_status_color(MODE_COLOR.get(rv.mode))
        # which robots are visible; the camera of the participant's page
        if snap is None:
            view = ("none",)
        elif snap.human_gated:
            view = ("all", n_used, None)  # watch every robot
        elif not self.blackout:
            view = ("all", n_used, snap.serving)  # demo: every robot, the served one in front
        else:
            view = ("one", snap.serving)  # the paper's teleop screen: one robot, or black
        # the cameras and the side view are framed for the participant's canvas: again when its
        # shape changes (the page reports it after it loaded, and on every resize)
        aspect = self._participant_aspect()
        if self._aspect_shown is None or abs(aspect - self._aspect_shown) > 0.02:
            self._aspect_shown = aspect
            self._serving_shown = "init"
        focus = view[1] if view[0] == "one" else (view[2] if view[0] == "all" else None)
        if view == self._serving_shown:
            self._reframe_resized(focus)
            return
        self._serving_shown = view
        black = view[0] == "none" or (view[0] == "one" and view[1] is None)
        idle_text = view[0] == "one" and view[1] is None  # a robot-gated condition, nobody waiting
        for i, rs in enumerate(scene.robots):
            if view[0] == "all":
                vis = i < view[1]
            elif view[0] == "one":
                vis = view[1] == i
            else:
                vis = False
            rs.root_frame.visible = vis
            rs.label.visible = vis
        self._set_black(black, idle_text)
        with self.lock:
            uis = list(self.clients.values())
        # the teleop view's second viewpoint: a side view of the served robot (app.scene)
        scene.show_side(view[1] if view[0] == "one" and self.cfg.side_view else None, aspect=aspect)
        # every page's camera frames what the view shows: observers see what the participant sees
        for ui in uis:
            if ui.role in ("participant", "observer"):
                self._frame(ui, focus)

    def _frame(self, ui: ClientUI, focus: int | None) -> None:
        try:
            ui.framed_aspect = float(ui.client.camera.aspect)
        except Exception:  # noqa: BLE001 - not reported yet
            ui.framed_aspect = None
        try:
            self.scene.focus_client(ui.client, focus)
        except Exception:  # noqa: BLE001 - the page went away
            pass

    def _reframe_resized(self, focus: int | None) -> None:
        """An observer's canvas changed shape (it loaded, or was resized): frame it again."""
        with self.lock:
            uis = [ui for ui in self.clients.values() if ui.role == "observer"]
        for ui in uis:
            try:
                aspect = float(ui.client.camera.aspect)
            except Exception:  # noqa: BLE001
                continue
            old = getattr(ui, "framed_aspect", None)
            if np.isfinite(aspect) and (old is None or not np.isfinite(old) or abs(aspect - old) > 0.02):
                self._frame(ui, focus)

    def _participant_aspect(self) -> float:
        """Width / height of the participant's 3D canvas (16:9 until the page reports it)."""
        with self.lock:
            ui = self.clients.get(self.participant) if self.participant is not None else None
        try:
            aspect = float(ui.client.camera.aspect) if ui is not None else 16.0 / 9.0
        except Exception:  # noqa: BLE001 - the page has not reported its canvas yet
            aspect = 16.0 / 9.0
        return aspect if np.isfinite(aspect) and aspect > 0 else 16.0 / 9.0

    def _sync_page_view(self, snap: Any) -> None:
        """Tell the participant's page which robot its teleop view shows (after the scene
        messages for that view went out): its keys count only for that robot, once the page has
        confirmed it (app.bridge.KeyBridge.show_view / key_hold)."""
        if self.bridge is None:
            return
        robot = snap.serving if snap is not None and not snap.finished else None
        want = (self.participant, robot)
        if self.participant is None or want == self._view_sent:
            self._view_next = None
            return
        if self._view_next != want:  # one UI tick later: viser has flushed the scene's messages
            self._view_next = want
            return
        try:
            self.bridge.show_view(self.participant, robot)
            self._view_sent = want
        except Exception:  # noqa: BLE001 - the page went away; the next page gets it
            log.debug("show_view failed", exc_info=True)

    def _set_black(self, black: bool, idle_text: bool = True) -> None:
        if self._black == black and self._idle_text == (black and idle_text):
            return
        self._black = black
        self._idle_text = black and idle_text
        srv = self.server.scene
        if black:
            srv.set_background_image(np.zeros((8, 8, 3), dtype=np.uint8), format="png")
        else:
            srv.set_background_image(None)
        floor = getattr(self.scene, "floor", None)
        if floor is not None:
            floor.visible = not black
        if getattr(self, "_idle_label", None) is not None:
            self._idle_label.remove()
            self._idle_label = None
        if self._idle_text:
            self._idle_label = srv.add_label(
                "/idle_message",
                "No robot currently needs help",
                position=(0.0, 0.0, 1.0),
                anchor="center",
                font_screen_scale=2.0,
            )

    # ------------------------------------------------------------ debug endpoint
    def debug_state(self) -> dict[str, Any]:
        """What ``GET /debug/state`` returns (``serve --debug-endpoint``; docs/RELIABILITY.md).

        The robot states a scripted supervisor needs (each robot's observation, mode, queue
        place, whether a command runs), the activity, the fleet counters, the app's UI-loop
        counters and the process's RSS. Read-only; called on a worker thread of the bridge.
        """
        ctrl = self.controller
        a = ctrl.activity if ctrl is not None else None
        with self.lock:
            roles = {str(cid): ui.role for cid, ui in self.clients.items()}
        pcfg = self.prepared.config if self.prepared is not None else self.cfg.prepare
        out: dict[str, Any] = {
            "version": 1,
            "pid": os.getpid(),
            "t_mono": time.monotonic(),
            "t_wall": time.time(),
            "ready": self.ready.is_set(),
            "message": self.message,
            "controller_message": getattr(ctrl, "message", "") or "",
            "participant_id": getattr(ctrl, "pid", None),
            "participant_client": self.participant,
            "clients": roles,
            "task": {"name": pcfg.task, "action_scale": float(pcfg.action_scale)},
            "stats": dict(self.stats),
            "rss_kb": _rss_kb(),
            "bridge": dict(vars(self.bridge.stats)) if self.bridge is not None else None,
            "activity": None,
            "condition": None,
        }
        if a is not None:
            out["activity"] = {
                "kind": a.kind,
                "title": a.title,
                "instructions": a.instructions,
                "version": a.version,
                "step_index": a.step_index,
                "has_game": a.game is not None,
                "step_kind": self._step_kind(ctrl, a),
            }
        cond = a.condition if a is not None else None
        if cond is not None:
            fleet = cond.fleet
            with cond.driver.lock:
                robots = [
                    {
                        "robot": r.id,
                        "mode": r.mode.value,
                        "busy": bool(r.busy),
                        "pending": len(r.pending),
                        "queue_position": fleet.queue.position(r.id),
                        "t": int(r.t),
                        "episode": int(r.episode),
                        "successes": int(r.successes),
                        "human_actions": int(r.human_actions),
                        "served_at": r.request.served_at if r.request is not None else None,
                        "obs": None if r.obs is None else np.asarray(r.obs, dtype=float).tolist(),
                    }
                    for r in fleet.robots
                ]
                c = {
                    "name": cond.name,
                    "algorithm": cond.algorithm,
                    "human_gated": fleet.human_gated,
                    "fleet_step": fleet.fleet_step,
                    "steps": fleet.steps,
                    "finished": cond.finished,
                    "serving": fleet.serving,
                    "queue": fleet.queue.robots(),
                    "counters": fleet.counters.as_dict(),
                    "error": cond.error,
                    "robots": robots,
                    "driver": {
                        "ticks": cond.driver.stats.ticks,
                        "control_steps": cond.driver.stats.control_steps,
                    },
                }
                lat = cond.driver.stats.human_latency[-20:]
            c["human_step_latency_ms"] = [round(1000 * (x.t_done - x.t_submit), 2) for x in lat]
            if fleet.human_gated:
                # what a watching person compares with their own action (app.person does the same)
                agent = cond.controller.agent
                for rv in robots:
                    if rv["obs"] is not None and rv["mode"] in ("autonomous", "human"):
                        rv["policy_action"] = np.asarray(
                            agent.evaluate(np.asarray(rv["obs"])).action, dtype=float
                        ).tolist()
            out["condition"] = c
        return _finite(out)

    def _step_kind(self, ctrl: Any, a: Activity) -> str | None:
        """The protocol step kind of the activity (cached per activity version)."""
        if not isinstance(ctrl, SessionController) or a.step_index is None:
            return None
        key = (id(ctrl), a.version)
        cached = getattr(self, "_step_kind_cache", None)
        if cached is None or cached[0] != key:
            step = ctrl.study.current_step(ctrl.pid)
            cached = self._step_kind_cache = (key, step.kind if step is not None else None)
        return cached[1]

    # ------------------------------------------------------------ shutdown
    def stop(self) -> None:
        self.stopping.set()
        if self.person is not None:
            self.person.stop()
        if self.controller is not None:
            self.controller.close()
        if self.experimenter is not None:
            self.experimenter.close()
        if self.bridge is not None:
            self.bridge.close()
        for r in self.robots:
            r.close()
        if self.study is not None:
            self.study.close()
        self.server.stop()

    def run(self) -> int:
        self.start()
        url = f"http://{self.cfg.host}:{self.server.get_port()}"
        if self.access_token is not None:
            url += f"/?token={self.access_token}"
        print(f"thrifty-study: participant page {url}", flush=True)
        if (self.study is not None or self.cfg.study is not None) and not self.cfg.prepare_only:
            print(
                f"thrifty-study: experimenter page http://{self.experimenter_host}:{self.cfg.experimenter_port}",
                flush=True,
            )
        try:
            while not self.stopping.is_set():
                if self.ready.is_set() and (self.cfg.prepare_only or self.startup_error is not None):
                    break  # prepared, or start-up failed: the process ends (non-zero on failure)
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()
        exc = self.startup_error
        if exc is not None:
            if self._created_study is not None:  # a study this start made, still empty: removed
                from study.api import remove_new_study

                remove_new_study(*self._created_study)
            if isinstance(exc, (ThriftyError, OSError)):
                raise ThriftyError(f"start-up failed: {exc}") from None
            raise exc  # the CLI reports it as an internal error (exit 1, traceback in a file)
        return 0 if not self.message else 1
