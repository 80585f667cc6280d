"""What both AI links (the JSON contract, :class:`guard.ai.zenoh_link.AiLink`; ROS 2,
:class:`guard.ai.ros2_link.Ros2Link`) do the same way, written once: the step's proposal slot and its
counters, the AI's liveliness, events, the guard's status queryable, the public decision publisher,
and closing. A transport parses its own payloads and tokens and hands the result here.

The step's slot (fail closed). :meth:`AiLinkBase.open_step` opens step k with an empty slot;
:meth:`AiLinkBase._offer` keeps only the newest valid input while the step is open (earlier ones are
counted ``superseded``); :meth:`AiLinkBase.wait_setpoint` closes the step and returns a
:class:`~guard.ports.Proposal`, which is all the guard loop ever receives: a tuple of finite
floats, or nothing plus a reason.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from certificates.errors import LinkError
from guard.ai.session import JSON, matched
from guard.ports import Proposal

__all__ = ["AiLinkBase"]


class AiLinkBase:
    """The shared half of an AI link (an AiPort with the transport's ``publish_state``).

    A subclass declares its own entities after ``super().__init__``, appends each to
    ``self._entities`` (undeclared in reverse order on close) and sets ``self._state_pub`` (the
    publisher whose subscribers make the link :attr:`ready`).
    """

    def __init__(self, session: zenoh.Session, vehicle_id: str, *, own_session: bool) -> None:
        self.ns = f"safesec/{vehicle_id}"
        self._session = session
        self._own = own_session
        self._cond = threading.Condition()
        self._open_k: int | None = None  # the step whose slot is open
        self._last_k: int | None = None  # the last step opened (for "late")
        self._answered = False
        self._slot: tuple[float, ...] | None = None
        self._slot_arrival: float | None = None
        self._slot_source: str | None = None
        self._slot_bad: str | None = None  # last invalid reason seen while the step was open
        self.counts: Counter[str] = Counter()
        self._alive_keys: set[str] = set()
        self.alive_seen = False
        self._events: list[tuple[str, str]] = []
        self._status: dict[str, Any] = {}
        self._status_lock = threading.Lock()
        self._entities: list[Any] = []
        self._state_pub: zenoh.Publisher | None = None
        try:
            self._pub_decision = session.declare_publisher(f"{self.ns}/guard/decision", encoding=JSON)
            self._entities.append(self._pub_decision)
            self._entities.append(session.declare_queryable(f"{self.ns}/guard/status", self._on_query))
        except zenoh.ZError as err:
            raise LinkError(f"zenoh: cannot declare {self.ns}/guard entities: {err}") from err

    # ------------------------------------------------------------------ what a transport hands in

    def _offer(self, accel: tuple[float, ...], arrival: float, source: str | None) -> None:
        """A valid input for the open step (the caller checked it is for that step); under ``_cond``."""
        if self._slot is not None:
            self.counts["superseded"] += 1
        self._slot, self._slot_arrival, self._slot_source = accel, arrival, source
        self._cond.notify_all()

    def _invalid(self, reason: str, for_open_step: bool) -> None:
        """An input dropped for ``reason``; remembered as the step's if it was for the open one."""
        self.counts[reason] += 1
        if for_open_step and self._open_k is not None:
            self._slot_bad = reason

    def _token(self, key: str, put: bool, alive_text: str) -> None:
        """The AI's liveliness token ``key`` appeared (``put``) or went; under ``_cond``."""
        if put:
            if not self._alive_keys:
                self._events.append(("info", alive_text))
            self._alive_keys.add(key)
            self.alive_seen = True
        else:
            self._alive_keys.discard(key)
            if not self._alive_keys:
                self._events.append(("error", "AI liveliness lost: falling back every step"))
        self._cond.notify_all()

    def _on_query(self, query: zenoh.Query) -> None:
        with self._status_lock:
            text = json.dumps(self._status, separators=(",", ":"))
        with contextlib.suppress(zenoh.ZError):
            query.reply(f"{self.ns}/guard/status", text, encoding=JSON)  # own key: a fleet query tells guards apart

    # ------------------------------------------------------------------ the guard's side (AiPort)

    @property
    def alive(self) -> bool:
        """False once an AI token was seen and then lost (an AI without a token is not required)."""
        with self._cond:
            return bool(self._alive_keys) or not self.alive_seen

    @property
    def has_token(self) -> bool:
        """An AI liveliness token is declared right now."""
        with self._cond:
            return bool(self._alive_keys)

    @property
    def ready(self) -> bool:
        """An AI token is declared and someone subscribes to the state."""
        return self._state_pub is not None and matched(self._state_pub) and self.has_token

    def open_step(self, k: int) -> None:
        """Start accepting setpoints for step k (call before publishing the state of step k)."""
        with self._cond:
            self._open_k = self._last_k = k
            self._slot = self._slot_arrival = self._slot_source = self._slot_bad = None
            self._answered = False

    def wait_setpoint(self, k: int, deadline: float, clock: Callable[[], float] = time.monotonic) -> Proposal:
        """The newest valid setpoint for step k, waiting until ``deadline`` (``clock`` time) or until
        the AI's token goes. Closes the step: anything for k that arrives afterwards is counted."""
        with self._cond:
            while self._slot is None and (self._alive_keys or not self.alive_seen):
                left = deadline - clock()
                if left <= 0:
                    break
                self._cond.wait(left)
            accel, arrival, bad, source = self._slot, self._slot_arrival, self._slot_bad, self._slot_source
            self._answered = accel is not None
            self._open_k = None
            gone = self.alive_seen and not self._alive_keys
        return Proposal.of_slot(accel, arrival, source, bad, gone)

    def publish_decision(self, record: Mapping[str, Any]) -> None:
        self._pub_decision.put(json.dumps(record, separators=(",", ":"), allow_nan=False))

    def set_status(self, status: Mapping[str, Any]) -> None:
        with self._status_lock:
            self._status = dict(status)

    def pop_events(self) -> list[tuple[str, str]]:
        with self._cond:
            out, self._events = self._events, []
        return out

    def fault_counts(self) -> dict[str, int]:
        with self._cond:
            return dict(self.counts)

    def close(self) -> None:
        for ent in reversed(self._entities):
            with contextlib.suppress(zenoh.ZError):
                ent.undeclare()
        if self._own:
            with contextlib.suppress(zenoh.ZError):
                self._session.close()
