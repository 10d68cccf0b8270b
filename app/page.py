"""The GUI of one page of the participant server (the participant's or an observer's).

Rebuilt when the activity changes (its version bumps) or the page's role or operator seat
changes (app.roles); refreshed from the UI loop's :class:`~app.snapshot.AppSnapshot` (only
what changed is sent). A seat of a fleet with several operators shows its own robot, banner and
Concentration game. A page that has not shown the access token gets only a modal
(``Role.PENDING`` / ``Role.DENIED``, app.roles). The NASA-TLX form is app.tlx_form.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any

from app.roles import Role
from app.session import DEMO_ALGORITHMS, Activity, DemoController
from app.snapshot import AppSnapshot
from app.ui import cards_html, counters_md, keymap_html, seat_md, teleop_banner_html

if TYPE_CHECKING:
    from app.server import ThriftyApp
    from app.tlx_form import TLXForm
    from study.concentration import Concentration


class ClientUI:
    """The GUI of one page (participant or observer); rebuilt when the activity changes."""

    def __init__(self, app: ThriftyApp, client: Any) -> None:
        self.app = app
        self.client = client
        self.handles: list[Any] = []
        self.version = -1  # the activity version built; -1: rebuild on the next refresh
        self.role_built: Role | None = None  # the role the GUI was built for
        self.built_for: tuple[Any, ...] | None = None  # role, seat, acting, note (_built_for)
        self.banner: Any = None
        self.counters: Any = None
        self.cards: Any = None
        self.status: Any = None
        self._last: dict[str, Any] = {}
        self.hg_buttons: list[Any] = []
        self.hand_back_btn: Any = None
        self.demo_dropdown: Any = None
        self.tlx_form: TLXForm | None = None

    @property
    def role(self) -> Role:
        """This page's role now (app.roles.Seats); a page already gone reads as pending."""
        return self.app.seats.role(self.client.client_id) or Role.PENDING

    @property
    def seat(self) -> int | None:
        """This page's operator seat (app.roles), None for an observer."""
        return self.app.seats.seat_of(self.client.client_id)

    def _acting(self, activity: Activity) -> bool:
        """Its keys and clicks count now: the participant (seat 0), or another seat while the
        running condition has that many operators."""
        seat = self.seat
        if self.role is not Role.PARTICIPANT or seat is None:
            return False
        cond = activity.condition
        return seat == 0 or (cond is not None and seat < cond.operators)

    def _game(self, activity: Activity) -> Concentration | None:
        """The Concentration game this page shows: its seat's own one, else the session's."""
        seat = self.seat
        if seat and self._acting(activity):
            return self.app.seat_game(seat, activity)
        return activity.game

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
        self.tlx_form = None
        self._last = {}

    def _add(self, h: Any) -> Any:
        self.handles.append(h)
        return h

    def _built_for(self, activity: Activity) -> tuple[Any, ...]:
        """What the GUI depends on besides the activity's version: role, seat, acting or not."""
        return (self.role, self.seat, self._acting(activity), self.app.seats.note(self.client.client_id))

    def rebuild(self, activity: Activity) -> None:
        gui = self.client.gui
        self.clear()
        self.version = activity.version
        role = self.role_built = self.role
        self.built_for = self._built_for(activity)
        if role.gated:
            self._build_gate()
            return
        seat = self.seat
        participant = self._acting(activity)  # its keys and clicks count (app.roles)
        cond = activity.condition
        head = f"### {activity.title}"
        line = seat_md(
            seat, cond.operators if cond is not None else 1, self.app.seats.note(self.client.client_id)
        )
        if line:
            head += f"\n\n{line}"
        if role is not Role.PARTICIPANT:
            head += "\n\n*Observer view: you can watch; only the participant's page controls the robots.*"
        elif participant and activity.instructions:
            head += f"\n\n{activity.instructions}"
        self.status = self._add(gui.add_markdown(head, order=0))
        demo = self.app.controller
        if isinstance(demo, DemoController) and participant and seat == 0:
            names = list(DEMO_ALGORITHMS)
            current = next((k for k, v in DEMO_ALGORITHMS.items() if v == demo.algorithm), names[0])
            dd = self._add(gui.add_dropdown("Algorithm", names, initial_value=current, order=1))
            dd.on_update(self._on_algorithm)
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
        game = self._game(activity)
        if game is not None:
            # the game on the left, like the paper's interface (game | teleop view | controls)
            panel = self._add(gui.add_panel())
            with panel.add_tab("Concentration"):
                self.cards = self._add(gui.add_html(cards_html(game, enabled=participant)))
            panel.dock_left()
            panel.set_width(350)
        if activity.kind == "tlx" and participant:
            self._build_tlx(activity)
        if self.app.message and participant:
            self._add(gui.add_markdown(f"⚠️ {self.app.message}", order=20))

    def _build_gate(self) -> None:
        """No GUI for a page that has not (yet) shown the access token: only a modal."""
        gui = self.client.gui
        if self.role_built is Role.DENIED:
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

    def _on_algorithm(self, ev: Any) -> None:
        if ev.target.value in DEMO_ALGORITHMS:
            self.app.switch_algorithm(DEMO_ALGORITHMS[ev.target.value])

    def _build_tlx(self, activity: Activity) -> None:
        from app import tlx_form  # the NASA-TLX form (radio marks, nothing pre-set)

        self.tlx_form = tlx_form.build(self, activity)

    # ------------------------------------------------------------ refreshing
    def refresh(self, activity: Activity, snap: AppSnapshot) -> None:
        if (
            self.version != activity.version
            or self.role_built is not self.role
            or self.built_for != self._built_for(activity)
        ):
            self.rebuild(activity)
        c = snap.condition
        if c is not None and self.banner is not None:
            # the robot this page's operator holds (the participant's: the served one)
            seat = self.seat
            mine = c.robot_of(seat) if seat is not None and seat < c.operators else c.serving
            self._set(
                "banner",
                self.banner,
                "content",
                teleop_banner_html(mine, c.queue, c.human_gated, c.finished),
            )
            extra = " · retraining…" if c.retraining else ""
            self._set(
                "counters",
                self.counters,
                "content",
                counters_md(c.counters, c.fleet_step, c.steps) + extra,
            )
            if self.hand_back_btn is not None:
                self._set("hb", self.hand_back_btn, "disabled", mine is None)
                self._set(
                    "hbl",
                    self.hand_back_btn,
                    "label",
                    "Hand back" if mine is None else f"Hand back Robot {mine + 1}",
                )
        game = self._game(activity)
        if game is not None and self.cards is not None:
            self._set(
                "cards",
                self.cards,
                "content",
                cards_html(game, enabled=self._acting(activity)),
            )

    def _set(self, key: str, handle: Any, attr: str, value: Any) -> None:
        if self._last.get(key) != value:
            self._last[key] = value
            setattr(handle, attr, value)


__all__ = ["ClientUI"]
