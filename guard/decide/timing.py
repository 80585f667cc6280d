"""The guard's step schedule and timing: which state each step uses, when it is due, and when its
setpoint is sent (vehicle clock vs local clock).

Both modes step on the vehicle's clock (LOCAL_POSITION_NED.time_boot_ms):

* lockstep: a step is the vehicle's next LOCAL_POSITION_NED (the simulator's clock waits for the
  setpoint answering it); none within :data:`LOCKSTEP_STALE_S` of wall time is a stale step;
* real time: step k uses the state stamped tbm0 + k dt (the guard asks for LOCAL_POSITION_NED at
  ``--telemetry-rate`` so that such a state exists), due at its predicted arrival; later than
  ``--telemetry-timeout`` after that (or, with an application offset, than the send instant less
  :data:`DECIDE_BUDGET_S`) the step is stale. A stream that jumps by half a period or more is
  followed (:class:`guard.vehicle.schedule.StateSchedule`).

Delay compensation (real time, :class:`ApplyOffset`). The vehicle cannot apply u(k) at the instant
t_k its state was measured: the AI and the Supervisor take time, and a variable delay delta_k turns
into a model mismatch (u(k-1) flown for delta_k too long). With a *fixed* application offset delta,
the step is decided on the predicted state at the application instant,

    x~(k) = Phi(delta) x(t_k) + Gamma(delta) u(k-1)          (exact ZOH of x'' = u over delta)

and the setpoint is sent so that the vehicle applies it at t_k + delta (:meth:`ApplyOffset.send_time`,
with the vehicle-to-local clock offset of :class:`ClockOffset`). The applied states then follow
x~(k+1) = A x~(k) + B u(k) (II.9) up to jitter, so the guarantee, the residual check and the log are
about x~; the raw measurement is still checked against the safe set.

Decide ahead (the real-time default: ``--apply-offset-ms 80``). With ``--arm`` the
application instants are a grid s_k = s_1 + (k - 1) dt anchored at the *measured* arming instant
(guard.run.process), and step k is decided on x~(k) = Phi(tau) x(t) + Gamma(tau) u(k-1) with the
exact tau = s_k - t of the state it uses (``ApplyOffset.predict(..., tau)``), so the AI and the
Supervisor have most of the period, and only the send (guard.vehicle.sender) has a deadline.

Timing bound (:class:`TimingBound`): the vehicle applies u(k) at s_k + e, |e| <= eps measured
(POSITION_TARGET_LOCAL_NED); the worst case of that over [-eps, eps] is folded into the safety
monitor (guard.decide.step.supervise), and a measured |e| > eps voids the guarantee.

Everything here is pure (times are arguments); :class:`guard.vehicle.schedule.StateSchedule`
waits on the vehicle link for the state each step uses.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.model import double_integrator, lag_closed_form, lag_mismatch

__all__ = [
    "DECIDE_BUDGET_S",
    "LOCKSTEP_AI_S",
    "LOCKSTEP_STALE_S",
    "ApplyOffset",
    "ClockOffset",
    "TimingBound",
    "ai_deadline",
]

Array = NDArray[np.float64]

#: The lag model's timing bound splits [-eps, eps] into this many pieces (TimingBound).
LAG_PIECES = 4
#: Lockstep: no new state for this long (wall clock) after answering one is stale telemetry.
LOCKSTEP_STALE_S = 1.0
#: Lockstep: how long (wall clock) the guard waits for the AI's answer to a state. Simulated time
#: stands still while the guard waits, so the AI gets its period on the simulated clock and a
#: lockstep flight is deterministic on a loaded machine (a late answer still falls back).
LOCKSTEP_AI_S = 1.0
#: With an apply offset: the AI's deadline is this long before the scheduled send (Supervisor
#: step, record, send; the Supervisor's p99 is well under 1 ms).
DECIDE_BUDGET_S = 0.002


@dataclass(frozen=True)
class ApplyOffset:
    """A fixed application offset: step k's input takes effect at vehicle time t_k + ``delta``.

    ``Phi``, ``Gamma`` are the exact zero-order hold of the certificate's model over ``delta``
    (II.9 with dt -> delta); ``lead`` is how long before the application instant (vehicle clock,
    s) the setpoint is sent: positive for a vehicle that applies a setpoint at its next control
    tick after receipt (PX4), negative for one that applies it from the tick it arrived in
    (``safesec sim`` integrates each physics tick at its end with the newest setpoint).
    """

    delta: float
    lead: float
    Phi: Array
    Gamma: Array
    axes: int = 2
    #: A response-lag certificate's tau (state [p, v, a] per axis): Phi, Gamma are the lag model's
    #: exact ZOH over the offset (:func:`certificates.model.lag_closed_form`); None: x'' = u.
    lag_tau: float | None = None

    @classmethod
    def for_lag(cls, A: Any, B: Any, dt: float, tau: float, delta: float, lead: float = 0.0) -> ApplyOffset:
        """The offset for a response-lag certificate (x = [p, v, a] per axis, a' = (u - a) / tau):
        Phi(s), Gamma(s) = the exact ZOH of the lag model over s. ValueError unless A, B are its ZOH
        at dt or delta is not in [0, dt)."""
        A = np.asarray(A, dtype=np.float64)
        B = np.asarray(B, dtype=np.float64)
        if not (np.isfinite(delta) and 0.0 <= delta < dt):
            raise ValueError(f"apply offset {delta * 1e3:g} ms must be in [0, dt = {dt * 1e3:g} ms)")
        why = lag_mismatch(A, B, dt, tau)
        if why is not None:
            raise ValueError(why)
        axes = int(B.shape[1])
        Phi, Gamma = _lag(delta, float(tau), axes)
        return cls(float(delta), float(lead), Phi, Gamma, axes, float(tau))

    @classmethod
    def for_double_integrator(cls, A: Any, B: Any, dt: float, delta: float, lead: float = 0.0) -> ApplyOffset:
        """The offset for a certificate whose model is x'' = u per axis, x = [p_n, v_n, p_e, v_e]
        or [p_n, v_n, p_e, v_e, p_d, v_d] (the number of axes is B's column count, m = n / 2).

        Phi(tau) = blockdiag([[1, tau], [0, 1]]), Gamma(tau) = blockdiag([[tau^2 / 2], [tau]]): the
        dt-scaling of the model. ValueError unless Phi(dt), Gamma(dt) are the certificate's A, B
        (any other model needs its own continuous-time form) or delta is not in [0, dt).
        """
        A = np.asarray(A, dtype=np.float64)
        B = np.asarray(B, dtype=np.float64)
        if not (np.isfinite(delta) and 0.0 <= delta < dt):
            raise ValueError(f"apply offset {delta * 1e3:g} ms must be in [0, dt = {dt * 1e3:g} ms)")
        axes = int(B.shape[1]) if B.ndim == 2 and B.shape[1] >= 1 else 0
        if axes < 1:
            raise ValueError(f"model input matrix B has shape {B.shape}")
        phi_dt, gamma_dt = _double_integrator(dt, axes)
        if A.shape != phi_dt.shape or B.shape != gamma_dt.shape:
            raise ValueError(
                f"model is {A.shape[0]}-state, {B.shape[1]}-input, not the {axes}-axis double integrator"
            )
        scale = max(1.0, float(np.max(np.abs(A))), float(np.max(np.abs(B))))
        err = max(float(np.max(np.abs(A - phi_dt))), float(np.max(np.abs(B - gamma_dt))))
        if err > 1e-9 * scale:
            raise ValueError(f"model (A, B) is not the exact ZOH of x'' = u per axis at dt (off by {err:.3g})")
        Phi, Gamma = _double_integrator(delta, axes)
        return cls(float(delta), float(lead), Phi, Gamma, axes)

    def predict(self, x: Array, u_flying: Array, tau: float | None = None) -> Array:
        """x~ = Phi(tau) x(t_k) + Gamma(tau) u(k-1): the state when u(k) takes effect, tau after
        the measurement (default tau = delta; the process passes the exact tau = s_k - t_k when
        its application grid s_k = s_1 + (k - 1) dt is anchored at the measured arming instant)."""
        if tau is None or tau == self.delta:
            Phi, Gamma = self.Phi, self.Gamma
        elif self.lag_tau is not None:
            Phi, Gamma = _lag(float(tau), self.lag_tau, self.axes)
        else:
            Phi, Gamma = _double_integrator(float(tau), self.axes)
        return np.asarray(Phi @ np.asarray(x, np.float64) + Gamma @ np.asarray(u_flying, np.float64))

    def send_time(self, t_step: float, clock_offset: float) -> float:
        """Local time (the clock of ``clock_offset``) at which to send step k's setpoint, for the
        step's vehicle time ``t_step``: vehicle time t_k + delta - lead, as local = vehicle + offset."""
        return t_step + self.delta - self.lead + clock_offset


@dataclass(frozen=True)
class TimingBound:
    """The worst case of an application error |e| <= eps on the next state (double integrator).

    The model assumes u(k) takes effect at s_k (the application instant). Applied at s_k + e
    instead, over the period [s_k, s_k + dt] with u(k-1) flown before the switch, the state at
    s_{k+1} differs from the model's f(x, u) = A x + B u by, per axis (a = the axis' input,
    du = u(k-1) - u(k)),

        dv = du e,        dp = du integral_0^e (dt - t) dt = du e (dt - e/2)

    (the switch time enters the ZOH integral p(dt) = p0 + v0 dt + integral_0^dt (dt - t) a(t) dt).
    The same formula holds for e < 0 (u(k) flown |e| early, before s_k: dv(s_k) = -du |e|,
    dp(s_k) = -du e^2 / 2, propagated over dt). So w(e) = e (dt G_p + G_v) - (e^2 / 2) G_p with
    G_p, G_v the position / velocity rows of du, and the worst case of the safety barrier

        max_{|e| <= eps} B(f(x, u) + w(e)) = max |L^-1 (y + c1 e + c2 e^2)|^2 - c1     (III.7)

    is a quartic in e: exact at the end points and the real roots of its derivative (a cubic)
    inside [-eps, eps]. Later switches (of u(k+1)) are the next step's e. ``eps``: s; 0 disables.

    The response-lag model (``lag_tau``, x = [p, v, a] per axis, :meth:`for_lag`). With Phi, Gamma
    its exact ZOH (continuous-time A_c, B_c), the same switch gives per axis

        w(e) = Phi(dt - e) Gamma(e) du = (integral_{dt-e}^{dt} Phi(s) B_c ds) du       (e >= 0)
        w(e) = -Phi(dt) Gamma(|e|) du = -(integral_{dt}^{dt+|e|} Phi(s) B_c ds) du       (e < 0)

    and every entry of Phi(s) B_c is >= 0 (the response of p, v, a to a unit input: s - tau (1 -
    e^(-s/tau)), 1 - e^(-s/tau), e^(-s/tau) / tau), so every component of w(e) is monotone in e over
    [-eps, eps]. Over each of ``LAG_PIECES`` pieces of [-eps, eps], w(e) therefore lies in the box
    spanned by its values at the piece's ends, and the convex |L^-1 (y + w)|^2 takes its maximum
    over a box at a vertex: the maximum over the pieces' vertices bounds the worst case from above
    (sound; it converges to the exact value as the pieces shrink).
    """

    eps: float
    dt: float
    Linv: Array  # L^-1, Q = L L' (the certificate's S = {x' Q^-1 x <= c1})
    lag_tau: float | None = None

    @classmethod
    def for_lag(cls, Q: Any, dt: float, eps: float, tau: float) -> TimingBound:
        """The bound on a response-lag certificate (state [p, v, a] per axis, a' = (u - a) / tau)."""
        tb = cls.for_certificate(Q, dt, eps)
        if not (np.isfinite(tau) and tau > 0):
            raise ValueError(f"lag tau must be > 0, got {tau!r}")
        return cls(tb.eps, tb.dt, tb.Linv, float(tau))

    def _lag_w(self, e: float) -> Array:
        """Per axis, the 3-vector w(e) / du of the lag model."""
        tau = float(self.lag_tau)  # type: ignore[arg-type]
        if e == 0.0:
            return np.zeros(3)
        if e > 0.0:
            _, G = lag_closed_form(e, tau, 1)
            Phi, _ = lag_closed_form(self.dt - e, tau, 1)
            return np.asarray((Phi @ G).reshape(-1))
        _, G = lag_closed_form(-e, tau, 1)
        Phi, _ = lag_closed_form(self.dt, tau, 1)
        return np.asarray(-(Phi @ G).reshape(-1))

    def _lag_worst(self, y: Array, du: Array) -> float:
        d = np.asarray(du, dtype=np.float64).reshape(-1)
        n = 3 * d.size
        cache = getattr(self, "_lag_cache", None)
        if cache is None:
            es = np.linspace(-self.eps, self.eps, LAG_PIECES + 1)
            cache = np.array([self._lag_w(float(e)) for e in es])  # (P+1, 3)
            object.__setattr__(self, "_lag_cache", cache)
        # per piece: the box [w(e_j), w(e_j+1)] per component; all its vertices (2^n per piece)
        W = cache  # (P+1, 3)
        full = np.zeros((W.shape[0], n))
        for i in range(d.size):
            full[:, 3 * i:3 * i + 3] = W * d[i]
        bits = ((np.arange(2 ** n)[:, None] >> np.arange(n)[None, :]) & 1).astype(bool)  # (2^n, n)
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        worst = -np.inf
        for j in range(full.shape[0] - 1):
            verts = np.where(bits, full[j + 1][None, :], full[j][None, :])  # (2^n, n)
            z = (y[None, :] + verts) @ self.Linv.T
            worst = max(worst, float(np.max(np.einsum("ij,ij->i", z, z))))
        return worst

    @classmethod
    def for_certificate(cls, Q: Any, dt: float, eps: float) -> TimingBound:
        if not (np.isfinite(eps) and 0.0 <= eps < dt / 2):
            raise ValueError(f"timing bound {eps * 1e3:g} ms must be in [0, dt/2 = {dt * 500:g} ms)")
        L = np.linalg.cholesky(np.asarray(Q, dtype=np.float64))
        return cls(float(eps), float(dt), np.asarray(np.linalg.inv(L), dtype=np.float64))

    def deviation(self, du: Array, e: float) -> Array:
        """w(e): the next-state deviation for an application error e (s), x = position/velocity
        pairs per axis ([p_n, v_n, p_e, v_e] or with [p_d, v_d]; one du per axis), or [p, v, a] per
        axis on the response-lag model (the class docstring's w(e), exact)."""
        d = np.asarray(du, dtype=np.float64).reshape(-1)
        if self.lag_tau is not None:
            w_axis = self._lag_w(float(e))
            return np.concatenate([di * w_axis for di in d])
        dp, dv = d * e * (self.dt - e / 2.0), d * e
        w = np.empty(2 * d.size)
        w[0::2], w[1::2] = dp, dv
        return w

    def worst_quadratic(self, y: Array, du: Array) -> float:
        """max_{|e| <= eps} |L^-1 (y + w(e))|^2 for the nominal next state y = f(x, u) (any axes;
        on the lag model an upper bound, see the class docstring)."""
        if self.lag_tau is not None:
            return self._lag_worst(y, du)
        d = np.asarray(du, dtype=np.float64).reshape(-1)
        gp = np.zeros(2 * d.size)
        gv = np.zeros(2 * d.size)
        gp[0::2] = d
        gv[1::2] = d
        c0 = self.Linv @ np.asarray(y, dtype=np.float64)
        c1 = self.Linv @ (self.dt * gp + gv)
        c2 = self.Linv @ (-0.5 * gp)
        # f(e) = |c0 + c1 e + c2 e^2|^2, coefficients lowest first
        f = np.array([c0 @ c0, 2 * c0 @ c1, c1 @ c1 + 2 * c0 @ c2, 2 * c1 @ c2, c2 @ c2])
        cands = [-self.eps, self.eps]
        df = np.polynomial.polynomial.polyder(f)
        if np.any(df != 0.0):
            for r in np.polynomial.polynomial.polyroots(np.trim_zeros(df, "b")):
                if abs(r.imag) < 1e-12 and -self.eps < r.real < self.eps:
                    cands.append(float(r.real))
        return float(max(np.polynomial.polynomial.polyval(np.array(cands), f)))


def _double_integrator(tau: float, axes: int = 2) -> tuple[Array, Array]:
    """Phi(tau), Gamma(tau): the exact ZOH of x'' = u per axis over tau (:mod:`certificates.model`)."""
    return double_integrator(tau, axes)


def _lag(s: float, tau: float, axes: int) -> tuple[Array, Array]:
    """Phi(s), Gamma(s) of the lag model (s = 0: I, 0)."""
    if s == 0.0:
        return np.eye(3 * axes), np.zeros((3 * axes, axes))
    return lag_closed_form(s, tau, axes)


class ClockOffset:
    """Vehicle clock -> local clock: offset = local - vehicle, robustly from telemetry arrivals.

    Every arrival is ``local = vehicle + offset + latency`` with latency >= 0, so the minimum of
    (arrival - time_boot_ms) over a sliding window of vehicle time is the offset plus the smallest
    latency seen (a monotonic deque: O(1) per sample). Pure: both times are arguments. A vehicle
    clock that goes backwards (a reboot) starts the window again.
    """

    def __init__(self, window_s: float = 2.0) -> None:
        self.window = float(window_s)
        self._q: deque[tuple[float, float]] = deque()  # (vehicle time, offset), offsets increasing
        self._last_t: float | None = None

    def observe(self, t_vehicle: float, t_local: float) -> None:
        if self._last_t is not None and t_vehicle < self._last_t:
            self._q.clear()
        self._last_t = t_vehicle
        off = t_local - t_vehicle
        while self._q and self._q[-1][1] >= off:
            self._q.pop()
        self._q.append((t_vehicle, off))
        while self._q[0][0] < t_vehicle - self.window:
            self._q.popleft()

    @property
    def offset(self) -> float | None:
        """local - vehicle (s), or None before the first sample."""
        return self._q[0][1] if self._q else None

    def local(self, t_vehicle: float) -> float | None:
        off = self.offset
        return None if off is None else t_vehicle + off


def ai_deadline(
    tick: float, dt: float, deadline_fraction: float, lockstep: bool, send_at: float | None
) -> float:
    """The instant (local clock) by which the AI's setpoint for a state received at ``tick`` must
    be in: ``deadline_fraction`` of the period (lockstep: up to :data:`LOCKSTEP_AI_S` of wall
    time), and with an application offset at most :data:`DECIDE_BUDGET_S` before the send."""
    deadline = tick + deadline_fraction * dt
    if lockstep:
        deadline = tick + max(deadline_fraction * dt, LOCKSTEP_AI_S)
    if send_at is not None:
        deadline = min(deadline, send_at - DECIDE_BUDGET_S)
    return deadline
