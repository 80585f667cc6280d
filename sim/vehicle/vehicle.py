"""The loopback MAVLink vehicle process: the loop, its clocks, physics steps and dispatch. IO edge.

The process is four modules by job: this one (the real-time and lockstep loops, the clocks,
receiving and dispatching messages, physics steps), :mod:`sim.vehicle.channels` (the UDP socket
or serial line and one MAVLink channel per destination and peer: sequence numbers, signing,
stream rates, latency), :mod:`sim.vehicle.encoders` (every message the vehicle sends, including
what POSITION_TARGET_LOCAL_NED reports) and :mod:`sim.vehicle.commands` (commands, SET_MODE,
the parameter and mission protocols). The vehicle's logic is the pure core
(:mod:`sim.vehicle.core`).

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

import gc
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from certificates.errors import ConfigError
from certificates.format import Certificate
from guard.vehicle.signing import SignatureCheck, SigningClock, signing_timestamp_now
from sim.vehicle.channels import SERIAL_ADDR, Address, Channels, Counters
from sim.vehicle.commands import Commands
from sim.vehicle.core import CoreConfig, Event, VehicleCore
from sim.vehicle.encoders import SEVERITY, Encoders, Measured
from sim.vehicle.link import Impairment, ImpairmentConfig
from sim.vehicle.profile import BoundedProcess
from sim.vehicle.setpoints import Setpoint, parse_setpoint
from sim.vehicle.truth import TruthRecorder

__all__ = ["SERIAL_ADDR", "Address", "SimConfig", "SimVehicle"]

log = logging.getLogger("safesec.sim")

#: With signing on, only these may arrive unsigned (they command nothing): the newer PX4's list
#: (src/modules/mavlink/mavlink_sign_control.cpp, unsigned_messages; ADSB_VEHICLE and COLLISION
#: only on a traffic link, which the sim has not). The older one accepted RADIO_STATUS, ADSB_VEHICLE
#: and COLLISION, and everything else too as MAV_SIGN_CFG allowed (0 always, 1 on USB): not modelled.
UNSIGNED_OK = frozenset({"HEARTBEAT", "RADIO_STATUS"})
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
    #: the truth's x in a response-lag certificate's layout ([p, v, a] per axis)
    truth_lag: bool = False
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
    #: POSITION_TARGET_LOCAL_NED: "apply" (the application instant, and a message per application)
    #: or "px4" (as PX4's stream builds it; :mod:`sim.vehicle.encoders`)
    setpoint_report: str = "apply"
    #: m the EKF origin lies above home: local z = z above home + this (:mod:`sim.vehicle.encoders`)
    origin_above_home: float = 0.0
    #: s the vehicle's signing clock starts away from the wall clock (``--signing-clock-offset``;
    #: negative: behind, as PX4's after a power cycle; see :meth:`SimVehicle._on_setup_signing`)
    signing_clock_offset: float = 0.0
    #: bounded estimate error (a vehicle profile, :mod:`sim.vehicle.profile`): per reported coordinate
    #: (p_n, p_e, z, v_n, v_e, v_z) |reported - true| <= bound, by ``estimate_shape`` ("walk" | "uniform")
    estimate_bounds: tuple[float, float, float, float, float, float] | None = None
    estimate_shape: str = "walk"
    estimate_tau: float = 0.25  #: s, time constant of the "walk" error
    #: m/s^2: the attitude estimate's error, per horizontal axis in the acceleration ATTITUDE shows
    #: (|a_attitude - a| <= this; drawn like the estimate error, ``estimate_shape``, ``estimate_tau``)
    attitude_error: float = 0.0
    #: s: every accepted setpoint applies this long after its arrival, at most ("uniform": drawn per
    #: setpoint in [0, apply_delay]; "fixed": always apply_delay), on the simulated clock, in lockstep too
    apply_delay: float = 0.0
    apply_delay_shape: str = "uniform"
    #: the flight's profile draw (:meth:`sim.vehicle.profile.Flight.to_json`), recorded in the truth log
    profile_record: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        start = signing_timestamp_now() + self.signing_clock_offset * 100_000 if math.isfinite(
            self.signing_clock_offset) else -1.0
        if not 0 <= start < 1 << 48:
            raise ConfigError("signing clock offset must put the clock between 2015-01-01 and the 48-bit end")
        if not math.isfinite(self.origin_above_home):
            raise ConfigError("origin above home must be finite")
        if self.setpoint_report not in ("apply", "px4"):
            raise ConfigError(f"setpoint report must be 'apply' or 'px4', got {self.setpoint_report!r}")
        if self.period_steps < 1:
            raise ConfigError("lockstep period must be at least one physics step")
        if not (math.isfinite(self.apply_delay) and 0.0 <= self.apply_delay < self.period_steps / max(
                self.core.dynamics.physics_rate_hz, 1e-9)):
            raise ConfigError("application delay must be >= 0 and shorter than the control period")
        if self.apply_delay_shape not in ("uniform", "fixed"):
            raise ConfigError(f"application delay shape must be 'uniform' or 'fixed', got {self.apply_delay_shape!r}")
        if self.lockstep and (self.link_in.latency or self.link_in.jitter
                              or self.link_out.latency or self.link_out.jitter):
            raise ConfigError("link latency is not supported with --lockstep (loss is)")


class SimVehicle:
    """The process. ``run()`` serves until ``stop()`` (signal handlers call it)."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.core = VehicleCore(config.core)
        sysid, compid = config.core.sysid, config.core.compid
        self.counters = Counters()
        #: PX4's signing timestamp (module docstring of guard.vehicle.signing): a counter from where
        #: the stored one stood (the wall clock + ``signing_clock_offset``), never the wall clock
        self.signing_clock = SigningClock(
            follow_wall=False, start=int(signing_timestamp_now() + config.signing_clock_offset * 100_000)
        )
        self.channels = Channels(
            bind=config.bind, destinations=config.destinations, serial=config.serial,
            sysid=sysid, compid=compid, signing_key=config.signing_key, rates_hz=config.rates_hz,
            max_peers=config.max_peers, link_out=Impairment(config.link_out), counters=self.counters,
            now=lambda: self.core.t, signing_clock=self.signing_clock,
        )
        self.bound: Address = self.channels.bound
        #: message factory only (``*_encode``); packing is per channel (:mod:`sim.vehicle.channels`)
        self._tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.enc = Encoders(self._tx, self.core, config.home, px4_report=config.setpoint_report == "px4",
                            origin_above_home=config.origin_above_home)
        self.commands = Commands(
            self.core, self.channels, self.enc, config.home, self._stream_message, self._after_core
        )
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True
        self._rx_serial = mavlink2.MAVLink(None)  #: the serial byte stream's parser (never reset)
        self._rx_serial.robust_parsing = True
        self._sig: SignatureCheck | None = None
        if config.signing_key is not None:
            self._sig = SignatureCheck(config.signing_key, clock=self.signing_clock)
        self._truth = (
            TruthRecorder(config.truth_path, config.truth_certificate, config.period_steps, config.truth_z_ref,
                          lag=config.truth_lag)
            if config.truth_path
            else None
        )
        self._in = Impairment(config.link_in)
        self._noise = np.random.default_rng(config.noise_seed)
        self._estimate: BoundedProcess | None = None
        if config.estimate_bounds is not None:
            # within the bound less 1e-4 of it: LOCAL_POSITION_NED's float32 fields round the reported
            # value by up to 1e-6 m (|p| < 16 m), and what the guard receives stays within the bound
            self._estimate = BoundedProcess([b * (1.0 - 1e-4) for b in config.estimate_bounds], config.estimate_shape,
                                            config.estimate_tau, np.random.default_rng([config.noise_seed, 0xE5]))
        self._delay_rng = np.random.default_rng([config.noise_seed, 0xDE1A])
        self._attitude_error: BoundedProcess | None = None
        if config.attitude_error > 0.0:
            # within the bound less 1e-4 of it: the float32 angles of ATTITUDE round the shown a by
            # ~1e-7 m/s^2, and the recovered a stays within the stated bound with them
            b = config.attitude_error * (1.0 - 1e-4)
            self._attitude_error = BoundedProcess([b, b], config.estimate_shape, config.estimate_tau,
                                                  np.random.default_rng([config.noise_seed, 0xA77]))
        self._measured: Measured = self._measure()
        self._log_counts: Counter[str] = Counter()
        self._stop = False
        self._closed = False
        self._last_mode = self.core.mode
        self._epoch = time.monotonic()  #: monotonic instant of simulated time 0 (real time)
        if self._truth is not None:
            if config.profile_record is not None:
                self._truth.profile(config.profile_record, self.core.t)
            self._truth.record(self.core)

    # ------------------------------------------------------------------ lifecycle
    def stop(self) -> None:
        self._stop = True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.channels.close()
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
            first = self.channels.next_delayed()
            wake = min(next_tick, first) if first is not None else next_tick
            self._wait_and_receive(max(0.0, wake - time.monotonic()))

    def _run_lockstep(self) -> None:
        next_beacon = 0.0
        while not self._stop:
            now = time.monotonic()
            if now >= next_beacon:
                self.channels.broadcast(self.enc.heartbeat())
                self.channels.broadcast(self.enc.local_position(self._measured))
                next_beacon = now + 1.0
            self._service_delayed(now)
            self._wait_and_receive(min(0.1, max(0.0, next_beacon - now)))

    def _wait_and_receive(self, timeout: float) -> None:
        if self.channels.wait_readable(timeout):
            self._drain()
            self._service_delayed(time.monotonic())

    def _drain(self) -> None:
        """Move pending datagrams into the delivery queue, stamped arrival (+ impaired latency)."""
        for _ in range(64):  # bounded, so physics keeps its schedule under a flood
            try:
                got = self.channels.recv()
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
            self.channels.push_delayed(at, True, data, addr)

    def _service_delayed(self, now: float) -> None:
        for at, inbound, data, addr in self.channels.pop_due(now):
            if inbound:
                self._handle_datagram(data, addr, at)
            else:
                self.channels.transmit(data, addr)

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
        self.channels.broadcast(self.enc.local_position(self._measured))

    def _measure(self) -> Measured:
        if self._attitude_error is not None:  # the attitude estimate: what ATTITUDE shows is a + error
            e_a = self._attitude_error.step(1.0 / self.core.rate)
            self.enc.accel_error = (float(e_a[0]), float(e_a[1]))
        s = self.core.state
        vals = [s.x[0], s.x[2], s.z, s.x[1], s.x[3], s.vz]
        cfg = self.config
        if cfg.pos_noise > 0 or cfg.vel_noise > 0:
            w = self._noise.standard_normal(6)
            for i in range(3):
                vals[i] += cfg.pos_noise * float(w[i])
                vals[3 + i] += cfg.vel_noise * float(w[3 + i])
        if self._estimate is not None:  # bounded: |reported - true| <= estimate_bounds, per coordinate
            e = self._estimate.step(1.0 / self.core.rate)
            for i in range(6):
                vals[i] += float(e[i])
        return tuple(vals)

    def _application_delay(self) -> float:
        """The delay of one accepted setpoint (s): within [0, apply_delay] by ``apply_delay_shape``."""
        d = self.config.apply_delay
        if d <= 0.0:
            return 0.0
        if self.config.apply_delay_shape == "fixed":
            return d
        return float(self._delay_rng.uniform(0.0, d))

    def _after_core(self) -> None:
        for ev in self.core.drain_events():
            self._report(ev)
        for applied in self.core.drain_applied():  # the application-time messages (PX4 sends none)
            if not self.enc.px4_report:
                self.channels.broadcast(self.enc.target_of_setpoint(applied.setpoint, applied.t))
        if self.core.mode is not self._last_mode:
            self._last_mode = self.core.mode
            self.channels.broadcast(self.enc.heartbeat())  # announce a mode change at once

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
            self.channels.broadcast(
                self._tx.statustext_encode(SEVERITY.get(ev.level, 6), ev.text.encode()[:50])
            )

    # ------------------------------------------------------------------ sending
    def _stream_message(self, name: str) -> Any:
        return self.enc.stream_message(name, self._measured)

    def _send_due(self, skip: set[str] | frozenset[str] = frozenset()) -> None:
        self.channels.send_due(self.core.t, self._stream_message, skip)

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
        self.channels.learn(addr)
        if kind == "SETUP_SIGNING":
            self._on_setup_signing(m, hdr)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(m, at)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.on_command(m, addr)
        elif kind == "SET_MODE":
            self.commands.on_set_mode(m, addr)
        elif kind.startswith("PARAM_"):
            self.commands.on_param(m, kind, addr)
        elif kind.startswith("MISSION_"):
            self.commands.on_mission(m, kind, addr)
        elif kind == "TIMESYNC":
            self._on_timesync(m, addr, at)

    def _on_timesync(self, m: Any, addr: Address, at: float | None) -> None:
        """TIMESYNC as PX4 answers it (src/modules/mavlink/mavlink_timesync.cpp, handle_message): a
        request (tc1 = 0) is answered at once with tc1 = the vehicle's time since boot in ns and ts1
        echoed; an answer (tc1 > 0) would feed PX4's own clock filter: the sim sends no requests and
        ignores it. PX4 stamps tc1 when its receiver handles the request (hrt_absolute_time() *
        1000), the instant it would take a setpoint too; the sim takes a setpoint at its arrival
        instant, so it stamps tc1 with the request's arrival instant (real time; the simulated time
        now if unknown; lockstep: the simulated time): tc1 - ts1 is then what a setpoint sent then
        waited (guard.decide.apply_bound)."""
        if int(m.tc1) != 0:
            return
        arrival = at if at is not None else time.monotonic()
        now = self.core.t if self.config.lockstep else arrival - self._epoch
        self.channels.reply(self._tx.timesync_encode(max(1, round(now * 1e9)), int(m.ts1)), addr)

    def _on_setup_signing(self, m: Any, hdr: Any) -> None:
        """SETUP_SIGNING as PX4 takes it (src/modules/mavlink/mavlink_sign_control.cpp,
        check_for_signing): with no key set every message is accepted unsigned, so this one is
        too, from any link, and its key (32 bytes) signs and checks everything from now on. With a
        key set it arrives here only signed with that key (an unsigned one was dropped above). The
        signing timestamp becomes initial_timestamp, even a lower one (the older and the newer
        mavlink_sign_control.cpp both store key and initial_timestamp and set the timestamp to
        it); after a power cycle PX4 starts from that stored value again, which the sim's
        ``--signing-clock-offset`` stands for. An all-zero key with timestamp 0 turns signing
        off, but only when signed (the newer file). Refusal while armed: found in neither file,
        not modelled. Not modelled: the key's storage, and the newest PX4's periodic checkpoint of
        the timestamp (mavlink_signing_storage); the table of seen streams starts afresh."""
        if m.target_system not in (0, self.core.config.sysid):
            return
        key = bytes(m.secret_key)
        blank = not any(key) and int(m.initial_timestamp) == 0
        if blank:
            if self._sig is not None and not hdr.incompat_flags & 1:
                self._report(Event(self.core.t, "warn", "SETUP_SIGNING blank key refused: not signed"))
                return
            self._sig = None
            self.channels.set_signing_key(None)
            self._report(Event(self.core.t, "info", "signing off (SETUP_SIGNING blank key)", True))
            return
        if len(key) != 32:
            self.counters.malformed += 1
            return
        self.signing_clock.reset(int(m.initial_timestamp))
        self._sig = SignatureCheck(key, clock=self.signing_clock)
        self.channels.set_signing_key(key)
        self._report(Event(self.core.t, "info", "signing key set (SETUP_SIGNING)", True))

    def _on_setpoint(self, m: Any, at: float | None = None) -> None:
        core = self.core
        sp = parse_setpoint(m, sysid=core.config.sysid, compid=core.config.compid, yaw=0.0)
        dz = self.config.origin_above_home
        if dz and isinstance(sp, Setpoint) and sp.d.pos is not None:  # local (EKF origin) z -> home frame
            sp = replace(sp, d=replace(sp.d, pos=sp.d.pos - dz))
        now_ms = core.time_boot_ms
        exact = self.config.exact_arrival and not self.config.lockstep
        tau = at - self._epoch if exact and at is not None else None
        if isinstance(sp, Setpoint) and self.config.apply_delay > 0.0:
            # a profile's application delay (the wait for the flight controller's next cycle): the
            # setpoint takes effect d after its arrival (lockstep: after T), the previous one acting meanwhile
            tau = (core.t if tau is None else tau) + self._application_delay()
        accepted = core.receive_setpoint(sp, at=tau)
        self._after_core()
        if accepted and self.config.lockstep and sp.time_boot_ms >= now_ms:
            self._advance_period()
