"""The loopback MAVLink vehicle process: UDP, MAVLink 2 (pymavlink), streams, clocks. IO edge.

One UDP socket bound to ``bind`` (default 127.0.0.1:14580, PX4 SITL's local port for the
companion link) carries everything. Streams go to the configured destinations (companion
127.0.0.1:14540, GCS 127.0.0.1:14550, as PX4 SITL) and to every peer that sent a valid (and, with
signing, validly signed) MAVLink message; replies (COMMAND_ACK, requested messages) go to the
sender. System 1, component 1 (autopilot), MAVLink 2 always.

Serial (``serial=(path, baud)``, ``safesec sim --serial PATH[,BAUD]``): no UDP at all; the one
peer on the line is the only destination and channel (address :data:`SERIAL_ADDR`), MAVLink 2
frames are parsed from the byte stream (a frame may span reads) and written whole
(:mod:`sim.vehicle.serialio`); signing, streams and commands are as on UDP. No kernel receive
timestamps: a setpoint's arrival instant is when the sim read it.

Each destination and each peer is its own channel, as each PX4 MAVLink instance is: its own
sequence numbers (so a GCS counts no loss because the companion link is busy), its own signing
timestamps (link_id = channel number) and its own stream rates. SET_MESSAGE_INTERVAL and
GET_MESSAGE_INTERVAL act on the sender's channel only (a sender is the channel of its address:
a client bound to the companion port is the companion channel).

Clocks
------
Real time: physics steps at ``physics_rate_hz`` on the monotonic clock; streams are due on
simulated time, which tracks the wall clock (simulated time t <-> monotonic instant epoch + t;
the epoch moves only when the sim resynchronises after a stall of more than 0.25 s). The
offboard-loss timer runs on simulated time.

Setpoint application (real time): an accepted SET_POSITION_TARGET_LOCAL_NED takes effect at its
arrival instant tau = (kernel receive time, SO_TIMESTAMPNS, on the monotonic clock, + any
configured inbound latency) - epoch, not at a physics tick: the physics step containing tau is
split there and integrated exactly across the switch (:meth:`sim.vehicle.core.VehicleCore.step`,
:meth:`sim.vehicle.dynamics.Physics.piece`). A setpoint whose tau is already in the past when it
is handled (the sim resynchronised, or more than 64 datagrams were queued) applies from the
current simulated time instead, and that later instant is what is reported. Lockstep is
unchanged: a setpoint applies at once, at T (below). ``--apply-at-tick`` restores the earlier
real-time rule (a setpoint applies from the start of the physics tick it arrived in, up to one
tick early), for guards whose send timing was tuned to it.

POSITION_TARGET_LOCAL_NED
-------------------------
Streamed at 10 Hz (PX4's onboard-link rate), and in addition sent once, to every destination,
the moment each accepted setpoint takes effect. In every POSITION_TARGET_LOCAL_NED the sim sends,
``time_boot_ms`` is **the instant (simulated time, ms since boot, rounded to the nearest ms) at
which the target it reports took effect**: for an offboard setpoint, the instant it became the
vehicle's current setpoint (its arrival instant tau in real time, T in lockstep); for Hold,
POSCTL or AUTO.LAND, the tick the Hold target was set (mode entry). It is *not* the send time: a
periodic repeat carries the same time_boot_ms as the one-shot message, so a client sees each
application once by its time_boot_ms changing. Fields: coordinate_frame MAV_FRAME_LOCAL_NED;
for an offboard setpoint type_mask is the setpoint's own (as received; BODY_NED inputs are
reported rotated into NED) and x..afz, yaw, yaw_rate its values (0 where ignored): the
*commanded* values, before tilt saturation. For Hold: x, y, z = the stopping point p*, z*
(type_mask 2552: position and yaw); AUTO.LAND: x, y and vz = MPC_LAND_SPEED (type_mask 2524).
An offboard setpoint received outside OFFBOARD is stored (and reported by the one-shot message)
but flown only from OFFBOARD entry; the periodic stream reports it only in OFFBOARD.

Resolution: time_boot_ms has 1 ms resolution, so the reported instant is within +-0.5 ms of
the simulated one. Against a 1 ms application-error bound that quantisation is half the budget:
a guard must either fold it in (eps_measured = eps - 0.5 ms) or use a finer report. A finer
report needs no new fields: DEBUG_VECT (common.xml, id 250; time_usec uint64) named e.g.
"SP_APPLY" with time_usec = the application instant in us since boot and x, y = afx, afy would
carry it at 1 us; the sim does not send it (proposal only).

Parameters and missions
-----------------------
PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name with param_index -1, or by index) and PARAM_SET
for the parameters of :mod:`sim.vehicle.params` (PX4 names and types, byte-wise INT32). Lists
and reads are answered to the requester; a PARAM_SET's PARAM_VALUE echo goes to every
destination and peer (the MAVLink parameter protocol broadcasts it). An applied set changes the
vehicle from the next physics step (COM_OF_LOSS_T at once). Missions: the vehicle has none;
MISSION_REQUEST_LIST gets MISSION_COUNT 0 for mission_type 0 (mission), 1 (fence), 2 (rally),
MISSION_CLEAR_ALL is accepted, and a mission upload (MISSION_COUNT > 0) is refused with
MISSION_ACK MAV_MISSION_UNSUPPORTED.

Lockstep (``lockstep=True``): simulated time advances only when the controller has delivered its
setpoint for the next control period:

1. The sim's current time is T = time_boot_ms of the last LOCAL_POSITION_NED it sent (the
   state x(k) at T = k * period). It starts at T = 0.
2. A SET_POSITION_TARGET_LOCAL_NED that is accepted (see :mod:`sim.vehicle.setpoints`) and whose
   time_boot_ms >= T is the setpoint for the period [T, T + period): the sim applies it,
   integrates ``period_steps`` physics steps (period = certificate dt, 0.1 s = 10 steps at
   100 Hz), sends the streams that came due in simulated time during the period, and then, last,
   LOCAL_POSITION_NED stamped T + period (the state x(k+1)).
3. An accepted setpoint stamped < T replaces the current setpoint as PX4 would, but does not
   advance time. A rejected setpoint never advances time. Commands (arm, mode, requests) are
   handled at once, at time T.
4. HEARTBEAT, and LOCAL_POSITION_NED of the current (unchanged) state, also go out once per
   second of *wall-clock* time, so a client can connect and learn T while time is stopped.
5. The offboard-loss timer runs on simulated time, so silence stops time instead of tripping the
   failsafe. Given the same sequence of received messages, a lockstep flight is bit-for-bit
   deterministic (the seeded disturbances and sensor noise advance per physics step only).
   Link latency is refused in lockstep (it would need a wall clock); seeded loss is allowed.
"""

from __future__ import annotations

import contextlib
import gc
import heapq
import logging
import math
import select
import socket
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from struct import error as struct_error
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from certificates.errors import ConfigError, LinkError
from certificates.format import Certificate
from guard.vehicle.signing import SignatureCheck, enable_signing, refresh_timestamp
from sim.vehicle.core import ARM_FORCE_MAGIC, CoreConfig, Event, VehicleCore
from sim.vehicle.dynamics import G
from sim.vehicle.link import Impairment, ImpairmentConfig
from sim.vehicle.modes import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    Mode,
    mode_from_custom,
    mode_from_main_sub,
)
from sim.vehicle.params import PARAMS, check_set, index_of, param_value
from sim.vehicle.serialio import SerialPort
from sim.vehicle.setpoints import (
    AX_IGNORE,
    AY_IGNORE,
    AZ_IGNORE,
    FRAME_LOCAL_NED,
    VX_IGNORE,
    VY_IGNORE,
    VZ_IGNORE,
    YAW_RATE_IGNORE,
    Z_IGNORE,
    Setpoint,
    parse_setpoint,
)
from sim.vehicle.streams import MSG_IDS, StreamSchedule
from sim.vehicle.truth import TruthRecorder

#: Linux SO_TIMESTAMPNS (asm-generic/socket.h): receive timestamps as struct timespec, CLOCK_REALTIME.
SO_TIMESTAMPNS = 35

__all__ = ["SERIAL_ADDR", "Address", "SimConfig", "SimVehicle"]

log = logging.getLogger("safesec.sim")

Address = tuple[str, int]
#: The one peer of a serial line (``--serial``), as a channel address.
SERIAL_ADDR: Address = ("serial", 0)

MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
CMD_NAV_RTL = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_ARM_DISARM = 400
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MSG_AUTOPILOT_VERSION = 148

MODE_FLAG_CUSTOM = 1
MODE_FLAG_AUTO = 4
MODE_FLAG_GUIDED = 8
MODE_FLAG_STABILIZE = 16
MODE_FLAG_MANUAL_INPUT = 64
MODE_FLAG_ARMED = 128

#: Sensors reported present/enabled/healthy in SYS_STATUS: 3D gyro, accel, mag, abs pressure,
#: GPS, angular rate / attitude / yaw / z / xy control, motor outputs, AHRS, battery.
SENSORS = (
    0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x4000 | 0x8000
    | 0x200000 | 0x2000000
)
SENSOR_PREARM_CHECK = 0x10000000

#: With signing on, only these may arrive unsigned (they command nothing).
UNSIGNED_OK = frozenset({"HEARTBEAT", "RADIO_STATUS"})

#: MAVLink STATUSTEXT severity of each event level (guard.ports.LEVELS: one vocabulary).
SEVERITY = {"error": 2, "warn": 4, "info": 6}
#: POSITION_TARGET_LOCAL_NED type_mask for Hold (position + yaw) and AUTO.LAND (x, y, vz + yaw).
MASK_HOLD = VX_IGNORE | VY_IGNORE | VZ_IGNORE | AX_IGNORE | AY_IGNORE | AZ_IGNORE | YAW_RATE_IGNORE
MASK_LAND = Z_IGNORE | VX_IGNORE | VY_IGNORE | AX_IGNORE | AY_IGNORE | AZ_IGNORE | YAW_RATE_IGNORE
MISSION_TYPES = (0, 1, 2)  #: MAV_MISSION_TYPE mission, fence, rally
assert (MASK_HOLD, MASK_LAND) == (2552, 2524)
EARTH_RADIUS = 6_371_000.0
LOG_FIRST = 5  #: per reason, log this many rejections in full, then every LOG_EVERY-th
LOG_EVERY = 1000


@dataclass(frozen=True)
class SimConfig:
    core: CoreConfig
    bind: Address = ("127.0.0.1", 14580)
    destinations: tuple[Address, ...] = (("127.0.0.1", 14540), ("127.0.0.1", 14550))
    lockstep: bool = False
    period_steps: int = 10
    truth_path: str | None = None
    truth_certificate: Certificate | None = None  #: draws the Foxglove scene in the truth log
    #: 3-axis certificate: NED z of p_d = 0 (-(reference altitude)); the truth's x gets p_d, v_d
    truth_z_ref: float | None = None
    signing_key: bytes | None = None
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    rates_hz: dict[str, float] | None = None
    link_in: ImpairmentConfig = field(default_factory=ImpairmentConfig)
    link_out: ImpairmentConfig = field(default_factory=lambda: ImpairmentConfig(seed=1))
    pos_noise: float = 0.0  #: m, std of the reported position
    vel_noise: float = 0.0  #: m/s, std of the reported velocity
    noise_seed: int = 2
    max_peers: int = 8
    #: real time: apply a setpoint at its arrival instant (False: from the start of the physics
    #: tick it arrived in, the sim's behaviour before exact arrival; ``--apply-at-tick``)
    exact_arrival: bool = True
    #: (device path, baud): serve one peer over this serial line instead of UDP (``--serial``)
    serial: tuple[str, int] | None = None

    def __post_init__(self) -> None:
        if self.period_steps < 1:
            raise ConfigError("lockstep period must be at least one physics step")
        if self.lockstep and (self.link_in.latency or self.link_in.jitter
                              or self.link_out.latency or self.link_out.jitter):
            raise ConfigError("link latency is not supported with --lockstep (loss is)")


@dataclass
class _Channel:
    """One destination's link, as a PX4 MAVLink instance: its own sequence numbers (and signing
    timestamps, link_id = channel number) and its own stream rates."""

    addr: Address
    mav: Any  #: mavlink2.MAVLink used to pack what goes to ``addr``
    schedule: StreamSchedule


@dataclass
class _Counters:
    datagrams: int = 0
    messages: int = 0
    malformed: int = 0
    unknown: int = 0
    unsigned_dropped: Counter[str] = field(default_factory=Counter)
    encode_errors: int = 0
    send_errors: int = 0
    sent: Counter[str] = field(default_factory=Counter)  #: per message type, per destination
    overruns: int = 0


def _int_param(value: float) -> int | None:
    if not math.isfinite(value) or value != int(value):
        return None
    return int(value)


def _ms(t: float) -> int:
    """Simulated time in s -> time_boot_ms (nearest ms, clamped to uint32)."""
    return max(0, min(2**32 - 1, round(t * 1000.0)))


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return 0
    return max(lo, min(hi, round(value)))


class SimVehicle:
    """The process. ``run()`` serves until ``stop()`` (signal handlers call it)."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.core = VehicleCore(config.core)
        sysid, compid = config.core.sysid, config.core.compid
        self._kernel_ts = False
        self._serial: SerialPort | None = None
        if config.serial is not None:
            self._serial = SerialPort(*config.serial)
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # unbound, never used
            self.bound: Address = SERIAL_ADDR
        else:
            self._sock = self._open_udp(config.bind)
            # Kernel receive timestamps: a setpoint applies from the physics tick it *arrived* in,
            # even when this process was scheduled late (a real vehicle does not stall).
            with contextlib.suppress(OSError, AttributeError):
                self._sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self._kernel_ts = True
            self.bound = self._sock.getsockname()
        #: message factory only (``*_encode``); packing is per channel, see :class:`_Channel`
        self._tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True
        self._rx_serial = mavlink2.MAVLink(None)  #: the serial byte stream's parser (never reset)
        self._rx_serial.robust_parsing = True
        self._sig: SignatureCheck | None = None
        if config.signing_key is not None:
            self._sig = SignatureCheck(config.signing_key)
        self._dests: list[Address] = [SERIAL_ADDR] if config.serial else list(config.destinations)
        self._peers: list[Address] = []
        self._channels: dict[Address, _Channel] = {}
        self._spare = self._encoder(255)  #: replies to senders beyond max_peers
        self._truth = (
            TruthRecorder(config.truth_path, config.truth_certificate, config.period_steps, config.truth_z_ref)
            if config.truth_path
            else None
        )
        self._in = Impairment(config.link_in)
        self._out = Impairment(config.link_out)
        self._delayed: list[tuple[float, int, bool, bytes, Address]] = []  # (t, seq, inbound..)
        self._seq = 0
        self._noise = np.random.default_rng(config.noise_seed)
        self._measured = self._measure()
        for addr in self._dests:
            self._add_channel(addr)
        self.counters = _Counters()
        self._log_counts: Counter[str] = Counter()
        self._stop = False
        self._closed = False
        self._last_mode = self.core.mode
        self._epoch = time.monotonic()  #: monotonic instant of simulated time 0 (real time)
        if self._truth is not None:
            self._truth.record(self.core)

    @staticmethod
    def _open_udp(bind: Address) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(bind)
        except OSError as err:
            sock.close()
            host, port = bind
            raise LinkError(
                f"cannot bind UDP {host}:{port}: {err.strerror or err}"
                + (" (is another sim running?)" if err.errno == 98 else "")
            ) from err
        sock.setblocking(False)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        return sock

    # ------------------------------------------------------------------ lifecycle
    def stop(self) -> None:
        self._stop = True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._sock.close()
        if self._serial is not None:
            self._serial.close()
        if self._truth is not None:
            self._truth.close()
        c, k = self.counters, self.core.counters
        rejected = sum(k.setpoints_rejected.values())
        unsigned = sum(c.unsigned_dropped.values())
        log.info(
            "stopped at t=%.2f s (%d steps): setpoints accepted %d, rejected %d; malformed "
            "datagrams %d; unsigned/badly signed dropped %d; failsafes %d",
            self.core.t, self.core.step_index, k.setpoints_accepted, rejected, c.malformed,
            unsigned, k.failsafes,
        )

    def run(self) -> None:
        # No full collection over start-up objects while flying: a gen-2 pass can stall the physics
        # loop by tens of milliseconds, which a real vehicle never does.
        gc.collect()
        gc.freeze()
        try:
            if self.config.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.close()

    def _run_realtime(self) -> None:
        h = 1.0 / self.core.rate
        self._send_due()
        next_tick = time.monotonic() + h
        self._epoch = next_tick - h - self.core.t
        while not self._stop:
            now = time.monotonic()
            self._drain()  # what arrived while we were busy or descheduled, with its arrival time
            steps = 0
            while now >= next_tick and steps < 20:
                self._service_delayed(next_tick)  # what arrived before this tick's end applies to it
                self._physics_step()
                self._send_due()
                next_tick += h
                steps += 1
            if now - next_tick > 0.25:  # stalled (machine overloaded): resynchronise
                self.counters.overruns += 1
                next_tick = now + h
                self._epoch = next_tick - h - self.core.t
            self._service_delayed(now)
            wake = min(next_tick, self._delayed[0][0]) if self._delayed else next_tick
            self._wait_and_receive(max(0.0, wake - time.monotonic()))

    def _run_lockstep(self) -> None:
        next_beacon = 0.0
        while not self._stop:
            now = time.monotonic()
            if now >= next_beacon:
                self._broadcast(self._heartbeat())
                self._broadcast(self._local_position())
                next_beacon = now + 1.0
            self._service_delayed(now)
            self._wait_and_receive(min(0.1, max(0.0, next_beacon - now)))

    def _wait_and_receive(self, timeout: float) -> None:
        port = self._serial
        try:
            if port is not None:
                writers = [port.fileno()] if port.pending else []
                readable, writable, _ = select.select([port.fileno()], writers, [], min(timeout, 0.1))
                if writable:
                    port.flush()
            else:
                readable, _, _ = select.select([self._sock.fileno()], [], [], min(timeout, 0.1))
        except (OSError, ValueError):
            return
        if readable:
            self._drain()
            self._service_delayed(time.monotonic())

    def _recv(self) -> tuple[bytes, Address, float] | None:
        """One datagram (or what a serial line delivered) with its arrival time (monotonic clock;
        the kernel's stamp when available)."""
        if self._serial is not None:
            data = self._serial.read()
            if not data:
                raise BlockingIOError
            return data, SERIAL_ADDR, time.monotonic()
        if self._kernel_ts:
            data, anc, _flags, addr = self._sock.recvmsg(65535, socket.CMSG_SPACE(16))
            now = time.monotonic()
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= 16:
                    sec, nsec = struct.unpack("qq", cdata[:16])
                    arrival = (sec * 1_000_000_000 + nsec - (time.time_ns() - time.monotonic_ns())) / 1e9
                    return data, addr, min(arrival, now)
            return data, addr, now
        data, addr = self._sock.recvfrom(65535)
        return data, addr, time.monotonic()

    def _drain(self) -> None:
        """Move pending datagrams into the delivery queue, stamped arrival (+ impaired latency)."""
        for _ in range(64):  # bounded, so physics keeps its schedule under a flood
            try:
                got = self._recv()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if got is None:
                return
            data, addr, arrival = got
            self.counters.datagrams += 1
            at = self._in.deliver_at(arrival)
            if at is None:
                continue
            self._push_delayed(at, True, data, addr)

    # ------------------------------------------------------------------ time
    def _physics_step(self) -> None:
        self.core.step()
        self._measured = self._measure()
        if self._truth is not None:
            self._truth.record(self.core)
        self._after_core()

    def _advance_period(self) -> None:
        """Lockstep: integrate one control period, then send what is due and the new state."""
        for _ in range(self.config.period_steps):
            self._physics_step()
        self._send_due(skip={"HEARTBEAT", "LOCAL_POSITION_NED"})
        self._broadcast(self._local_position())

    def _measure(self) -> tuple[float, ...]:
        s = self.core.state
        vals = [s.x[0], s.x[2], s.z, s.x[1], s.x[3], s.vz]
        cfg = self.config
        if cfg.pos_noise > 0 or cfg.vel_noise > 0:
            w = self._noise.standard_normal(6)
            for i in range(3):
                vals[i] += cfg.pos_noise * float(w[i])
                vals[3 + i] += cfg.vel_noise * float(w[3 + i])
        return tuple(vals)

    def _after_core(self) -> None:
        for ev in self.core.drain_events():
            self._report(ev)
        for applied in self.core.drain_applied():  # the application-time messages
            self._broadcast(self._target_of_setpoint(applied.setpoint, applied.t))
        if self.core.mode is not self._last_mode:
            self._last_mode = self.core.mode
            self._broadcast(self._heartbeat())  # announce a mode change at once

    def _report(self, ev: Event) -> None:
        key = ev.text
        self._log_counts[key] += 1
        n = self._log_counts[key]
        if ev.level != "warn" or n <= LOG_FIRST or n % LOG_EVERY == 0:
            level = {"error": logging.ERROR, "warn": logging.WARNING}.get(
                ev.level, logging.INFO
            )
            suffix = f" (x{n})" if n > LOG_FIRST else ""
            log.log(level, "t=%.2f %s%s", ev.t, ev.text, suffix)
        if self._truth is not None:
            self._truth.event(ev)
        if ev.statustext:
            self._broadcast(
                self._tx.statustext_encode(SEVERITY.get(ev.level, 6), ev.text.encode()[:50])
            )

    # ------------------------------------------------------------------ sending
    def _encoder(self, link_id: int) -> Any:
        cfg = self.config
        mav = mavlink2.MAVLink(None, srcSystem=cfg.core.sysid, srcComponent=cfg.core.compid)
        if cfg.signing_key is not None:
            enable_signing(mav, cfg.signing_key, link_id=link_id)
        return mav

    def _add_channel(self, addr: Address) -> None:
        if addr not in self._channels:
            self._channels[addr] = _Channel(
                addr, self._encoder(len(self._channels) % 255),
                StreamSchedule(self.config.rates_hz, start=self.core.t),
            )

    def _pack(self, msg: Any, mav: Any) -> bytes | None:
        if self._sig is not None:
            refresh_timestamp(mav)
        try:
            buf = bytes(msg.pack(mav))
        except (struct_error, OverflowError, ValueError, TypeError) as err:
            self.counters.encode_errors += 1
            log.error("cannot encode %s: %s", msg.get_type(), err)
            return None
        mav.seq = (mav.seq + 1) % 256
        self.counters.sent[msg.get_type()] += 1
        return buf

    def _send_to(self, msg: Any, ch: _Channel) -> None:
        buf = self._pack(msg, ch.mav)
        if buf is not None:
            self._send_raw(buf, ch.addr)

    def _broadcast(self, msg: Any) -> None:
        """To every destination and peer, each packed with its own channel's sequence number."""
        for ch in self._channels.values():
            self._send_to(msg, ch)

    def _reply(self, msg: Any, addr: Address) -> None:
        ch = self._channels.get(addr)
        if ch is not None:
            self._send_to(msg, ch)
            return
        buf = self._pack(msg, self._spare)
        if buf is not None:
            self._send_raw(buf, addr)

    def _send_raw(self, buf: bytes, addr: Address) -> None:
        now = time.monotonic()
        at = self._out.deliver_at(now)
        if at is None:
            return
        if at > now:
            self._push_delayed(at, False, buf, addr)
            return
        self._transmit(buf, addr)

    def _transmit(self, buf: bytes, addr: Address) -> None:
        if self._serial is not None:
            if not self._serial.write(buf):
                self.counters.send_errors += 1
            return
        try:
            self._sock.sendto(buf, addr)
        except OSError:
            self.counters.send_errors += 1

    def _push_delayed(self, at: float, inbound: bool, data: bytes, addr: Address) -> None:
        self._seq += 1
        heapq.heappush(self._delayed, (at, self._seq, inbound, data, addr))

    def _service_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            at, _, inbound, data, addr = heapq.heappop(self._delayed)
            if inbound:
                self._handle_datagram(data, addr, at)
            else:
                self._transmit(data, addr)

    def _send_due(self, skip: set[str] | frozenset[str] = frozenset()) -> None:
        """Each channel's due streams (built once per call, packed per channel)."""
        built: dict[str, Any] = {}
        for ch in self._channels.values():
            for name in ch.schedule.due(self.core.t):
                if name in skip:
                    continue
                if name not in built:
                    built[name] = self._stream_message(name)
                self._send_to(built[name], ch)

    # ------------------------------------------------------------------ messages
    def _stream_message(self, name: str) -> Any:
        build = {
            "HEARTBEAT": self._heartbeat,
            "SYS_STATUS": self._sys_status,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "LOCAL_POSITION_NED": self._local_position,
            "ATTITUDE": self._attitude,
            "GLOBAL_POSITION_INT": self._global_position,
            "HOME_POSITION": self._home_position,
            "POSITION_TARGET_LOCAL_NED": self._position_target,
            "GPS_RAW_INT": self._gps_raw,
            "VFR_HUD": self._vfr_hud,
        }[name]
        return build()

    def _heartbeat(self) -> Any:
        core = self.core
        base = MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE | MODE_FLAG_GUIDED
        base |= MODE_FLAG_MANUAL_INPUT if core.mode is Mode.POSCTL else MODE_FLAG_AUTO
        if core.armed:
            base |= MODE_FLAG_ARMED
        return self._tx.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base,
            core.mode.custom_mode, core.system_status, 3,
        )

    def _sys_status(self) -> Any:
        health = SENSORS | SENSOR_PREARM_CHECK
        return self._tx.sys_status_encode(
            SENSORS | SENSOR_PREARM_CHECK, SENSORS | SENSOR_PREARM_CHECK, health,
            100, 16_200, -1, 100, 0, 0, 0, 0, 0, 0,
        )

    def _extended_sys_state(self) -> Any:
        return self._tx.extended_sys_state_encode(0, self.core.landed_state)

    def _local_position(self) -> Any:
        pn, pe, z, vn, ve, vz = self._measured
        return self._tx.local_position_ned_encode(self.core.time_boot_ms, pn, pe, z, vn, ve, vz)

    def _attitude(self) -> Any:
        a_n, a_e = self.core.state.a_applied
        roll = math.atan2(a_e, G)
        pitch = -math.atan2(a_n, G)
        return self._tx.attitude_encode(self.core.time_boot_ms, roll, pitch, 0.0, 0.0, 0.0, 0.0)

    def _target_of_setpoint(self, sp: Setpoint, t: float) -> Any:
        def v(x: float | None) -> float:
            return 0.0 if x is None else x

        return self._tx.position_target_local_ned_encode(
            _ms(t), FRAME_LOCAL_NED, sp.type_mask & 0xFFFF,
            v(sp.n.pos), v(sp.e.pos), v(sp.d.pos), v(sp.n.vel), v(sp.e.vel), v(sp.d.vel),
            v(sp.n.acc), v(sp.e.acc), v(sp.d.acc), v(sp.yaw), v(sp.yaw_rate),
        )

    def _position_target(self) -> Any:
        """What the vehicle is following now (see the module docstring, POSITION_TARGET_LOCAL_NED)."""
        core = self.core
        if core.mode is Mode.OFFBOARD and core.setpoint is not None and core.setpoint_t is not None:
            return self._target_of_setpoint(core.setpoint, core.setpoint_t)
        hold = core.hold
        pn, pe, z = (hold.p_n, hold.p_e, hold.z) if hold is not None else self._measured[:3]
        if core.mode is Mode.AUTO_LAND:
            vz = core.config.controller.land_speed
            return self._tx.position_target_local_ned_encode(
                _ms(core.hold_t), FRAME_LOCAL_NED, MASK_LAND, pn, pe, 0.0, 0.0, 0.0, vz,
                0.0, 0.0, 0.0, 0.0, 0.0,
            )
        return self._tx.position_target_local_ned_encode(
            _ms(core.hold_t), FRAME_LOCAL_NED, MASK_HOLD, pn, pe, z, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0,
        )

    def _param_value(self, index: int) -> Any:
        name, wire, kind = param_value(self.core.config, index)
        return self._tx.param_value_encode(name.encode(), wire, kind, len(PARAMS), index)

    def _latlon(self, p_n: float, p_e: float) -> tuple[int, int]:
        lat0, lon0, _ = self.config.home
        lat = lat0 + math.degrees(p_n / EARTH_RADIUS)
        lon = lon0 + math.degrees(p_e / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        return _clamp_int(lat * 1e7, -900_000_000, 900_000_000), _clamp_int(
            lon * 1e7, -1_800_000_000, 1_800_000_000
        )

    def _global_position(self) -> Any:
        pn, pe, z, vn, ve, vz = self._measured
        lat, lon = self._latlon(pn, pe)
        alt0 = self.config.home[2]
        i32 = (-(2**31), 2**31 - 1)
        i16 = (-(2**15), 2**15 - 1)
        return self._tx.global_position_int_encode(
            self.core.time_boot_ms, lat, lon,
            _clamp_int((alt0 - z) * 1000, *i32), _clamp_int(-z * 1000, *i32),
            _clamp_int(vn * 100, *i16), _clamp_int(ve * 100, *i16), _clamp_int(vz * 100, *i16),
            0,
        )

    def _gps_raw(self) -> Any:
        """GPS_RAW_INT: a 3D fix at the reported position (what pymavlink's tools read)."""
        pn, pe, z, vn, ve, _vz = self._measured
        lat, lon = self._latlon(pn, pe)
        alt = _clamp_int((self.config.home[2] - z) * 1000, -(2**31), 2**31 - 1)
        vel = _clamp_int(math.hypot(vn, ve) * 100, 0, 65534)
        cog = _clamp_int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100, 0, 35999) if vel else 65535
        return self._tx.gps_raw_int_encode(
            round(self.core.t * 1e6), mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120, vel, cog, 12,
        )

    def _vfr_hud(self) -> Any:
        """VFR_HUD: ground speed, heading (north: the sim does not yaw), throttle, altitude AMSL."""
        _pn, _pe, z, vn, ve, vz = self._measured
        ground = math.hypot(vn, ve)
        a_z = self.core.state.a_z
        throttle = _clamp_int(50.0 * (1.0 - a_z / G), 0, 100) if self.core.armed else 0
        return self._tx.vfr_hud_encode(
            ground, ground, 0, throttle, self.config.home[2] - z, -vz,
        )

    def _home_position(self) -> Any:
        alt0 = self.config.home[2]
        lat, lon = self._latlon(0.0, 0.0)
        return self._tx.home_position_encode(
            lat, lon, round(alt0 * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            round(self.core.t * 1e6),
        )

    def _autopilot_version(self) -> Any:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        )
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "PX4 v1.15.0 official"
        return self._tx.autopilot_version_encode(
            caps, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5AFE5EC000000001
        )

    # ------------------------------------------------------------------ receiving
    def _handle_datagram(self, data: bytes, addr: Address, at: float | None = None) -> None:
        """Parse one datagram; ``at`` is its (impaired) arrival instant on the monotonic clock."""
        if addr == SERIAL_ADDR:  # a byte stream: frames span reads, the parser keeps its buffer
            rx = self._rx_serial
        else:  # each datagram on its own
            rx = self._rx
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
            rx.have_prefix_error = False
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:  # any decoder failure on hostile bytes: drop the datagram
            self.counters.malformed += 1
            return
        for m in msgs:
            try:
                self._handle_message(m, addr, at)
            except Exception as err:  # never let one message kill the vehicle
                self.counters.malformed += 1
                log.error("error handling %s from %s:%d: %s", m.get_type(), *addr, err)

    def _handle_message(self, m: Any, addr: Address, at: float | None = None) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA":
            self.counters.malformed += 1
            return
        if isinstance(m, mavlink2.MAVLink_unknown):
            self.counters.unknown += 1
            return
        hdr = m.get_header()
        self.counters.messages += 1
        if self._sig is not None:
            reason = self._sig.verify(
                m.get_msgbuf(), hdr.incompat_flags, hdr.srcSystem, hdr.srcComponent
            )
            if reason:
                if kind in UNSIGNED_OK:
                    return  # harmless, but does not make the sender a peer
                self.counters.unsigned_dropped[reason] += 1
                self._report(Event(self.core.t, "warn", f"dropped {kind}: {reason}"))
                return
        self._learn(addr)
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(m, at)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._on_command(m, addr)
        elif kind == "SET_MODE":
            self._on_set_mode(m, addr)
        elif kind.startswith("PARAM_"):
            self._on_param(m, kind, addr)
        elif kind.startswith("MISSION_"):
            self._on_mission(m, kind, addr)

    def _learn(self, addr: Address) -> None:
        if addr in self._dests or addr in self._peers:
            return
        if len(self._peers) < self.config.max_peers:
            self._peers.append(addr)
            self._add_channel(addr)
            log.info("new peer %s:%d", *addr)

    def _on_setpoint(self, m: Any, at: float | None = None) -> None:
        core = self.core
        sp = parse_setpoint(m, sysid=core.config.sysid, compid=core.config.compid, yaw=0.0)
        now_ms = core.time_boot_ms
        exact = self.config.exact_arrival and not self.config.lockstep
        tau = at - self._epoch if exact and at is not None else None
        accepted = core.receive_setpoint(sp, at=tau)
        self._after_core()
        if accepted and self.config.lockstep and sp.time_boot_ms >= now_ms:
            self._advance_period()

    def _ack(self, m: Any, addr: Address, command: int, result: int) -> None:
        hdr = m.get_header()
        self._reply(
            self._tx.command_ack_encode(command, result, 0, 0, hdr.srcSystem, hdr.srcComponent),
            addr,
        )

    def _on_command(self, m: Any, addr: Address) -> None:
        sysid, compid = self.core.config.sysid, self.core.config.compid
        if m.target_system not in (0, sysid) or m.target_component not in (0, compid):
            return  # for someone else: PX4 does not answer either
        cmd = int(m.command)
        if m.get_type() == "COMMAND_LONG":
            p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
        else:
            p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
        result, then = self._command(cmd, p, addr)
        self._ack(m, addr, cmd, result)
        if then is not None:
            self._reply(then, addr)
        self._after_core()

    def _command(self, cmd: int, p: list[float], addr: Address) -> tuple[int, Any]:
        """(MAV_RESULT, message to send after the ACK or None). Stream rates are per channel:
        SET/GET_MESSAGE_INTERVAL act on the channel of the sender's address only."""
        core = self.core
        if cmd == CMD_ARM_DISARM:
            arm = _int_param(p[0])
            if arm not in (0, 1):
                return MAV_RESULT_DENIED, None
            result, reason = core.arm(arm == 1, force=_int_param(p[1]) == ARM_FORCE_MAGIC)
            if result != MAV_RESULT_ACCEPTED:
                core.note("warn", reason, statustext=True)
            return result, None
        if cmd == CMD_DO_SET_MODE:
            base, main, sub = _int_param(p[0]), _int_param(p[1]), _int_param(p[2])
            if base is None or not base & MODE_FLAG_CUSTOM or main is None:
                return MAV_RESULT_DENIED, None
            return core.request_mode(mode_from_main_sub(main, sub or 0)).result, None
        if cmd == CMD_NAV_LAND:
            return core.request_mode(Mode.AUTO_LAND).result, None
        if cmd == CMD_NAV_TAKEOFF:
            # param7: altitude AMSL (m), NaN: MIS_TAKEOFF_ALT above home (PX4)
            alt0 = self.config.home[2]
            z_target = -(p[6] - alt0) if math.isfinite(p[6]) else -core.config.takeoff_alt
            result, reason = core.takeoff(z_target)
            if result != MAV_RESULT_ACCEPTED:
                core.note("warn", reason, statustext=True)
            return result, None
        if cmd == CMD_NAV_RTL:
            core.note("warn", f"command {cmd} refused (no RTL)", statustext=True)
            return MAV_RESULT_DENIED, None
        if cmd in (CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = MSG_AUTOPILOT_VERSION if cmd != CMD_REQUEST_MESSAGE else _int_param(p[0])
            if msg_id == MSG_AUTOPILOT_VERSION:
                return MAV_RESULT_ACCEPTED, self._autopilot_version()
            name = next((n for n, i in MSG_IDS.items() if i == msg_id), None)
            if name is None:
                return MAV_RESULT_UNSUPPORTED, None
            return MAV_RESULT_ACCEPTED, self._stream_message(name)
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            msg_id = _int_param(p[0])
            if msg_id is None or not math.isfinite(p[1]):
                return MAV_RESULT_DENIED, None
            ch = self._channels.get(addr)
            if ch is None:
                return MAV_RESULT_DENIED, None
            ok = ch.schedule.set_interval_us(msg_id, p[1], self.core.t)
            return (MAV_RESULT_ACCEPTED if ok else MAV_RESULT_UNSUPPORTED), None
        if cmd == CMD_GET_MESSAGE_INTERVAL:
            msg_id = _int_param(p[0])
            ch = self._channels.get(addr)
            iv = ch.schedule.interval_us(msg_id) if msg_id is not None and ch else None
            if iv is None:
                return MAV_RESULT_UNSUPPORTED, None
            return MAV_RESULT_ACCEPTED, self._tx.message_interval_encode(msg_id, iv)
        return MAV_RESULT_UNSUPPORTED, None

    def _for_us(self, m: Any) -> bool:
        cfg = self.core.config
        return bool(m.target_system in (0, cfg.sysid) and m.target_component in (0, cfg.compid))

    def _on_param(self, m: Any, kind: str, addr: Address) -> None:
        """PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET (see :mod:`sim.vehicle.params`)."""
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET") or not self._for_us(m):
            return
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(PARAMS)):
                self._reply(self._param_value(i), addr)
            return
        name = str(m.param_id).rstrip("\x00")
        if kind == "PARAM_REQUEST_READ":
            index = index_of(name) if m.param_index < 0 else int(m.param_index)
            if index is None or not 0 <= index < len(PARAMS):
                what = name if m.param_index < 0 else f"index {m.param_index}"
                self.core.note("warn", f"param request: unknown param {what}")
            else:
                self._reply(self._param_value(index), addr)
            self._after_core()
            return
        result = check_set(self.core.config, name, float(m.param_value), int(m.param_type))
        if result.index is None:
            self.core.note("warn", f"[pm] {result.reason}", statustext=True)
        elif result.reason:
            self.core.note("warn", f"[pm] {result.reason}", statustext=True)
            self._broadcast(self._param_value(result.index))  # the unchanged value
        else:
            self.core.reconfigure(result.config)
            value = PARAMS[result.index].get(result.config)
            self.core.note("info", f"param {name} set to {value:g}")
            self._broadcast(self._param_value(result.index))
        self._after_core()

    def _on_mission(self, m: Any, kind: str, addr: Address) -> None:
        """The mission protocol with an empty mission (no mission, fence or rally points)."""
        if kind not in ("MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL", "MISSION_COUNT"):
            return
        if not self._for_us(m):
            return
        hdr = m.get_header()
        mtype = int(getattr(m, "mission_type", 0))
        src = (hdr.srcSystem, hdr.srcComponent)
        if kind == "MISSION_REQUEST_LIST" and mtype in MISSION_TYPES:
            self._reply(self._tx.mission_count_encode(*src, 0, mtype), addr)
            return
        ok = kind == "MISSION_CLEAR_ALL" or (kind == "MISSION_COUNT" and int(m.count) == 0)
        ok = ok and mtype in (*MISSION_TYPES, mavlink2.MAV_MISSION_TYPE_ALL)
        result = mavlink2.MAV_MISSION_ACCEPTED if ok else mavlink2.MAV_MISSION_UNSUPPORTED
        self._reply(self._tx.mission_ack_encode(*src, result, mtype), addr)

    def _on_set_mode(self, m: Any, addr: Address) -> None:
        if m.target_system not in (0, self.core.config.sysid):
            return
        if not m.base_mode & MODE_FLAG_CUSTOM:
            result = MAV_RESULT_DENIED
        else:
            result = self.core.request_mode(mode_from_custom(int(m.custom_mode))).result
        self._ack(m, addr, CMD_DO_SET_MODE, result)
        self._after_core()

