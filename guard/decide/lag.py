"""The achieved acceleration of a response-lag certificate, known from the guard's own inputs. Pure.

A ``lag_double_integrator`` certificate (:mod:`certificates.model`) has the state [p, v, a] per axis,
a the achieved acceleration: a' = (u - a) / tau. The vehicle reports p and v (LOCAL_POSITION_NED),
not a. The guard knows every input it applied and when it took effect, so it knows a through the
model itself: with u held from t0, a(t) = u + (a(t0) - u) e^(-(t - t0) / tau), the exact ZOH that
:func:`certificates.model.lag_closed_form` uses (phi = e^(-dt/tau): a(k+1) = phi a(k) + (1 - phi) u(k)).
:class:`LagTracker` keeps those instants and evaluates a_hat at any vehicle time.

Engagement (the reset, :meth:`LagTracker.reset`): a vehicle that is disarmed and held still has
a = 0 (``--arm``: the guard arms it itself); one that already flies (the operator armed it and
switched to OFFBOARD) starts from the acceleration its newest ATTITUDE shows (below), else 0 (the
hover state). The certificate's ``estimate_e`` entry for a is what covers the error of a_hat.

The cross-check (:func:`accel_from_attitude`). PX4 reaches an acceleration setpoint through its
attitude: mc_pos_control's PositionControl::_accelerationControl points the thrust along
body_z = normalize(-a_n, -a_e, g) (standard gravity for the tilt, the vertical setpoint only scales
the collective thrust), and ControlMath::bodyzToAttitude makes that the body z axis R e3 of the
attitude with the yaw setpoint. Inverted: a_n = -g R13 / R33, a_e = -g R23 / R33 for the reported
attitude R (ZYX roll, pitch, yaw). The vertical axis shows no tilt: a 3-axis certificate's a_d
rests on the model alone. :func:`attitude_mismatch` compares the two per horizontal axis against
the stated tolerance; beyond it, the step is not covered (``attitude_mismatch``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ATTITUDE_FLOOR",
    "ATTITUDE_SAME_INSTANT",
    "AccelWatch",
    "AttitudeCheck",
    "G",
    "LagTracker",
    "accel_from_attitude",
    "accel_watch_of",
    "arm_elapsed",
    "attitude_mismatch",
    "attitude_of_accel",
    "attitude_tolerance_of",
    "lag_of",
    "lag_state",
    "resolve_accel_estimate",
    "tracker_error_bound",
    "tracker_error_bounds",
]

Array = NDArray[np.float64]

#: Standard gravity (PX4's CONSTANTS_ONE_G).
G = 9.80665
#: The smallest cross-check tolerance (m/s^2): float32 angles and whole-ms stamps, with margin.
ATTITUDE_FLOOR = 1e-3
#: A measured a (``accel_source = "attitude"``) covers the step only if it comes from the ATTITUDE
#: of the state's own instant (its whole-ms stamp within this of the state's, s; PX4 streams
#: ATTITUDE at 100 Hz on an onboard link, the sim too): the budget states the error of a measured a
#: at the instant it is measured (estimate_e of a, all of it the attitude's own error under the px4
#: profile), and carrying it across time through the model adds the tau and delay terms, and the
#: process disturbance on a, for which it leaves no room.
ATTITUDE_SAME_INSTANT = 0.0005


def _one_minus_phi(h: float, tau: float) -> float:
    """1 - e^(-h/tau) without cancellation (as lag_closed_form)."""
    return -math.expm1(-h / tau)


class LagTracker:
    """a_hat(t) per axis from the inputs applied and the instants they took effect (vehicle s).

    ``applied(t, u)``: u takes effect at t (non-decreasing instants; an equal instant replaces the
    last input); ``retime_last(t)``: the last input took effect at t instead (a measured instant);
    ``at(t)``: a_hat(t) for any t from the reset on. Entries older than ``keep`` seconds behind the
    newest are folded into the anchor (memory stays bounded)."""

    def __init__(self, tau: float, axes: int, keep: float = 2.0) -> None:
        if not (isinstance(tau, int | float) and math.isfinite(tau) and tau > 0):
            raise ValueError(f"lag tracker: tau must be a finite number > 0, got {tau!r}")
        if not (isinstance(axes, int) and axes >= 1):
            raise ValueError(f"lag tracker: axes must be an integer >= 1, got {axes!r}")
        self.tau, self.axes, self.keep = float(tau), int(axes), float(keep)
        self._t0: float | None = None
        self._a0 = np.zeros(self.axes)
        self._u0 = np.zeros(self.axes)  # the input flown at the anchor
        self._inputs: list[tuple[float, Array]] = []

    @property
    def started(self) -> bool:
        return self._t0 is not None

    def reset(self, t: float, a0: Sequence[float] | Array, u_flying: Sequence[float] | Array | None = None) -> None:
        """a(t) = a0, flying ``u_flying`` from t on (default: a0 held, i.e. no input change)."""
        a = np.asarray(a0, dtype=np.float64).reshape(-1)
        if a.shape != (self.axes,) or not np.all(np.isfinite(a)):
            raise ValueError(f"lag tracker: a0 must be {self.axes} finite numbers, got {a0!r}")
        self._t0, self._a0 = float(t), a.copy()
        self._u0 = a.copy() if u_flying is None else np.asarray(u_flying, dtype=np.float64).reshape(-1).copy()
        self._inputs = []

    def applied(self, t: float, u: Sequence[float] | Array) -> None:
        if self._t0 is None:
            raise ValueError("lag tracker: applied() before reset()")
        v = np.asarray(u, dtype=np.float64).reshape(-1)
        if v.shape != (self.axes,) or not np.all(np.isfinite(v)):
            raise ValueError(f"lag tracker: u must be {self.axes} finite numbers, got {u!r}")
        t = max(float(t), self._t0)
        if self._inputs and t < self._inputs[-1][0]:
            raise ValueError(f"lag tracker: input instant {t} before the previous {self._inputs[-1][0]}")
        if self._inputs and t == self._inputs[-1][0]:
            self._inputs[-1] = (t, v.copy())
        else:
            self._inputs.append((t, v.copy()))
        self._fold(t - self.keep)

    def reanchor(self, t: float, a_measured: Sequence[float] | Array) -> bool:
        """A measured a at t (the first ``len(a_measured)`` axes; the others keep the model's): the
        anchor moves to t with the input then in effect, later inputs kept. False (nothing changes)
        for a t before the anchor or a non-finite value."""
        if self._t0 is None or t < self._t0:
            return False
        am = np.asarray(a_measured, dtype=np.float64).reshape(-1)
        if am.size > self.axes or not np.all(np.isfinite(am)):
            return False
        a = self.at(t)
        a[: am.size] = am
        u = self.flying(t)
        self._inputs = [(t_i, u_i) for t_i, u_i in self._inputs if t_i > t]
        self._t0, self._a0, self._u0 = float(t), a, u.copy()
        return True

    def retime_last(self, t: float) -> None:
        """The last input took effect at ``t`` (kept between its neighbours and the anchor)."""
        if not self._inputs or self._t0 is None:
            return
        lo = self._inputs[-2][0] if len(self._inputs) > 1 else self._t0
        self._inputs[-1] = (max(lo, float(t)), self._inputs[-1][1])

    def at(self, t: float) -> Array:
        """a_hat at vehicle time t (t before the anchor is evaluated at the anchor)."""
        if self._t0 is None:
            raise ValueError("lag tracker: at() before reset()")
        # plain floats (the same IEEE operations as the arrays, a + g (u - a) per axis): the guard
        # calls this every step over up to ``keep`` seconds of inputs
        tau = self.tau
        t_cur, a, u = self._t0, self._a0.tolist(), self._u0.tolist()
        for t_i, u_i in self._inputs:
            if t_i > t:
                break
            if t_i > t_cur:
                g = _one_minus_phi(t_i - t_cur, tau)
                a = [ak + g * (uk - ak) for ak, uk in zip(a, u, strict=True)]
            t_cur, u = t_i, u_i.tolist()
        if t > t_cur:
            g = _one_minus_phi(t - t_cur, tau)
            a = [ak + g * (uk - ak) for ak, uk in zip(a, u, strict=True)]
        return np.array(a, dtype=np.float64)

    def flying(self, t: float) -> Array:
        """The input in effect at t."""
        u = self._u0
        for t_i, u_i in self._inputs:
            if t_i > t:
                break
            u = u_i
        return np.asarray(u, dtype=np.float64)

    def _fold(self, before: float) -> None:
        """Fold inputs that took effect before ``before`` into the anchor (the last one stays)."""
        assert self._t0 is not None
        while len(self._inputs) > 1 and self._inputs[1][0] <= before:
            t_i, u_i = self._inputs.pop(0)
            self._a0 = self.at_anchor(t_i)
            self._t0, self._u0 = t_i, u_i

    def at_anchor(self, t: float) -> Array:
        """a at t from the anchor with the anchor's input (t <= the first pending instant)."""
        assert self._t0 is not None
        if t <= self._t0:
            return self._a0.copy()
        return np.asarray(self._a0 + _one_minus_phi(t - self._t0, self.tau) * (self._u0 - self._a0))


    def drift_bound(self, t0: float, t1: float, e0: Sequence[float] | Array, tau_lo: float, tau_hi: float,
                    late: float = 0.0, axes: Sequence[int] | None = None) -> Array:
        """Per axis (``axes``: those only, in that order; default all), a bound of
        |a(t1) - a_hat(t1)| for a true vehicle whose |a(t0) - a_hat(t0)| <= e0 (one per axis given),
        whose time constant is anywhere in [tau_lo, tau_hi] and which applies each input up to
        ``late`` s after the instant this tracker has for it (no process disturbance: the caller
        adds the budget's). Over each piece of length h with the input u held, e = a - a_hat moves
        exactly as e+ = phi' e + (phi' - phi)(a_hat - u) (phi = e^(-h/tau), phi' that of the true
        time constant), so |e+| <= max phi' |e| + max |phi' - phi| |a_hat - u| (both at an end of
        the range: monotone in tau'); an input switch applied up to ``late`` later moves a by at most
        (1 - e^(-late/tau_lo)) |u_new - u_old|, which the following decay can only shrink. Plain
        floats over the pieces (the guard calls it every step)."""
        if self._t0 is None:
            raise ValueError("lag tracker: drift_bound() before reset()")
        idx = list(range(self.axes)) if axes is None else [int(i) for i in axes]
        e = [abs(float(v)) for v in np.asarray(e0, dtype=np.float64).reshape(-1)]
        if len(e) != len(idx):
            raise ValueError(f"lag tracker: e0 must be {len(idx)} numbers, got {e0!r}")
        t0, t1 = float(t0), float(t1)
        if not t1 > t0:
            return np.array(e)
        a_all, u_all = self.at(t0), self.flying(t0)
        a = [float(a_all[i]) for i in idx]
        u = [float(u_all[i]) for i in idx]
        switches = [(t_i, u_i) for t_i, u_i in self._inputs if t0 < t_i < t1]
        late_gain = _one_minus_phi(late, tau_lo) if late > 0.0 else 0.0
        tau = self.tau
        s0 = t0
        for s1, u_next in [*switches, (t1, None)]:
            h = s1 - s0
            if h > 0.0:
                phi = math.exp(-h / tau)
                dphi = max(abs(math.exp(-h / tau_lo) - phi), abs(math.exp(-h / tau_hi) - phi))
                decay = math.exp(-h / tau_hi)
                for n in range(len(idx)):
                    e[n] = decay * e[n] + dphi * abs(a[n] - u[n])
                    a[n] = u[n] + (a[n] - u[n]) * phi
            if u_next is not None:
                for n, i in enumerate(idx):
                    un = float(u_next[i])
                    e[n] += late_gain * abs(un - u[n])
                    u[n] = un
            s0 = s1
        return np.array(e)


class AccelWatch:
    """The guard's running bound on the error of an achieved acceleration that nothing measures or
    cross-checks (the vertical axis of a 3-axis certificate: ATTITUDE shows no thrust). The budget's
    ``estimate_e`` of that a is an assumption of the proof like any other; this keeps it measurable.
    From the engagement (where the start check takes the budget's own bound) the bound E of
    |a - a_hat| is carried from each state's instant to the next through the inputs the guard
    applied (:meth:`LagTracker.drift_bound`: the time constant anywhere in ``tau_range``, each input
    up to ``delay`` late) plus the budget's process disturbance of a per control period. A step whose
    E is beyond the budget's estimate error of a is not covered (``accel_bound``); E shrinks again
    as the vehicle's a settles on the inputs (e^(-dt/tau) per period), and coverage resumes."""

    def __init__(self, axes: Sequence[int], limit: Sequence[float], w: Sequence[float], tau_lo: float,
                 tau_hi: float, delay: float, dt: float) -> None:
        self.axes = tuple(int(i) for i in axes)
        self.limit = np.asarray(limit, dtype=np.float64).reshape(-1)
        self.w = np.asarray(w, dtype=np.float64).reshape(-1)
        if self.limit.shape != (len(self.axes),) or self.w.shape != self.limit.shape:
            raise ValueError("accel watch: one limit and one process bound per watched axis")
        self.tau_lo, self.tau_hi, self.delay, self.dt = float(tau_lo), float(tau_hi), float(delay), float(dt)
        self.e = self.limit.copy()
        self._t: float | None = None

    def reset(self, t: float) -> None:
        self.e, self._t = self.limit.copy(), float(t)

    def advance(self, tracker: LagTracker, t: float) -> None:
        """Carry E to the state stamped t (vehicle s); one process bound per control period passed."""
        if self._t is None or not tracker.started or not t > self._t:
            return
        e = tracker.drift_bound(self._t, t, self.e, self.tau_lo, self.tau_hi, self.delay, self.axes)
        periods = max(1, round((t - self._t) / self.dt))
        self.e = e + periods * self.w
        self._t = float(t)

    def beyond(self) -> tuple[int, float, float] | None:
        """(axis, E, limit) of a watched axis whose bound is beyond the budget's, else None."""
        for i, ax in enumerate(self.axes):
            if self.e[i] > self.limit[i]:
                return ax, float(self.e[i]), float(self.limit[i])
        return None


def accel_watch_of(cert: object) -> AccelWatch | None:
    """The :class:`AccelWatch` of a 3-axis response-lag certificate with a mismatch budget (its
    vertical a rests on the model alone); None otherwise (a planar certificate's a is measured or
    cross-checked against ATTITUDE)."""
    lag = lag_of(cert)
    raw = getattr(cert, "raw", None)
    mm = raw.get("mismatch") if isinstance(raw, dict) else None
    if lag is None or lag[1] < 3 or not isinstance(mm, dict):
        return None
    tau = lag[0]
    lo_hi = mm.get("tau_range") or [tau, tau]
    e, w = mm.get("estimate_e"), mm.get("process_w")
    j = 3 * 2 + 2  # the vertical a
    lim = float(e[j]) if isinstance(e, list) and len(e) > j else 0.0
    wa = float(w[j]) if isinstance(w, list) and len(w) > j else 0.0
    return AccelWatch([2], [lim], [wa], float(lo_hi[0]), float(lo_hi[1]), float(mm.get("delay", 0.0)),
                      float(cert.dt))  # type: ignore[attr-defined]


def lag_state(x_pv: Sequence[float] | Array, a: Sequence[float] | Array) -> Array:
    """[p, v] per axis and a per axis -> the certificate's [p, v, a] per axis."""
    pv = np.asarray(x_pv, dtype=np.float64).reshape(-1)
    acc = np.asarray(a, dtype=np.float64).reshape(-1)
    axes = acc.size
    if pv.size != 2 * axes:
        raise ValueError(f"lag state: {pv.size} position/velocity values for {axes} axes")
    out = np.empty(3 * axes)
    out[0::3], out[1::3], out[2::3] = pv[0::2], pv[1::2], acc
    return out


def accel_from_attitude(roll: float, pitch: float, yaw: float) -> tuple[float, float]:
    """The horizontal acceleration (a_n, a_e) that PX4's attitude (roll, pitch, yaw; rad) stands
    for (module docstring: body z axis R e3 = normalize(-a_n, -a_e, g))."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    r13 = cy * sp * cr + sy * sr
    r23 = sy * sp * cr - cy * sr
    r33 = cp * cr
    if not r33 > 0.0:
        return math.nan, math.nan  # upside down or level with the horizon: no acceleration setpoint
    return -G * r13 / r33, -G * r23 / r33


def attitude_of_accel(a_n: float, a_e: float, yaw: float = 0.0) -> tuple[float, float]:
    """(roll, pitch) of PX4's attitude for the horizontal acceleration (a_n, a_e) at ``yaw`` (the
    inverse of :func:`accel_from_attitude`; what a PX4-like vehicle reports)."""
    # rotate into the yaw frame: a_x forward, a_y right
    cy, sy = math.cos(yaw), math.sin(yaw)
    a_x, a_y = cy * a_n + sy * a_e, -sy * a_n + cy * a_e
    pitch = -math.atan2(a_x, G)
    roll = math.atan2(a_y, math.hypot(a_x, G))
    return roll, pitch


@dataclass(frozen=True)
class AttitudeCheck:
    """One cross-check: the acceleration the attitude shows, a_hat at its stamp, the worst error."""

    t: float
    a_attitude: tuple[float, ...]
    a_hat: tuple[float, ...]
    error: float
    tolerance: float

    @property
    def ok(self) -> bool:
        return self.error <= self.tolerance


def attitude_mismatch(
    tracker: LagTracker, t: float, roll: float, pitch: float, yaw: float, tolerance: float
) -> AttitudeCheck:
    """Compare a_hat(t) with the ATTITUDE stamped t on the horizontal axes (non-finite: a mismatch)."""
    a_n, a_e = accel_from_attitude(roll, pitch, yaw)
    ah = tracker.at(t)
    err = max(abs(a_n - float(ah[0])), abs(a_e - float(ah[1])))
    if not math.isfinite(err):
        err = math.inf
    return AttitudeCheck(float(t), (a_n, a_e), tuple(float(v) for v in ah[:2]), err, float(tolerance))


def arm_elapsed(dv_over_u: float, tau: float, limit: float = 0.2) -> float | None:
    """s >= 0 with s - tau (1 - e^(-s/tau)) = dv / u: how long a vehicle at rest (a = 0) has flown a
    constant u under the lag when its velocity has moved by dv (None if not in [0, limit])."""
    target = float(dv_over_u)
    if not math.isfinite(target) or target < 0.0:
        return None

    def g(s: float) -> float:
        return s - tau * _one_minus_phi(s, tau)

    if target > g(limit):
        return None
    lo, hi = 0.0, limit
    for _ in range(80):  # g is increasing: bisection to float resolution
        mid = 0.5 * (lo + hi)
        if g(mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def lag_of(cert: object) -> tuple[float, int] | None:
    """(tau, axes) of a ``lag_double_integrator`` certificate, else None."""
    raw = getattr(cert, "raw", None)
    model = raw.get("model") if isinstance(raw, dict) else None
    if not (isinstance(model, dict) and model.get("kind") == "lag_double_integrator"):
        return None
    tau = model.get("tau")
    if isinstance(tau, bool) or not isinstance(tau, int | float) or not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"lag certificate: model.tau must be a finite number > 0, got {tau!r}")
    m = int(cert.m)  # type: ignore[attr-defined]
    return float(tau), m


def attitude_tolerance_of(cert: object) -> float:
    """The cross-check's tolerance: the certificate's stated estimate error of a on the horizontal
    axes (mismatch.estimate_e; the guarantee allows a_hat to be off by that much), at least
    :data:`ATTITUDE_FLOOR`."""
    raw = getattr(cert, "raw", None)
    mm = raw.get("mismatch") if isinstance(raw, dict) else None
    e = mm.get("estimate_e") if isinstance(mm, dict) else None
    tol = 0.0
    if isinstance(e, list):
        vals = [float(v) for i, v in enumerate(e) if i % 3 == 2 and i < 6 and isinstance(v, int | float)]
        tol = max(vals) if vals else 0.0
    return max(ATTITUDE_FLOOR, tol)


def tracker_error_bound(cert: object) -> float | None:
    """How far the model-only a_hat may drift from the true a over the certificate's budget (m/s^2;
    None without a budget): per step the error e = a - a_hat moves as e+ = phi e + (phi' - phi)(a - u)
    + w_a + d_a, with phi = e^(-dt/tau), phi' that of any tau' in tau_range, |a - u| <= a_max + u_max
    (the safe and input boxes), w_a the budget's process_w on a, and d_a = (1 - e^(-delay/tau_lo))
    (u_max - u_min) what a setpoint applied up to ``delay`` late changes; the fixed point of the
    bound, sup over the steps, is (max |phi' - phi| (a_max + u_max) + w_a + d_a) / (1 - phi).
    Compared with estimate_e[a] at start-up: a larger value means the budget's stated error of a
    does not cover model-only tracking at the budget's extremes (the cross-check then flags steps).
    The largest of :func:`tracker_error_bounds`."""
    per_axis = tracker_error_bounds(cert)
    return None if per_axis is None else max(per_axis, default=0.0)


def tracker_error_bounds(cert: object) -> list[float] | None:
    """:func:`tracker_error_bound` per axis of the lag model (north, east(, down)); None without a
    budget. The vertical axis of a 3-axis certificate always rests on the model (ATTITUDE shows no
    thrust), so its entry is what the budget must cover there whatever ``--accel-estimate`` says."""
    lag = lag_of(cert)
    raw = getattr(cert, "raw", None)
    mm = raw.get("mismatch") if isinstance(raw, dict) else None
    if lag is None or not isinstance(mm, dict):
        return None
    tau, axes = lag
    dt = float(cert.dt)  # type: ignore[attr-defined]
    lo_hi = mm.get("tau_range") or [tau, tau]
    t_lo, t_hi = float(lo_hi[0]), float(lo_hi[1])
    phi = math.exp(-dt / tau)
    dphi = max(abs(math.exp(-dt / t) - phi) for t in (t_lo, t_hi))
    box_u = cert.input_box  # type: ignore[attr-defined]
    H = np.asarray(cert.H, dtype=np.float64)  # type: ignore[attr-defined]
    out: list[float] = []
    for i in range(axes):
        j = 3 * i + 2
        rows = H[:, j][np.all(np.delete(H, j, axis=1) == 0.0, axis=1)]
        a_max = 1.0 / float(np.max(np.abs(rows))) if rows.size and np.max(np.abs(rows)) > 0 else math.inf
        u_lo, u_hi = float(box_u.lower[i]), float(box_u.upper[i])
        u_max = max(abs(u_lo), abs(u_hi))
        w = mm.get("process_w")
        w_a = float(w[j]) if isinstance(w, list) and len(w) > j else 0.0
        d_a = -math.expm1(-float(mm.get("delay", 0.0)) / t_lo) * (u_hi - u_lo)
        out.append((dphi * (a_max + u_max) + w_a + d_a) / (1.0 - phi))
    return out


def resolve_accel_estimate(choice: str, cert: object, tolerance: float) -> str:
    """The achieved-acceleration source a flight uses: ``choice`` "model" or "attitude" as given;
    "auto": the model (a from the guard's own inputs, ATTITUDE only cross-checks it) when its drift
    over the budget (:func:`tracker_error_bound`) stays within ``tolerance``, the certified error of a,
    else the attitude (a measured from ATTITUDE each step), because the budget then does not cover
    model-only tracking and the proof would not apply at its extremes."""
    if choice not in ("auto", "model", "attitude"):
        raise ValueError(f"accel estimate must be 'auto', 'model' or 'attitude', got {choice!r}")
    if choice != "auto":
        return choice
    drift = tracker_error_bound(cert)
    return "model" if drift is None or drift <= tolerance else "attitude"
