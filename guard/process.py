"""``safesec guard``: the guard process between an AI (zenoh) and a vehicle (MAVLink).

This module only wires the parts together; the decisions are made by :class:`guard.loop.GuardCore`
(pure) around the :class:`guard.Supervisor`. Per period (the certificate's dt):

    newest LOCAL_POSITION_NED -> <ns>/state -> wait for <ns>/ai/setpoint of step k (deadline
    inside the period) -> Supervisor.step -> SET_POSITION_TARGET_LOCAL_NED -> /guard/step (MCAP)
    -> <ns>/guard/decision

Engagement as PX4 requires. Disarmed, a PX4 vehicle (and the sim) holds still, so x0 is the state
at arming: the guard streams fallback setpoints, asks for OFFBOARD (retrying a refusal), then runs
step 0 on the held x0 and arms, so that the first period the vehicle flies is already supervised.
Without ``--arm`` the operator arms and switches to OFFBOARD; the guard streams fallback
setpoints meanwhile and engages on the first heartbeat that shows both.

Clocks. Both modes step on the vehicle's clock (LOCAL_POSITION_NED.time_boot_ms). Real time:
step k uses the state stamped tbm0 + k dt (the guard asks for LOCAL_POSITION_NED at
``--telemetry-rate`` so that such a state exists; a stale state 10-30 ms off the period is the
largest model mismatch otherwise); if it has not arrived ``--telemetry-timeout`` after it was
due, the step is stale. ``--lockstep``: a step is the sim's next LOCAL_POSITION_NED; the setpoint
answering it carries the same time_boot_ms, which tells the sim to integrate the next period.
In real time the AI's deadline is ``deadline_fraction`` of dt (wall clock) after the state arrived
(in lockstep, where simulated time waits, up to LOCKSTEP_AI_S of wall time),
and recorded times ``t`` are the vehicle's clock (time_boot_ms / 1000).

Delay compensation (real time, ``--apply-offset-ms`` delta > 0; :class:`guard.loop.ApplyOffset`).
Step k is decided on x~(k) = Phi(delta) x(t_k) + Gamma(delta) u(k-1), the state predicted for
t_k + delta (published as step k's ``<ns>/state``, with t = t_k + delta), and its setpoint is sent
at the local time of vehicle time t_k + delta - ``--send-lead-ms`` (the vehicle-to-local clock
offset is the minimum of arrival - time_boot_ms over the last 2 s of telemetry), so that the
vehicle applies it at t_k + delta whatever the AI's answer time was. The AI's deadline is inside
the offset (``DECIDE_BUDGET_S`` before the send); a state that has not arrived by then makes the
step stale, so the send stays on time. With ``--arm`` the vehicle is armed on a zero-acceleration
setpoint (it stays at x0), and the step schedule restarts at the newest state after arming.

Exit: SIGINT/SIGTERM or the end of ``--max-steps``/``--seconds`` -> command Hold (never RTL: it
flies back to the start and gives the secret away), finish the MCAP file, exit 0.
"""

from __future__ import annotations

import argparse
import gc
import importlib.metadata
import signal
import sys
import time
from collections.abc import Callable
from types import FrameType
from typing import Any

import numpy as np

from certificates import load_certificate, verify
from certificates.errors import CertificateError, ConfigError, LinkError, SafesecError
from certificates.format import Certificate
from guard.config import GuardConfig, add_trust_flags, load_config
from guard.loop import (
    CONFIG_SCHEMA,
    EVENT_SCHEMA,
    STEP_SCHEMA,
    ApplyOffset,
    Event,
    GuardCore,
    GuardMode,
    Proposal,
)
from guard.mcaplog import McapJsonWriter
from guard.supervisor import Supervisor
from guard.vehicle_link import StateSample, VehicleLink
from guard.zenoh_link import AiLink

__all__ = ["GuardProcess", "configure", "make_supervisor", "run"]

MAV_RESULT_ACCEPTED = 0
MSG_LOCAL_POSITION_NED = 32
#: Lockstep: no new state for this long (wall clock) after answering one is stale telemetry.
LOCKSTEP_STALE_S = 1.0
#: Seconds of fallback setpoints streamed before OFFBOARD is requested (PX4 wants a live stream).
PRESTREAM_S = 1.0
#: Lockstep: how long (wall clock) the guard waits for the AI's answer to a state.
LOCKSTEP_AI_S = 1.0
#: With an apply offset: the AI's deadline is this long before the scheduled send (Supervisor
#: step, record, send; the Supervisor's p99 is well under 1 ms).
DECIDE_BUDGET_S = 0.002


def _version() -> str:
    try:
        return importlib.metadata.version("safesec")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - not installed
        return "0+unknown"


# --------------------------------------------------------------------------- command line


def configure(parser: argparse.ArgumentParser) -> None:
    """Flags of ``safesec guard``; every default is None so that ``--config`` values can apply."""
    d = GuardConfig()
    add = parser.add_argument
    add("--config", metavar="FILE", help="TOML file with the same names as these flags")
    add("--vehicle", metavar="URL", help=f"pymavlink URL of the vehicle (default {d.vehicle})")
    add("--certificate", metavar="NAME|FILE", help=f"certificate (default {d.certificate})")
    add("--vehicle-id", metavar="ID", help=f"zenoh namespace safesec/ID (default {d.vehicle_id})")
    add(
        "--zenoh-listen",
        metavar="ENDPOINT",
        action="append",
        help=f"zenoh endpoint to listen on, repeatable (default {d.zenoh_listen[0]})",
    )
    add(
        "--zenoh-connect",
        metavar="ENDPOINT",
        action="append",
        help="zenoh endpoint to connect to, repeatable (then no default listen)",
    )
    add("--log", metavar="FILE.mcap", help="record /guard/config, /guard/step, /guard/event")
    add(
        "--arm",
        action="store_true",
        default=None,
        help="arm and take OFFBOARD itself (default: wait for the operator)",
    )
    add(
        "--lockstep",
        action="store_true",
        default=None,
        help="step with the simulator's clock instead of the wall clock",
    )
    add("--signing-key", metavar="FILE", help="MAVLink 2 signing key (64 hex digits or 32 bytes)")
    add_trust_flags(parser)
    add(
        "--deadline-fraction",
        type=float,
        metavar="F",
        help=f"AI deadline as a fraction of the period (default {d.deadline_fraction})",
    )
    add(
        "--stale-steps",
        type=int,
        metavar="N",
        help=f"stale-telemetry steps flown on the prediction before Hold (default {d.stale_steps})",
    )
    add(
        "--telemetry-timeout",
        type=float,
        metavar="S",
        help=f"real time: a step's state arriving S s after it was due makes the step stale "
        f"(default {d.telemetry_timeout:g})",
    )
    add(
        "--telemetry-rate",
        type=float,
        metavar="HZ",
        help=f"real time: request LOCAL_POSITION_NED at HZ, 0 to leave it (default {d.telemetry_rate:g})",
    )
    add(
        "--apply-offset-ms",
        type=float,
        metavar="MS",
        help="real time: the vehicle applies step k's input at t_k + MS (vehicle clock) and the step is "
        "decided on the state predicted for that instant; choose MS above the AI's answer time + compute + "
        "link latency + |send lead|, below the period, a multiple of the vehicle's control tick; 0: off "
        f"(default {d.apply_offset_ms:g})",
    )
    add(
        "--send-lead-ms",
        type=float,
        metavar="MS",
        help="real time: send the setpoint MS before its application instant (vehicle clock); > 0 (a few "
        "ms) for a vehicle applying at its next tick after receipt (PX4), -tick/2 for one applying from "
        f"the tick it arrives in (safesec sim: -5) (default {d.send_lead_ms:g})",
    )
    add(
        "--heartbeat-timeout",
        type=float,
        metavar="S",
        help=f"heartbeat timeout at start-up and in flight (default {d.heartbeat_timeout})",
    )
    add(
        "--engage-timeout",
        type=float,
        metavar="S",
        help=f"with --arm, give up engaging after S seconds (default {d.engage_timeout})",
    )
    add(
        "--wait-ai",
        type=float,
        metavar="S",
        help="before engaging, wait up to S s for the AI's liveliness token (default 0)",
    )
    add("--max-steps", type=int, metavar="N", help="end the flight after N engaged steps")
    add("--seconds", type=float, metavar="S", help="end the flight after S seconds of flight")
    add("--witness-policy", choices=("paper", "central"), help="witness input (default paper)")
    add(
        "--disturbance-bound",
        metavar="W[,W,W,W]",
        help="per-step disturbance bound (one, or per state component) sizing the tightened "
        "acceptance levels c1' < c1, c2' < c2; a measured residual beyond it voids the guarantee "
        "(default auto: the certificate's certified robust.w_bound; 'none': no tightening)",
    )
    add(
        "--hold-z",
        type=float,
        metavar="Z",
        help="z (NED, m) to hold; default: the z measured at start-up",
    )


def run(args: argparse.Namespace) -> int:
    cfg = load_config({k: v for k, v in vars(args).items() if k != "command"})
    return GuardProcess(cfg).run()


# --------------------------------------------------------------------------- wiring helpers


def make_supervisor(cert: Certificate, cfg: GuardConfig) -> tuple[Supervisor, dict[str, Any], Any]:
    """The Supervisor with the acceptance levels of ``cfg`` (tightened from a disturbance bound)."""
    c1_check = c2_check = None
    levels = None
    info: dict[str, Any] = {"witness_policy": cfg.witness_policy, "disturbance_bound": None}
    bound = cfg.disturbance_bound
    if bound is None:  # auto: the bound the certificate is verified robust for, if it states one
        from certificates.verify import certified_w_bound

        cw = certified_w_bound(cert)
        bound = tuple(cw.tolist()) if cw is not None else ()
    if bound:
        try:
            from guard.robust import robust_levels
        except ImportError as err:
            raise ConfigError("disturbance-bound: guard.robust is not available") from err
        try:
            levels = robust_levels(cert, list(bound))
        except ValueError as err:
            raise ConfigError(f"disturbance-bound {list(bound)}: {err}") from err
        c1_check, c2_check = float(levels.c1_check), float(levels.c2_check)
        info["disturbance_bound"] = levels.w_bound.tolist()
        info["robust"] = levels.describe()
    sup = Supervisor(cert, cfg.witness_policy, c1_check=c1_check, c2_check=c2_check)  # type: ignore[arg-type]
    info.update(c1=cert.c1, c2=cert.c2, c1_check=sup.c1_check, c2_check=sup.c2_check)
    return sup, info, levels


class Recorder:
    """The guard's MCAP log (or nothing). Log times are the wall clock, ns."""

    def __init__(self, path: str | None) -> None:
        self._w: McapJsonWriter | None = None
        if path is not None:
            self._w = McapJsonWriter(path, library=f"safesec-guard {_version()}")
            self._w.add_topic("/guard/config", "safesec.GuardConfig", CONFIG_SCHEMA)
            self._w.add_topic("/guard/step", "safesec.GuardStep", STEP_SCHEMA)
            self._w.add_topic("/guard/event", "safesec.GuardEvent", EVENT_SCHEMA)

    def write(self, topic: str, obj: dict[str, Any]) -> None:
        if self._w is not None:
            self._w.write(topic, obj, time.time_ns())

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None


# --------------------------------------------------------------------------- the process


class GuardProcess:
    """One guard run. ``run()`` returns the exit code (0 after a clean stop)."""

    def __init__(self, cfg: GuardConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self._clock = clock
        self._stop_reason: str | None = None
        self._recorder = Recorder(None)
        self._link: VehicleLink | None = None
        self._ai: AiLink | None = None
        self._core: GuardCore | None = None
        self._last_t = 0.0
        self._last_ai_reason = "ok"
        self._ai_fault_seen: set[str] = set()
        self._vehicle_lost = False
        self._engaged_at = 0.0
        self._offset: ApplyOffset | None = None
        self._u_sent: tuple[float, float] | None = None  # the input the vehicle flies (last sent)
        self._anchor_ms: int | None = None  # --arm with an offset: restart the step schedule here

    # ------------------------------------------------------------------ start-up

    def run(self) -> int:
        cfg = self.cfg
        sys.setswitchinterval(0.0005)  # the hot path waits on other threads: hand the GIL over fast
        cert = load_certificate(cfg.certificate)
        report = verify(cert)
        if not report.ok:
            raise CertificateError(f"certificate {cert.name} fails verification: {', '.join(map(str, report.failed))}")
        self.cert = cert
        sup, sup_info, levels = make_supervisor(cert, cfg)
        key = cfg.mavlink_key()
        offset = self._apply_offset(cert)
        self._core = GuardCore(sup, cfg.stale_steps, levels=levels, offset=offset, safe_H=np.asarray(cert.H))
        self._offset = offset
        self._K = np.asarray(cert.K)
        link = VehicleLink(
            cfg.vehicle,
            source_system=cfg.source_system,
            source_component=cfg.source_component,
            signing_key=key,
            vehicle_sysid=cfg.vehicle_sysid,
        )
        self._link = link
        try:
            link.wait_heartbeat(cfg.heartbeat_timeout)
            s0 = link.wait_state(0, cfg.heartbeat_timeout)
            if s0 is None:
                raise LinkError(
                    f"vehicle link {cfg.vehicle}: heartbeat but no LOCAL_POSITION_NED "
                    f"within {cfg.heartbeat_timeout:g} s"
                )
            try:
                sup.reset(s0.x)  # the start-up check of x0 in X0; reset again at engagement
            except ValueError as err:
                raise SafesecError(f"initial state refused: {err}") from err
            self._hold_z = cfg.hold_z if cfg.hold_z is not None else s0.z
            self._last_t = s0.time_boot_ms / 1000.0
            self._ai = AiLink.open(cfg.vehicle_id, cfg.zenoh_listen, cfg.zenoh_connect)
            self._recorder = Recorder(cfg.log)
            self._recorder.write(
                "/guard/config",
                {
                    "certificate": dict(cert.raw),
                    "sha256": cert.sha256,
                    "version": _version(),
                    "options": cfg.to_json(),
                    "supervisor": sup_info,
                    "vehicle": {"target": list(link.target), "signed": link.signed},
                },
            )
            self._request_telemetry_rate()
            self._install_signals()
            # Latency: move everything allocated at start-up (pymavlink's dialect, scipy, zenoh)
            # out of the collector's reach, so a full collection cannot stall a step.
            gc.collect()
            gc.freeze()
            return self._fly(s0)
        finally:
            self._shutdown()

    def _apply_offset(self, cert: Certificate) -> ApplyOffset | None:
        """The delay compensation of ``--apply-offset-ms`` (None in lockstep or at 0)."""
        cfg = self.cfg
        if cfg.lockstep or cfg.apply_offset_ms <= 0.0:
            return None
        delta, lead = cfg.apply_offset_ms / 1e3, cfg.send_lead_ms / 1e3
        if delta - lead >= cert.dt:
            raise ConfigError(
                f"config: apply-offset-ms {cfg.apply_offset_ms:g} - send-lead-ms {cfg.send_lead_ms:g} must be "
                f"below the period ({cert.dt * 1e3:g} ms)"
            )
        try:
            return ApplyOffset.for_double_integrator(cert.A, cert.B, cert.dt, delta, lead)
        except ValueError as err:
            raise ConfigError(
                f"certificate {cert.name}: --apply-offset-ms needs the double-integrator model: {err} "
                "(use --apply-offset-ms 0)"
            ) from err

    def _request_telemetry_rate(self) -> None:
        cfg, link = self.cfg, self._link
        assert link is not None
        if cfg.lockstep or cfg.telemetry_rate <= 0:
            return  # in lockstep a state comes with every period anyway
        try:
            res = link.set_message_interval(MSG_LOCAL_POSITION_NED, cfg.telemetry_rate, retries=3, timeout=0.3)
        except LinkError as err:
            res = -1
            self._event("warn", f"LOCAL_POSITION_NED rate request: {err}")
        if res == MAV_RESULT_ACCEPTED:
            self._event("info", f"LOCAL_POSITION_NED requested at {cfg.telemetry_rate:g} Hz")
        else:
            self._event("warn", f"LOCAL_POSITION_NED rate request refused (MAV_RESULT {res})")

    def _install_signals(self) -> None:
        def handler(signum: int, _frame: FrameType | None) -> None:
            self._stop_reason = signal.Signals(signum).name

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    # ------------------------------------------------------------------ events and status

    def _event(self, level: str, text: str, t: float | None = None) -> None:
        ev = Event(self._last_t if t is None else t, level, text)
        self._emit(ev)

    def _emit(self, ev: Event) -> None:
        self._recorder.write("/guard/event", ev.to_json())
        if ev.level in ("warn", "error"):
            print(f"safesec guard: {ev.level}: {ev.text}", file=sys.stderr, flush=True)

    def _poll_side_events(self) -> None:
        assert self._ai is not None and self._link is not None
        for level, text in self._ai.pop_events():
            self._event(level, text)
        for reason in self._ai.fault_counts():
            if reason not in self._ai_fault_seen:
                self._ai_fault_seen.add(reason)
                self._event("warn", f"AI link: dropped a setpoint ({reason}); counting")
        st = self._link.status()
        lost = st is None or self._clock() - st.received > self.cfg.heartbeat_timeout
        if lost != self._vehicle_lost:
            self._vehicle_lost = lost
            self._event(
                "error" if lost else "info",
                "vehicle heartbeat lost" if lost else "vehicle heartbeat back",
            )

    def _publish_status(self) -> None:
        assert self._ai is not None and self._core is not None
        st = self._link.status() if self._link is not None else None
        status = self._core.status()
        status.update(
            certificate_sha256=self.cert.sha256,
            certificate=self.cert.name,
            vehicle_id=self.cfg.vehicle_id,
            ai_faults=self._ai.fault_counts(),
            vehicle_mode=st.mode if st else None,
            vehicle_armed=st.armed if st else None,
        )
        self._ai.set_status(status)

    # ------------------------------------------------------------------ the flight

    def _fallback(self, x: np.ndarray) -> tuple[float, float]:
        u = self.cert.input_box.clip(self._K @ x)
        return float(u[0]), float(u[1])

    def _fly(self, s0: StateSample) -> int:
        cfg, core = self.cfg, self._core
        assert core is not None and self._link is not None and self._ai is not None
        link = self._link
        dt = self.cert.dt
        dt_ms = round(dt * 1000)
        limit = cfg.max_steps
        if cfg.seconds is not None:
            by_time = max(1, round(cfg.seconds / dt))
            limit = by_time if limit is None else min(limit, by_time)
        clock = "lockstep" if cfg.lockstep else "real time"
        self._event(
            "info",
            f"guard started: certificate {self.cert.name} ({self.cert.sha256[:12]}), vehicle {link.target}, {clock}",
        )
        self._emit(core.to_mode(GuardMode.STREAMING, self._last_t, "streaming fallback setpoints"))
        start = self._clock()
        target_ms = s0.time_boot_ms
        last_sample = s0
        used_seq = s0.seq - 1  # s0 itself counts as fresh for the first step
        prestream = max(1, round(PRESTREAM_S / dt))
        streamed = 0
        next_engage_try = prestream
        stale_run = 0
        exit_code = 0
        first = True
        while self._stop_reason is None:
            # ---- this step's state: a new one, or None (stale)
            if cfg.lockstep:
                sample = s0 if first else link.wait_state(used_seq, LOCKSTEP_STALE_S, last_sample.time_boot_ms)
            else:
                # Steps follow the vehicle's clock: step k uses the state stamped
                # tbm0 + k dt, due at its predicted arrival; late by more than the
                # telemetry timeout, the step is stale.
                if first:
                    sample = link.newest_state() or s0
                    target_ms = sample.time_boot_ms
                else:
                    target_ms += dt_ms
                    due = last_sample.received + (target_ms - last_sample.time_boot_ms) / 1000.0
                    until = due + cfg.telemetry_timeout
                    send_at = self._send_at(target_ms / 1000.0) if core.mode is GuardMode.ENGAGED else None
                    if send_at is not None:  # the send stays on time: a later state makes the step stale
                        until = min(until, send_at - DECIDE_BUDGET_S)
                    sample = link.wait_state_at(target_ms, max(0.0, until - self._clock()))
                    if sample is not None and sample.time_boot_ms - target_ms >= dt_ms // 2:
                        target_ms = sample.time_boot_ms  # the stream jumped (or we were late)
            tick = self._clock()
            first = False
            if sample is not None:
                last_sample, used_seq = sample, sample.seq
                self._last_t = sample.time_boot_ms / 1000.0
                stale_run = 0
            else:
                stale_run += 1
            self._poll_side_events()

            # ---- by guard mode
            if core.mode is GuardMode.STREAMING:
                engaged = False
                if cfg.arm:
                    if self._clock() - start > cfg.engage_timeout:
                        self._event("error", f"could not engage within {cfg.engage_timeout:g} s")
                        exit_code = 2
                        break
                    streamed += 1
                    waiting = cfg.wait_ai > 0 and not self._ai.ready and self._clock() - start < cfg.wait_ai
                    if waiting and cfg.lockstep:
                        # every streamed setpoint advances the lockstep clock: while the AI is not up
                        # yet, stream at the wall-clock period instead of as fast as the sim answers
                        time.sleep(dt)
                    if sample is not None and streamed >= next_engage_try and not waiting:
                        engaged = self._engage_with_arm(sample, tick)
                        if core.mode is GuardMode.STOPPED:
                            exit_code = 2
                            break
                        if self._anchor_ms is not None:  # the steps restart at the state after arming
                            target_ms, self._anchor_ms = self._anchor_ms, None
                        next_engage_try = streamed + max(1, round(0.5 / dt))
                else:
                    st = link.status()
                    if sample is not None and st is not None and st.armed and st.offboard:
                        if not self._engage(sample, tick):
                            exit_code = 2
                            break
                        engaged = True
                if not engaged:  # stream the fallback; answers the state in lockstep
                    self._send(last_sample.time_boot_ms, self._fallback(last_sample.x))
            elif core.mode is GuardMode.ENGAGED:
                self._check_vehicle_mode()
                if core.mode is GuardMode.ENGAGED:
                    tbm = sample.time_boot_ms if sample is not None else last_sample.time_boot_ms + stale_run * dt_ms
                    self._engaged_step(sample, tick, tbm / 1000.0, tbm)
            if core.mode is GuardMode.HOLDING:  # keep the stream alive, claim nothing
                self._send(last_sample.time_boot_ms, self._fallback(last_sample.x))
            self._publish_status()
            if limit is not None and core.k >= limit:
                self._stop_reason = f"end of flight ({core.k} steps)"
        self._finish(self._stop_reason or "stopped")
        return exit_code

    # ------------------------------------------------------------------ engagement

    def _keepalive(self, u: tuple[float, float] | None = None) -> Callable[[], None] | None:
        """Re-send a setpoint between command retries (real time only: in lockstep the sim's clock
        stands still until the next setpoint, and an extra one would advance it)."""
        if self.cfg.lockstep:
            return None
        link = self._link
        assert link is not None

        def again() -> None:
            s = link.newest_state()
            if s is None:
                return
            self._send(s.time_boot_ms, u if u is not None else self._fallback(s.x))

        return again

    def _engage_with_arm(self, sample: StateSample, tick: float) -> bool:
        """OFFBOARD (retried later if refused), then step 0 on the held x0, then arm.

        Called before anything answers ``sample``: in lockstep the sim waits (its clock stands
        still) while the commands are exchanged, then step 0's setpoint starts the first period.
        """
        link, core = self._link, self._core
        assert link is not None and core is not None
        st = link.status()
        if st is None or not st.offboard:
            try:
                res = link.set_offboard(retries=3, timeout=0.3, between=self._keepalive())
            except LinkError as err:
                self._event("warn", f"{err}; streaming and retrying")
                return False
            if res != MAV_RESULT_ACCEPTED:
                self._event("warn", f"OFFBOARD refused (MAV_RESULT {res}); streaming and retrying")
                return False
            self._event("info", "OFFBOARD accepted")
        if not self._engage(sample, tick, send=False):
            return False
        out = self._decide(sample, tick, sample.time_boot_ms / 1000.0)
        u = (float(out.u[0]), float(out.u[1]))
        try:
            res = link.arm(retries=5, timeout=0.3, between=self._keepalive(u))
        except LinkError as err:
            res = -1
            self._event("error", str(err))
        if res != MAV_RESULT_ACCEPTED:
            self._event("error", f"arming refused (MAV_RESULT {res}): not flying")
            self._emit(core.to_mode(GuardMode.STOPPED, self._last_t, "arming refused"))
            return False
        self._engaged_at = self._clock()
        self._event("info", "armed: the guard is in control")
        self._anchor_ms = self._arm_anchor_ms()
        self._send_and_record(out, sample.time_boot_ms, None)
        return True

    def _arm_anchor_ms(self) -> int | None:
        """With an offset, the step schedule after arming: the vehicle held still at x0 = x~(0)
        and started flying u(0) (sent before the arm command) when it armed, at about vehicle time
        (ack arrival) + lead. Step k >= 1 then uses the state stamped nearest to that + k dt - delta,
        so that its application instant is the arming instant + k dt (returned: that stamp - dt)."""
        if self._offset is None or self._link is None:
            return None
        off = self._link.clock_offset()
        if off is None:
            return None
        armed_at = self._clock() - off + self._offset.lead
        half_sample_ms = 500.0 / self.cfg.telemetry_rate if self.cfg.telemetry_rate > 0 else 0.0
        return round((armed_at - self._offset.delta) * 1000.0 - half_sample_ms)

    def _engage(self, s: StateSample, tick: float, send: bool = True) -> bool:
        """Reset the Supervisor on the engagement state; False (and STOPPED) if x0 is refused."""
        core = self._core
        assert core is not None
        t = s.time_boot_ms / 1000.0
        u_flying = None if self._offset is None or self._u_sent is None else np.asarray(self._u_sent)
        if not send:
            u_flying = None  # --arm: the vehicle is disarmed, held at x0
        try:
            for ev in core.engage(t, s.x, u_flying):
                self._emit(ev)
        except ValueError as err:
            self._event("error", f"engagement refused: {err}", t)
            self._emit(core.to_mode(GuardMode.STOPPED, t, "initial state outside X0"))
            return False
        self._engaged_at = self._clock()
        if send:
            self._engaged_step(s, tick, t, s.time_boot_ms)
        return True

    def _check_vehicle_mode(self) -> None:
        """A heartbeat newer than the engagement that shows the vehicle out of armed OFFBOARD
        means the guard no longer flies it (failsafe, operator): stop claiming anything."""
        link, core = self._link, self._core
        assert link is not None and core is not None
        st = link.status()
        if st is None or st.received <= self._engaged_at:
            return
        if not (st.armed and st.offboard):
            arm = "armed" if st.armed else "disarmed"
            why = f"vehicle left armed OFFBOARD (now {st.mode}, {arm})"
            self._emit(core.to_mode(GuardMode.HOLDING, self._last_t, why))
            self._event("error", "the guard no longer controls the vehicle; guarantee not claimed")

    # ------------------------------------------------------------------ one engaged step

    _pending_arrival: float | None = None
    _pending_rtt: float | None = None
    _published = 0.0

    def _send_at(self, t: float) -> float | None:
        """Local time to send the setpoint of the step at vehicle time ``t`` (None: at once)."""
        if self._offset is None or self._link is None:
            return None
        off = self._link.clock_offset()
        return None if off is None else self._offset.send_time(t, off)

    def _send(self, tbm: int, u: tuple[float, float]) -> None:
        assert self._link is not None
        self._link.send_setpoint(tbm, u[0], u[1], self._hold_z)
        self._u_sent = u

    def _decide(self, sample: StateSample | None, tick: float, t: float, send_at: float | None = None) -> Any:
        core, ai = self._core, self._ai
        assert core is not None and ai is not None
        if sample is not None:
            k = core.k
            ai.open_step(k)
            x_dec = core.decision_state(sample.x)  # x~(k) with an offset, else x(t_k)
            t_dec = t if self._offset is None else t + self._offset.delta
            self._published = time.perf_counter()
            ai.publish_state(k, t_dec, x_dec)
            deadline = tick + self.cfg.deadline_fraction * self.cert.dt
            if self.cfg.lockstep:
                # Simulated time stands still while the guard waits: give the AI its period on the
                # simulated clock, i.e. up to LOCKSTEP_AI_S of wall time, so that a lockstep flight is
                # deterministic on a loaded machine (a late answer still falls back).
                deadline = tick + max(self.cfg.deadline_fraction * self.cert.dt, LOCKSTEP_AI_S)
            if send_at is not None:  # the AI's deadline is inside the offset
                deadline = min(deadline, send_at - DECIDE_BUDGET_S)
            proposal = ai.wait_setpoint(k, deadline, self._clock)
        else:
            proposal = Proposal(None, "telemetry_stale")
        if proposal.reason != self._last_ai_reason and sample is not None:
            if proposal.reason == "ok":
                self._event("info", f"AI link ok again at step {core.k}", t)
            elif self._last_ai_reason == "ok":
                self._event("warn", f"AI link: {proposal.reason} at step {core.k}: fallback", t)
            self._last_ai_reason = proposal.reason
        self._pending_arrival = proposal.arrival
        self._pending_rtt = None if proposal.arrival is None else (proposal.arrival - self._published) * 1e6
        out = core.step(t, None if sample is None else sample.x, proposal)
        for ev in out.events:
            self._emit(ev)
        return out

    def _engaged_step(self, sample: StateSample | None, tick: float, t: float, tbm: int) -> None:
        send_at = self._send_at(t)
        out = self._decide(sample, tick, t, send_at)
        self._send_and_record(out, tbm, self._pending_arrival, send_at)
        if out.hold:
            self._command_hold("telemetry stale")

    def _send_and_record(self, out: Any, tbm: int, arrival: float | None, send_at: float | None = None) -> None:
        link, ai = self._link, self._ai
        assert link is not None and ai is not None
        ready = time.perf_counter()
        if send_at is not None:  # the vehicle applies it at its scheduled instant
            left = send_at - self._clock()
            if left > 0.0:
                time.sleep(left)
        self._send(tbm, (float(out.u[0]), float(out.u[1])))
        sent = time.perf_counter()
        rec = out.record
        rec["t"] = tbm / 1000.0
        rec["time_boot_ms"] = int(tbm)
        rec["latency_us"] = None if arrival is None else (sent - arrival) * 1e6
        rec["latency_ready_us"] = None if arrival is None else (ready - arrival) * 1e6
        rec["send_lag_us"] = None if send_at is None else (self._clock() - send_at) * 1e6
        rec["ai_rtt_us"] = self._pending_rtt
        self._recorder.write("/guard/step", rec)
        ai.publish_decision(rec)

    # ------------------------------------------------------------------ stopping

    def _command_hold(self, why: str) -> None:
        link = self._link
        assert link is not None
        try:
            res = link.set_hold(retries=3, timeout=0.3, between=self._keepalive())
            level = "info" if res == MAV_RESULT_ACCEPTED else "error"
            self._event(level, f"Hold (AUTO.LOITER) commanded ({why}): MAV_RESULT {res}")
        except LinkError as err:
            self._event("error", f"Hold (AUTO.LOITER) not acknowledged ({why}): {err}")

    def _finish(self, why: str) -> None:
        core = self._core
        assert core is not None
        st = self._link.status() if self._link is not None else None
        if core.mode is GuardMode.ENGAGED or (
            core.mode is GuardMode.STREAMING and st is not None and st.offboard and self.cfg.arm
        ):
            self._command_hold(why)
        verdicts = ", ".join(f"{k} {v}" for k, v in sorted(core.verdicts.items())) or "none"
        faults = self._ai.fault_counts() if self._ai is not None else {}
        self._event(
            "info",
            f"stopping ({why}): {core.k} steps; verdicts: {verdicts}; "
            f"AI link drops: {faults or 'none'}; faults: {dict(core.faults) or 'none'}; "
            f"guarantee {'held' if core.guarantee else 'VOID'}",
        )
        if core.mode is not GuardMode.STOPPED:
            self._emit(core.to_mode(GuardMode.STOPPED, self._last_t, why))

    def _shutdown(self) -> None:
        try:
            self._recorder.close()
        finally:
            if self._ai is not None:
                self._ai.close()
            if self._link is not None:
                self._link.close()
