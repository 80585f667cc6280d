"""The values that cross the guard's boundaries (the AI's proposal, a state sample, an application
report, the vehicle's status, an event) and one small protocol per link (STYLE.md, 7). The lowest
room of guard: it imports nothing of the guard, so every other room can hand these values on.

The real links are :class:`guard.vehicle.link.VehicleLink` (MAVLink, pymavlink),
:class:`guard.ai.zenoh_link.AiLink` (zenoh) and :class:`guard.log.recorder.McapRecorder` (MCAP). A test
drives the real :class:`guard.run.process.GuardProcess` with in-memory fakes of these protocols
(``tests/guard/run/test_process.py``), deterministically and without sockets or sleeps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "LEVELS",
    "MAIN_AUTO",
    "MAIN_OFFBOARD",
    "SUB_LOITER",
    "AiPort",
    "Applied",
    "Event",
    "LinkTiming",
    "Proposal",
    "RecorderPort",
    "StateSample",
    "TimedChannel",
    "VehiclePort",
    "VehicleStatus",
]

#: PX4 custom_mode numbers (px4_custom_mode.h) that a :class:`VehicleStatus` is read against.
MAIN_AUTO, SUB_LOITER, MAIN_OFFBOARD = 4, 3, 6

#: Event levels, lowest to highest: the one vocabulary of the guard and the simulator.
LEVELS = ("info", "warn", "error")


@dataclass(frozen=True)
class Event:
    """One ``/guard/event``: ``{t, level, text}`` (level one of :data:`LEVELS`)."""

    t: float
    level: str
    text: str

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"event level {self.level!r} is not one of {LEVELS}")

    def to_json(self) -> dict[str, Any]:
        return {"t": self.t, "level": self.level, "text": self.text}


@dataclass(frozen=True)
class Proposal:
    """The AI's input for one step as the guard loop sees it: m floats, or None and why."""

    accel: tuple[float, ...] | None
    reason: str  # "ok", "silent", "ai_gone", "malformed:<why>", ...
    arrival: float | None = None  # time.perf_counter() when the applied sample arrived
    source: str | None = None  # who sent it: "<cert CN>@<zenoh id>" (AiLink.source_of), None if unknown

    @classmethod
    def of_slot(
        cls,
        accel: tuple[float, ...] | None,
        arrival: float | None,
        source: str | None,
        bad: str | None,
        gone: bool,
    ) -> Proposal:
        """What an AI link's step slot amounts to when the step closes (every AI link uses this):
        the newest valid setpoint unless the AI is gone; else why there is none."""
        if accel is not None and not gone:
            return cls(accel, "ok", arrival, source)
        if gone:
            return cls(None, "ai_gone")
        if bad is not None:
            return cls(None, f"malformed:{bad}")
        return cls(None, "silent")


@dataclass(frozen=True)
class TimedChannel:
    """What a send worker process needs to write setpoints on this link itself
    (:class:`guard.vehicle.sender.ProcessSender`): the link's file descriptor and its kind, ``udp``
    (sendto the pinned peer) or ``serial`` (one write per packet: a tty takes each write whole)."""

    fd: int
    kind: str


@dataclass(frozen=True)
class Applied:
    """One POSITION_TARGET_LOCAL_NED application report: the vehicle applied (a_n, a_e) (and
    a_d = afz for a 3-axis setpoint, type_mask 3135; else None) at vehicle time ``time_boot_ms``
    (ms); ``received`` is our local receive time."""

    time_boot_ms: int
    a_n: float
    a_e: float
    received: float
    a_d: float | None = None

    @property
    def u(self) -> tuple[float, ...]:
        """The applied input as the certificate's u (2 or 3 numbers)."""
        return (self.a_n, self.a_e) if self.a_d is None else (self.a_n, self.a_e, self.a_d)


@dataclass(frozen=True)
class StateSample:
    """One LOCAL_POSITION_NED: x = [p_n, v_n, p_e, v_e] (DESIGN.md), exactly as received; for a
    3-axis link x = [p_n, v_n, p_e, v_e, p_d, v_d] with p_d = z - z_ref (:mod:`guard.decide.axes`).
    ``z``, ``vz`` are the raw NED values either way."""

    x: NDArray[np.float64]
    z: float
    vz: float
    time_boot_ms: int
    received: float  # local monotonic clock, s
    seq: int  # 1, 2, ... in order of reception


@dataclass(frozen=True)
class VehicleStatus:
    armed: bool
    main_mode: int
    sub_mode: int
    mode: str  # e.g. "OFFBOARD", "AUTO.LOITER"
    system_status: int
    received: float

    @property
    def offboard(self) -> bool:
        return self.main_mode == MAIN_OFFBOARD

    @property
    def holding(self) -> bool:
        return self.main_mode == MAIN_AUTO and self.sub_mode == SUB_LOITER


@dataclass(frozen=True)
class LinkTiming:
    """What the TIMESYNC exchange says now (guard.decide.apply_bound): vehicle = local + theta, theta
    in [theta_lo, theta_hi] (s); lead_max: the largest (vehicle stamp - local send) of a request,
    i.e. theta + its delay until the vehicle took it; the smallest and largest round trip (s) in
    the window, and how many samples."""

    theta_lo: float
    theta_hi: float
    lead_max: float
    rtt_min: float
    rtt_max: float
    samples: int


class VehiclePort(Protocol):
    """The vehicle (PX4 or ``safesec sim``) as the guard uses it."""

    @property
    def target(self) -> tuple[int, int]: ...
    @property
    def signed(self) -> bool: ...
    def status(self) -> VehicleStatus | None: ...
    def newest_state(self) -> StateSample | None: ...
    def wait_state(self, after_seq: int, timeout: float, after_time_boot_ms: int = -1) -> StateSample | None: ...
    def wait_state_at(self, time_boot_ms: int, timeout: float) -> StateSample | None: ...
    def clock_offset(self) -> float | None: ...
    def wait_applied(self, after_ms: int, timeout: float) -> Applied | None: ...
    def report_counts(self) -> dict[str, int]: ...
    def last_controller_report_ms(self) -> int | None: ...
    def timesync(self) -> None: ...
    def link_timing(self) -> LinkTiming | None: ...
    def send_setpoint(self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None = None) -> None: ...
    def timed_channel(self) -> TimedChannel | None: ...
    def pack_setpoint(
        self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None = None
    ) -> tuple[bytes, tuple[str, int] | None]: ...
    def set_message_interval(self, msg_id: int, rate_hz: float, **kw: Any) -> int: ...
    def arm(self, **kw: Any) -> int: ...
    def set_offboard(self, **kw: Any) -> int: ...
    def set_hold(self, **kw: Any) -> int: ...
    def pop_events(self) -> list[tuple[str, str]]: ...
    def rejected_counts(self) -> dict[str, int]: ...
    def latest(self, kind: str) -> Any | None: ...
    def close(self) -> None: ...


class AiPort(Protocol):
    """The AI side (zenoh): states out, proposals in, decisions and status out."""

    @property
    def ready(self) -> bool: ...
    def open_step(self, k: int) -> None: ...
    def publish_state(self, k: int, t: float, x: Sequence[float] | np.ndarray) -> None: ...
    def wait_setpoint(self, k: int, deadline: float, clock: Callable[[], float] = ...) -> Proposal: ...
    def publish_decision(self, record: Mapping[str, Any]) -> None: ...
    def set_status(self, status: Mapping[str, Any]) -> None: ...
    def pop_events(self) -> list[tuple[str, str]]: ...
    def fault_counts(self) -> dict[str, int]: ...
    def close(self) -> None: ...


class RecorderPort(Protocol):
    """Where records go (an MCAP file, or nowhere)."""

    def write(self, topic: str, obj: dict[str, Any]) -> None: ...
    def close(self) -> None: ...
