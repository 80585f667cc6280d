"""The MAVLink link to the vehicle (PX4 or ``safesec sim``): the guard's trust boundary.

One receive thread parses everything that arrives and keeps only what the guard needs: the
newest LOCAL_POSITION_NED (float32 values as received, with its time_boot_ms and local receive
time; every accepted one also feeds the vehicle-to-local clock offset,
:class:`guard.decide.timing.ClockOffset`), the newest HEARTBEAT (armed flag, PX4 custom mode) and
COMMAND_ACKs. The guard's threads send setpoints and commands under one short lock (sequence
numbers, signing timestamps).

Trust ("MAVLink")
--------------------------
* **Signing.** With a key, every message sent is signed and every message received must be
  validly signed (:class:`guard.vehicle.signing.SignatureCheck`; unsigned, badly signed, replayed: dropped
  and counted). Timestamps follow the MAVLink signing spec (:mod:`guard.vehicle.signing`): one local
  signing timestamp (``signing_store``: kept in the key directory, so it never goes back across a
  restart) stamps what we send and is raised by what we accept; a stream we have not seen must be
  above the stored value and at most one minute behind the local one.
* **A vehicle whose signing clock is behind ours.** PX4's signing timestamp starts, after a power
  cycle, at what SETUP_SIGNING stored, not at the wall time; its validly signed HEARTBEATs are then
  refused as too old (or as below the stored value), and it would never be pinned. It catches up
  as soon as it accepts one signed packet from us (the MAVLink C library raises its timestamp to
  every accepted one), so in answer to such a HEARTBEAT (signature verified, an autopilot, from the
  address we would pin) the link sends one signed HEARTBEAT of its own to that address, at most
  every :data:`WAKE_EVERY` s. It carries nothing but our type; the vehicle's next HEARTBEAT, stamped
  at or above our clock, pins it. Replayed old packets stay refused: their timestamps are below.
* **Pinning.** The vehicle is the system/component and the source address of the first valid
  autopilot HEARTBEAT (with ``vehicle_sysid``: the first one of that system; on ``udpout`` it must
  come from the destination address). Every message from any other source is dropped and counted
  (``"other source"``): a HEARTBEAT from it never changes :meth:`VehicleLink.status`.
* **Send only to the vehicle.** UDP is done here, not by pymavlink (whose ``udpin`` sends to
  every address it ever received a datagram from): before the pin nothing is sent (but the one
  signed HEARTBEAT above), after it only the pinned address gets our datagrams. Each datagram is
  parsed on its own, so bytes from two senders never merge into one message. TCP (pymavlink's
  transport) and serial devices (raw termios) have one peer by construction.
* **Vehicle clock.** A LOCAL_POSITION_NED whose time_boot_ms goes backwards, or jumps more than
  :data:`MAX_TIME_JUMP_MS` ahead of the expected one (the previous accepted sample's plus the local
  time elapsed since it arrived), is dropped, counted and reported as an event: the step it was
  for goes stale and the vehicle-to-local clock offset is never taken over.

:meth:`VehicleLink.rejected_counts` and :meth:`VehicleLink.pop_events` are for the process to log.

PX4's wire conventions (custom_mode, parameter encoding) are :mod:`guard.vehicle.px4`; the byte
transports are :mod:`guard.vehicle.transport`.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mav

from certificates.errors import ConfigError, LinkError
from guard.decide.apply_bound import LinkClock
from guard.decide.axes import TYPE_MASK_ACCEL_XY_POS_Z, TYPE_MASK_ACCEL_XYZ, Axes
from guard.decide.timing import ClockOffset
from guard.ports import Applied, LinkTiming, StateSample, TimedChannel, VehicleStatus
from guard.vehicle.px4 import (
    MAIN_AUTO,
    MAIN_OFFBOARD,
    SUB_LOITER,
    decode_px4_mode,
    param_decode,
    param_encode,
)
from guard.vehicle.signing import (
    NEW_STREAM_TOO_OLD,
    REPLAYED,
    SignatureCheck,
    SigningClock,
    TimestampStore,
    enable_signing,
    refresh_timestamp,
)
from guard.vehicle.transport import Address, Serial, Transport, Udp, open_transport

__all__ = [
    "ATTITUDE_HISTORY", "EVENT_EVERY", "EVENT_FIRST", "MAX_TIME_JUMP_MS", "OBSERVED", "WAKE_EVERY", "VehicleLink",
]



#: A LOCAL_POSITION_NED stamped more than this ahead of the expected time_boot_ms is rejected.
MAX_TIME_JUMP_MS = 1000.0
#: Per rejection reason, report this many events in full, then every EVENT_EVERY-th.
EVENT_FIRST = 3
EVENT_EVERY = 1000

#: A TIMESYNC request whose write took longer than this (s) is not used (see VehicleLink.timesync).
TIMESYNC_WRITE_S = 0.0005

#: At most one signed HEARTBEAT to a vehicle whose signing clock is behind ours per this many seconds.
WAKE_EVERY = 0.5

#: Messages kept as received (newest only) for :meth:`VehicleLink.latest` (the take-off, guard/takeoff.py;
#: ATTITUDE: a response-lag certificate's cross-check of the achieved acceleration, guard/decide/lag.py).
OBSERVED = frozenset({"ATTITUDE", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "HOME_POSITION"})
#: ATTITUDE messages kept for :meth:`VehicleLink.attitude_at` (0.64 s at PX4's 100 Hz onboard rate).
ATTITUDE_HISTORY = 64


class VehicleLink:
    """MAVLink 2 link to one vehicle. ``start()`` runs the receive thread; ``close()`` stops it.

    ``url``: ``udpin:HOST:PORT`` (also ``udp:``), ``udpout:HOST:PORT``, ``tcp:``/``tcpin:HOST:PORT``
    or a serial device ``/dev/X[,BAUD]``. ``signing_key``: 32 bytes, or None for an unsigned link.
    ``vehicle_sysid``: pin the first autopilot of this system id (None: the first autopilot).
    ``axes``: the certificate layout (:func:`guard.decide.axes.vehicle_axes`; default 2 axes, altitude held):
    the state it reads and the setpoint type_mask it sends and recognises. ``signing_store``: where the
    local signing timestamp is kept (:class:`guard.vehicle.signing.TimestampStore`; None: in memory only).
    """

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 1,
        source_component: int = 191,
        signing_key: bytes | None = None,
        vehicle_sysid: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        axes: Axes | None = None,
        signing_store: TimestampStore | None = None,
    ) -> None:
        self._clock = clock
        self.axes = Axes(2) if axes is None else axes
        if signing_key is not None and len(signing_key) != 32:
            raise ConfigError("signing key must be 32 bytes")
        if vehicle_sysid is not None and not 1 <= vehicle_sysid <= 255:
            raise ConfigError(f"vehicle sysid must be 1-255, got {vehicle_sysid!r}")
        self._io: Transport = open_transport(url)
        self.url = url
        self._tx = mav.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._rx = mav.MAVLink(None)
        self._rx.robust_parsing = True
        self._sig: SignatureCheck | None = None
        self._sigclock: SigningClock | None = None
        self._last_wake: float | None = None
        self.wakes = 0  #: signed HEARTBEATs sent to a vehicle whose signing clock was behind ours
        #: Pre-built setpoints (:meth:`pack_setpoint`): a signing stream of their own (link id + 1),
        #: since they are sent later than packed, while other packets may go out meanwhile.
        self._tx_timed = mav.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        if signing_key is not None:
            self._sigclock = clk = SigningClock(store=signing_store)
            self._sig = SignatureCheck(signing_key, clock=clk, floor=clk.stored_floor)
            enable_signing(self._tx, signing_key, link_id=source_component, clock=clk)
            enable_signing(self._tx_timed, signing_key, link_id=source_component + 1, clock=clk)
        self.signed = signing_key is not None
        self._source = (source_system, source_component)
        self._want_sysid = vehicle_sysid
        self._lock = threading.Lock()  # the sending MAVLink object and the socket
        self._cond = threading.Condition()  # new state / heartbeat / ack; counters and events
        self._state: StateSample | None = None
        self._recent: deque[StateSample] = deque(maxlen=32)
        self._applied: deque[Applied] = deque(maxlen=64)  # POSITION_TARGET_LOCAL_NED, by application instant
        self._clock_offset = ClockOffset()  # vehicle clock -> ours, from every accepted LOCAL_POSITION_NED
        self._link_clock = LinkClock()  # TIMESYNC: vehicle clock vs ours, and the round trip
        self._timesync_out: dict[int, float] = {}  # ts1 (ns) of our requests -> local send instant (s)
        #: POSITION_TARGET_LOCAL_NED seen, by kind: "application" (our own type_mask: the stamp is the
        #: instant it took effect) or "controller" (any other: PX4's controller setpoint report)
        self._report_counts: Counter[str] = Counter()
        self._last_controller_ms: int | None = None
        self._counts_timesync: Counter[str] = Counter()  # TIMESYNC requests not used, by reason
        self._status: VehicleStatus | None = None
        self._acks: dict[int, int] = {}
        self._latest: dict[str, Any] = {}  # OBSERVED kind -> newest message
        #: the newest ATTITUDE messages (a state is decided on after newer attitudes may have come)
        self._attitudes: deque[Any] = deque(maxlen=ATTITUDE_HISTORY)
        self._params: dict[str, tuple[float, int, int]] = {}  # name -> (wire value, type, arrival no.)
        self._param_no = 0
        self._seq = 0
        self._target: tuple[int, int] | None = None
        self._counts: Counter[str] = Counter()
        self._events: deque[tuple[str, str]] = deque(maxlen=256)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.unsent = 0  # sends dropped: no vehicle pinned yet (UDP), or a socket error

    # ------------------------------------------------------------------ trust: counters, events

    @property
    def rejected(self) -> int:
        """Every message dropped so far (bad data, signature, other source, clock), in total."""
        with self._cond:
            return sum(self._counts.values())

    def rejected_counts(self) -> dict[str, int]:
        """Dropped messages by reason: ``bad data``, ``unsigned``, ``bad signature``, ``replayed or
        old timestamp``, ``new stream too old``, ``other source``, ``time_boot_ms backwards``,
        ``time_boot_ms jump``, ``unknown message``, ``before pin`` (anything but an autopilot
        HEARTBEAT before the vehicle is pinned)."""
        with self._cond:
            return dict(self._counts)

    def pop_events(self) -> list[tuple[str, str]]:
        """The events since the last call, oldest first: (level in info|warn|error, one-line text)."""
        with self._cond:
            out = list(self._events)
            self._events.clear()
            return out

    @property
    def pinned(self) -> tuple[int, int, Address | None] | None:
        """The vehicle: (system, component, UDP address or None on TCP/serial); None before the pin."""
        if self._target is None:
            return None
        return (*self._target, self._io.peer)

    def _reject(self, reason: str, text: str | None = None, level: str = "warn") -> None:
        """Count one dropped message; with ``text``, report it as an event (rate-limited)."""
        with self._cond:
            self._counts[reason] += 1
            n = self._counts[reason]
            if text is not None and (n <= EVENT_FIRST or n % EVENT_EVERY == 0):
                suffix = f" ({n} so far)" if n > 1 else ""
                self._events.append((level, f"vehicle link: {text}{suffix}"))

    def _event(self, level: str, text: str) -> None:
        with self._cond:
            self._events.append((level, f"vehicle link: {text}"))

    # ------------------------------------------------------------------ receive side

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
            self._thread.start()

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._io.fileno()], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                chunks = self._io.read()
            except Exception:  # a transport error on hostile input: count, never die
                self._reject("bad data")
                continue
            for data, addr in chunks:
                self._datagram(data, addr)

    def _datagram(self, data: bytes, addr: Address | None) -> None:
        rx = self._rx
        if addr is not None:  # UDP: each datagram on its own, never merged with another sender's
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = mav.HEADER_LEN_V1 + 2
            rx.have_prefix_error = False
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises many kinds on garbage
            self._reject("bad data")
            return
        if not msgs and addr is not None:  # a datagram holding no whole message: junk
            self._reject("bad data")
            return
        now = self._clock()
        for msg in msgs:
            try:
                self._handle(msg, addr, now)
            except Exception:  # never let one message kill the link
                self._reject("bad data")

    def _handle(self, msg: Any, addr: Address | None, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._reject("bad data")
            return
        if isinstance(msg, mav.MAVLink_unknown):
            self._reject("unknown message")
            return
        hdr = msg.get_header()
        src = (int(hdr.srcSystem), int(hdr.srcComponent))
        if self._target is not None and (src != self._target or (addr is not None and addr != self._io.peer)):
            self._reject("other source", self._describe(kind, src, addr))
            return
        if self._sig is not None:
            reason = self._sig.verify(msg.get_msgbuf(), hdr.incompat_flags, src[0], src[1])
            if reason:
                self._reject(reason, f"dropped {kind} from {self._who(src, addr)}: {reason}")
                if reason in (NEW_STREAM_TOO_OLD, REPLAYED) and self._target is None:
                    self._wake(msg, kind, src, addr)
                return
        if self._target is None and not self._pin(msg, kind, src, addr):
            return
        if kind == "LOCAL_POSITION_NED":
            self._on_position(msg, now)
        elif kind == "POSITION_TARGET_LOCAL_NED":
            self._on_target(msg, now)
        elif kind == "TIMESYNC":
            self._on_timesync(msg, now)
        elif kind == "HEARTBEAT":
            main, sub, name = decode_px4_mode(int(msg.custom_mode))
            armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            with self._cond:
                self._status = VehicleStatus(armed, main, sub, name, int(msg.system_status), now)
                self._cond.notify_all()
        elif kind in OBSERVED:
            with self._cond:
                self._latest[kind] = msg
                if kind == "ATTITUDE":
                    self._attitudes.append(msg)
                    self._cond.notify_all()  # a step may be waiting for the attitude of its instant
        elif kind == "PARAM_VALUE":
            name = str(msg.param_id).rstrip("\x00")
            with self._cond:
                self._param_no += 1
                self._params[name] = (float(msg.param_value), int(msg.param_type), self._param_no)
                self._cond.notify_all()
        elif kind == "COMMAND_ACK":
            target = (int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0)))
            if target[0] not in (0, self._source[0]) or target[1] not in (0, self._source[1]):
                return  # for another client of the same vehicle
            with self._cond:
                self._acks[int(msg.command)] = int(msg.result)
                self._cond.notify_all()

    def _pin(self, msg: Any, kind: str, src: tuple[int, int], addr: Address | None) -> bool:
        """Pin the vehicle on its first valid autopilot HEARTBEAT; False: not the vehicle (yet)."""
        if kind != "HEARTBEAT" or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
            self._reject("before pin")
            return False
        if self._want_sysid is not None and src[0] != self._want_sysid:
            text = f"ignored the autopilot {self._who(src, addr)}: pinned to system {self._want_sysid}"
            self._reject("other source", text)
            return False
        io = self._io
        if isinstance(io, Udp):
            if io.fixed is not None and addr != io.fixed:
                text = f"ignored HEARTBEAT from {self._who(src, addr)}: not {io.fixed[0]}:{io.fixed[1]}"
                self._reject("other source", text)
                return False
            io.peer = addr
        self._target = src
        how = "signed" if self.signed else "UNSIGNED"
        self._event("info", f"pinned the vehicle: {self._who(src, addr)} ({how})")
        return True

    def _wake(self, msg: Any, kind: str, src: tuple[int, int], addr: Address | None) -> None:
        """A validly signed autopilot HEARTBEAT stamped behind our signing clock, before the pin: send
        one signed HEARTBEAT to where it came from, so the vehicle takes our timestamp (module docstring)."""
        if kind != "HEARTBEAT" or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
            return
        if self._want_sysid is not None and src[0] != self._want_sysid:
            return
        io = self._io
        if isinstance(io, Udp) and io.fixed is not None and addr != io.fixed:
            return
        now = self._clock()
        if self._last_wake is not None and now - self._last_wake < WAKE_EVERY:
            return
        self._last_wake = now
        hb = self._tx.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                       mav.MAV_STATE_ACTIVE)
        with self._lock:
            refresh_timestamp(self._tx, self._sigclock)
            buf = bytes(hb.pack(self._tx))
            self._tx.seq = (self._tx.seq + 1) % 256
            sent = io.send_to(buf, addr) if isinstance(io, Udp) and addr is not None else io.send(buf)
        if sent:
            self.wakes += 1
            if self.wakes == 1:
                self._event("info", f"the signed HEARTBEAT of {self._who(src, addr)} is stamped behind our "
                            "signing clock (its clock restarted?): sent a signed HEARTBEAT so it takes ours")

    def _on_position(self, msg: Any, now: float) -> None:
        tbm = int(msg.time_boot_ms)
        prev = self._state
        if prev is not None:
            if tbm < prev.time_boot_ms:
                text = f"dropped LOCAL_POSITION_NED: time_boot_ms {tbm} went back from {prev.time_boot_ms}"
                self._reject("time_boot_ms backwards", text, "error")
                return
            expected = prev.time_boot_ms + (now - prev.received) * 1000.0
            if tbm > expected + MAX_TIME_JUMP_MS:
                ahead = (tbm - expected) / 1000.0
                text = f"dropped LOCAL_POSITION_NED: time_boot_ms {tbm} is {ahead:.3g} s ahead of {expected:.0f}"
                self._reject("time_boot_ms jump", text, "error")
                return
        x = self.axes.state(msg.x, msg.vx, msg.y, msg.vy, msg.z, msg.vz)
        with self._cond:
            self._seq += 1
            self._state = sample = StateSample(x, float(msg.z), float(msg.vz), tbm, now, self._seq)
            self._recent.append(sample)
            self._clock_offset.observe(sample.time_boot_ms / 1000.0, now)
            self._cond.notify_all()

    @staticmethod
    def _who(src: tuple[int, int], addr: Address | None) -> str:
        where = f" at {addr[0]}:{addr[1]}" if addr is not None else ""
        return f"system {src[0]} component {src[1]}{where}"

    def _describe(self, kind: str, src: tuple[int, int], addr: Address | None) -> str:
        return f"ignored {kind} from {self._who(src, addr)} (not the pinned vehicle)"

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

    def _on_target(self, msg: Any, now: float) -> None:
        """POSITION_TARGET_LOCAL_NED. With our own setpoint's type_mask (3387, or 3135 on a 3-axis
        link, whose afz is carried as a_d) it is an *application report* (``safesec sim``'s default:
        time_boot_ms is the instant the target took effect; a periodic repeat carries the same
        stamp): one :class:`Applied` per new stamp. Any other type_mask is a *controller report*
        (PX4: the position controller's setpoint, type_mask from its NaN fields, stamped with the
        controller's cycle; :mod:`guard.decide.apply_bound`): counted, it says nothing about when
        a setpoint was applied."""
        mask = self.axes.type_mask
        if int(msg.type_mask) != mask:
            with self._cond:
                self._report_counts["controller"] += 1
                self._last_controller_ms = int(msg.time_boot_ms)
                self._cond.notify_all()
            return
        tbm = int(msg.time_boot_ms)
        a_d = float(msg.afz) if mask == TYPE_MASK_ACCEL_XYZ else None
        with self._cond:
            self._report_counts["application"] += 1
            if self._applied and self._applied[-1].time_boot_ms == tbm:
                return
            self._applied.append(Applied(tbm, float(msg.afx), float(msg.afy), now, a_d))
            self._cond.notify_all()

    def wait_applied(self, after_ms: int, timeout: float) -> Applied | None:
        """The first reported application stamped after ``after_ms`` (vehicle ms), waiting up
        to ``timeout`` s for it; None if none came."""
        deadline = self._clock() + max(0.0, timeout)
        with self._cond:
            while True:
                for a in self._applied:
                    if a.time_boot_ms > after_ms:
                        return a
                left = deadline - self._clock()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def report_counts(self) -> dict[str, int]:
        """POSITION_TARGET_LOCAL_NED received so far, by kind (``application``, ``controller``)."""
        with self._cond:
            return dict(self._report_counts)

    def last_controller_report_ms(self) -> int | None:
        """time_boot_ms of the newest controller report (None: none yet)."""
        with self._cond:
            return self._last_controller_ms

    def _on_timesync(self, msg: Any, now: float) -> None:
        """TIMESYNC (src/modules/mavlink/mavlink_timesync.cpp): tc1 = 0 is the vehicle's request
        (PX4 streams them at 10 Hz on an onboard link): answered with our clock in ns and ts1
        echoed. tc1 > 0 answers one of our requests (ts1 ours): a sample for the link clock."""
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0:
            self._send(self._tx.timesync_encode(round(self._clock() * 1e9), ts1))
            return
        with self._cond:
            sent = self._timesync_out.pop(ts1, None)
            if sent is not None and tc1 > 0:
                self._link_clock.observe(sent, tc1 / 1e9, now)

    def timesync(self) -> None:
        """Send a TIMESYNC request (tc1 = 0, ts1 = our clock in ns); the answer feeds :meth:`link_timing`.
        The send instant kept for it is taken after packing and signing, just before the write (ts1
        only identifies the request): the vehicle cannot have seen it earlier. A request whose write
        took longer than :data:`TIMESYNC_WRITE_S` (this process descheduled in between) is not kept:
        its answer would count our own stall as link delay."""
        ts1 = round(self._clock() * 1e9)
        msg = self._tx.timesync_encode(0, ts1)
        with self._lock:
            if self._sig is not None:
                refresh_timestamp(self._tx)
            buf = bytes(msg.pack(self._tx))
            self._tx.seq = (self._tx.seq + 1) % 256
            before = self._clock()
            sent = self._io.send(buf)
            after = self._clock()
        if not sent:
            self.unsent += 1
            return
        if after - before > TIMESYNC_WRITE_S:  # our own write was held up: its delay says nothing of the link
            with self._cond:
                self._counts_timesync["slow write"] += 1
            return
        with self._cond:
            if len(self._timesync_out) > 64:  # unanswered ones: keep the newest
                for old in sorted(self._timesync_out)[:-32]:
                    del self._timesync_out[old]
            self._timesync_out[ts1] = before

    def link_timing(self) -> LinkTiming | None:
        """The vehicle clock against ours and the round trip, from TIMESYNC (None: no answer yet)."""
        with self._cond:
            return self._link_clock.timing(self._clock())

    def clock_offset(self) -> float | None:
        """Our clock minus the vehicle's (s): min of (arrival - time_boot_ms) over the last 2 s of
        LOCAL_POSITION_NED, i.e. the offset plus the smallest link latency; None before any."""
        with self._cond:
            return self._clock_offset.offset

    def latest(self, kind: str) -> Any | None:
        """The newest ATTITUDE, EXTENDED_SYS_STATE, GLOBAL_POSITION_INT or HOME_POSITION from the vehicle."""
        with self._cond:
            return self._latest.get(kind)

    def attitude_at(self, time_boot_ms: int, wait: float = 0.0) -> Any | None:
        """The newest ATTITUDE stamped at or before ``time_boot_ms`` among the last
        :data:`ATTITUDE_HISTORY` received (None if none is that old): the attitude of a state's
        instant, though newer ones may have arrived while the step was waiting. ``wait`` (s): first
        wait up to that long for one stamped at or after ``time_boot_ms`` (PX4 and the sim stream
        LOCAL_POSITION_NED before the ATTITUDE of the same instant)."""
        with self._cond:
            if wait > 0.0:
                end = time.monotonic() + wait
                while not (self._attitudes and int(self._attitudes[-1].time_boot_ms) >= time_boot_ms):
                    left = end - time.monotonic()
                    if left <= 0.0:
                        break
                    self._cond.wait(left)
            for msg in reversed(self._attitudes):
                if int(msg.time_boot_ms) <= time_boot_ms:
                    return msg
        return None

    def newest_state(self) -> StateSample | None:
        return self._state

    def status(self) -> VehicleStatus | None:
        return self._status

    @property
    def target(self) -> tuple[int, int]:
        return self._target or (1, 1)

    # ------------------------------------------------------------------ send side

    def _send(self, msg: Any) -> None:
        """Pack (signed with a key) and send ``msg`` to the pinned vehicle only."""
        with self._lock:
            if self._sig is not None:
                refresh_timestamp(self._tx, self._sigclock)
            buf = bytes(msg.pack(self._tx))
            self._tx.seq = (self._tx.seq + 1) % 256
            sent = self._io.send(buf)
        if not sent:
            self.unsent += 1

    def _setpoint(self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None) -> Any:
        sys_id, comp_id = self.target
        mask = TYPE_MASK_ACCEL_XY_POS_Z if a_d is None else TYPE_MASK_ACCEL_XYZ
        return self._tx.set_position_target_local_ned_encode(
            int(time_boot_ms) & 0xFFFFFFFF,
            sys_id,
            comp_id,
            mav.MAV_FRAME_LOCAL_NED,
            mask,
            0.0,
            0.0,
            float(z) if a_d is None else 0.0,
            0.0,
            0.0,
            0.0,
            float(a_n),
            float(a_e),
            0.0 if a_d is None else float(a_d),
            0.0,
            0.0,
        )

    def send_setpoint(self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED frame: type_mask 3387 (x/y accel, z position
        ``z``) without ``a_d``; with it type_mask 3135 (x/y/z accel, ``z`` unused; PX4's
        acceleration setpoints are gravity-compensated: a_d = 0 is hover)."""
        self._send(self._setpoint(time_boot_ms, a_n, a_e, z, a_d))

    def timed_channel(self) -> TimedChannel | None:
        """The descriptor a send worker process may write :meth:`pack_setpoint`'s packets to
        (None for TCP: a stream written by two processes could interleave a partial write)."""
        if isinstance(self._io, Udp):
            return TimedChannel(self._io.fileno(), "udp")
        if isinstance(self._io, Serial):
            return TimedChannel(self._io.fileno(), "serial")
        return None

    def pack_setpoint(
        self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None = None
    ) -> tuple[bytes, Address | None]:
        """The packet :meth:`send_setpoint` would send, for someone else to send later (a send worker,
        :meth:`timed_channel`), and the UDP peer to send it to (None: serial, or none pinned yet).
        Signed on its own stream (link id + 1): its timestamp is its packing time, and the stream
        carries only these packets, sent in the order packed. The sequence number is the link's."""
        msg = self._setpoint(time_boot_ms, a_n, a_e, z, a_d)
        with self._lock:
            if self._sig is not None:
                refresh_timestamp(self._tx_timed, self._sigclock)
            self._tx_timed.seq = self._tx.seq
            buf = bytes(msg.pack(self._tx_timed))
            self._tx.seq = (self._tx.seq + 1) % 256
            peer = self._io.peer
        return buf, peer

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
            self._send(self._tx.command_long_encode(sys_id, comp_id, command, attempt, *p))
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

    # ------------------------------------------------------------------ parameters (PX4 protocol)

    def _param_exchange(self, name: str, msg: Any, timeout: float, retries: int, what: str) -> tuple[float, int]:
        """Send ``msg`` until a PARAM_VALUE named ``name`` arrives after it (from the pinned vehicle:
        others are dropped before this); (wire value, type). LinkError if none after ``retries``."""
        if not 1 <= len(name) <= 16:
            raise ValueError(f"parameter name must be 1-16 characters, got {name!r}")
        if self._target is None:
            raise LinkError(f"vehicle link {self.url}: {what} {name}: no vehicle pinned")
        for _ in range(max(1, retries)):
            with self._cond:
                mark = self._param_no
            self._send(msg)
            end = self._clock() + timeout
            with self._cond:
                while True:
                    got = self._params.get(name)
                    if got is not None and got[2] > mark:
                        return got[0], got[1]
                    left = end - self._clock()
                    if left <= 0:
                        break
                    self._cond.wait(left)
        raise LinkError(f"vehicle link {self.url}: {what} {name}: no PARAM_VALUE after {max(1, retries)} tries")

    def get_param(self, name: str, timeout: float = 0.5, retries: int = 3) -> float | int:
        """PARAM_REQUEST_READ by name; the value (int for INT32, decoded byte-wise). LinkError if the
        vehicle does not answer; ValueError for a type other than INT32 / REAL32."""
        sys_id, comp_id = self.target
        msg = self._tx.param_request_read_encode(sys_id, comp_id, name.encode(), -1)
        wire, kind = self._param_exchange(name, msg, timeout, retries, "reading")
        return param_decode(wire, kind)

    def set_param(self, name: str, value: float, kind: int, timeout: float = 0.5, retries: int = 3) -> float | int:
        """PARAM_SET; returns the value the vehicle echoes (the caller compares it: a refusing sim
        echoes the unchanged value). Real PX4 sends nothing on a type mismatch: LinkError after the
        retries. ValueError for a bad value or type."""
        sys_id, comp_id = self.target
        wire = param_encode(value, kind)
        msg = self._tx.param_set_encode(sys_id, comp_id, name.encode(), wire, kind)
        echo, echo_kind = self._param_exchange(name, msg, timeout, retries, "setting")
        return param_decode(echo, echo_kind)

    def setup_signing(self, key: bytes, initial_timestamp: int) -> None:
        """SETUP_SIGNING to the pinned vehicle: ``key`` (32 bytes) signs and checks its MAVLink from
        then on (PX4: src/modules/mavlink/mavlink_sign_control.cpp, which takes it unsigned on any
        link while it has no key, afterwards only signed with the key it has). No answer comes back:
        the caller checks for signed messages. ``initial_timestamp``: 10 us units since 2015-01-01."""
        if len(key) != 32:
            raise ConfigError("signing key must be 32 bytes")
        sys_id, comp_id = self.target
        self._send(self._tx.setup_signing_encode(sys_id, comp_id, key, int(initial_timestamp)))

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
            self._io.close()
