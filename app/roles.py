"""Who each page of the participant server is: the role state machine.

The first page to connect is the **participant** (it may teleoperate and its clicks count);
later pages are **observers** (view only). When the participant's page goes away (a reload or a
closed tab) the seat is free and the next page to connect (or to pass the access check) takes
it; an observer becomes the participant only by reconnecting, so nobody answers for the
participant. With an access token (``serve --token``) a page is **pending** until its bridge
socket shows the token, then participant or observer; a page the bridge refused is **denied**.

Transitions (anything else leaves the role as it is)::

    connect:    (new) -> PARTICIPANT | OBSERVER       no access token
                (new) -> PENDING                      with an access token
    page_ok:    PENDING | DENIED -> PARTICIPANT | OBSERVER
    denied:     PENDING -> DENIED
    disconnect: any -> (gone); the participant's seat is free
"""

from __future__ import annotations

import enum
import threading


class Role(enum.StrEnum):
    PENDING = "pending"  # waits for its bridge socket to show the access token
    DENIED = "denied"  # the bridge refused it: no controls, ever
    PARTICIPANT = "participant"  # the one page whose keys and clicks count
    OBSERVER = "observer"  # view only

    @property
    def gated(self) -> bool:
        """No study GUI for this page (only the access modal)."""
        return self in (Role.PENDING, Role.DENIED)

    @property
    def watches(self) -> bool:
        """The page shows the scene (its camera is framed by the app)."""
        return self in (Role.PARTICIPANT, Role.OBSERVER)


class Seats:
    """The role of every connected page, and which one is the participant. Thread-safe."""

    def __init__(self, needs_token: bool) -> None:
        self.needs_token = needs_token
        self._lock = threading.RLock()
        self._roles: dict[int, Role] = {}
        self._participant: int | None = None

    @property
    def participant(self) -> int | None:
        return self._participant

    def role(self, client_id: int) -> Role | None:
        with self._lock:
            return self._roles.get(client_id)

    def roles(self) -> dict[int, Role]:
        with self._lock:
            return dict(self._roles)

    def is_participant(self, client_id: int) -> bool:
        return self._participant is not None and client_id == self._participant

    def _seat(self, client_id: int) -> Role:
        if self._participant is None:
            self._participant = client_id
            return Role.PARTICIPANT
        return Role.OBSERVER

    def connect(self, client_id: int) -> Role:
        with self._lock:
            role = Role.PENDING if self.needs_token else self._seat(client_id)
            self._roles[client_id] = role
            return role

    def page_ok(self, client_id: int) -> Role | None:
        """The bridge accepted the page's access token: a real page of the study. Returns the
        new role when it changed (None otherwise)."""
        with self._lock:
            if not (role := self._roles.get(client_id)) or not role.gated:
                return None
            role = self._roles[client_id] = self._seat(client_id)
            return role

    def deny(self, client_id: int) -> bool:
        """The bridge refused the page (no or a wrong access token); True when it was pending."""
        with self._lock:
            if self._roles.get(client_id) is not Role.PENDING:
                return False
            self._roles[client_id] = Role.DENIED
            return True

    def disconnect(self, client_id: int) -> None:
        with self._lock:
            self._roles.pop(client_id, None)
            if self._participant == client_id:
                self._participant = None


__all__ = ["Role", "Seats"]
