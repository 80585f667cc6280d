"""In-memory fakes of the guard process's links (:mod:`guard.ports`), for planar and 3-axis flights.

The fake vehicle is the certified model itself in lockstep (float32 telemetry, as MAVLink carries
it; in 3 axes z = z_ref + p_d as LOCAL_POSITION_NED reports it), the fake AI answers every state at
once with whatever its policy returns (any length: the Supervisor judges it), and the clock is made
up: a run is deterministic, needs no sockets and no sleeps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from certificates import Certificate
from guard.decide.axes import Axes
from guard.ports import Proposal, StateSample, VehicleStatus
from guard.vehicle.px4 import MAIN_AUTO, MAIN_OFFBOARD, SUB_LOITER, decode_px4_mode

__all__ = ["FakeAi", "FakeClock", "FakeVehicle", "ListRecorder"]

PLANAR_Z = -10.0  # the z a planar fake reports (held 10 m above home)


class FakeClock:
    """Monotonic, advancing 1 ms per reading: time passes only when the process looks."""

    def __init__(self) -> None:
        self.t = 100.0
        self.at_limit: Callable[[], None] = lambda: None
        self.limit = float("inf")

    def __call__(self) -> float:
        self.t += 0.001
        if self.t > self.limit:
            self.at_limit()
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(0.0, s)


class FakeVehicle:
    """A lockstep vehicle flying x(k+1) = A x + B u exactly: a setpoint stamped >= T advances T.

    ``axes``: the layout (planar unless given); ``push(k)`` adds a drift to the state per period;
    ``telemetry_until``: stop sending states after this many periods; ``leave_offboard_at``: an
    operator takes over at that period.
    """

    def __init__(
        self,
        cert: Certificate,
        x0: np.ndarray,
        clock: FakeClock,
        *,
        axes: Axes | None = None,
        push: Callable[[int], np.ndarray] | None = None,
        telemetry_until: int | None = None,
        leave_offboard_at: int | None = None,
    ) -> None:
        self.cert = cert
        self.axes = axes or Axes(2)
        self.x = np.asarray(x0, dtype=np.float64)
        self.truth = [self.x.copy()]
        self.T = 0
        self.seq = 1
        self.armed = False
        self.main, self.sub = 3, 0  # POSCTL
        self.clock = clock
        self.push = push
        self.sent: list[tuple[int, float, float, float, float | None]] = []
        self.commands: list[str] = []
        self.telemetry_until = telemetry_until
        self.leave_offboard_at = leave_offboard_at

    # telemetry
    def _sample(self) -> StateSample:
        x32 = self.x.astype(np.float32).astype(np.float64)
        if not self.axes.vertical:
            return StateSample(x32, PLANAR_Z, 0.0, self.T, self.clock(), self.seq)
        z = np.float32(self.axes.z_of(self.x[4]))
        x = self.axes.state(x32[0], x32[1], x32[2], x32[3], float(z), x32[5])
        return StateSample(x, float(z), float(x32[5]), self.T, self.clock(), self.seq)

    @property
    def target(self) -> tuple[int, int]:
        return (1, 1)

    @property
    def signed(self) -> bool:
        return False

    def status(self) -> VehicleStatus:
        _, _, name = decode_px4_mode((self.main << 16) | (self.sub << 24))
        return VehicleStatus(self.armed, self.main, self.sub, name, 4, self.clock())

    def newest_state(self) -> StateSample:
        return self._sample()

    def wait_state(self, after_seq: int, timeout: float, after_time_boot_ms: int = -1) -> StateSample | None:
        if self.seq > after_seq and after_time_boot_ms < self.T:
            return self._sample()
        self.clock.sleep(timeout)
        return None

    def wait_state_at(self, time_boot_ms: int, timeout: float) -> StateSample | None:  # pragma: no cover
        raise AssertionError("real-time scheduling in a lockstep test")

    def clock_offset(self) -> float | None:
        return None

    def wait_applied(self, after_ms: int, timeout: float) -> None:  # pragma: no cover
        raise AssertionError("application reports are a real-time matter")

    def report_counts(self) -> dict[str, int]:  # pragma: no cover
        return {}

    def last_controller_report_ms(self) -> int | None:  # pragma: no cover
        return None

    def timesync(self) -> None:  # pragma: no cover
        return None

    def link_timing(self) -> None:  # pragma: no cover
        return None

    def timed_channel(self) -> None:
        return None  # no descriptor: the guard sends from its sender thread (real time) or inline

    def pack_setpoint(
        self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None = None
    ) -> tuple[bytes, tuple[str, int] | None]:  # pragma: no cover
        raise AssertionError("no timed channel: nothing is pre-built")

    # commands
    def send_setpoint(self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None = None) -> None:
        self.sent.append((time_boot_ms, a_n, a_e, z, a_d))
        if self.axes.vertical:
            assert a_d is not None, "a 3-axis flight sent a planar (z position) setpoint"
        else:
            assert a_d is None, "a planar flight sent a vertical acceleration"
        if time_boot_ms < self.T:
            return
        k = self.T // 100
        if self.leave_offboard_at is not None and k == self.leave_offboard_at:
            self.main, self.sub = MAIN_AUTO, SUB_LOITER  # an operator takes over
        if self.armed and self.main == MAIN_OFFBOARD:
            u = [a_n, a_e] if a_d is None else [a_n, a_e, a_d]
            self.x = self.cert.A @ self.x + self.cert.B @ np.array(u)
            if self.push is not None:
                self.x = self.x + self.push(k)
        self.truth.append(self.x.copy())
        self.T += 100
        if self.telemetry_until is None or k + 1 < self.telemetry_until:
            self.seq += 1

    def set_message_interval(self, msg_id: int, rate_hz: float, **kw: Any) -> int:
        return 0

    def arm(self, **kw: Any) -> int:
        self.commands.append("arm")
        self.armed = True
        return 0

    def set_offboard(self, **kw: Any) -> int:
        self.commands.append("offboard")
        self.main, self.sub = MAIN_OFFBOARD, 0
        return 0

    def set_hold(self, **kw: Any) -> int:
        self.commands.append("hold")
        self.main, self.sub = MAIN_AUTO, SUB_LOITER
        return 0

    def pop_events(self) -> list[tuple[str, str]]:
        return []

    def rejected_counts(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        pass


class FakeAi:
    """Answers every published state with ``policy(k, x)`` as given (None: silent)."""

    def __init__(self, policy: Callable[[int, np.ndarray], Sequence[float] | None], perf: FakeClock) -> None:
        self.policy = policy
        self.perf = perf
        self.pending: tuple[float, ...] | None = None
        self.states: list[tuple[int, float, list[float]]] = []
        self.decisions: list[dict[str, Any]] = []
        self.status: dict[str, Any] = {}

    @property
    def ready(self) -> bool:
        return True

    def open_step(self, k: int) -> None:
        self.pending = None

    def publish_state(self, k: int, t: float, x: Sequence[float] | np.ndarray) -> None:
        xs = [float(v) for v in x]
        self.states.append((k, t, xs))
        u = self.policy(k, np.array(xs))
        self.pending = None if u is None else tuple(float(v) for v in u)

    def wait_setpoint(self, k: int, deadline: float, clock: Callable[[], float] | None = None) -> Proposal:
        if self.pending is None:
            return Proposal(None, "silent")
        return Proposal(self.pending, "ok", self.perf())

    def publish_decision(self, record: Mapping[str, Any]) -> None:
        self.decisions.append(dict(record))

    def set_status(self, status: Mapping[str, Any]) -> None:
        self.status = dict(status)

    def pop_events(self) -> list[tuple[str, str]]:
        return []

    def fault_counts(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        pass


class ListRecorder:
    """The guard's records, in order, as (topic, record)."""

    def __init__(self) -> None:
        self.records: list[tuple[str, dict[str, Any]]] = []

    def write(self, topic: str, obj: dict[str, Any]) -> None:
        self.records.append((topic, obj))

    def close(self) -> None:
        pass

    def topic(self, name: str) -> list[dict[str, Any]]:
        return [o for t, o in self.records if t == name]
