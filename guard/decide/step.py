"""The guard's pure core: its modes, and one engaged step around the Supervisor.

No IO and no clock (STYLE.md, 1-2): the process passes the step's time ``t`` (vehicle clock, s),
the measured state (or None when telemetry is stale) and the AI's :class:`Proposal`, and gets back
a :class:`StepOutcome`: the input to send, what it was decided on, and any events. The same code
therefore runs in real time, in lockstep and in unit tests with made-up numbers. The process
builds the ``/guard/step`` record from the outcome after the send (:func:`guard.log.records.step_record`).

One engaged step (Algorithm 1, lines 6-21, with the faults the guard handles), fail closed throughout:

1. telemetry fresh -> x is the measurement (or, with a fixed application offset, the state
   predicted for the application instant, :class:`guard.decide.timing.ApplyOffset`); stale -> x is the
   model's prediction f(x, u) of the previous step, flown on the fallback, for at most
   ``stale_steps`` steps; one more and the core asks for Hold and stops claiming the guarantee;
2. measured x outside S (B(x) > 0) or (x, x_hat) outside S_O, a raw measurement outside the safe
   set, or a one-step residual beyond the stated disturbance bound: fallback, an error event, and
   the guarantee is marked void for the rest of the flight (the log says so; the core never pretends);
3. otherwise the Supervisor decides on the AI's input (None when the AI was late, silent, gone or
   malformed: that is an ordinary ``no_proposal`` fallback).

A response-lag certificate (``lag``, :class:`guard.decide.lag.LagTracker`): the telemetry gives p and
v; the core puts in a_hat, the achieved acceleration the model gives from the inputs the core
decided and the instants they took effect (the step's time t in lockstep, its application instant
t + tau with an application offset), so the certificate state [p, v, a] per axis is what every check,
the Supervisor, the record and the AI see. An ATTITUDE report given with the step is cross-checked
against a_hat (:func:`guard.decide.lag.attitude_mismatch`); beyond ``attitude_tolerance`` the step
is not covered (``attitude_mismatch``, counted), like a residual beyond the bound.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from guard.decide.lag import (
    ATTITUDE_FLOOR,
    ATTITUDE_SAME_INSTANT,
    AccelWatch,
    AttitudeCheck,
    LagTracker,
    accel_from_attitude,
    accel_watch_of,
    attitude_mismatch,
    attitude_tolerance_of,
    lag_of,
    resolve_accel_estimate,
)
from guard.decide.robust import RobustLevels, StepLevels
from guard.decide.supervisor import EPS_B, VERDICTS, Decision, Supervisor
from guard.decide.timing import ApplyOffset, TimingBound
from guard.ports import Event, Proposal

__all__ = ["GUARD_VERDICTS", "TRANSITIONS", "GuardCore", "GuardMode", "StepOutcome", "supervise"]

Array = NDArray[np.float64]

#: The verdict of a guard's step: the Supervisor's (:data:`guard.decide.supervisor.VERDICTS`), or
#: ``not_covered``: the measured state was not where the certificate says it can be (the step's
#: ``uncovered`` names why: a residual beyond the budget, outside S or S_O, an attitude mismatch...),
#: so the AI's valid proposal was not considered and the fallback flew (the Supervisor saw no
#: proposal: replay recomputes ``no_proposal`` for it).
GUARD_VERDICTS = (*VERDICTS, "not_covered")


class GuardMode(Enum):
    STARTING = "starting"  # links opening, certificate checked
    STREAMING = "streaming"  # fallback setpoints streamed, waiting for arm + OFFBOARD
    ENGAGED = "engaged"  # Algorithm 1 running, the guarantee claimed
    HOLDING = "holding"  # Hold commanded, the guarantee no longer claimed
    STOPPED = "stopped"


#: Allowed mode changes (modes as data, STYLE.md 9). Anything else is a bug and raises.
TRANSITIONS: dict[GuardMode, frozenset[GuardMode]] = {
    GuardMode.STARTING: frozenset({GuardMode.STREAMING, GuardMode.STOPPED}),
    GuardMode.STREAMING: frozenset({GuardMode.ENGAGED, GuardMode.HOLDING, GuardMode.STOPPED}),
    GuardMode.ENGAGED: frozenset({GuardMode.HOLDING, GuardMode.STOPPED}),
    GuardMode.HOLDING: frozenset({GuardMode.STOPPED}),
    GuardMode.STOPPED: frozenset(),
}


@dataclass(frozen=True)
class StepOutcome:
    """What one engaged step decided, and on what (the step record is built from it after the send)."""

    k: int
    t: float
    x: Array  # the state the step was decided on (measured, predicted at the application instant, or stale)
    x_measured: Array | None  # the raw measurement (None when stale)
    xhat: Array  # x_hat(k), the witness the step was decided with
    u_ai: Array | None  # the proposal given to the Supervisor (None when withheld or absent)
    decision: Decision
    reason: str
    source: str  # "measured" | "predicted"
    ai: str  # what the AI link delivered: ok, silent, ai_gone, malformed:...
    ai_source: str | None  # who sent the proposal (Proposal.source), None if none or unknown
    guarantee: bool  # claimed at every step of the flight so far (every step covered)
    apply_offset_ms: float
    events: tuple[Event, ...]
    hold: bool  # command Hold now: the guarantee is no longer claimed
    #: This step is covered by the proof (its state measured, inside S and S_O and the safe set, reached
    #: within the stated mismatch bound, its input applied within the timing bound); else ``uncovered``
    #: names why, as a fault code (outside_S, outside_SO, measured_unsafe, beyond_bound,
    #: attitude_mismatch (a lag certificate: the vehicle's attitude does not show a_hat),
    #: accel_bound (a 3-axis lag certificate: the vertical a_hat's running error bound is beyond the
    #: budget's, :class:`guard.decide.lag.AccelWatch`),
    #: beyond_timing_bound, hold). A step flown on the prediction while telemetry is stale (at most
    #: ``stale_steps``) counts as covered: the proof then rests on the model's prediction.
    covered: bool = True
    uncovered: str | None = None

    @property
    def u(self) -> Array:
        """The input to send."""
        return self.decision.u


def supervise(
    sup: Supervisor,
    x: Array,
    u_ai: Any,
    timing: TimingBound | None,
    u_prev: Array | None,
    per_step: StepLevels | None = None,
    *,
    level_u_prev: bool = True,
) -> Decision:
    """Supervisor.step, with the safety monitor (Alg. 1, line 8) at this step's level and over every
    application error |e| <= eps (:class:`guard.decide.timing.TimingBound`, u_prev = u(k-1)).

    ``per_step`` (a mismatch budget, :class:`guard.decide.robust.StepLevels`; the Supervisor is then
    built at its loosest level): the level follows from the measured |a - u_ai| and |u(k-1) - u_ai|,
    and a proposal whose next state passes the Supervisor's level but not this one is
    rejected_safety. With a timing bound, a proposal whose nominal next state passes but whose worst
    case over e leaves the level is rejected_safety. The guard and ``safesec replay`` both decide
    through this function. The checks run inside :meth:`Supervisor.step` (its ``check``), on the
    step's own L^-1 f(x, u_ai), after line 8 and before the dead-man gate and the OP.
    """
    tb = timing
    if tb is not None and tb.eps <= 0.0:
        tb = None
    if u_prev is not None and len(u_prev) != sup.m:
        u_prev = None  # not an input of this Supervisor: unknown (the worst-case delay term, not timed)
    if u_ai is None or (per_step is None and (tb is None or u_prev is None)):
        return sup.step(x, u_ai)
    c1 = sup.cert.c1
    timed = tb is not None and u_prev is not None
    up = u_prev if level_u_prev else None

    def check(ly: Array, q: float, u: Array, xv: Array) -> tuple[str, float] | None:
        c1c = sup.c1_check
        shifted = False  # f is shifted by c_k, the delay term's centre (the signed per-step check)
        joint: float | None = None  # max over |e| <= eps of ||L^-1 (y + w(e))||^2, computed at most once
        if per_step is not None and q - per_step.worst <= -EPS_B:
            # within the budget's worst-case level (guard.decide.robust: sound whatever this step's box)
            if not timed:
                return None
            assert tb is not None and u_prev is not None
            joint = tb.worst_quadratic(sup.predict(xv, u), u_prev - u)
            if joint - per_step.worst <= -EPS_B:
                return None
        if per_step is not None:
            box_k, lshift = per_step.box_and_shift(xv, u, up)
            if lshift is not None:  # the delay term's sign (guard.decide.robust): f + c_k over W'_k
                shifted = True
                ly = ly + lshift
                q = float(ly @ ly)
                joint = None  # the fast path's was of the unshifted f
            why = "B(f(x,u_ai)) > 0 at this step's mismatch (measured |a - u_ai|, |u(k-1) - u_ai|)"
            if per_step.exact:  # the vertex check (guard.decide.robust): every corner of W_k in S
                lo, hi = per_step.vertex_bounds(ly, box_k)
                if q + lo - c1 > -EPS_B:
                    return why, q + lo - c1  # a corner outside S
                exact = q + hi - c1 > -EPS_B  # the bound does not decide: every corner
                vq = per_step.vertex_quadratic_l(ly, box_k) if exact else q + hi
                if vq - c1 > -EPS_B:
                    return why, vq - c1
                if not timed:
                    return None
                assert tb is not None and u_prev is not None
                # sound either way: the vertex maximum (or its bound) plus the timing deviation's own
                # worst case (the triangle inequality on the timing part only), or, below, the level
                # with the joint worst case over e
                wt = tb.worst_quadratic(np.zeros_like(ly), u_prev - u)
                for _ in range(2):
                    if (math.sqrt(max(vq, 0.0)) + math.sqrt(max(wt, 0.0))) ** 2 - c1 <= -EPS_B:
                        return None
                    if exact:
                        break
                    vq, exact = per_step.vertex_quadratic_l(ly, box_k), True
            c1c = min(c1c, per_step.level_of_box(box_k))
            if q - c1c > -EPS_B:
                return why, q - c1
        if not timed:
            return None
        assert tb is not None and u_prev is not None
        if joint is None:
            f = sup.predict(xv, u)
            c = per_step.shift(u, up) if shifted and per_step is not None else None
            joint = tb.worst_quadratic(f if c is None else f + c, u_prev - u)
        worst = joint
        if worst - c1c <= -EPS_B:
            return None
        why = f"B(f(x,u_ai) + w(e)) > 0 for an application error |e| <= {tb.eps * 1e3:g} ms (timing bound)"
        return why, worst - c1

    return sup.step(x, u_ai, check)


def _floats(a: Any) -> list[float] | None:
    return None if a is None else [float(v) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


@dataclass
class GuardCore:
    """Sequencing of engaged steps around a Supervisor. Stateful, but pure: no IO, no clock."""

    sup: Supervisor
    stale_steps: int = 5
    #: Consecutive measured states outside S before Hold: streaming fallbacks from outside the
    #: certified set cannot promise anything, and someone else may be flying the vehicle.
    outside_steps: int = 3
    #: The stated disturbance bound: a measured one-step residual x - f(x_prev, u_prev) beyond it
    #: voids the guarantee (None: not checked).
    levels: RobustLevels | None = None
    #: Real time: the fixed application offset (None: decide on the measurement itself).
    offset: ApplyOffset | None = None
    #: The safe set's rows H (safe iff H x <= 1): the raw measurement is checked against it too.
    safe_H: Array | None = None
    #: Real time: the application-timing bound eps folded into the safety monitor (None: off).
    timing: TimingBound | None = None
    #: A response-lag certificate: the tracker of the achieved acceleration (None: no lag).
    lag: LagTracker | None = None
    #: The ATTITUDE cross-check's tolerance on |a_attitude - a_hat| per horizontal axis (m/s^2).
    attitude_tolerance: float = ATTITUDE_FLOOR
    #: The newest ATTITUDE cross-check (None: none yet), and how many steps were cross-checked.
    attitude_last: AttitudeCheck | None = None
    attitude_checks: int = 0
    #: Where a_hat comes from: "model" (the inputs through the model, cross-checked against ATTITUDE)
    #: or "attitude" (measured: the acceleration the ATTITUDE of the state's own instant shows,
    #: ``ATTITUDE_SAME_INSTANT``; the one-step residual check then covers a as it covers p and v,
    #: and a step without the ATTITUDE of its instant is not covered,
    #: ``attitude_stale``). The vertical axis of a 3-axis certificate stays on the model either way.
    accel_source: str = "model"
    #: A 3-axis lag certificate: the running bound of the vertical a's error (nothing measures it);
    #: a step whose bound is beyond the budget's estimate error of a is not covered (``accel_bound``)
    accel_watch: AccelWatch | None = None
    #: s: the application delay the certificate's mismatch budget states (``[mismatch] delay``): a
    #: setpoint applied up to this late is the certified model, not a timing error; only the part of
    #: an application error outside [0, budget_delay] is allowed for by the residual check
    budget_delay: float = 0.0
    mode: GuardMode = GuardMode.STARTING
    k: int = 0
    guarantee: bool = True
    verdicts: Counter[str] = field(default_factory=Counter)
    faults: Counter[str] = field(default_factory=Counter)
    _stale: int = 0
    _x_prev: Array | None = None
    _u_prev: Array | None = None
    #: u(k-2) and the interval (s) the application error of u(k-1) is known to lie in (reported, or
    #: bounded from the link: :meth:`note_application`); None: not known, no allowance
    _u_prev2: Array | None = None
    _e_prev: tuple[float, float] | None = None
    _outside: bool = False
    _outside_run: int = 0

    # ------------------------------------------------------------------ modes

    def use_lag(self, cert: Any, accel_estimate: str = "auto") -> None:
        """A response-lag certificate: the tracker of a, the cross-check's tolerance, where a comes
        from (:func:`guard.decide.lag.resolve_accel_estimate`) and the vertical a's watch, as the
        guard flies it; nothing for another certificate."""
        lag = lag_of(cert)
        if lag is None:
            return
        self.lag = LagTracker(*lag)
        self.attitude_tolerance = attitude_tolerance_of(cert)
        self.accel_source = resolve_accel_estimate(accel_estimate, cert, self.attitude_tolerance)
        self.accel_watch = accel_watch_of(cert)

    def to_mode(self, new: GuardMode, t: float, why: str = "") -> Event:
        if new not in TRANSITIONS[self.mode]:
            raise ValueError(f"guard mode {self.mode.value} -> {new.value} is not allowed")
        old, self.mode = self.mode, new
        text = f"guard mode {old.value} -> {new.value}" + (f": {why}" if why else "")
        return Event(t, "error" if new is GuardMode.HOLDING else "info", text)

    def engage(self, t: float, x0: Array, u_flying: Array | None = None, a0: Array | None = None) -> list[Event]:
        """Algorithm 1, lines 1-4, at the engagement state. ValueError if x0 is not in X0.

        ``u_flying``: the input the vehicle flies when x0 is measured (with an offset, x~(0) is
        predicted with it); None for a vehicle held still (disarmed): x~(0) = x0. A lag
        certificate: x0 is the telemetry's [p, v] and ``a0`` the achieved acceleration at t (None:
        0, a vehicle held still or hovering); the tracker starts there.
        """
        self._x_prev, self._stale = None, 0
        self._u_prev = None if u_flying is None else np.asarray(u_flying, dtype=np.float64).reshape(-1)
        self._u_prev2, self._e_prev = None, None
        if self.lag is not None:
            a = np.zeros(self.lag.axes) if a0 is None else np.asarray(a0, dtype=np.float64).reshape(-1)
            self.lag.reset(t, a, self._u_prev)
            self.attitude_last = None
            if self.accel_watch is not None:
                self.accel_watch.reset(t)
        x_dec = self.decision_state(self.certificate_state(t, x0))
        xhat0 = self.sup.reset(x_dec)
        self.k = 0
        ev = self.to_mode(GuardMode.ENGAGED, t, "vehicle armed in OFFBOARD")
        return [ev, Event(t, "info", f"engaged at x0 = {_floats(x_dec)}, x_hat(0) = {_floats(xhat0)}")]

    def certificate_state(self, t: float, x_measured: Array) -> Array:
        """The certificate state of a telemetry state stamped t: itself, or with the lag a_hat(t)
        put in ([p, v, a] per axis; a_hat = 0 before the tracker started: a vehicle held still)."""
        x = np.asarray(x_measured, dtype=np.float64).reshape(-1)
        if self.lag is None:
            return x
        a = self.lag.at(t) if self.lag.started else np.zeros(self.lag.axes)
        if x.size != 2 * a.size:
            raise ValueError(f"telemetry state of {x.size} values for a {a.size}-axis lag certificate")
        out = np.empty(3 * a.size)
        out[0::3], out[1::3], out[2::3] = x[0::2], x[1::2], a
        return out

    def observe_attitude(self, t: float, attitude: tuple[float, float, float, float] | None) -> bool:
        """``accel_source = "attitude"``: re-anchor a_hat on the ATTITUDE (time s, roll, pitch, yaw)
        if it is fresh for the state stamped t; False if there is none (the step is not covered)."""
        if self.lag is None or self.accel_source != "attitude" or not self.lag.started:
            return True
        if attitude is None or not (abs(attitude[0] - t) <= ATTITUDE_SAME_INSTANT):
            return False
        a_n, a_e = accel_from_attitude(attitude[1], attitude[2], attitude[3])
        return self.lag.reanchor(attitude[0], [a_n, a_e])

    def apply_instant(self, t: float, tau: float | None = None) -> float:
        """When the input decided on the state stamped t takes effect (vehicle s): t + tau (tau: the
        process' exact lead on its application grid), t + delta with an offset, else t."""
        if tau is not None:
            return t + tau
        return t + (self.offset.delta if self.offset is not None else 0.0)

    def lag_retime(self, t_applied: float) -> None:
        """The last input took effect at ``t_applied`` (measured: arming, the vehicle's report)."""
        if self.lag is not None and self.lag.started:
            self.lag.retime_last(t_applied)

    def decision_state(self, x_measured: Array, tau: float | None = None) -> Array:
        """The state the step is decided on: x~(k) = Phi x(t_k) + Gamma u(k-1) with an offset
        (u(k-1): the last input decided, or the one given at engagement), else x(t_k) itself."""
        x = np.asarray(x_measured, dtype=np.float64).reshape(-1)
        if self.offset is None or self._u_prev is None:
            return x
        return self.offset.predict(x, self._u_prev, tau)

    # ------------------------------------------------------------------ one engaged step

    def step(
        self,
        t: float,
        x_measured: Array | None,
        proposal: Proposal,
        tau: float | None = None,
        attitude: tuple[float, float, float, float] | None = None,
    ) -> StepOutcome:
        """One engaged step at vehicle time t; ``tau``: the measurement's age at the application
        instant (None: the offset's delta), see :meth:`decision_state`. A lag certificate:
        ``x_measured`` is the telemetry's [p, v] (a_hat is put in here) and ``attitude`` the newest
        ATTITUDE (time s, roll, pitch, yaw) to cross-check, or None."""
        if self.mode is not GuardMode.ENGAGED:
            raise ValueError(f"step() in guard mode {self.mode.value}")
        events: list[Event] = []
        k = self.k
        hold = False
        x_raw: Array | None = None
        att_stale = False
        if self.accel_watch is not None and self.lag is not None:
            self.accel_watch.advance(self.lag, t)  # the vertical a's error bound, carried to this instant
        if x_measured is not None and self.lag is not None and self.accel_source == "attitude":
            att_stale = not self.observe_attitude(t, attitude)  # idempotent: the process may have called it
            self.attitude_checks += 0 if att_stale else 1
            attitude = None  # measured now: the residual check covers a
        if x_measured is not None:
            x_raw = self.certificate_state(t, x_measured)
            x = self.decision_state(x_raw, tau)
            if self._stale:
                events.append(Event(t, "info", f"telemetry back after {self._stale} stale steps"))
            self._stale = 0
            source = "measured"
        else:
            if self._x_prev is None or self._u_prev is None:
                raise ValueError("no telemetry for the first engaged step")
            self._stale += 1
            self.faults["telemetry_stale"] += 1
            x = self.sup.predict(self._x_prev, self._u_prev)
            source = "predicted"
            if self._stale == 1:
                events.append(Event(t, "warn", "telemetry stale: flying the fallback on the model's prediction"))
            if self._stale > self.stale_steps:
                hold = True
        xhat_k = self.sup.xhat
        u_ai: Any = proposal.accel
        uncovered: str | None = None
        if source == "measured":
            reason_override, uncovered = self._check_measured(t, x, x_raw, xhat_k, events, attitude, att_stale)
            if reason_override:
                u_ai = None  # this step is not covered: the AI gets no say in it (fail closed)
        else:
            u_ai = None
            # A short stale run is flown on the model's prediction, as the certificate's own model
            # (covered as it always was; the budget states no multi-step prediction error).
            reason_override = "telemetry stale: fallback on the model's prediction"
        if source == "measured" and self._outside_run >= self.outside_steps and not hold:
            hold = True
            why = f"measured state outside S for {self._outside_run} consecutive steps"
            events.append(self.to_mode(GuardMode.HOLDING, t, why))
            events.append(Event(t, "error", f"{why}: commanding Hold; the guarantee is no longer claimed"))
        if proposal.reason != "ok" and source == "measured":
            self.faults[proposal.reason.split(":", 1)[0]] += 1
        d = self._timing_checked(x, u_ai)
        if reason_override and source == "measured" and uncovered is not None and proposal.reason == "ok":
            d = replace(d, verdict="not_covered")  # what happened: not "no_proposal", the AI did propose
        self.verdicts[d.verdict] += 1
        reason = reason_override or (d.reason if proposal.reason == "ok" else f"ai {proposal.reason}")
        if hold and self.mode is GuardMode.ENGAGED:  # stale telemetry (outside S switched mode above)
            self.guarantee = False
            reason = f"telemetry stale for {self._stale} steps: Hold"
            events.append(self.to_mode(GuardMode.HOLDING, t, f"telemetry stale for {self._stale} steps"))
            events.append(Event(t, "error", "commanding Hold; the guarantee is no longer claimed"))
        elif hold:
            reason = f"outside S for {self._outside_run} steps: Hold"
        if hold:
            uncovered = uncovered or "hold"
        if uncovered is not None:
            self.guarantee = False
        u_given = None if u_ai is None else np.asarray(u_ai, dtype=np.float64)
        self._x_prev = x
        self._u_prev2, self._e_prev = self._u_prev, None
        self._u_prev = np.asarray(d.u, dtype=np.float64)
        if self.lag is not None and self.lag.started:
            self.lag.applied(self.apply_instant(t, tau), self._u_prev)
        self.k = k + 1
        return StepOutcome(
            k=k,
            t=float(t),
            x=x,
            x_measured=x_raw,
            xhat=xhat_k,
            u_ai=u_given,
            decision=d,
            reason=reason,
            source=source,
            ai=proposal.reason,
            ai_source=proposal.source,
            guarantee=self.guarantee,
            apply_offset_ms=0.0 if self.offset is None else self.offset.delta * 1e3,
            events=tuple(events),
            hold=hold,
            covered=uncovered is None,
            uncovered=uncovered,
        )

    def _timing_checked(self, x: Array, u_ai: Any) -> Decision:
        per_step = getattr(self.levels, "per_step", None)  # a stand-in of the levels may lack it
        # the first step's u(k-1) is not in the log (replay decides its level as unknown): so here
        return supervise(self.sup, x, u_ai, self.timing, self._u_prev, per_step, level_u_prev=self.k > 0)

    def note_application(self, lo: float, hi: float) -> None:
        """The application error of the input just decided lies in [lo, hi] (s): measured (the
        vehicle's report, +- its rounding) or bounded from the link. The next step's residual check
        then allows the deviation that error causes (:meth:`TimingBound.deviation`): a setpoint
        applied a known few ms off its instant is not a disturbance beyond the bound."""
        if np.isfinite(lo) and np.isfinite(hi) and lo <= hi:
            self._e_prev = (float(lo), float(hi))

    def _residual_beyond(self, residual: Array) -> bool:
        """Is the one-step residual outside the stated bound for every application error the last
        input may have had? Exact at each error tried (the end points and 31 between): an error
        range missed between them can only make a step uncovered, never covered."""
        assert self.levels is not None
        if not self.levels.exceeds(residual):
            return False
        tb, e, u1, u2 = self.timing, self._e_prev, self._u_prev, self._u_prev2
        if tb is None or e is None or u1 is None or u2 is None or u1.shape != u2.shape:
            return True
        du = u2 - u1  # the switch u(k-2) -> u(k-1), at its instant + e
        d = self.budget_delay  # the budget's levels already hold a delay in [0, d]: only the rest deviates
        return all(self.levels.exceeds(residual - tb.deviation(du, float(v - min(max(v, 0.0), d))))
                   for v in np.linspace(e[0], e[1], 33))

    def void_timing(self, t: float, fault: str, text: str) -> list[Event]:
        """A measured timing error beyond the bound: this step is not covered (the caller marks its
        record); coverage resumes as after a residual beyond the bound."""
        self.faults[fault] += 1
        self.guarantee = False
        return [Event(t, "error", f"{text}: step not covered (application timing beyond the bound)")]

    def _check_measured(
        self,
        t: float,
        x: Array,
        x_raw: Array | None,
        xhat: Array,
        events: list[Event],
        attitude: tuple[float, float, float, float] | None = None,
        attitude_stale: bool = False,
    ) -> tuple[str, str | None]:
        """Is the measured state where the certificate says it can be? ('', None) if so, else why
        not and the fault code: this step is not covered. The proof restarts from any later step
        whose state is back inside S and S_O, reached within the bound (robust invariance needs
        nothing of the past but the current state), so coverage resumes there."""
        b = self.sup.barrier(x)
        bo = self.sup.barrier_o(x, xhat)
        raw_unsafe = self.safe_H is not None and x_raw is not None and bool(np.any(self.safe_H @ x_raw > 1.0))
        beyond = False
        if self.levels is not None and self._x_prev is not None and self._u_prev is not None:
            beyond = self._residual_beyond(x - self.sup.predict(self._x_prev, self._u_prev))
        self._outside_run = self._outside_run + 1 if (b > 0.0 or raw_unsafe) else 0
        att_off = False
        if self.lag is not None and attitude is not None and self.lag.started:
            chk = attitude_mismatch(self.lag, *attitude, tolerance=self.attitude_tolerance)
            self.attitude_last = chk
            self.attitude_checks += 1
            att_off = not chk.ok
        drift = None if self.accel_watch is None else self.accel_watch.beyond()
        if not (b > 0.0 or bo > 0.0 or raw_unsafe or beyond or att_off or attitude_stale or drift):
            if self._outside:
                self._outside = False
                events.append(Event(t, "info", "measured state back inside S and S_O within the bound: covered again"))
            return "", None
        if b > 0.0:
            what, fault = "state outside S", "outside_S"
        elif bo > 0.0:
            what, fault = "(x, x_hat) outside S_O", "outside_SO"
        elif raw_unsafe:
            what, fault = "raw measurement outside the safe set", "measured_unsafe"
        elif beyond:
            what, fault = "disturbance beyond the stated bound", "beyond_bound"
        elif drift is not None:
            ax, e_ax, lim = drift
            what = (f"the model-only a of axis {ax} may be off by up to {e_ax:.3g} m/s^2 (its running bound), "
                    f"beyond the budget's {lim:g}")
            fault = "accel_bound"
        elif attitude_stale:
            what = "no ATTITUDE of the state's instant (a not measured there)"
            fault = "attitude_stale"
        else:
            last = self.attitude_last
            assert last is not None
            what = (f"attitude shows a = {[round(v, 3) for v in last.a_attitude]} m/s^2, the model a_hat = "
                    f"{[round(v, 3) for v in last.a_hat]} (off by {last.error:.3g} > {last.tolerance:g})")
            fault = "attitude_mismatch"
        self.faults[fault] += 1
        why = f"{what} (B = {b:.3g}, B_O = {bo:.3g}): step not covered"
        if not self._outside:
            events.append(Event(t, "error", f"measured {why}; falling back until it is covered again"))
        self._outside = True
        return why, fault

    def status(self) -> dict[str, Any]:
        return {
            "mode": self.mode.value,
            "step": self.k,
            "verdicts": dict(self.verdicts),
            "faults": dict(self.faults),
            "guarantee": self.guarantee and self.mode is GuardMode.ENGAGED,
        }


