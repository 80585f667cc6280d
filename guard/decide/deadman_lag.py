"""Dead-man safety on the response-lag model: the check of :mod:`guard.decide.deadman` for a
``lag_double_integrator`` certificate (state [p, v, a] per axis). Pure.

The question is the same: if the guard dies right after sending u, the vehicle flies u until the
offboard stream is declared lost (a duration tau_f anywhere in ``hold.fly_window(COM_OF_LOSS_T)``),
then Hold brakes to rest; does that continuous trajectory stay in the certificate's safe box
(including the achieved-acceleration rows |a| <= a_max)? Here every acceleration the vehicle is
asked for, u and then the Hold demand, goes through the first-order response a' = (c - a) / tau of
the certificate (the sim's ``--actuator-tau`` on every guarded axis, :mod:`sim.vehicle.dynamics`).

Model (the sim's PD Hold law, SIM_HOLD_MODEL 0; PX4's own Hold planner is not covered on the lag
model and is refused in one line):

1. Fly phase, per axis from (p0, v0, a0) with u held (tilt-saturated as the sim does; a_d clipped
   to +-accel_z_limit): a(t) = u + (a0 - u) e^(-t/tau), v and p its exact integrals (closed form).
   Checked on a grid of step <= 2.5 ms over [0, max fly window] with the chord bound: a function
   with |f''| <= F deviates from its chord over a cell of width d by at most F d^2 / 8 (p'' = a,
   |a| <= max(|a0|, |u|); v'' = a' with |a'| <= |u - a0| / tau); a is monotone, so its ends bound it.
2. Hold phase, entered at a physics tick with (p1, v1, a1). Horizontal: target
   p_t = p1 + v1 |v1| / (2 MPC_ACC_HOR), demand c = SIM_HOLD_KP (p_t - p) - SIM_HOLD_KD v at every
   tick, held over it, through the lag. Unsaturated this is, per axis, the linear tick map
   z+ = M z on z = (e, v, a), e = p - p_t, M = A_h + B_h K (A_h, B_h the lag model's exact ZOH over
   the tick, :func:`certificates.model.lag_closed_form`; K = [-kp, -kd, 0]). The trajectory is
   Z_k = M^k z1 with M^k tabulated once over a horizon of ``horizon`` s; past it, every later
   state is z_k = M^j z_N, so |z_k| <= G_inf |z_N| entrywise with G_inf = sup over all j >= 0 of
   |M^j| (the maximum over the first 20000 powers, and past them a Lyapunov bound: with
   M' P M - P = -I, z' P z shrinks by 1 - 1/lambda_max(P) per step). Between ticks the chord bound again (p'' = a with
   |a| <= max(|a|, |c|) of the tick, v'' = a' with |a'| <= |c - a| / tau). The trajectory must stay
   unsaturated (demand norm below g tan MPC_TILTMAX_AIR at every tick, tail included), else the
   command is judged not dead-man safe (not modelled). Vertical (3 axes): Hold holds the entry
   altitude, c = MPC_Z_VEL_P_ACC (MPC_Z_P (z1 - z) - v), the same way, unsaturated (velocity
   setpoint within MPC_Z_VEL_MAX_UP / _DN, |c| <= accel_z_limit).
3. The fly duration tau_f is not known exactly: the check evaluates ``samples`` durations evenly
   over the window and adds, to every bound, what the nearest sample can miss: the entry state moves
   by at most (|v| d, |a| d, |a'| d) over half a spacing d, the target by |dp1| + |v1| |dv1| / A,
   and the Hold trajectory by G dz with G = max_k |M^k| (entrywise).

Every approximation above is on the safe side (an upper bound of the excursion), so ``margin`` is a
lower bound of the exact one and ``safe`` never passes a command the model would not.

Tables (what :meth:`LagDeadmanCheck.margin` computes per call; :meth:`LagDeadmanCheck.margin_sampled`
is steps 1-3 as written above, kept as the reference and for what the tables do not reach).
The Hold trajectory from z1 = (e1, v1, a1) is M^k z1, linear in z1, and horizontally
e1 = -r v1 with r = |v1_horizontal| / (2 MPC_ACC_HOR) (vertically r = 0). So every extreme the
check needs (sup and inf over all ticks k >= 0, tail included, of e, v, a and the demand c = K z)
is a positively homogeneous function of z1, and over the two charts
    chart 1 (|a1| <= |v1|): z1 = v1 (-r, 1, q),   q = a1 / v1 in [-1, 1], r in [0, r_max],
    chart 2 (|a1| > |v1|):  z1 = a1 (-r', q', 1), q' = v1 / a1 in (-1, 1), r' = r q' in [-r_max, r_max],
it is f times a function of two numbers that is *convex* (a sup: a sup over k of linear functions,
the tail G_inf |M^N w| a norm) or *concave* (an inf); for f < 0 sup and inf swap. These are
tabulated once per certificate on a grid (``TABLE_NR`` x ``TABLE_NQ`` vertices per chart, r_max
from the box's largest entry speed times ``TABLE_SPEED_FACTOR``), exactly at the vertices, widened
by a relative ``TABLE_PAD``; between vertices the barycentric interpolation on the cell's triangle
lies above a convex function and below a concave one, so it bounds them on the safe side. Per call
the fly phase is closed form (a at its ends, v at its ends and where a = 0, p at 0, hi / 2 and hi
with the chord bound), the fly duration is sampled once, at the middle of the window, with what it
misses over half the window bounded as in step 3 (|v|, |a| and |a'| = |a0 - u| e^(-lo / tau) / tau
over the window; through G_inf, the sup of every power), and each axis' Hold extremes come from one
table interpolation, in plain floats (no numpy per call; ``safesec bench --decision`` times it).
An entry speed beyond
the tables (far outside the box) or an input that is not 3 m and m plain numbers takes the sampled
form.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import solve_discrete_lyapunov

from certificates.errors import ConfigError
from certificates.format import Certificate
from certificates.model import lag_closed_form, lag_mismatch
from guard.decide.deadman import EPS_MARGIN, HoldModel

__all__ = ["LagDeadmanCheck", "lag_box_of"]

Array = NDArray[np.float64]
Vec = Sequence[float] | Array


def lag_box_of(cert: Certificate) -> tuple[Array, Array]:
    """Per coordinate of [p, v, a] per axis: (hu, hl), the largest positive and the most negative H
    coefficient (0: side not bounded). ValueError unless H is an axis-aligned box."""
    n = cert.n
    hu = np.zeros(n)
    hl = np.zeros(n)
    for i, row in enumerate(np.asarray(cert.H, dtype=np.float64).tolist()):
        nz = [j for j, v in enumerate(row) if v != 0.0]
        if len(nz) > 1:
            raise ValueError(f"dead-man check supports axis-aligned box safe sets only: H row {i} couples "
                             f"coordinates {nz}")
        if not nz:
            continue
        j = nz[0]
        if row[j] > 0:
            hu[j] = max(hu[j], row[j])
        else:
            hl[j] = min(hl[j], row[j])
    return hu, hl


def _sup_powers(M: Array, P: Array, r: Array, long_s: int = 20000) -> Array:
    """sup over every j >= 0 of |M^j| entrywise: the maximum over the first ``long_s`` powers, and
    past them the Lyapunov bound (M' P M = P - I: z' P z shrinks by the factor 1 - 1/lambda_max(P)
    per step, so |(M^j)_ab| <= r_a sqrt(P_bb) (1 - 1/lambda_max(P))^(j/2))."""
    G = np.abs(np.eye(3))
    Mj = np.eye(3)
    for _ in range(long_s):
        Mj = M @ Mj
        G = np.maximum(G, np.abs(Mj))
    lam = float(np.max(np.linalg.eigvalsh(P)))
    beyond = np.outer(r, np.sqrt(np.diag(P))) * (1.0 - 1.0 / lam) ** (long_s / 2.0)
    return np.asarray(np.maximum(G, beyond))


def _powers(M: Array, n: int) -> Array:
    out = np.empty((n + 1, 3, 3))
    out[0] = np.eye(3)
    for k in range(n):
        out[k + 1] = M @ out[k]
    return out


def _traj(Mk2: Array, z1: Array) -> Array:
    """Y[k, :, s] = M^k z1[s] for the tabulated powers Mk2 ((N+1) 3, 3) and entries z1 (S, 3):
    (N+1, 3, S), the time axis first (reductions over it are contiguous)."""
    return (Mk2 @ z1.T).reshape(Mk2.shape[0] // 3, 3, -1)


#: The Hold tables' grids: chart 1 over (r, q) in [0, r_max] x [-1, 1], chart 2 over (r', q') in
#: [-r_max, r_max] x [-1, 1] (module docstring, "Tables"); r_max = this many times the largest
#: entry speed the box allows, over 2 MPC_ACC_HOR. On 1500 random states per profile, 33 x 129
#: vertices moved the margin's p99 loss against :meth:`LagDeadmanCheck.margin_sampled` by less than
#: 1e-4 (0.0045 here, 0.0054 in 3D; it is the one fly-duration sample's, not the grid's) at twice the
#: build time.
TABLE_NR, TABLE_NQ, TABLE_SPEED_FACTOR = 17, 65, 1.25
#: Rounding of the tables and of their interpolation: every bound widened by this, relative to the
#: size of its terms (an upper bound is never tight, so widening is always on the safe side).
TABLE_PAD = 1e-12


def _hold_tables(Mk: Array, G_inf: Array, K: Array, r_max: float, nr: int,
                 nq: int) -> tuple[list[list[tuple[float, ...]]], tuple[float, float, float, float]]:
    """Per chart, per grid vertex w (chart 1: w = (-r, 1, q); chart 2: w = (-r', q', 1)), the eight
    numbers (sup, inf of e; of v; of a; of the demand c = K z) over every tick k >= 0 of the Hold
    trajectory M^k w: the tabulated powers ``Mk`` ((N+1) 3, 3) and past them the tail bound
    |M^k w| <= G_inf |M^N w| entrywise. Vertex index iq * n_r + ir. Also the grids (r0 of chart 1,
    dr, r0 of chart 2, dq)."""
    N1 = Mk.shape[0] // 3
    r1 = np.linspace(0.0, r_max, nr)
    r2 = np.linspace(-r_max, r_max, 2 * nr - 1)
    q = np.linspace(-1.0, 1.0, nq)
    out = []
    for chart, rg in ((1, r1), (2, r2)):
        R2, Q2 = np.meshgrid(rg, q)  # (nq, nr): index iq * nr + ir after ravel
        R, Qg = R2.ravel(), Q2.ravel()
        W = np.stack([-R, np.ones_like(R), Qg]) if chart == 1 else np.stack([-R, Qg, np.ones_like(R)])
        vals = np.empty((8, W.shape[1]))
        step = 512
        for s0 in range(0, W.shape[1], step):
            Wc = W[:, s0 : s0 + step]
            Y = (Mk @ Wc).reshape(N1, 3, -1)
            c = K[0] * Y[:, 0, :] + K[1] * Y[:, 1, :]  # K[2] = 0
            tail = G_inf @ np.abs(Y[-1])  # (3, S)
            tail_c = abs(K[0]) * tail[0] + abs(K[1]) * tail[1]
            for i in range(3):
                vals[2 * i, s0 : s0 + step] = np.maximum(Y[:, i, :].max(axis=0), tail[i])
                vals[2 * i + 1, s0 : s0 + step] = np.minimum(Y[:, i, :].min(axis=0), -tail[i])
            vals[6, s0 : s0 + step] = np.maximum(c.max(axis=0), tail_c)
            vals[7, s0 : s0 + step] = np.minimum(c.min(axis=0), -tail_c)
        scale = TABLE_PAD * (1.0 + np.abs(vals))
        vals[0::2] += scale[0::2]
        vals[1::2] -= scale[1::2]
        if not np.all(np.isfinite(vals)):
            raise ConfigError("hold model: the Hold tables of the lag dead-man check are not finite")
        out.append([tuple(col) for col in vals.T.tolist()])
    grids = (float(r1[0]), float(r1[1] - r1[0]), float(r2[0]), float(q[1] - q[0]))
    return out, grids


def _interp(tab: list[tuple[float, ...]], nr: int, fx: float, fy: float, f: float) -> list[float]:
    """f times the eight bounds at fractional grid position (fx, fy) (ir + fr, iq + fq): barycentric
    interpolation on the cell's triangle. Each sup is convex in w (a sup of linear functions, the
    tail a norm), each inf concave, so this is an upper (lower) bound of the sup (inf) in between;
    for f < 0 the sups and infs swap (returned in the order sup, inf of e, v, a, c all the same).
    :meth:`LagDeadmanCheck.margin` runs this inline; the tests hold it against the trajectory."""
    ir = min(int(fx), nr - 2)
    fr = fx - ir
    iq = min(int(fy), (len(tab) // nr) - 2)
    fq = fy - iq
    k = iq * nr + ir
    if fr + fq <= 1.0:
        f0, f1, f2 = tab[k], tab[k + 1], tab[k + nr]  # (0,0), (1,0), (0,1)
    else:
        f0, f1, f2 = tab[k + nr + 1], tab[k + nr], tab[k + 1]  # (1,1), (0,1), (1,0)
        fr, fq = 1.0 - fr, 1.0 - fq  # the weights of (0,1) and (1,0)
    w1, w2 = f * fr, f * fq
    w0 = f - w1 - w2
    out = [w0 * a + w1 * b + w2 * c for a, b, c in zip(f0, f1, f2, strict=True)]
    if f < 0.0:
        out[0::2], out[1::2] = out[1::2], out[0::2]
    return out


class LagDeadmanCheck:
    """The dead-man check on a lag certificate (module docstring); the interface of
    :class:`guard.decide.deadman.DeadmanCheck` (``safe``, ``margin``, ``fly_window``, ``eps``)."""

    def __init__(self, cert: Certificate, loss_timeout: float, hold: HoldModel | None = None,
                 *, fly_window: tuple[float, float] | None = None, eps: float = EPS_MARGIN,
                 horizon: float = 3.0, samples: int = 5) -> None:
        hold = HoldModel() if hold is None else hold
        model = cert.raw.get("model")
        tau = model.get("tau") if isinstance(model, dict) else None
        if not (isinstance(model, dict) and model.get("kind") == "lag_double_integrator"
                and isinstance(tau, int | float) and not isinstance(tau, bool) and tau > 0):
            raise ValueError("the lag dead-man check needs a lag_double_integrator certificate")
        if hold.kind != "sim":
            raise ConfigError("dead-man check on the response-lag model covers the sim's PD Hold law "
                              "(SIM_HOLD_MODEL 0) only, not PX4's Hold planner")
        axes = cert.m
        if cert.n != 3 * axes or axes not in (2, 3):
            raise ValueError(f"lag dead-man check needs n = 3 m with 2 or 3 axes, got n={cert.n}, m={axes}")
        why = lag_mismatch(np.asarray(cert.A, np.float64), np.asarray(cert.B, np.float64), cert.dt, float(tau))
        if why is not None:
            raise ValueError(f"dead-man check: {why}")
        if isinstance(loss_timeout, bool) or not isinstance(loss_timeout, int | float) \
                or not math.isfinite(loss_timeout) or loss_timeout < 0:
            raise ValueError(f"loss_timeout must be a finite number >= 0, got {loss_timeout!r}")
        if not (math.isfinite(eps) and eps >= 0.0):
            raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
        self.cert, self.hold, self.eps = cert, hold, float(eps)
        self.loss_timeout = float(loss_timeout)
        self.tau = float(tau)
        self.axes = axes
        win = hold.fly_window(self.loss_timeout) if fly_window is None else fly_window
        lo, hi = (float(v) for v in win)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
            raise ValueError(f"fly_window must be 0 <= lo <= hi, finite, got {fly_window!r}")
        self.fly_window = (lo, hi)
        self._hu, self._hl = lag_box_of(cert)
        h = hold.period
        self._h = h
        A_h, B_h = lag_closed_form(h, self.tau, 1)
        n_ticks = max(1, math.ceil(horizon / h))
        self._K_h = np.array([-hold.kp, -hold.kd, 0.0])
        self._K_v = np.array([-hold.z_p * hold.z_vel_p, -hold.z_vel_p, 0.0])
        self._laws = []
        for K in (self._K_h, self._K_v)[: (2 if axes == 3 else 1)]:
            assert K[2] == 0.0  # the demand uses e and v only
            M = A_h + B_h @ K[None, :]
            if max(abs(np.linalg.eigvals(M))) >= 1.0:
                raise ConfigError("hold model: the Hold loop with the response lag is not stable; not modelled")
            Mk = _powers(M, n_ticks)
            P = solve_discrete_lyapunov(M.T, np.eye(3))
            r = np.sqrt(np.diag(np.linalg.inv(P)))  # |row_i z| <= sqrt(z' P z) r_i
            G = np.max(np.abs(Mk), axis=0)
            G_inf = _sup_powers(M, P, r)
            self._laws.append((np.ascontiguousarray(Mk.reshape(-1, 3)), G_inf, G, K))
        self._taus = np.linspace(lo, hi, max(2, int(samples))) if hi > lo else np.array([lo])
        self._half = 0.5 * (hi - lo) / max(1, len(self._taus) - 1) if hi > lo else 0.0
        n_fly = max(2, math.ceil(hi / 0.0025) + 1)
        self._t_fly = np.linspace(0.0, hi, n_fly)
        self._d_fly = hi / (n_fly - 1) if hi > 0 else 0.0
        self._L = hold.accel_limit
        self._ex_fly, self._one_fly = np.exp(-self._t_fly / self.tau), -np.expm1(-self._t_fly / self.tau)
        self._ex_s, self._one_s = np.exp(-self._taus / self.tau), -np.expm1(-self._taus / self.tau)
        self._build_fast(h)

    def _build_fast(self, h: float) -> None:
        """The constants and tables of :meth:`margin` (module docstring, "Tables")."""
        tau, (lo, hi) = self.tau, self.fly_window
        self._hu_l, self._hl_l = self._hu.tolist(), self._hl.tolist()
        self._tm = 0.5 * (lo + hi)  # the one sampled fly duration, and what it misses either side
        self._dm = 0.5 * (hi - lo)
        self._ex_m, self._one_m = math.exp(-self._tm / tau), -math.expm1(-self._tm / tau)
        self._ex_lo, self._ex_hi, self._one_hi = math.exp(-lo / tau), math.exp(-hi / tau), -math.expm1(-hi / tau)
        # p(t) = p0 + v0 t + u q(t) + d0 tau l(t), q = t^2 / 2, l = t - tau (1 - e^(-t / tau)): at the
        # fly phase's middle position sample, at its end and at the middle of the window
        def ql(t: float) -> tuple[float, float]:
            return 0.5 * t * t, t + tau * math.expm1(-t / tau)

        self._fly_c = (0.5 * hi, *ql(0.5 * hi))
        self._pq_hi, self._pq_m = ql(hi), ql(self._tm)
        self._d2_fly = (0.5 * hi) ** 2 / 8.0  # the chord bound over half the fly phase
        self._rows = [(j, hu, hl) for j, (hu, hl) in enumerate(zip(self._hu_l, self._hl_l, strict=True))
                      if hu > 0.0 or hl < 0.0]
        self._z_vel_min = min(self.hold.z_vel_max_up, self.hold.z_vel_max_dn)
        self._h2 = h * h / 8.0
        vel = [1 + 3 * i for i in range(self.axes)]
        vmax = [max(1.0 / self._hu[i] if self._hu[i] > 0 else math.inf,
                    -1.0 / self._hl[i] if self._hl[i] < 0 else math.inf) for i in vel]
        s_max = math.hypot(vmax[0], vmax[1])
        self._fast: list[tuple[Any, ...]] | None = None
        if not math.isfinite(s_max):
            return  # an unbounded entry speed: no table reaches; the sampled form throughout
        A = self.hold.brake_accel
        r_max = TABLE_SPEED_FACTOR * s_max / (2.0 * A)
        self._r_max = r_max
        fast = []
        for Mk, G_inf, _G, K in self._laws:
            tabs, (r01, dr, r02, dq) = _hold_tables(Mk, G_inf, K, r_max, TABLE_NR, TABLE_NQ)
            fast.append((tabs[0], tabs[1], r01, dr, r02, dq, G_inf.tolist(), abs(float(K[0])), abs(float(K[1]))))
        self._fast = fast
        self._dims = (TABLE_NR, 2 * TABLE_NR - 1, TABLE_NQ)  # the tables' vertices per row (charts 1, 2), rows

    # ------------------------------------------------------------------ the check

    def safe(self, x: Vec, u: Vec) -> bool:
        return self.margin(x, u) > self.eps

    def margin(self, x: Vec, u: Vec) -> float:
        """A lower bound of min over the trajectory and the H rows of 1 - a_i' x(t); -inf if unusable.

        The tabulated form (module docstring, "Tables"), in plain floats; :meth:`margin_sampled`
        where the tables do not reach (an entry speed beyond them) or the input is not 3 m and m
        plain numbers."""
        fast = self._fast
        if fast is None:
            return self.margin_sampled(x, u)
        m = self.axes
        try:
            xs = list(map(float, x))
            us = list(map(float, u))
        except (TypeError, ValueError):
            return self.margin_sampled(x, u)
        if len(xs) != 3 * m or len(us) != m:
            return self.margin_sampled(x, u)
        isf = math.isfinite
        if not all(map(isf, xs)) or not all(map(isf, us)):
            return -math.inf
        hold, tau, L = self.hold, self.tau, self._L
        nrm = math.hypot(us[0], us[1])
        if nrm > L:  # the sim's tilt saturation of the flown command
            us[0] *= L / nrm
            us[1] *= L / nrm
        if m == 3:
            zl = hold.accel_z_limit
            us[2] = -zl if us[2] < -zl else (zl if us[2] > zl else us[2])
        hi_t, dm, tm = self.fly_window[1], self._dm, self._tm
        ex_m, one_m, ex_lo, ex_hi, one_hi = self._ex_m, self._one_m, self._ex_lo, self._ex_hi, self._one_hi
        d2, (t_c, q_c, l_c), (q_hi, l_hi), (q_m, l_m) = self._d2_fly, self._fly_c, self._pq_hi, self._pq_m
        lo_c = [0.0] * (3 * m)
        hi_c = [0.0] * (3 * m)
        ent = []
        for i in range(m):
            j = 3 * i
            p0, v0, a0 = xs[j], xs[j + 1], xs[j + 2]
            ui = us[i]
            d0 = a0 - ui
            dt = d0 * tau
            # 1. the fly phase: a monotone (its ends), v exact (its ends and where a = 0), p at
            # 0, hi / 2, hi with the chord bound between them (|p''| = |a| <= max(|a0|, |u|))
            pc = p0 + v0 * t_c + ui * q_c + dt * l_c  # p(t) = p0 + v0 t + u t^2 / 2 + d0 tau (t - tau (1 - e))
            pe = p0 + v0 * hi_t + ui * q_hi + dt * l_hi
            aa0 = a0 if a0 >= 0.0 else -a0
            au = ui if ui >= 0.0 else -ui
            pad = (aa0 if aa0 > au else au) * d2
            plo = p0 if p0 < pc else pc
            plo = plo if plo < pe else pe
            phi = p0 if p0 > pc else pc
            phi = phi if phi > pe else pe
            a_end = ui + d0 * ex_hi
            v_end = v0 + ui * hi_t + dt * one_hi
            vlo, vhi = (v0, v_end) if v0 < v_end else (v_end, v0)
            if d0 != 0.0:
                rr = -ui / d0
                if ex_hi < rr < 1.0:
                    ts = -tau * math.log(rr)
                    vs = v0 + ui * ts + dt * (1.0 - rr)
                    if vs < vlo:
                        vlo = vs
                    elif vs > vhi:
                        vhi = vs
            lo_c[j], hi_c[j] = plo - pad, phi + pad
            lo_c[j + 1], hi_c[j + 1] = vlo, vhi
            lo_c[j + 2], hi_c[j + 2] = (a0, a_end) if a0 < a_end else (a_end, a0)
            # the Hold entry at the middle of the fly window, and what it misses over half of it
            a_lo = ui + d0 * ex_lo
            ae = abs(a_end)
            al = abs(a_lo)
            ent.append((p0 + v0 * tm + ui * q_m + dt * l_m, v0 + ui * tm + dt * one_m,
                        ui + d0 * ex_m, (vhi if vhi > -vlo else -vlo) * dm, (ae if ae > al else al) * dm,
                        abs(d0) * ex_lo / tau * dm))
        # 2. the Hold phase, from the tables
        A = hold.brake_accel
        s = math.hypot(ent[0][1], ent[1][1])
        r = s / (2.0 * A)
        if r > self._r_max:
            return self.margin_sampled(x, u)
        dvv = math.hypot(ent[0][4], ent[1][4])
        de = (2.0 * s * dvv + dvv * dvv) / (2.0 * A)  # |v1 s - v1' s'| over the window, / (2 A)
        h2 = self._h2
        n1, n2, nq = self._dims
        nr1, nr2, nq1 = n1 - 1.0, n2 - 1.0, nq - 1.0
        c_h0 = 0.0
        for i in range(m):
            p1, v1, a1, dp, dv, da = ent[i]
            law = 0 if i < 2 else 1
            tab1, tab2, r01, dr, r02, dq, Gi, k0, k1 = fast[law]
            rr = r if law == 0 else 0.0
            av, aa = abs(v1), abs(a1)
            if av == 0.0 and aa == 0.0:
                esup = einf = vsup = vinf = asup = ainf = c_abs = 0.0
            else:
                if aa <= av:  # chart 1: z1 = v1 (-r, 1, a1 / v1)
                    f, tab, nr, nrf = v1, tab1, n1, nr1
                    fx, fy = (rr - r01) / dr, (a1 / v1 + 1.0) / dq
                else:  # chart 2: z1 = a1 (-r v1 / a1, v1 / a1, 1)
                    qq = v1 / a1
                    f, tab, nr, nrf = a1, tab2, n2, nr2
                    fx, fy = (rr * qq - r02) / dr, (qq + 1.0) / dq
                fx = 0.0 if fx < 0.0 else (nrf if fx > nrf else fx)
                fy = 0.0 if fy < 0.0 else (nq1 if fy > nq1 else fy)
                # _interp, inline (the hot path): the cell's triangle, barycentric weights times f
                ir = int(fx)
                ir = ir if ir < nr - 1 else nr - 2
                iq = int(fy)
                iq = iq if iq < nq - 1 else nq - 2
                fr, fq = fx - ir, fy - iq
                k = iq * nr + ir
                if fr + fq <= 1.0:
                    f0, f1, f2 = tab[k], tab[k + 1], tab[k + nr]
                else:
                    f0, f1, f2 = tab[k + nr + 1], tab[k + nr], tab[k + 1]
                    fr, fq = 1.0 - fr, 1.0 - fq
                w1, w2 = f * fr, f * fq
                w0 = f - w1 - w2
                b0, b1, b2, b3, b4, b5, b6, b7 = [w0 * a + w1 * b + w2 * c for a, b, c in zip(f0, f1, f2, strict=True)]
                if f >= 0.0:
                    esup, einf, vsup, vinf, asup, ainf, csup, cinf = b0, b1, b2, b3, b4, b5, b6, b7
                else:  # sup <-> inf
                    esup, einf, vsup, vinf, asup, ainf, csup, cinf = b1, b0, b3, b2, b5, b4, b7, b6
                c_abs = csup if csup > -cinf else -cinf
            dz0 = de if law == 0 else 0.0
            g0, g1, g2 = Gi
            se = g0[0] * dz0 + g0[1] * dv + g0[2] * da  # what the sampled duration misses, through G
            sv = g1[0] * dz0 + g1[1] * dv + g1[2] * da
            sa = g2[0] * dz0 + g2[1] * dv + g2[2] * da
            c_bound = c_abs + k0 * se + k1 * sv
            a_abs = (asup if asup > -ainf else -ainf) + sa
            ext_e = se + (a_abs if a_abs > c_bound else c_bound) * h2 + dp + dz0
            ext_v = sv + (c_bound + a_abs) / tau * h2
            base = p1 + v1 * rr  # the target p_t = p1 - e1 (horizontal), the entry altitude (vertical)
            j = 3 * i
            t0 = einf + base - ext_e
            if t0 < lo_c[j]:
                lo_c[j] = t0
            t0 = esup + base + ext_e
            if t0 > hi_c[j]:
                hi_c[j] = t0
            t0 = vinf - ext_v
            if t0 < lo_c[j + 1]:
                lo_c[j + 1] = t0
            t0 = vsup + ext_v
            if t0 > hi_c[j + 1]:
                hi_c[j + 1] = t0
            t0 = ainf - sa
            if t0 < lo_c[j + 2]:
                lo_c[j + 2] = t0
            t0 = asup + sa
            if t0 > hi_c[j + 2]:
                hi_c[j + 2] = t0
            if law == 0:
                if i == 0:
                    c_h0 = c_bound
                elif math.hypot(c_h0, c_bound) >= L:
                    return -math.inf  # braking would reach the tilt limit: not modelled
            else:
                vsp = hold.z_p * ((esup if esup > -einf else -einf) + se)
                if c_bound >= hold.accel_z_limit or vsp >= self._z_vel_min:
                    return -math.inf  # the vertical Hold would saturate: not modelled
        marg = math.inf
        for j, hu, hl in self._rows:
            if hu > 0.0:
                t0 = 1.0 - hu * hi_c[j]
                if t0 < marg:
                    marg = t0
            if hl < 0.0:
                t0 = 1.0 - hl * lo_c[j]
                if t0 < marg:
                    marg = t0
        return marg

    def margin_sampled(self, x: Vec, u: Vec) -> float:
        """The reference form of :meth:`margin` (module docstring, steps 1-3 as written: the fly
        phase on a 2.5 ms grid, ``samples`` fly durations, the Hold trajectory of each tabulated tick
        by tick); used by :meth:`margin` where its tables do not reach, and by the tests."""
        try:
            xv = np.asarray(x, dtype=np.float64).reshape(-1)
            uv = np.asarray(u, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            return -math.inf
        m = self.axes
        if xv.shape != (3 * m,) or uv.shape != (m,) or not (np.all(np.isfinite(xv)) and np.all(np.isfinite(uv))):
            return -math.inf
        hold = self.hold
        ua = uv.copy()
        nrm = math.hypot(ua[0], ua[1])
        if nrm > self._L:  # the sim's tilt saturation of the flown command
            ua[:2] *= self._L / nrm
        if m == 3:
            ua[2] = max(-hold.accel_z_limit, min(hold.accel_z_limit, float(ua[2])))
        tau, half, h2 = self.tau, self._half, self._h * self._h / 8.0
        X = xv.reshape(m, 3)
        p0, v0, a0 = X[:, 0:1], X[:, 1:2], X[:, 2:3]
        ui = ua[:, None]
        d0 = a0 - ui
        # 1. the fly phase (m, T), exactly, with the chord bound between grid points
        t, ex, one = self._t_fly, self._ex_fly, self._one_fly
        a = ui + d0 * ex
        v = v0 + ui * t + d0 * tau * one
        pp = p0 + v0 * t + 0.5 * ui * t * t + d0 * tau * (t - tau * one)
        amax = np.maximum(np.abs(a0[:, 0]), np.abs(ua))
        jmax = np.abs(d0[:, 0]) / tau
        dd2 = self._d_fly * self._d_fly / 8.0
        lo_v = np.stack([pp.min(axis=1) - amax * dd2, v.min(axis=1) - jmax * dd2, a.min(axis=1)], axis=1)
        hi_v = np.stack([pp.max(axis=1) + amax * dd2, v.max(axis=1) + jmax * dd2, a.max(axis=1)], axis=1)
        # the Hold entries at the sampled fly durations (m, S, 3), and what the nearest sample misses
        ts, exs, ones = self._taus, self._ex_s, self._one_s
        ent = np.stack([p0 + v0 * ts + 0.5 * ui * ts * ts + d0 * tau * (ts - tau * ones),
                        v0 + ui * ts + d0 * tau * ones, ui + d0 * exs], axis=2)
        dz = np.stack([np.abs(v).max(axis=1), amax, jmax], axis=1) * half  # (m, 3)
        A = hold.brake_accel
        speed = np.hypot(ent[0, :, 1], ent[1, :, 1])  # (S,)
        dv = float(math.hypot(dz[0, 1], dz[1, 1]))
        de = float(speed.max()) * dv / A
        # 2. the horizontal Hold: e = p - p_t, p_t = p1 + v1 |v1| / (2 A)
        e1 = -ent[:2, :, 1] * speed / (2.0 * A)  # (2, S)
        z1 = np.stack([e1, ent[:2, :, 1], ent[:2, :, 2]], axis=2)  # (2, S, 3)
        base = ent[:2, :, 0] - e1  # p_t
        dzi = np.stack([np.full(2, de), dz[:2, 1], dz[:2, 2]], axis=1)  # (2, 3)
        dbase = dz[:2, 0] + de
        groups = [(0, z1, base, dzi, dbase)]
        if m == 3:  # the vertical Hold holds the entry altitude: e = z - z1
            z1v = np.stack([np.zeros_like(ent[2, :, 1]), ent[2, :, 1], ent[2, :, 2]], axis=1)[None]
            dziv = np.array([[0.0, dz[2, 1], dz[2, 2]]])
            groups.append((1, z1v, ent[2:3, :, 0], dziv, dz[2:3, 0]))
        c_h = None
        for law, zz, bb, dzz, db in groups:
            Mk, G_inf, G, K = self._laws[law]
            na, S = zz.shape[0], zz.shape[1]
            Y = _traj(Mk, zz.reshape(na * S, 3))  # (N+1, 3, na S)
            zlo = Y.min(axis=0).T.reshape(na, S, 3)
            zhi = Y.max(axis=0).T.reshape(na, S, 3)
            c = K[0] * Y[:, 0, :] + K[1] * Y[:, 1, :]  # (N+1, na S); K[2] = 0
            cm = np.maximum(-c.min(axis=0), c.max(axis=0)).reshape(na, S).max(axis=1)  # (na,)
            zN = Y[-1].T  # (na S, 3)
            # the tail k >= N: z_k = M^(k-N) z_N, |z_k| <= G_inf |z_N| entrywise (sup over every power)
            tail = (np.abs(zN) @ G_inf.T).reshape(na, S, 3)
            hi_tail = tail.max(axis=1)
            spread = dzz @ G.T  # (na, 3): what the nearest fly-duration sample misses
            cm = np.maximum(cm, abs(K[0]) * hi_tail[:, 0] + abs(K[1]) * hi_tail[:, 1])
            c_bound = cm + abs(K[0]) * spread[:, 0] + abs(K[1]) * spread[:, 1]
            a_abs = np.maximum(np.maximum(-zlo[:, :, 2].min(axis=1), zhi[:, :, 2].max(axis=1)), hi_tail[:, 2])
            a_abs = a_abs + spread[:, 2]
            # between ticks: p'' = a with |a| <= max(|a|, |c|), v'' = a' with |a'| <= |c - a| / tau
            infl = np.stack([np.maximum(a_abs, c_bound) * h2, (c_bound + a_abs) / tau * h2, np.zeros(na)], axis=1)
            extra = spread + infl
            extra[:, 0] += db
            zlo = np.minimum(zlo, -tail)  # per sample: the tabulated part and the tail
            zhi = np.maximum(zhi, tail)
            lo_h = np.stack([(zlo[:, :, 0] + bb).min(axis=1), zlo[:, :, 1].min(axis=1), zlo[:, :, 2].min(axis=1)], 1)
            hi_h = np.stack([(zhi[:, :, 0] + bb).max(axis=1), zhi[:, :, 1].max(axis=1), zhi[:, :, 2].max(axis=1)], 1)
            rows = slice(0, 2) if law == 0 else slice(2, 3)
            lo_v[rows] = np.minimum(lo_v[rows], lo_h - extra)
            hi_v[rows] = np.maximum(hi_v[rows], hi_h + extra)
            if law == 0:
                c_h = c_bound
            else:
                vsp = hold.z_p * (max(-float(zlo[0, :, 0].min()), float(zhi[0, :, 0].max())) + float(spread[0, 0]))
                if float(c_bound[0]) >= hold.accel_z_limit or vsp >= min(hold.z_vel_max_up, hold.z_vel_max_dn):
                    return -math.inf  # the vertical Hold would saturate: not modelled
        assert c_h is not None
        if math.hypot(float(c_h[0]), float(c_h[1])) >= self._L:
            return -math.inf  # braking would reach the tilt limit: not modelled
        lo_f, hi_f = lo_v.reshape(-1), hi_v.reshape(-1)
        marg = np.minimum(np.where(self._hu > 0.0, 1.0 - self._hu * hi_f, np.inf),
                          np.where(self._hl < 0.0, 1.0 - self._hl * lo_f, np.inf))
        return float(marg.min())
