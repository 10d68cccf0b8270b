"""``thrifty-study serve``: the participant page (viser), the experimenter page, and what ties
the fleet, the scene, the key bridge and the study store together.

The pieces: :class:`ServeConfig` (the options, checked before anything starts), app.startup
(the start-up sequence on its own thread), app.roles (participant / observer / pending /
denied), app.page (each page's GUI), app.view_policy (what the 3D view shows: a pure function
of the snapshot), app.ui_loop (the 20 Hz loop: poses to the scene, the view, labels, banners,
cameras, arming) and :class:`ThriftyApp` (their state, the pages' input, the snapshot).

Threads: viser's (GUI callbacks), the key bridge's (keys and card clicks), one fleet driver per
running condition (see ``thrifty_core.fleet.realtime``), and the UI loop. Nothing waits on the
browser: robots that are not waiting for a person keep stepping whatever the page does.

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
the bridge port returns :meth:`ThriftyApp.debug_state`, the detailed
:class:`~app.snapshot.AppSnapshot` as JSON (robot states, the activity, counters), for
``thrifty-study bot``.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.page import ClientUI
from app.prepare import PrepareConfig, Prepared, default_cache_dir
from app.roles import Seats
from app.session import Activity, ActivityKind, DemoController, SessionController
from app.snapshot import ActivityView, AppSnapshot, PracticeProgress, TaskInfo
from app.startup import StartupProgress, create_study_if_missing, start_up
from app.ui_loop import UILoop
from thrifty_core.errors import Terminated, ThriftyError

if TYPE_CHECKING:
    from app.bridge import KeyBridge
    from app.experimenter import ExperimenterPage
    from app.scene import FleetScene
    from app.startup import SimulatorBoot
    from study.concentration import Concentration
    from study.person import SimulatedPerson
    from study.protocol import Study

log = logging.getLogger(__name__)

LOOPBACK = ("127.0.0.1", "localhost", "::1")
TOKEN_RE = re.compile(r"[A-Za-z0-9._~-]{1,256}")  # URL-safe as it is: ?token=... needs no escaping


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
    # serve --demo --operators M --allocation P: M operator seats (one tab each, app.roles); a study
    # sets both per condition in its config
    operators: int = 1
    allocation: str = "fifo"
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
        from study.config import MAX_ROBOTS  # the study config's maximum: one constant

        if not 1 <= self.robots <= MAX_ROBOTS:
            raise ThriftyError(f"--robots must be 1..{MAX_ROBOTS}, got {self.robots}")
        if not 1 <= self.operators <= self.robots:
            raise ThriftyError(
                f"--operators must be 1..{self.robots} (at most --robots), got {self.operators}"
            )
        from thrifty_core.fleet.allocation import POLICIES

        if self.allocation not in POLICIES:
            raise ThriftyError(f"unknown --allocation {self.allocation!r}; choose from {', '.join(POLICIES)}")
        if (self.operators != 1 or self.allocation != "fifo") and not self.demo:
            raise ThriftyError(
                "--operators and --allocation are for --demo; a study sets them per condition "
                "(operators and allocation in its config)"
            )
        if self.speed < 0:
            raise ThriftyError(f"--speed must be >= 0 (0 = as fast as possible), got {self.speed}")
        if not 0 <= self.key_lockout_s <= 5:
            raise ThriftyError(f"--key-lockout-s must be 0..5 (seconds), got {self.key_lockout_s}")
        if self.token is not None and not TOKEN_RE.fullmatch(self.token):
            raise ThriftyError(
                "--token must be 1..256 characters from A-Z a-z 0-9 . _ ~ - (it goes into the "
                "page's URL as ?token=...)"
            )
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
                with Study.open(self.study, readonly=True) as st:  # a thrifty-study file, or refused
                    if self.participant is not None:
                        st.participant(self.participant)  # in the study, or refused now
            else:
                check_new_study_file(self.study)
                if self.participant is not None:
                    raise ThriftyError(
                        f"--participant {self.participant}: the study {self.study} does not exist yet, "
                        "so it has no participants; create it and add one with `thrifty-study study "
                        "add`, or start without --participant"
                    )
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


class ThriftyApp:
    """The whole live app: the participant server and what it is wired to. ``run()`` blocks
    until interrupted. Start-up is app.startup, roles app.roles, the pages app.page, the view
    app.view_policy and the 20 Hz loop app.ui_loop; this class holds their state and takes the
    pages' input (on viser's and the bridge's threads)."""

    def __init__(self, cfg: ServeConfig) -> None:
        cfg.validate()  # before the heavy imports: a refusal comes at once
        self.cfg = cfg
        cfg.check_ports(self.experimenter_host)
        import viser

        self.startup_error: BaseException | None = None
        # a study this start creates, with the folders made for it: removed if start-up fails
        self._created_study = create_study_if_missing(cfg)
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
        self.access_token = cfg.token or None  # pages must show it (?token=) when set
        # operator seats (app.roles): the demo's --operators; a study opens its condition's seats
        # while the condition runs (sync_seats)
        self.seats = Seats(
            needs_token=self.access_token is not None, open_seats=cfg.operators if cfg.demo else 1
        )
        self._chime_operator: dict[int, int] = {}  # robot -> the operator its last help_served went to
        self.clients: dict[int, ClientUI] = {}
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self.message = ""
        self.auto_answer = False
        self.person: SimulatedPerson | None = None
        self.controller: SessionController | DemoController | None = None
        self.robots: list[Any] = []
        self.boot: SimulatorBoot | None = None  # the simulators' start (app.startup), once begun
        self.scene: FleetScene | None = None
        self.bridge: KeyBridge | None = None
        self.prepared: Prepared | None = None
        self.study: Study | None = None
        self.experimenter: ExperimenterPage | None = None
        self.ui_loop: UILoop | None = None
        self.stats: dict[str, float] = {
            "ui_ticks": 0,
            "scene_updates": 0,
            "pose_updates": 0,
            "last_scene_ms": 0.0,
        }
        self._step_kind_cache: tuple[tuple[int, int], str | None] | None = None
        self.progress = StartupProgress(self.server.gui)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    # ------------------------------------------------------------ start-up (app.startup)
    def start(self) -> ThriftyApp:
        threading.Thread(target=start_up, args=(self,), name="thrifty-startup", daemon=True).start()
        return self

    def attach(self, robots: list[Any]) -> UILoop:
        """The prepared app's live parts on ``robots``: the scene, the key bridge, the demo or
        the study (and the experimenter page). Returns the UI loop, not started yet."""
        from app.bridge import KeyBridge
        from app.scene import PEG_TASK_COLORS, FleetScene, SceneOptions

        assert self.prepared is not None
        cfg = self.cfg
        scene = self.scene = FleetScene(
            self.server,
            [robots[0].model] * len(robots),
            options=SceneOptions(color_overrides=PEG_TASK_COLORS),
            side_view=cfg.side_view,
        )
        scene.set_initial_camera()
        self.ui_loop = UILoop(self, scene, robots)
        bridge = self.bridge = KeyBridge(
            self.server,
            host=cfg.host,
            port=cfg.bridge_port,
            on_key=self._on_key,
            on_unarmed_key=self._on_unarmed_key,
            on_ui=self._on_ui,
            on_page=self._on_page,
            access_token=self.access_token,
            on_denied=self._on_denied,
            debug_state=self.debug_state if cfg.debug_endpoint else None,
            lockout_s=cfg.key_lockout_s,
            lock_camera_keys=True,
        )
        for client in list(self.server.get_clients().values()):
            bridge.inject(client)
        if self.demo:
            self.controller = DemoController(
                self.prepared,
                robots,
                speed=cfg.speed,
                threshold_overrides=cfg.threshold_overrides,
                event_hooks=[self._on_fleet_event],
                operators=cfg.operators,
                allocation=cfg.allocation,
            )
        elif cfg.study is not None:
            from app.experimenter import ExperimenterPage
            from study.protocol import Study

            self.study = Study.open(cfg.study)
            if cfg.participant:
                self.start_participant(cfg.participant)
            page = self.experimenter = ExperimenterPage(
                self, cfg.study, self.study, self.experimenter_host, cfg.experimenter_port, cfg.port
            )
            got = page.server.get_port()
            if cfg.experimenter_port and got != cfg.experimenter_port:
                raise ThriftyError(
                    f"port {cfg.experimenter_port} on {self.experimenter_host} "
                    "is not free (another program took it during start-up); "
                    "choose another with --experimenter-port PORT"
                )
        return self.ui_loop

    # ------------------------------------------------------------ study control (experimenter)
    def session(self) -> SessionController | None:
        """The participant session running now (None in the demo or before one started)."""
        c = self.controller
        return c if isinstance(c, SessionController) else None

    def start_participant(self, pid: str, resume: bool = True) -> None:
        assert self.study is not None and self.prepared is not None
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
        """Every event of the live condition (fleet thread): the chime calls the operator the
        request was served to (the participant with one operator), on that seat's page only."""
        if ev.type == "help_served":  # the fleet emits the request's chime right after it
            self._chime_operator[int(ev.robot)] = int(getattr(ev, "operator", 0) or 0)
            return
        if ev.type != "chime" or self.bridge is None:
            return
        op = self._chime_operator.pop(int(ev.robot), 0) if ev.robot is not None else 0
        page = self.seats.holder(op)
        if page is not None:
            self.bridge.chime(page)

    # ------------------------------------------------------------ participant input
    @property
    def participant(self) -> int | None:
        """The viser client id of the participant's page (None while the seat is free)."""
        return self.seats.participant

    def is_participant(self, client_id: int) -> bool:
        return self.seats.is_participant(client_id)

    def seat_of(self, client_id: int) -> int | None:
        """The operator seat of this page (app.roles), None for an observer."""
        return self.seats.seat_of(client_id)

    def _operator(self, client_id: int) -> int | None:
        """The operator this page acts as in the running condition: its seat, when the
        condition has that many operators (seat 0, the participant, always); else None."""
        seat = self.seats.seat_of(client_id)
        if seat is None or seat == 0:
            return seat
        ctrl = self.controller
        cond = ctrl.activity.condition if ctrl is not None else None
        return seat if cond is not None and seat < cond.operators else None

    def _on_key(self, client_id: int, ev: Any) -> None:
        ctrl = self.controller
        op = self._operator(client_id)
        if not ev.down or ev.repeat or op is None or ctrl is None:
            return
        if ev.key in "123456789" and len(ev.key) == 1:
            self.take_over(client_id, int(ev.key) - 1, "key")  # not a teleop key: never held
            return
        # a teleop key counts only for the robot the page showed when it was pressed, once the
        # page confirmed the current view and its lockout passed (docs/DATA.md, key_dropped)
        self._teleop_key(client_id, ev, op, None)

    def _on_unarmed_key(self, client_id: int, ev: Any) -> None:
        """A teleop key-down the bridge did not deliver because this page was disarmed (it was
        pressed before the disarm reached the page, e.g. between a hand-back and a take-over
        that waits for the robot's step): recorded, never applied, and the page is told."""
        op = self._operator(client_id)
        if ev.repeat or op is None or self.controller is None:
            return
        self._teleop_key(client_id, ev, op, "not armed")

    def _teleop_key(self, client_id: int, ev: Any, op: int, hold: str | None) -> None:
        ctrl = self.controller
        cond = ctrl.activity.condition if ctrl is not None else None
        bridge = self.bridge
        if cond is None or cond.finished or bridge is None:
            return

        def dropped(served: int | None, shown: int | None) -> None:
            bridge.tell_dropped(client_id, served, shown)

        cond.shown_key(
            ev.key,
            ev.shown_robot,
            hold=hold or bridge.key_hold(client_id, ev),
            view=ev.view,
            on_dropped=dropped,
            operator=op,
        )

    def _on_ui(self, client_id: int, name: str, value: Any) -> None:
        if name == "flip" and self.is_participant(client_id) and self.controller is not None:
            self.controller.flip(value)
        elif name == "flip" and (seat := self._operator(client_id)) is not None:
            self.seat_flip(seat, value)
        elif name == "tlx" and self.controller is not None:
            from app import tlx_form

            tlx_form.on_ui(self, client_id, value)

    def take_over(self, client_id: int, robot: int, source: str) -> None:
        op = self._operator(client_id)
        if op is not None and self.controller is not None:
            self.controller.take_over(robot, source, operator=op)

    def hand_back(self, client_id: int) -> None:
        op = self._operator(client_id)
        if op is not None and self.controller is not None:
            self.controller.hand_back(operator=op)

    # ------------------------------------------------------------ operator seats (app.roles)
    def seat_game(self, seat: int, activity: Activity) -> Concentration | None:
        """The Concentration game seat ``seat`` plays (the session's for seat 0, each other seat
        of a robot-gated part its own, recorded with its operator: app.session)."""
        if seat == 0:
            return activity.game
        ctl = self.controller
        return ctl.seat_game(seat, activity) if ctl is not None else None

    def seat_flip(self, seat: int, card: Any) -> None:
        if seat != 0 and self.controller is not None:
            self.controller.seat_flip(seat, card)

    def sync_seats(self, activity: Activity | None = None) -> None:
        """The running condition's seats: as many open as it has operators, and each of its
        operators away while their seat has no page (the fleet's ``set_away``: a robot held by
        a closed tab waits, its request keeps its place). One operator: nothing changes, as in
        the one-person study. Called by the UI loop and when a page comes or goes."""
        a = activity if activity is not None else self.current_activity()
        cond = a.condition
        running = cond is not None and not cond.finished
        if self.demo or running:
            self.seats.set_open(cond.operators if cond is not None else self.cfg.operators)
        else:
            self.seats.set_open(1)
        if cond is None or not running or cond.operators <= 1:
            return
        holders = self.seats.holders()
        for op in range(cond.operators):
            away = op not in holders
            if away != (op in cond.away):
                cond.set_away(op, away)

    def submit_tlx(
        self, client_id: int, answers: dict[str, dict[str, int]] | None = None, pairwise: Any = None
    ) -> None:
        if not self.is_participant(client_id):
            raise ThriftyError("only the participant's page can answer")
        if not isinstance(self.controller, SessionController):
            raise ThriftyError("no session is running")
        self.controller.submit_tlx(answers, pairwise)

    def switch_algorithm(self, algorithm: str) -> None:
        c = self.controller
        if isinstance(c, DemoController) and algorithm != c.algorithm:
            threading.Thread(target=c.switch, args=(algorithm,), daemon=True).start()

    def set_auto_answer(self, on: bool) -> None:
        from study.person import SimulatedPerson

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

    # ------------------------------------------------------------ pages and roles (app.roles)
    def pages(self) -> list[ClientUI]:
        with self.lock:
            return list(self.clients.values())

    def _reapply_view(self) -> None:
        if self.ui_loop is not None:
            self.ui_loop.view.invalidate()

    def _on_connect(self, client: Any) -> None:
        with self.lock:
            role = self.seats.connect(client.client_id)  # pending until the bridge sees the token
            self.clients[client.client_id] = ClientUI(self, client)
        log.info("client %s connected as %s", client.client_id, role)
        if self.scene is not None:
            self.scene.focus_client(client, None)
        self._reapply_view()  # camera and visibility for the new page

    def _on_page(self, client_id: int, connected: bool) -> None:
        # the page has loaded (its camera is live now): re-apply the view and the camera
        if connected:
            # the bridge accepted its access token; its URL may ask for an operator seat
            page = self.bridge.page(client_id) if self.bridge is not None else None
            role = self.seats.page_ok(client_id, page.seat_request if page is not None else None)
            if role is not None:
                log.info(
                    "client %s passed the access check: %s (seat %s)",
                    client_id,
                    role,
                    self.seats.seat_of(client_id),
                )
                self._sync_seats_now()
            self._reapply_view()

    def _sync_seats_now(self) -> None:
        try:
            self.sync_seats()
        except Exception:  # the UI loop tries again on its next tick
            log.debug("seat sync failed", exc_info=True)

    def _on_denied(self, client_id: int) -> None:
        """The bridge refused this page: it did not show the access token."""
        if self.seats.deny(client_id):
            log.warning("client %s refused: no or wrong access token", client_id)

    def _on_disconnect(self, client: Any) -> None:
        with self.lock:
            self.clients.pop(client.client_id, None)
            # an observer becomes the participant only by reconnecting (a reload); the seat
            # stays free until then, so nobody answers for the participant
            seat = self.seats.disconnect(client.client_id)
        if self.ui_loop is not None:
            self.ui_loop.view.forget(client.client_id)
        log.info("client %s disconnected", client.client_id)
        if seat is not None:
            self._sync_seats_now()  # with several operators: this seat's operator is away

    # ------------------------------------------------------------ the snapshot (app.snapshot)
    def current_activity(self) -> Activity:
        ctrl = self.controller
        if ctrl is None:
            return Activity(ActivityKind.WAITING, "Welcome", "The experimenter will start the session.")
        return ctrl.activity

    def snapshot(self, activity: Activity | None = None, detail: bool = False) -> AppSnapshot:
        """The app now: what the pages, the experimenter page and the bot read. ``detail``: also
        the robots' observations (and the policy's actions, human-gated), latencies and RSS."""
        ctrl = self.controller
        a = activity if activity is not None else (ctrl.activity if ctrl is not None else None)
        pcfg = self.prepared.config if self.prepared is not None else self.cfg.prepare
        session = self.session()
        cond = a.condition if a is not None else None
        practice = None
        if session is not None and a is not None and a.kind == "condition":
            prog = session.practice_status()
            practice = PracticeProgress(**prog) if prog is not None else None
        activity_view = None
        if a is not None:
            activity_view = ActivityView(
                kind=a.kind,
                title=a.title,
                instructions=a.instructions,
                version=a.version,
                step_index=a.step_index,
                has_game=a.game is not None,
                step_kind=self._step_kind(session, a) if session is not None else None,
            )
        return AppSnapshot(
            pid=os.getpid(),
            t_mono=time.monotonic(),
            t_wall=time.time(),
            ready=self.ready.is_set(),
            task=TaskInfo(name=pcfg.task, action_scale=float(pcfg.action_scale)),
            message=self.message,
            controller_message=(ctrl.message or "") if ctrl is not None else "",
            participant_id=session.pid if session is not None else None,
            participant_client=self.participant,
            clients={str(cid): str(role) for cid, role in self.seats.roles().items()},
            seats={str(cid): seat for seat, cid in self.seats.holders().items()},
            stats=dict(self.stats),
            bridge=dict(vars(self.bridge.stats)) if self.bridge is not None else None,
            activity=activity_view,
            condition=cond.snapshot(detail=detail) if cond is not None else None,
            practice=practice,
            rss_kb=_rss_kb() if detail else None,
        )

    def debug_state(self) -> dict[str, Any]:
        """What ``GET /debug/state`` returns (``serve --debug-endpoint``; docs/RELIABILITY.md):
        the detailed :class:`~app.snapshot.AppSnapshot` as JSON. Read-only; called on a worker
        thread of the bridge."""
        return self.snapshot(detail=True).to_json()

    def _step_kind(self, ctrl: SessionController, a: Activity) -> str | None:
        """The protocol step kind of the activity (cached per activity version)."""
        if a.step_index is None:
            return None
        key = (id(ctrl), a.version)
        cached = self._step_kind_cache
        if cached is None or cached[0] != key:
            step = ctrl.study.current_step(ctrl.pid)
            cached = self._step_kind_cache = (key, step.kind if step is not None else None)
        return cached[1]

    # ------------------------------------------------------------ shutdown
    def stop(self) -> None:
        """Stop everything; every part is stopped even if one fails (the study is always
        closed). The first failure is raised once all are done, the others logged."""
        self.stopping.set()
        parts: list[tuple[str, Callable[[], Any]]] = []
        if self.person is not None:
            parts.append(("the teleop device", self.person.stop))
        if self.controller is not None:
            parts.append(("the session", self.controller.close))
        if self.experimenter is not None:
            parts.append(("the experimenter page", self.experimenter.close))
        if self.bridge is not None:
            parts.append(("the key bridge", self.bridge.close))
        parts.extend((f"robot {i + 1}'s simulator", r.close) for i, r in enumerate(self.robots))
        if self.boot is not None:  # simulators still starting, or started but not yet handed over
            parts.append(("the simulators still starting", self.boot.cancel))
        if self.study is not None:
            parts.append(("the study file", self.study.close))
        parts.append(("the web server", self.server.stop))
        first: BaseException | None = None
        for what, stop_part in parts:
            try:
                stop_part()
            except Exception as exc:  # noqa: BLE001 - the rest must still be stopped
                log.error("stopping %s failed: %s", what, exc)
                first = first or exc
        if first is not None:
            raise first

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
        interrupted: BaseException | None = None
        try:
            while not self.stopping.is_set():
                if self.ready.is_set() and (self.cfg.prepare_only or self.startup_error is not None):
                    break  # prepared, or start-up failed: the process ends (non-zero on failure)
                time.sleep(0.5)
        except KeyboardInterrupt as stop_exc:  # Ctrl-C: stop quietly; SIGTERM: re-raised below
            interrupted = stop_exc
        finally:
            try:
                self.stop()
            except Exception:
                if interrupted is None:
                    raise
                # stopping on Ctrl-C / SIGTERM: stop() logged the failure; the interruption
                # decides the exit (130 / 143), not a part that failed to close on the way
        if isinstance(interrupted, Terminated):
            raise interrupted  # app.cli ends the workers still running (a preparation's pool)
        exc = self.startup_error
        if exc is not None:
            if self._created_study is not None:  # a study this start made, still empty: removed
                from study.api import remove_new_study

                remove_new_study(*self._created_study)
            if isinstance(exc, (ThriftyError, OSError)):
                raise ThriftyError(f"start-up failed: {exc}") from None
            raise exc  # the CLI reports it as an internal error (exit 1, traceback in a file)
        return 0 if not self.message else 1
