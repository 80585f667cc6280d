"""The MAVLink link to the vehicle (PX4 or ``safesec sim``), over pymavlink.

One receive thread parses everything the vehicle sends and keeps only what the guard needs: the
newest LOCAL_POSITION_NED (float32 values as received, with its time_boot_ms and local receive
time; every arrival also feeds the vehicle-to-local clock offset, :class:`guard.schedule.ClockOffset`),
the newest HEARTBEAT (armed flag, PX4 custom mode) and COMMAND_ACKs. The guard's thread
sends setpoints and commands. pymavlink's MAVLink object is shared by both directions (sequence
numbers, signing timestamps), so parsing and sending hold one short lock; a setpoint send is a
few tens of microseconds.

Only messages from the vehicle (the system/component of the first autopilot HEARTBEAT) are used.
With a signing key, outgoing messages are signed and unsigned or badly signed incoming ones are
dropped by pymavlink (counted in ``rejected``).

PX4 custom_mode layout (px4_custom_mode.h): ``main_mode << 16 | sub_mode << 24``.
"""

from __future__ import annotations

import hashlib
import os
import select
import threading
import time
import types
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import contextlib

import numpy as np
from numpy.typing import NDArray
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from certificates.errors import ConfigError, LinkError
from guard.schedule import ClockOffset

__all__ = [
    "PX4_MAIN",
    "TYPE_MASK_ACCEL_XY_POS_Z",
    "StateSample",
    "VehicleLink",
    "VehicleStatus",
    "custom_mode",
    "decode_px4_mode",
    "load_signing_key",
]

#: SET_POSITION_TARGET_LOCAL_NED type_mask: use z position and x/y acceleration (DESIGN.md).
TYPE_MASK_ACCEL_XY_POS_Z = 3387

#: PX4 main modes (px4_custom_mode.h) and the AUTO sub modes we name.
PX4_MAIN = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
}
MAIN_AUTO, SUB_LOITER, MAIN_OFFBOARD = 4, 3, 6


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def decode_px4_mode(custom: int) -> tuple[int, int, str]:
    """(main, sub, name) of a PX4 custom_mode, e.g. ``AUTO.LOITER`` or ``OFFBOARD``."""
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    name = PX4_MAIN.get(main, f"MAIN{main}")
    if main == MAIN_AUTO:
        name += "." + PX4_AUTO_SUB.get(sub, f"SUB{sub}")
    return main, sub, name


def load_signing_key(path: str) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file.

    The file holds 32 raw bytes, or 64 hex digits, or a passphrase whose SHA-256 is the key
    (MAVProxy's ``signing setup`` convention). Surrounding whitespace is ignored.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise ConfigError(f"signing key {path}: cannot read ({err.strerror or err})") from err
    if len(data) == 32:
        return data
    text = data.strip()
    if not text:
        raise ConfigError(f"signing key {path}: file is empty")
    try:
        if len(text) == 64:
            return bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        pass
    return hashlib.sha256(text).digest()


def _check_signature(self: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's MAVLink.check_signature, but the stream timestamp is recorded only *after* the
    signature verified: otherwise one forged packet with a huge timestamp would lock the
    vehicle's real telemetry out (pymavlink 2.4 records it first)."""
    link_id = msgbuf[-13]
    timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    digest = hashlib.sha256(self.signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if digest != bytes(msgbuf[-6:]):
        return False
    key = (link_id, src_system, src_component)
    last = self.signing.stream_timestamps.get(key)
    if last is not None and timestamp <= last:
        return False  # replayed or old
    if last is None and timestamp + 6000 * 1000 < self.signing.timestamp:
        return False  # a new stream more than a minute in the past
    self.signing.stream_timestamps[key] = timestamp
    self.signing.timestamp = max(self.signing.timestamp, timestamp)
    return True


@dataclass(frozen=True)
class StateSample:
    """One LOCAL_POSITION_NED: x = [p_n, v_n, p_e, v_e] (DESIGN.md), exactly as received."""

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


class VehicleLink:
    """MAVLink 2 link to one vehicle. ``start()`` runs the receive thread; ``close()`` stops it."""

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 1,
        source_component: int = 191,
        signing_key: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._clock = clock
        try:
            self._conn: Any = mavutil.mavlink_connection(
                url,
                source_system=source_system,
                source_component=source_component,
                dialect="common",
                autoreconnect=False,
            )
        except (OSError, ValueError) as err:
            raise LinkError(f"vehicle link {url}: cannot open ({err})") from err
        self._conn.WIRE_PROTOCOL_VERSION = "2.0"
        self._conn.first_byte = False
        self.url = url
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ConfigError("signing key must be 32 bytes")
            self._conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
            mav_obj = self._conn.mav
            mav_obj.check_signature = types.MethodType(_check_signature, mav_obj)
        self.signed = signing_key is not None
        self._lock = threading.Lock()  # the MAVLink object: parse and send
        self._cond = threading.Condition()  # new state / heartbeat / ack
        self._state: StateSample | None = None
        self._recent: deque[StateSample] = deque(maxlen=32)
        self._clock_offset = ClockOffset()  # vehicle clock -> ours, from every LOCAL_POSITION_NED
        self._status: VehicleStatus | None = None
        self._acks: dict[int, int] = {}
        self._seq = 0
        self._target: tuple[int, int] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rejected = 0  # bad data / bad or missing signatures
        self.sent_setpoints = 0

    # ------------------------------------------------------------------ receive side

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
            self._thread.start()

    def _rx_loop(self) -> None:
        fd = self._conn.fd
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            while True:
                with self._lock:
                    try:
                        msg = self._conn.recv_msg()
                    except Exception:  # pymavlink raises many kinds on garbage; never die
                        self.rejected += 1
                        break
                if msg is None:
                    break
                self._handle(msg)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.rejected += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        now = self._clock()
        if self._target is None:
            if kind != "HEARTBEAT" or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                return
            self._target = src
        elif src != self._target:
            return
        if kind == "LOCAL_POSITION_NED":
            x = np.array([msg.x, msg.vx, msg.y, msg.vy], dtype=np.float64)
            with self._cond:
                self._seq += 1
                self._state = sample = StateSample(
                    x, float(msg.z), float(msg.vz), int(msg.time_boot_ms), now, self._seq
                )
                self._recent.append(sample)
                self._clock_offset.observe(sample.time_boot_ms / 1000.0, now)
                self._cond.notify_all()
        elif kind == "HEARTBEAT":
            main, sub, name = decode_px4_mode(int(msg.custom_mode))
            armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            with self._cond:
                self._status = VehicleStatus(armed, main, sub, name, int(msg.system_status), now)
                self._cond.notify_all()
        elif kind == "COMMAND_ACK":
            with self._cond:
                self._acks[int(msg.command)] = int(msg.result)
                self._cond.notify_all()

    def wait_heartbeat(self, timeout: float) -> VehicleStatus:
        """Block until the vehicle's first HEARTBEAT; LinkError after ``timeout`` seconds."""
        self.start()
        end = self._clock() + timeout
        with self._cond:
            while self._status is None:
                left = end - self._clock()
                if left <= 0:
                    raise LinkError(f"vehicle link {self.url}: no heartbeat within {timeout:g} s")
                self._cond.wait(min(left, 0.1))
            return self._status

    def wait_state(self, after_seq: int, timeout: float, after_time_boot_ms: int = -1) -> StateSample | None:
        """The newest sample with ``seq > after_seq`` and ``time_boot_ms > after_time_boot_ms``
        (a re-sent state is not a new one), waiting up to ``timeout`` s; else None."""
        end = self._clock() + timeout
        with self._cond:
            while self._state is None or self._state.seq <= after_seq or self._state.time_boot_ms <= after_time_boot_ms:
                left = end - self._clock()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._state

    def wait_state_at(self, time_boot_ms: int, timeout: float) -> StateSample | None:
        """The *earliest* recent sample stamped >= ``time_boot_ms`` (the state at that vehicle
        time, not a later one), waiting up to ``timeout`` s; else None."""
        end = self._clock() + timeout
        with self._cond:
            while True:
                for s in self._recent:
                    if s.time_boot_ms >= time_boot_ms:
                        return s
                left = end - self._clock()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def clock_offset(self) -> float | None:
        """Our clock minus the vehicle's (s): min of (arrival - time_boot_ms) over the last 2 s of
        LOCAL_POSITION_NED, i.e. the offset plus the smallest link latency; None before any."""
        with self._cond:
            return self._clock_offset.offset

    def newest_state(self) -> StateSample | None:
        return self._state

    def status(self) -> VehicleStatus | None:
        return self._status

    @property
    def target(self) -> tuple[int, int]:
        return self._target or (1, 1)

    # ------------------------------------------------------------------ send side

    def send_setpoint(self, time_boot_ms: int, a_n: float, a_e: float, z: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED frame, type_mask 3387 (x/y accel, z pos)."""
        sys_id, comp_id = self.target
        with self._lock:
            self._conn.mav.set_position_target_local_ned_send(
                int(time_boot_ms) & 0xFFFFFFFF,
                sys_id,
                comp_id,
                mav.MAV_FRAME_LOCAL_NED,
                TYPE_MASK_ACCEL_XY_POS_Z,
                0.0,
                0.0,
                float(z),
                0.0,
                0.0,
                0.0,
                float(a_n),
                float(a_e),
                0.0,
                0.0,
                0.0,
            )
        self.sent_setpoints += 1

    def command(
        self,
        command: int,
        params: tuple[float, ...],
        *,
        retries: int = 5,
        timeout: float = 0.3,
        between: Callable[[], None] | None = None,
    ) -> int:
        """COMMAND_LONG with retries until a COMMAND_ACK; returns its MAV_RESULT.

        ``between`` runs before every (re)try, e.g. to keep the setpoint stream alive. A
        temporarily rejected or in-progress command is retried too. LinkError if never acked.
        """
        sys_id, comp_id = self.target
        p = (tuple(float(v) for v in params) + (0.0,) * 7)[:7]
        result: int | None = None
        for attempt in range(retries):
            if between is not None:
                between()
            with self._cond:
                self._acks.pop(command, None)
            with self._lock:
                self._conn.mav.command_long_send(sys_id, comp_id, command, attempt, *p)
            end = self._clock() + timeout
            with self._cond:
                while command not in self._acks and self._clock() < end:
                    self._cond.wait(max(0.0, end - self._clock()))
                result = self._acks.pop(command, None)
            if result is not None and result not in (
                mav.MAV_RESULT_TEMPORARILY_REJECTED,
                mav.MAV_RESULT_IN_PROGRESS,
            ):
                return result
        if result is None:
            raise LinkError(f"vehicle link: command {command} not acknowledged after {retries} tries")
        return result

    def set_message_interval(self, msg_id: int, rate_hz: float, **kw: Any) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL (PX4): stream ``msg_id`` at ``rate_hz``."""
        interval_us = 1e6 / rate_hz
        return self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us), **kw)

    def arm(self, **kw: Any) -> int:
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), **kw)

    def set_offboard(self, **kw: Any) -> int:
        return self._set_mode(MAIN_OFFBOARD, 0, **kw)

    def set_hold(self, **kw: Any) -> int:
        """Hold = PX4 AUTO.LOITER. (Never RTL: it flies to the start and reveals the secret.)"""
        return self._set_mode(MAIN_AUTO, SUB_LOITER, **kw)

    def _set_mode(self, main: int, sub: int, **kw: Any) -> int:
        flags = float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        return self.command(mav.MAV_CMD_DO_SET_MODE, (flags, float(main), float(sub)), **kw)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        with contextlib.suppress(OSError):
            self._conn.close()
