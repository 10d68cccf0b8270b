"""Who each page of the participant server is: the role state machine, with operator seats.

The first page to connect is the **participant** (it may teleoperate and its clicks count);
later pages are **observers** (view only). When the participant's page goes away (a reload or a
closed tab) the seat is free and the next page to connect (or to pass the access check) takes
it; an observer becomes the participant only by reconnecting, so nobody answers for the
participant. With an access token (``serve --token``) a page is **pending** until its bridge
socket shows the token, then participant or observer; a page the bridge refused is **denied**.

Operator seats (issue 14): a fleet with M operators has M seats, one browser tab each. Seat 0
(shown as "Seat 1") is the participant of the paper's study: with one operator nothing else
changes. Every seated page has the role PARTICIPANT and a seat number (its operator index in
the fleet: the keys it sends and the robot it is shown are that operator's). A page is seated
when it connects in the lowest free seat below :attr:`Seats.open` (the running condition's
operators; 1 outside a condition), or, once its bridge socket opens, in the seat its URL asks
for (``?seat=K``, 1-based, any seat up to :data:`MAX_SEATS`, so a second operator's tab can
wait through the parts that need one person). A tab asking for a seat another tab holds (or a
seat that does not exist) becomes an observer with a :meth:`Seats.note` saying why; nothing it
sends counts. A seat given on connecting is only provisional until that page's bridge socket
opens: a tab asking for it first takes it, and the other page moves to the lowest free seat
(tabs on ``?seat=1`` and ``?seat=2`` that connect in the other order, e.g. both reconnecting
after a restart, each get the seat they ask for).

Transitions (anything else leaves the role as it is)::

    connect:    (new) -> PARTICIPANT (lowest free seat below open) | OBSERVER   no access token
                (new) -> PENDING                                                with an access token
    page_ok:    PENDING | DENIED -> PARTICIPANT | OBSERVER      (the seat asked for, if any)
                PARTICIPANT | OBSERVER -> PARTICIPANT(seat K) | OBSERVER(note)   it asks for seat K
                (seat K held by a page whose socket has not opened: that page -> the lowest
                free seat below open | OBSERVER)
    denied:     PENDING -> DENIED
    disconnect: any -> (gone); its seat is free
"""

from __future__ import annotations

import enum
import threading

MAX_SEATS = 12  # as many operators as the server has robots at most (study.config.MAX_ROBOTS)


class Role(enum.StrEnum):
    PENDING = "pending"  # waits for its bridge socket to show the access token
    DENIED = "denied"  # the bridge refused it: no controls, ever
    PARTICIPANT = "participant"  # a seated page (an operator): its keys and clicks count
    OBSERVER = "observer"  # view only

    @property
    def gated(self) -> bool:
        """No study GUI for this page (only the access modal)."""
        return self in (Role.PENDING, Role.DENIED)

    @property
    def watches(self) -> bool:
        """The page shows the scene (its camera is framed by the app)."""
        return self in (Role.PARTICIPANT, Role.OBSERVER)


def parse_seat(text: str | None) -> int | None | str:
    """A page's ``?seat=`` (1-based) as a seat index; None when absent or empty; a one-line
    reason (a ``str``) when it names no seat."""
    if text is None or not str(text).strip():
        return None
    s = str(text).strip()
    if not s.isdigit() or not 1 <= int(s) <= MAX_SEATS:
        return f"there is no seat {s[:8]!r} (seats are 1..{MAX_SEATS})"
    return int(s) - 1


class Seats:
    """The role and seat of every connected page. Thread-safe."""

    def __init__(self, needs_token: bool, open_seats: int = 1) -> None:
        self.needs_token = needs_token
        self._lock = threading.RLock()
        self._roles: dict[int, Role] = {}
        self._holder: dict[int, int] = {}  # seat -> client id
        self._notes: dict[int, str] = {}  # client id -> why it is an observer (seat taken)
        self._confirmed: set[int] = set()  # pages whose bridge socket opened (page_ok)
        self._open = max(1, int(open_seats))

    # -- state ---------------------------------------------------------------------------------
    @property
    def participant(self) -> int | None:
        """The page in seat 0 (the participant of the paper's one-person study)."""
        return self._holder.get(0)

    @property
    def open(self) -> int:
        """Seats given to pages that ask for none (the running condition's operators)."""
        return self._open

    def set_open(self, n: int) -> None:
        with self._lock:
            self._open = max(1, min(MAX_SEATS, int(n)))

    def role(self, client_id: int) -> Role | None:
        with self._lock:
            return self._roles.get(client_id)

    def roles(self) -> dict[int, Role]:
        with self._lock:
            return dict(self._roles)

    def seat_of(self, client_id: int) -> int | None:
        """The seat (operator index) of this page, None for an observer or an unseated page."""
        with self._lock:
            return next((s for s, c in self._holder.items() if c == client_id), None)

    def holder(self, seat: int) -> int | None:
        """The client id of the page in ``seat``."""
        with self._lock:
            return self._holder.get(seat)

    def holders(self) -> dict[int, int]:
        """seat -> client id, for every seated page."""
        with self._lock:
            return dict(sorted(self._holder.items()))

    def note(self, client_id: int) -> str | None:
        """Why this page is an observer although it asked for a seat (None otherwise)."""
        with self._lock:
            return self._notes.get(client_id)

    def is_participant(self, client_id: int) -> bool:
        p = self._holder.get(0)
        return p is not None and client_id == p

    # -- transitions ---------------------------------------------------------------------------
    def _seat(self, client_id: int, wanted: int | None | str = None) -> Role:
        """Seat the (unseated) page: in ``wanted`` (an index, or a reason it names no seat), or
        the lowest free seat below :attr:`open`; an observer otherwise."""
        self._notes.pop(client_id, None)
        if isinstance(wanted, str):
            self._notes[client_id] = wanted
            return Role.OBSERVER
        if wanted is not None:
            other = self._holder.get(wanted)
            if other is not None and other != client_id and other in self._confirmed:
                self._notes[client_id] = f"seat {wanted + 1} is taken by another tab: this tab only watches"
                return Role.OBSERVER
            self._holder[wanted] = client_id
            if other is not None and other != client_id:  # seated on connecting only: it moves
                self._roles[other] = self._seat(other)
            return Role.PARTICIPANT
        free = next((s for s in range(self._open) if s not in self._holder), None)
        if free is None:
            return Role.OBSERVER
        self._holder[free] = client_id
        return Role.PARTICIPANT

    def _unseat(self, client_id: int) -> int | None:
        seat = next((s for s, c in self._holder.items() if c == client_id), None)
        if seat is not None:
            del self._holder[seat]
        return seat

    def connect(self, client_id: int) -> Role:
        with self._lock:
            role = Role.PENDING if self.needs_token else self._seat(client_id)
            self._roles[client_id] = role
            return role

    def page_ok(self, client_id: int, seat: str | None = None) -> Role | None:
        """The page's bridge socket opened (with the access token, when one is needed), asking
        for ``seat`` (its ``?seat=``, 1-based; None: any). Returns the new role when the role
        or the seat changed (None otherwise)."""
        with self._lock:
            if not (role := self._roles.get(client_id)):
                return None
            self._confirmed.add(client_id)
            wanted = parse_seat(seat)
            if role.gated:
                role = self._roles[client_id] = self._seat(client_id, wanted)
                return role
            if wanted is None:
                return None  # seated (or watching) since it connected, as before
            if isinstance(wanted, int) and self.seat_of(client_id) == wanted:
                return None
            self._unseat(client_id)
            role = self._roles[client_id] = self._seat(client_id, wanted)
            return role

    def deny(self, client_id: int) -> bool:
        """The bridge refused the page (no or a wrong access token); True when it was pending."""
        with self._lock:
            if self._roles.get(client_id) is not Role.PENDING:
                return False
            self._roles[client_id] = Role.DENIED
            return True

    def disconnect(self, client_id: int) -> int | None:
        """The page went away; returns the seat it freed (None: it held none)."""
        with self._lock:
            self._roles.pop(client_id, None)
            self._notes.pop(client_id, None)
            self._confirmed.discard(client_id)
            return self._unseat(client_id)


__all__ = ["MAX_SEATS", "Role", "Seats", "parse_seat"]
