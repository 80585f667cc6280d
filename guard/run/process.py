"""The guard process: one flight between an AI (zenoh) and a vehicle (MAVLink), over injected links.

This module only wires the parts; the links are given (:mod:`guard.ports` protocols: the real ones
are opened by :mod:`guard.run.cli`, tests pass in-memory fakes). One engaged step, in the order it
happens, all in :meth:`GuardProcess._engaged_step`:

    state     StateSchedule.next()            the newest LOCAL_POSITION_NED for step k (guard/schedule.py)
    publish   ai.publish_state(k, t, x~)      <ns>/state: the state the step is decided on
    proposal  ai.wait_setpoint(k, deadline)   <ns>/ai/setpoint of step k, or why not
    decide    core.step(t, x, proposal)       the checks of the measured state, then Supervisor.step
                                              (guard/core.py -> guard/supervisor.py -> guard/op.py)
    send      ProcessSender (guard/sender.py) SET_POSITION_TARGET_LOCAL_NED at its scheduled instant, packed
                                              and signed here, written by a SCHED_FIFO worker process
                                              (guard/send_worker.py; a thread for TCP) in real time with
                                              an offset; else inline;
                                              type_mask 3387 (x/y accel, z held), or 3135 (x/y/z accel)
                                              with a 3-axis certificate (guard/axes.py)
    applied   vehicle.wait_applied(...)       POSITION_TARGET_LOCAL_NED: when the vehicle applied it; an
                                              error beyond --timing-bound-ms voids the guarantee
    record    step_record(outcome, timeline)  /guard/step (MCAP), its public part to <ns>/guard/decision;
                                              timeline stamped/received/published/proposal/decided/
                                              sent/applied

Engagement as PX4 requires. Disarmed, a PX4 vehicle (and the sim) holds still, so x0 is the state
at arming: the guard streams fallback setpoints, asks for OFFBOARD (retrying a refusal), then runs
step 0 on the held x0 and arms, so that the first period the vehicle flies is already supervised.
Without ``--arm`` the operator arms and switches to OFFBOARD; the guard streams fallback
setpoints meanwhile and engages on the first heartbeat that shows both.

Clocks: see :mod:`guard.decide.timing`. Recorded times ``t`` are the vehicle's clock
(time_boot_ms / 1000). With an application offset the state is published with t = t_k + delta.

Exit: :meth:`GuardProcess.stop` (SIGINT/SIGTERM) or the end of ``--max-steps``/``--seconds`` ->
command Hold (never RTL: it flies back to the start and gives the secret away), exit 0.
"""

from __future__ import annotations

import gc
import math
import sys
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from certificates.errors import LinkError
from certificates.format import Certificate
from certificates.verify import certified_mismatch
from guard.decide.apply_bound import application_bound
from guard.decide.lag import (
    accel_from_attitude,
    arm_elapsed,
    tracker_error_bound,
    tracker_error_bounds,
)
from guard.decide.robust import SupervisorSetup
from guard.decide.step import GuardCore, GuardMode, StepOutcome
from guard.decide.timing import ApplyOffset, TimingBound, ai_deadline
from guard.log.records import Timeline, public_decision, step_record
from guard.ports import AiPort, Event, Proposal, RecorderPort, StateSample, VehiclePort
from guard.run.config import GuardConfig
from guard.vehicle.awake import KeepAwake, cpuidle_driver
from guard.vehicle.schedule import StateSchedule
from guard.vehicle.sender import (
    FIFO_PRIORITY,
    PROCESS_PRIORITY,
    ProcessSender,
    Sender,
    SendJob,
    open_sender,
    raise_process_priority,
)

__all__ = ["APPLY_WAIT_S", "MAV_RESULT_ACCEPTED", "MSG_LOCAL_POSITION_NED", "PRESTREAM_S", "GuardProcess"]

MAV_RESULT_ACCEPTED = 0
MSG_LOCAL_POSITION_NED = 32
#: Seconds of fallback setpoints streamed before OFFBOARD is requested (PX4 wants a live stream).
PRESTREAM_S = 1.0
#: Real time: after a send, wait this long (s) for the vehicle's POSITION_TARGET_LOCAL_NED that
#: reports when it applied the setpoint (the step record carries the application error).
APPLY_WAIT_S = 0.015
#: Arming takes effect at the start of the vehicle's control tick that handles the command (the
#: sim: its 10 ms physics tick; the ack goes out in that tick): on average half a tick before the
#: ack's send instant, which is what the clock offset maps the ack's arrival to.
ARM_LEAD_S = -0.005
#: A measured a: wait at most this long (s) for the ATTITUDE of the state's instant, which PX4 and the
#: sim stream just after its LOCAL_POSITION_NED (a step without it is not covered).
ATTITUDE_WAIT = 0.003
#: Before arming: wait this long (s) for the vehicle's report that it holds u(0).
PRELOAD_WAIT_S = 1.0
#: After arming: wait this long (s) for the state the arming instant is measured from.
ARM_MEASURE_WAIT_S = 1.0
#: Below this |u(0)| (m/s^2) the arming instant is not measured from the velocity (and matters little).
ARM_MEASURE_MIN_U = 0.1
#: Before arming, with no application report: wait at most this long (s) for the vehicle's first
#: TIMESYNC answer (the link bound needs one).
TIMESYNC_WAIT_S = 0.5
#: Per-step timing sources (the ``timing_source`` of a step record): the vehicle reported the
#: application instant; it was bounded from the link (TIMESYNC, send window, controller period);
#: neither (the step is not covered: its timing was not checked).
TIMING_SOURCES = ("reported", "link_bound", "unbounded")
#: The application instant is reported in whole ms: a measured error is beyond the timing bound
#: only if it exceeds eps by more than this rounding (ms).
APPLY_RESOLUTION_MS = 0.5


class GuardProcess:
    """One guard flight over the given links; :meth:`run` returns the exit code (0: clean stop).

    ``s0`` is the vehicle's state at start-up (already checked to lie in X0 by the caller);
    ``clock`` is the local monotonic clock of the link's receive times, ``perf`` the counter of the
    AI link's arrival stamps, ``sleep`` how the process waits for a scheduled send.
    """

    def __init__(
        self,
        cfg: GuardConfig,
        cert: Certificate,
        setup: SupervisorSetup,
        vehicle: VehiclePort,
        ai: AiPort,
        recorder: RecorderPort,
        s0: StateSample,
        *,
        offset: ApplyOffset | None = None,
        timing: TimingBound | None = None,
        clock: Callable[[], float] = time.monotonic,
        perf: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.cfg, self.cert = cfg, cert
        self.sup = setup.sup
        self.sup.deadman_defer = True  # settled after each send (_engaged_step)
        self.vehicle, self.ai, self.recorder = vehicle, ai, recorder
        self.core = GuardCore(
            setup.sup,
            cfg.stale_steps,
            cfg.outside_steps,
            levels=setup.levels,
            offset=offset,
            safe_H=cert.H,
            timing=timing,
        )
        self.core.use_lag(cert, cfg.accel_estimate)  # a response-lag certificate: a from the inputs decided
        self._offset, self._timing = offset, timing
        # a budget's application delay: applied up to this late is the certified model (guard.decide.step)
        mm = cert.raw.get("mismatch") if isinstance(cert.raw, dict) else None
        self._budget_delay = float(mm.get("delay", 0.0)) if isinstance(mm, dict) else 0.0
        self.core.budget_delay = self._budget_delay
        self._sender: Sender | ProcessSender | None = None
        self._awake: KeepAwake | None = None
        self._applied_ms = -1  # the newest application report used
        #: does the vehicle report the application instant (its POSITION_TARGET_LOCAL_NED carries our
        #: own type_mask)? None: not known yet; False: PX4's controller report, or none: never wait for one
        self._reports_application: bool | None = None
        self._s1: float | None = None  # step 1's application instant (vehicle s), measured at arming
        self._perf_minus_clock = perf() - clock()
        self._clock, self._perf, self._sleep = clock, perf, sleep
        self._s0 = s0
        self._hold_z = cfg.hold_z if cfg.hold_z is not None else s0.z
        self._last_t = s0.time_boot_ms / 1000.0
        self._stop_reason: str | None = None
        self._last_ai_reason = "ok"
        self._ai_fault_seen: set[str] = set()
        self._vehicle_lost = False
        self._engaged_at = 0.0
        self._u_sent: tuple[float, ...] | None = None  # the input the vehicle flies (last sent)
        self._deadman_warned = False
        self.schedule = StateSchedule(
            vehicle, s0, cert.dt, lockstep=cfg.lockstep, telemetry_timeout=cfg.telemetry_timeout, clock=clock
        )

    def stop(self, reason: str) -> None:
        """End the flight at the next step (a signal handler may call this)."""
        self._stop_reason = reason

    # ------------------------------------------------------------------ the flight

    def run(self) -> int:
        cfg, core = self.cfg, self.core
        self._request_telemetry_rate()
        clock_name = "lockstep" if cfg.lockstep else "real time"
        self._event(
            "info",
            f"guard started: certificate {self.cert.name} ({self.cert.sha256[:12]}), "
            f"vehicle {self.vehicle.target}, {clock_name}",
        )
        if cfg.insecure:
            self._event("warn", "--insecure: MAVLink unsigned, zenoh open: anyone on the network may interfere")
        self._emit(core.to_mode(GuardMode.STREAMING, self._last_t, "streaming fallback setpoints"))
        limit = cfg.max_steps
        if cfg.seconds is not None:
            by_time = max(1, round(cfg.seconds / self.cert.dt))
            limit = by_time if limit is None else min(limit, by_time)
        if self._offset is not None:
            gc.collect()
            gc.freeze()  # start-up objects out of the collector's way: shorter GIL-holding collections
            why = raise_process_priority() if cfg.realtime_priority else "not requested"
            if why is None:
                self._event("info", f"guard threads: SCHED_FIFO {PROCESS_PRIORITY}")
            else:
                self._event("warn", f"guard threads without real-time priority: {why}")
            self._awake = KeepAwake(cfg.keep_awake)
            self._event("info" if cfg.keep_awake != "off" else "warn", self._awake.status
                        + ("; on this machine an idle CPU halts whatever PM QoS asks: --keep-awake spin keeps it "
                           "from halting" if cfg.keep_awake == "qos" and cpuidle_driver() == "none" else ""))
            self._open_sender()
        if self._timing is not None:
            self._event("info", f"application timing bound eps = {self._timing.eps * 1e3:g} ms folded into acceptance"
                                + ("" if self._budget_delay <= 0 else "; an application up to "
                                   f"{self._budget_delay * 1e3:g} ms late is the certificate's budgeted delay"))
        if core.lag is not None and core.accel_source == "attitude":
            drift = tracker_error_bound(self.cert)
            why = ("" if self.cfg.accel_estimate != "auto" or drift is None else
                   f" (auto: over the budget the model's a_hat may drift {drift:.3g} m/s^2, beyond the certified "
                   f"{core.attitude_tolerance:g})")
            self._event("info", f"response-lag certificate (tau {core.lag.tau:g} s): the achieved acceleration "
                                "measured from ATTITUDE (horizontal; the vertical axis on the model only), carried "
                                f"to each state's stamp through the model; residuals checked against the budget{why}")
        elif core.lag is not None:
            self._event("info", f"response-lag certificate (tau {core.lag.tau:g} s): the achieved acceleration "
                                "from the guard's own inputs, cross-checked against ATTITUDE within "
                                f"{core.attitude_tolerance:g} m/s^2 (horizontal; the vertical axis on the model only)")
            drift = tracker_error_bound(self.cert)
            if drift is not None and drift > core.attitude_tolerance:
                self._event("warn", "at the budget's extremes (tau_range, delay, process_w on a) the model's a_hat "
                                    f"may drift up to {drift:.3g} m/s^2 from the truth, beyond the certified "
                                    f"{core.attitude_tolerance:g}: such steps are not covered (attitude_mismatch); "
                                    "--accel-estimate attitude measures a instead")
        if core.lag is not None:
            self._warn_vertical_drift()
        self._start = self._clock()
        self._streamed = 0
        self._next_engage_try = max(1, round(PRESTREAM_S / self.cert.dt))
        exit_code = 0
        held = 0  # periods streamed in HOLDING: they count toward --max-steps / --seconds too
        while self._stop_reason is None:
            sample = self.schedule.next(self._send_at_if_engaged)
            tick = self._clock()
            if sample is not None:
                self._last_t = sample.time_boot_ms / 1000.0
            self._poll_side_events()
            if core.mode is GuardMode.STREAMING:
                if not self._streaming_step(sample, tick):
                    exit_code = 2
                    break
            elif core.mode is GuardMode.ENGAGED:
                self._check_vehicle_mode()
                if core.mode is GuardMode.ENGAGED:
                    self._engaged_step(sample, tick, self.schedule.tbm)
            if core.mode is GuardMode.HOLDING:  # keep the stream alive, claim nothing
                self._send_fallback(self.schedule.last)
                held += 1
            self._publish_status()
            if limit is not None and core.k + held >= limit:
                self._stop_reason = f"end of flight ({core.k} steps" + (f", {held} holding)" if held else ")")
        self._finish(self._stop_reason or "stopped")
        return exit_code

    def _warn_vertical_drift(self) -> None:
        """A 3-axis lag certificate: a_d always rests on the model (ATTITUDE shows no thrust); say so
        when the budget's extremes may take it beyond the certified estimate error of a_d. The core's
        running bound (:class:`guard.decide.lag.AccelWatch`) then names each step it does not cover."""
        bounds = tracker_error_bounds(self.cert)
        mm = certified_mismatch(self.cert)
        if bounds is None or len(bounds) < 3 or mm is None or len(mm.estimate_e) < 9:
            return
        est = mm.estimate_e
        if bounds[2] > float(est[8]):
            self._event("warn", "the vertical achieved acceleration a_d rests on the model alone (ATTITUDE shows no "
                                f"thrust): at the budget's extremes it may drift up to {bounds[2]:.3g} m/s^2 from the "
                                f"truth, beyond the certified {float(est[8]):g}; a step is covered only while the "
                                "running bound of its error from the inputs flown stays within it (else accel_bound)")

    # ------------------------------------------------------------------ before engagement

    def _streaming_step(self, sample: StateSample | None, tick: float) -> bool:
        """Stream the fallback and engage when it is time. False: give up (exit 2)."""
        cfg, core = self.cfg, self.core
        engaged = False
        if cfg.arm:
            if self._clock() - self._start > cfg.engage_timeout:
                self._event("error", f"could not engage within {cfg.engage_timeout:g} s")
                return False
            self._streamed += 1
            waiting = cfg.wait_ai > 0 and not self.ai.ready and self._clock() - self._start < cfg.wait_ai
            if waiting and cfg.lockstep:
                # every streamed setpoint advances the lockstep clock: while the AI is not up
                # yet, stream at the wall-clock period instead of as fast as the sim answers
                self._sleep(self.cert.dt)
            if sample is not None and self._streamed >= self._next_engage_try and not waiting:
                engaged = self._engage_with_arm(sample, tick)
                if core.mode is GuardMode.STOPPED:
                    return False
                self._next_engage_try = self._streamed + max(1, round(0.5 / self.cert.dt))
        else:
            st = self.vehicle.status()
            if sample is not None and st is not None and st.armed and st.offboard:
                if not self._engage(sample, tick):
                    return False
                engaged = True
        if not engaged:  # stream the fallback; answers the state in lockstep
            self._send_fallback(self.schedule.last)
            if self._offset is not None:  # real time: the link bound is ready when the steps start
                self.vehicle.timesync()
        return True

    def _engage_with_arm(self, sample: StateSample, tick: float) -> bool:
        """OFFBOARD (retried later if refused), then step 0 on the held x0, then arm.

        Called before anything answers ``sample``: in lockstep the sim waits (its clock stands
        still) while the commands are exchanged, then step 0's setpoint starts the first period.
        """
        vehicle, core = self.vehicle, self.core
        st = vehicle.status()
        if st is None or not st.offboard:
            try:
                res = vehicle.set_offboard(retries=3, timeout=0.3, between=self._keepalive())
            except LinkError as err:
                self._event("warn", f"{err}; streaming and retrying")
                return False
            if res != MAV_RESULT_ACCEPTED:
                self._event("warn", f"OFFBOARD refused (MAV_RESULT {res}); streaming and retrying")
                return False
            self._event("info", "OFFBOARD accepted")
        if not self._engage(sample, tick, send=False):
            return False
        t = sample.time_boot_ms / 1000.0
        out, tl = self._decide(sample, tick, t, sample.time_boot_ms, None)
        u = tuple(float(v) for v in out.u)
        if self._offset is not None:  # real time: the vehicle holds u(0) when it arms
            self._preload(sample, u)
        try:
            res = vehicle.arm(retries=5, timeout=0.3, between=self._keepalive(u))
        except LinkError as err:
            res = -1
            self._event("error", str(err))
        if res != MAV_RESULT_ACCEPTED:
            self._event("error", f"arming refused (MAV_RESULT {res}): not flying")
            self._emit(core.to_mode(GuardMode.STOPPED, self._last_t, "arming refused"))
            return False
        self._engaged_at = self._clock()
        self._event("info", "armed: the guard is in control")
        anchor = self._arm_anchor_ms(sample, u)
        self._send_and_record(out, replace(tl, after_arming=True), None)
        if anchor is not None:  # the steps restart at the state after arming
            self.schedule.restart_at(anchor)
        return True

    def _preload(self, sample: StateSample, u: tuple[float, ...]) -> None:
        """Real time, before arming: send u(0) and wait for the vehicle's report that it holds it
        (POSITION_TARGET_LOCAL_NED), so that it flies u(0) from the arming instant on, not the
        streamed fallback (a vehicle may date arming from the start of the control tick that
        handles it). Lockstep does not need it: the sim's clock stands still until step 0.

        This is also where the guard learns whether the vehicle reports the application instant:
        a report with our own type_mask does; a controller report (PX4: another type_mask) stamped
        after the send, and none of ours, says it does not, and the guard stops waiting at once
        (:mod:`guard.decide.apply_bound`). Either way it starts TIMESYNC for the link bound."""
        off = self.vehicle.clock_offset()
        after = -1 if off is None else round((self._clock() - off) * 1000.0) - 50
        sent_ms = None if off is None else round((self._clock() - off) * 1000.0)
        self.vehicle.timesync()
        self._send(sample.time_boot_ms, u)
        want = tuple(np.float32(v) for v in u)
        end = self._clock() + PRELOAD_WAIT_S
        while self._clock() < end:
            rep = self.vehicle.wait_applied(after, min(0.05, max(0.0, end - self._clock())))
            if rep is None:
                last = self.vehicle.last_controller_report_ms()
                if sent_ms is not None and last is not None and last > sent_ms:
                    self._no_application_reports(last)
                    break
                continue
            after = rep.time_boot_ms
            self._reports_application = True
            if tuple(np.float32(v) for v in rep.u) == want:
                return
        else:
            if not self._reports_application:
                self._no_application_reports(None)
        if self._reports_application:
            self._event("warn", "the vehicle did not report holding u(0) before arming")
            return
        end = self._clock() + TIMESYNC_WAIT_S
        while self.vehicle.link_timing() is None and self._clock() < end:
            self._sleep(0.01)
            self.vehicle.timesync()

    def _learn_reports(self) -> None:
        """Engaged without the preload (the operator armed): the vehicle reports the application
        instant if a report with our type_mask has come; if only controller reports have, it does not."""
        counts = self.vehicle.report_counts()
        if counts.get("application", 0) > 0:
            self._reports_application = True
        elif counts.get("controller", 0) > 0:
            self._no_application_reports(self.vehicle.last_controller_report_ms())

    def _no_application_reports(self, controller_ms: int | None) -> None:
        """The vehicle does not report when it applies a setpoint: bound it from the link."""
        self._reports_application = False
        what = "no report of the setpoint came"
        half = self.cfg.controller_period_ms / 2
        if controller_ms is not None:
            what = f"its POSITION_TARGET_LOCAL_NED is the controller's ({controller_ms} ms), not our type_mask"
        self._event(
            "info",
            f"the vehicle does not report the application instant ({what}): application timing bounded from "
            f"the link (TIMESYNC, send window, controller period {self.cfg.controller_period_ms:g} ms; setpoints "
            f"sent {half:g} ms earlier to centre it)",
        )

    def _arm_anchor_ms(self, s0: StateSample, u0: tuple[float, ...]) -> int | None:
        """With an offset, the step schedule after arming: the vehicle held still at x0 = x~(0)
        and started flying u(0) (sent before the arm command) when it armed. Step k >= 1 uses the
        state stamped nearest to (arming instant) + k dt - delta, so that its application instant is
        the arming instant + k dt (returned: that stamp - dt).

        The arming instant is measured, not assumed: held still at v0 and flying u(0) since t_arm,
        a state stamped t shows v = v0 + u(0) (t - t_arm), so t_arm = t - (v - v0) / u(0) on the
        axis with the larger |u(0)| (a lag certificate: from the attitude, :meth:`_arm_from_attitude`,
        else from the velocity under the lag). Without a usable measurement (|u(0)| tiny, no state) it is
        estimated as (ack arrival) + :data:`ARM_LEAD_S`."""
        if self._offset is None:
            return None
        off = self.vehicle.clock_offset()
        if off is None:
            return None
        armed_at = self._clock() - off + ARM_LEAD_S
        half_sample_ms = 500.0 / self.cfg.telemetry_rate if self.cfg.telemetry_rate > 0 else 0.0
        i = max(range(len(u0)), key=lambda j: (abs(u0[j]), -j))  # the largest |u0|, first on a tie
        if abs(u0[i]) >= ARM_MEASURE_MIN_U and self.core.lag is not None and i < 2:
            t_arm_att = self._arm_from_attitude(round((armed_at + 0.02) * 1000.0), u0[i], i)
            if t_arm_att is not None:
                self.core.lag_retime(t_arm_att)
                self._event("info", f"armed at vehicle time {t_arm_att:.4f} s (measured from the attitude)")
                self._s1 = t_arm_att + self.cert.dt
                return round((t_arm_att - self._offset.delta) * 1000.0)
        if abs(u0[i]) >= ARM_MEASURE_MIN_U:
            after = round((armed_at + 0.02) * 1000.0)
            s = self.vehicle.wait_state_at(after, ARM_MEASURE_WAIT_S)
            if s is not None:
                t = s.time_boot_ms / 1000.0
                dv = float(s.x[1 + 2 * i]) - float(s0.x[1 + 2 * i])
                if self.core.lag is None:
                    t_arm = t - dv / u0[i]
                else:  # under the lag from a = 0: dv = u0 (s - tau (1 - e^(-s/tau))), s = t - t_arm
                    elapsed = arm_elapsed(dv / u0[i], self.core.lag.tau)
                    t_arm = t - (math.inf if elapsed is None else elapsed)
                if t - 0.1 <= t_arm <= t:
                    self.core.lag_retime(t_arm)
                    self._event("info", f"armed at vehicle time {t_arm:.4f} s (measured from the velocity)")
                    self._s1 = t_arm + self.cert.dt
                    return round((t_arm - self._offset.delta) * 1000.0)
        self._event("warn", "arming instant not measured: estimated from the ack")
        self.core.lag_retime(armed_at)
        return round((armed_at - self._offset.delta) * 1000.0 - half_sample_ms)

    def _arm_from_attitude(self, after_ms: int, u0: float, i: int) -> float | None:
        """A lag certificate: the arming instant from the attitude (a velocity barely moves in the first
        tens of ms under the lag; the achieved acceleration does). At rest and flying u0 since t_arm,
        the ATTITUDE stamped t shows a = u0 (1 - e^(-(t - t_arm)/tau)) on axis i, so
        t_arm = t + tau ln(1 - a / u0). None without a usable ATTITUDE within the wait."""
        lag = self.core.lag
        assert lag is not None
        end = self._clock() + ARM_MEASURE_WAIT_S
        while self._clock() < end:
            att = self._attitude()
            if att is not None and att[0] * 1000.0 >= after_ms:
                a = accel_from_attitude(att[1], att[2], att[3])[i]
                r = a / u0
                if not (math.isfinite(r) and 0.0 < r < 1.0):
                    return None
                t_arm = att[0] + lag.tau * math.log1p(-r)
                return t_arm if att[0] - 0.1 <= t_arm <= att[0] else None
            self._sleep(0.002)
        return None

    def _engage(self, s: StateSample, tick: float, send: bool = True) -> bool:
        """Reset the Supervisor on the engagement state (Alg. 1, lines 1-4); False (and STOPPED)
        if x0 is refused. ``send``: run and send step 0 now (the operator armed already)."""
        core = self.core
        t = s.time_boot_ms / 1000.0
        u_flying = None if self._offset is None or self._u_sent is None else np.asarray(self._u_sent)
        a0 = None  # a lag certificate: a vehicle held still (disarmed, --arm) has a = 0
        if not send:
            u_flying = None  # --arm: the vehicle is disarmed, held at x0
        elif core.lag is not None:  # already flying (the operator armed it): a from its attitude
            a0 = self._attitude_accel()
        try:
            for ev in core.engage(t, s.x, u_flying, a0):
                self._emit(ev)
        except ValueError as err:
            self._event("error", f"engagement refused: {err}", t)
            self._emit(core.to_mode(GuardMode.STOPPED, t, "initial state outside X0"))
            return False
        self._engaged_at = self._clock()
        if send:
            self._engaged_step(s, tick, s.time_boot_ms)
        return True

    def _open_sender(self, thread_only: bool = False) -> None:
        """The sender of the scheduled setpoints: the send worker process where the vehicle link
        allows it (its own interpreter: no GIL to wait for at the instant), else the sender thread."""
        channel = None if thread_only else self.vehicle.timed_channel()
        self._sender, why = open_sender(
            self._send, self._clock, channel, realtime=self.cfg.realtime_priority, spin=self.cfg.send_spin_ms / 1e3
        )
        if why is not None:
            self._event("warn", f"{why}: sending from a thread of the guard")
        name = self._sender.name
        if self._sender.rt is None:
            self._event("info", f"{name}: SCHED_FIFO {FIFO_PRIORITY}")
        else:
            self._event("warn", f"{name} without real-time priority: {self._sender.rt}")

    def _keepalive(self, u: tuple[float, ...] | None = None) -> Callable[[], None] | None:
        """Re-send a setpoint between command retries (real time only: in lockstep the sim's clock
        stands still until the next setpoint, and an extra one would advance it)."""
        if self.cfg.lockstep:
            return None

        def again() -> None:
            s = self.vehicle.newest_state()
            if s is None:
                return
            if u is None:
                self._send_fallback(s)
            else:
                self._send(s.time_boot_ms, u)

        return again

    # ------------------------------------------------------------------ one engaged step

    def _engaged_step(self, sample: StateSample | None, tick: float, tbm: int) -> None:
        """One step of Algorithm 1 on the vehicle: decide, send on time, record."""
        send_at = self._send_at(tbm / 1000.0)
        out, tl = self._decide(sample, tick, tbm / 1000.0, tbm, send_at)
        self._send_and_record(out, tl, send_at)
        self.sup.settle_deadman()  # the fallback's dead-man count, once the setpoint is out
        if out.hold:
            self._command_hold(out.reason)

    def _decide(
        self, sample: StateSample | None, tick: float, t: float, tbm: int, send_at: float | None
    ) -> tuple[StepOutcome, Timeline]:
        """Publish the state, wait for the AI's proposal, and let the core decide."""
        core, ai = self.core, self.ai
        published: float | None = None
        if sample is not None:
            k = core.k
            ai.open_step(k)
            # x~(k) with an offset, else x(t_k); with a lag certificate a_hat(t) put in (measured from
            # the attitude with --accel-estimate attitude)
            attitude = self._attitude(t)
            core.observe_attitude(t, attitude)
            x_dec = core.decision_state(core.certificate_state(t, sample.x), self._tau(t))
            t_dec = t if self._offset is None else self._apply_instant(t)
            published = self._perf()
            ai.publish_state(k, t_dec, x_dec)
            deadline = ai_deadline(tick, self.cert.dt, self.cfg.deadline_fraction, self.cfg.lockstep, send_at)
            proposal = ai.wait_setpoint(k, deadline, self._clock)
            self._note_ai(proposal, t)
        else:
            proposal = Proposal(None, "telemetry_stale")
            attitude = None
        out = core.step(t, None if sample is None else sample.x, proposal, self._tau(t), attitude)
        for ev in out.events:
            self._emit(ev)
        received = None if sample is None else sample.received + self._perf_minus_clock
        off = None if self.cfg.lockstep else self.vehicle.clock_offset()
        stamped = None if off is None else tbm / 1000.0 + off + self._perf_minus_clock
        return out, Timeline(tbm, stamped, received, published=published, arrival=proposal.arrival)

    def _send_and_record(self, out: StepOutcome, tl: Timeline, send_at: float | None) -> None:
        """Send the step's input (at ``send_at``, local clock, if given), then record it once."""
        ready = self._perf()
        u = tuple(float(v) for v in out.u)
        if send_at is not None and self._sender is not None:  # the worker (or thread) sends it on time
            job = SendJob(send_at, tl.time_boot_ms, u)
            done: SendJob | None = None
            if isinstance(self._sender, ProcessSender):  # packed and signed now; the worker only writes it
                try:
                    job.packet, job.peer = self._pack(tl.time_boot_ms, u)
                except Exception as err:  # logged below, and sent inline
                    job.error = f"{type(err).__name__}: {err}"
            if job.error is None:
                self._sender.submit(job)
                done = self._sender.wait(max(0.0, send_at - self._clock()) + 1.0)
            if done is None or done.sent is None or done.error:
                name = self._sender.name
                why = job.error or (done.error if done is not None else None) or "timeout"
                self._event("error", f"{name}: setpoint not sent ({why})")
                self._send(tl.time_boot_ms, u)
                sent_local = self._clock()
                if self._sender.dead:  # e.g. the worker process was killed: go on from a thread
                    self._sender.close()
                    self._open_sender(thread_only=True)
            else:
                sent_local = done.sent
                self._u_sent = u
            sent = sent_local + self._perf_minus_clock
            lag: float | None = sent_local - send_at
        else:
            if send_at is not None:  # the vehicle applies it at its scheduled instant
                left = send_at - self._clock()
                if left > 0.0:
                    self._sleep(left)
            self._send(tl.time_boot_ms, u)
            sent = self._perf()
            sent_local = self._clock()
            lag = None if send_at is None else sent_local - send_at
        tl = replace(tl, ready=ready, sent=sent, send_lag=lag)
        if send_at is not None and self._offset is not None and not tl.after_arming:
            if self._reports_application is None:  # engaged without --arm: learn it from the link
                self._learn_reports()
            tl, late = self._application(out, tl, u, send_at, sent_local)
            if late is not None:
                out = replace(out, guarantee=False, covered=False, uncovered=out.uncovered or late)
        rec = step_record(out, tl)
        self.recorder.write("/guard/step", rec)
        self.ai.publish_decision(public_decision(rec))
        if send_at is not None and self._offset is not None:
            self.vehicle.timesync()  # one round trip per step keeps the link bound fresh

    def _application(
        self, out: StepOutcome, tl: Timeline, u: tuple[float, ...], send_at: float, sent_local: float
    ) -> tuple[Timeline, str | None]:
        """Measure, don't assume: when did the vehicle apply this setpoint? Where the vehicle reports
        it, the application error (reported instant - intended instant s_k, vehicle clock) goes into
        the record; where it does not (PX4), or this report is missing, it is bounded from the link
        (:func:`guard.decide.apply_bound.application_bound`). An error (or a bound) beyond the timing
        bound, or timing neither reported nor bounded, leaves the step uncovered. ``timing_source``
        says which one decided."""
        assert self._offset is not None
        intended_ms = self._apply_instant(tl.time_boot_ms / 1000.0) * 1e3
        eps = self._timing.eps if self._timing is not None else None
        if self._reports_application is not False:
            # the report of this setpoint: the first one after the previous report and after the
            # middle of the previous period (older ones answer earlier setpoints)
            after = max(self._applied_ms, round(intended_ms - 500.0 * self.cert.dt))
            rep = self.vehicle.wait_applied(after, APPLY_WAIT_S)
            if rep is None:
                self.core.faults["application_unreported"] += 1
            else:
                self._applied_ms = rep.time_boot_ms
                if tuple(np.float32(v) for v in rep.u) != tuple(np.float32(v) for v in u):
                    self.core.faults["application_unmatched"] += 1
                else:
                    return self._reported(out, tl, rep.time_boot_ms, intended_ms, eps)
        link = self.vehicle.link_timing()
        off = self.vehicle.clock_offset()
        if link is None or off is None:
            self.core.faults["application_unbounded"] += 1
            if eps is None:
                return replace(tl, timing_source="unbounded"), None
            text = f"step {out.k}: application timing neither reported nor bounded (no TIMESYNC answer)"
            for ev in self.core.void_timing(out.t, "application_unbounded", text):
                self._emit(ev)
            return replace(tl, timing_source="unbounded"), "timing_unbounded"
        # the send window in local time, the intended instant on the vehicle clock
        lo, hi = application_bound(send_at, sent_local, link, self.cfg.controller_period_ms / 1e3, intended_ms / 1e3)
        tl = replace(tl, timing_source="link_bound", apply_bound_ms=(lo * 1e3, hi * 1e3))
        self.core.note_application(lo, hi)
        if eps is not None and (lo < -eps or hi > eps + self._budget_delay):
            text = (
                f"step {out.k}: the application instant is bounded to [{lo * 1e3:+.2f}, {hi * 1e3:+.2f}] ms "
                f"off its instant (timing bound {eps * 1e3:g} ms{self._delay_text()}; from the link)"
            )
            for ev in self.core.void_timing(out.t, "beyond_timing_bound", text):
                self._emit(ev)
            return tl, "beyond_timing_bound"
        return tl, None

    def _reported(
        self, out: StepOutcome, tl: Timeline, rep_ms: int, intended_ms: float, eps: float | None
    ) -> tuple[Timeline, str | None]:
        """The vehicle reported the application instant ``rep_ms``: the measured error decides."""
        self.core.lag_retime(rep_ms / 1e3)  # a lag certificate: a_hat from the measured instant
        err_ms = rep_ms - intended_ms
        res = APPLY_RESOLUTION_MS
        self.core.note_application((err_ms - res) / 1e3, (err_ms + res) / 1e3)
        late: str | None = None
        off = self.vehicle.clock_offset()
        applied = None if off is None else rep_ms / 1e3 + off + self._perf_minus_clock
        if eps is not None and not (-eps * 1e3 - res <= err_ms <= (eps + self._budget_delay) * 1e3 + res):
            text = (
                f"step {out.k}: the vehicle applied the input {err_ms:+.1f} ms off its instant "
                f"(timing bound {eps * 1e3:g} ms{self._delay_text()})"
            )
            for ev in self.core.void_timing(out.t, "beyond_timing_bound", text):
                self._emit(ev)
            late = "beyond_timing_bound"
        return replace(tl, applied=applied, apply_error_ms=err_ms, timing_source="reported"), late

    def _delay_text(self) -> str:
        return "" if self._budget_delay <= 0 else f", after the budget's delay of {self._budget_delay * 1e3:g} ms"

    def _send_at_if_engaged(self, t: float) -> float | None:
        return self._send_at(t) if self.core.mode is GuardMode.ENGAGED else None

    def _send_at(self, t: float) -> float | None:
        """Local time to send the setpoint of the step at vehicle time ``t`` (None: at once)."""
        if self._offset is None:
            return None
        off = self.vehicle.clock_offset()
        if off is None:
            return None
        # where the application is bounded from the link, the setpoint waits up to a controller
        # period after its receipt: send half a period earlier, so that the bound is centred on s_k
        centre = self.cfg.controller_period_ms / 2e3 if self._reports_application is False else 0.0
        return self._apply_instant(t) - self._offset.lead - centre + off

    def _apply_instant(self, t: float) -> float:
        """The application instant s_k (vehicle clock, s) of the step whose state is stamped t:
        on the grid s_1 + j dt anchored at the measured arming instant if there is one (the step
        whose s_k is nearest t + delta), else t + delta."""
        assert self._offset is not None
        if self._s1 is None:
            return t + self._offset.delta
        dt = self.cert.dt
        return self._s1 + dt * round((t + self._offset.delta - self._s1) / dt)

    def _tau(self, t: float) -> float | None:
        """s_k - t: how far ahead of its measurement the step is decided (None: no offset/grid)."""
        if self._offset is None or self._s1 is None:
            return None
        tau = self._apply_instant(t) - t
        return tau if 0.0 <= tau < self.cert.dt else None

    def _send(self, tbm: int, u: tuple[float, ...]) -> None:
        """The setpoint of u: 2 axes (x/y accel, z held at the hold z), 3 axes (x/y/z accel)."""
        self.vehicle.send_setpoint(tbm, u[0], u[1], self._hold_z, a_d=u[2] if len(u) == 3 else None)
        self._u_sent = u

    def _pack(self, tbm: int, u: tuple[float, ...]) -> tuple[bytes, tuple[str, int] | None]:
        """The packet :meth:`_send` would send, for the send worker process to send at its instant."""
        return self.vehicle.pack_setpoint(tbm, u[0], u[1], self._hold_z, a_d=u[2] if len(u) == 3 else None)

    def _send_fallback(self, s: StateSample) -> None:
        """The certified fallback on a state, outside engaged steps (streaming, holding)."""
        u = self.sup.fallback(self.core.certificate_state(s.time_boot_ms / 1000.0, s.x))
        self._send(s.time_boot_ms, tuple(float(v) for v in u))

    def _attitude(self, t: float | None = None) -> tuple[float, float, float, float] | None:
        """The newest ATTITUDE (time s, roll, pitch, yaw) for a lag certificate's cross-check; with
        ``t``, the newest stamped at or before the state's instant t (vehicle s)."""
        if self.core.lag is None:
            return None
        at = getattr(self.vehicle, "attitude_at", None)
        if t is None or at is None:
            msg = self.vehicle.latest("ATTITUDE")
        else:  # measured a: the ATTITUDE of the state's own instant (it follows the state on the link)
            wait = ATTITUDE_WAIT if self.core.accel_source == "attitude" else 0.0
            msg = at(round(t * 1000.0), wait) if wait > 0.0 else at(round(t * 1000.0))
        if msg is None:
            return None
        return (int(msg.time_boot_ms) / 1000.0, float(msg.roll), float(msg.pitch), float(msg.yaw))

    def _attitude_accel(self) -> np.ndarray | None:
        """The achieved acceleration the newest ATTITUDE shows (vertical: 0, the model only)."""
        att = self._attitude()
        lag = self.core.lag
        if att is None or lag is None:
            return None
        a_n, a_e = accel_from_attitude(att[1], att[2], att[3])
        if not (np.isfinite(a_n) and np.isfinite(a_e)):
            return None
        return np.array([a_n, a_e] + [0.0] * (lag.axes - 2))

    # ------------------------------------------------------------------ watching the links

    def _note_ai(self, proposal: Proposal, t: float) -> None:
        if proposal.reason == self._last_ai_reason:
            return
        if proposal.reason == "ok":
            self._event("info", f"AI link ok again at step {self.core.k}", t)
        elif self._last_ai_reason == "ok":
            self._event("warn", f"AI link: {proposal.reason} at step {self.core.k}: fallback", t)
        self._last_ai_reason = proposal.reason

    def _check_vehicle_mode(self) -> None:
        """A heartbeat newer than the engagement that shows the vehicle out of armed OFFBOARD
        means the guard no longer flies it (failsafe, operator): stop claiming anything."""
        st = self.vehicle.status()
        if st is None or st.received <= self._engaged_at:
            return
        if not (st.armed and st.offboard):
            arm = "armed" if st.armed else "disarmed"
            why = f"vehicle left armed OFFBOARD (now {st.mode}, {arm})"
            self._emit(self.core.to_mode(GuardMode.HOLDING, self._last_t, why))
            self._event("error", "the guard no longer controls the vehicle; guarantee not claimed")

    def _poll_side_events(self) -> None:
        if self.sup.deadman_fallback_unsafe and not self._deadman_warned:  # once, then counted
            self._deadman_warned = True
            self._event("warn", f"dead-man: the certified fallback is not dead-man safe at step {self.core.k}; "
                                "counting (stop summary)")
        for level, text in self.ai.pop_events():
            self._event(level, text)
        for level, text in self.vehicle.pop_events():
            self._event(level, text)
        for reason in self.ai.fault_counts():
            if reason not in self._ai_fault_seen:
                self._ai_fault_seen.add(reason)
                self._event("warn", f"AI link: dropped a setpoint ({reason}); counting")
        st = self.vehicle.status()
        lost = st is None or self._clock() - st.received > self.cfg.heartbeat_timeout
        if lost != self._vehicle_lost:
            self._vehicle_lost = lost
            self._event("error" if lost else "info", "vehicle heartbeat lost" if lost else "vehicle heartbeat back")

    def _publish_status(self) -> None:
        st = self.vehicle.status()
        status = self.core.status()
        status.update(
            certificate_sha256=self.cert.sha256,
            certificate=self.cert.name,
            vehicle_id=self.cfg.vehicle_id,
            ai_faults=self.ai.fault_counts(),
            vehicle_mode=st.mode if st else None,
            vehicle_armed=st.armed if st else None,
        )
        self.ai.set_status(status)

    def _request_telemetry_rate(self) -> None:
        cfg = self.cfg
        if cfg.lockstep or cfg.telemetry_rate <= 0:
            return  # in lockstep a state comes with every period anyway
        try:
            res = self.vehicle.set_message_interval(MSG_LOCAL_POSITION_NED, cfg.telemetry_rate, retries=3, timeout=0.3)
        except LinkError as err:
            res = -1
            self._event("warn", f"LOCAL_POSITION_NED rate request: {err}")
        if res == MAV_RESULT_ACCEPTED:
            self._event("info", f"LOCAL_POSITION_NED requested at {cfg.telemetry_rate:g} Hz")
        else:
            self._event("warn", f"LOCAL_POSITION_NED rate request refused (MAV_RESULT {res})")

    # ------------------------------------------------------------------ events and stopping

    def _event(self, level: str, text: str, t: float | None = None) -> None:
        self._emit(Event(self._last_t if t is None else t, level, text))

    def _emit(self, ev: Event) -> None:
        self.recorder.write("/guard/event", ev.to_json())
        if ev.level in ("warn", "error"):
            print(f"safesec guard: {ev.level}: {ev.text}", file=sys.stderr, flush=True)

    def _command_hold(self, why: str) -> None:
        try:
            res = self.vehicle.set_hold(retries=3, timeout=0.3, between=self._keepalive())
            level = "info" if res == MAV_RESULT_ACCEPTED else "error"
            self._event(level, f"Hold (AUTO.LOITER) commanded ({why}): MAV_RESULT {res}")
        except LinkError as err:
            self._event("error", f"Hold (AUTO.LOITER) not acknowledged ({why}): {err}")

    def _finish(self, why: str) -> None:
        core = self.core
        st = self.vehicle.status()
        if core.mode is GuardMode.ENGAGED or (
            core.mode is GuardMode.STREAMING and st is not None and st.offboard and self.cfg.arm
        ):
            self._command_hold(why)
        verdicts = ", ".join(f"{k} {v}" for k, v in sorted(core.verdicts.items())) or "none"
        faults = self.ai.fault_counts()
        self._event(
            "info",
            f"stopping ({why}): {core.k} steps; verdicts: {verdicts}; "
            f"AI link drops: {faults or 'none'}; MAVLink rejected: {self.vehicle.rejected_counts() or 'none'}; "
            f"faults: {dict(core.faults) or 'none'}; "
            + (f"dead-man: {self.sup.deadman_rejected} rejected, fallback not dead-man safe "
               f"{self.sup.deadman_fallback_unsafe}; " if self.sup.deadman is not None else "")
            + (f"ATTITUDE cross-check: {core.attitude_checks} steps, {core.faults.get('attitude_mismatch', 0)} "
               "beyond the tolerance; " if core.lag is not None and core.accel_source == "model" else "")
            + (f"a measured from ATTITUDE: {core.attitude_checks} steps, {core.faults.get('attitude_stale', 0)} "
               "without a fresh one; " if core.lag is not None and core.accel_source == "attitude" else "")
            + f"guarantee {'held' if core.guarantee else 'VOID'}",
        )
        if core.mode is not GuardMode.STOPPED:
            self._emit(core.to_mode(GuardMode.STOPPED, self._last_t, why))
        if self._sender is not None:
            self._sender.close()
            self._sender = None
        if self._awake is not None:
            self._awake.close()
            self._awake = None
