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
   Z_k = M^k z1 with M^k tabulated once over a horizon of ``horizon`` s; past it, a Lyapunov
   matrix P (M' P M - P = -I) bounds every later state: z_k' P z_k <= z_N' P z_N, so
   |row_i z_k| <= sqrt(z_N' P z_N (P^-1)_ii). Between ticks the chord bound again (p'' = a with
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
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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


def _powers(M: Array, n: int) -> Array:
    out = np.empty((n + 1, 3, 3))
    out[0] = np.eye(3)
    for k in range(n):
        out[k + 1] = M @ out[k]
    return out


def _traj(Mk: Array, z1: Array) -> Array:
    """Z[s, k] = M^k z1[s] for the tabulated powers Mk (N+1, 3, 3) and entries z1 (S, 3)."""
    n1 = Mk.shape[0]
    return np.ascontiguousarray((Mk.reshape(n1 * 3, 3) @ z1.T).reshape(n1, 3, -1).transpose(2, 0, 1))


class LagDeadmanCheck:
    """The dead-man check on a lag certificate (module docstring); the interface of
    :class:`guard.decide.deadman.DeadmanCheck` (``safe``, ``margin``, ``fly_window``, ``eps``)."""

    def __init__(self, cert: Certificate, loss_timeout: float, hold: HoldModel | None = None,
                 *, fly_window: tuple[float, float] | None = None, eps: float = EPS_MARGIN,
                 horizon: float = 8.0, samples: int = 5) -> None:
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
            M = A_h + B_h @ K[None, :]
            if max(abs(np.linalg.eigvals(M))) >= 1.0:
                raise ConfigError("hold model: the Hold loop with the response lag is not stable; not modelled")
            Mk = _powers(M, n_ticks)
            P = solve_discrete_lyapunov(M.T, np.eye(3))
            r = np.sqrt(np.diag(np.linalg.inv(P)))  # |row_i z| <= sqrt(z' P z) r_i
            G = np.max(np.abs(Mk), axis=0)
            self._laws.append((Mk, P, r, G, K))
        self._taus = np.linspace(lo, hi, max(2, int(samples))) if hi > lo else np.array([lo])
        self._half = 0.5 * (hi - lo) / max(1, len(self._taus) - 1) if hi > lo else 0.0
        n_fly = max(2, math.ceil(hi / 0.0025) + 1)
        self._t_fly = np.linspace(0.0, hi, n_fly)
        self._d_fly = hi / (n_fly - 1) if hi > 0 else 0.0
        self._L = hold.accel_limit

    # ------------------------------------------------------------------ the check

    def safe(self, x: Vec, u: Vec) -> bool:
        return self.margin(x, u) > self.eps

    def margin(self, x: Vec, u: Vec) -> float:
        """A lower bound of min over the trajectory and the H rows of 1 - a_i' x(t); -inf if unusable."""
        try:
            xv = np.asarray(x, dtype=np.float64).reshape(-1)
            uv = np.asarray(u, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            return -math.inf
        m = self.axes
        if xv.shape != (3 * m,) or uv.shape != (m,) or not (np.all(np.isfinite(xv)) and np.all(np.isfinite(uv))):
            return -math.inf
        hold = self.hold
        u_h = uv[:2].copy()
        nrm = math.hypot(u_h[0], u_h[1])
        if nrm > self._L:  # the sim's tilt saturation of the flown command
            u_h *= self._L / nrm
        u_all = list(u_h) + ([max(-hold.accel_z_limit, min(hold.accel_z_limit, float(uv[2])))] if m == 3 else [])
        lo_v = np.full(3 * m, np.inf)
        hi_v = np.full(3 * m, -np.inf)
        tau, taus, half = self.tau, self._taus, self._half
        entries = np.empty((m, len(taus), 3))
        rates = np.empty((m, 3))  # |dp/dt|, |dv/dt|, |da/dt| bounds over the fly phase
        for i in range(m):
            p0, v0, a0 = xv[3 * i: 3 * i + 3]
            ui = u_all[i]
            d0 = a0 - ui
            t = self._t_fly
            ex = np.exp(-t / tau)
            one = -np.expm1(-t / tau)
            a = ui + d0 * ex
            v = v0 + ui * t + d0 * tau * one
            p = p0 + v0 * t + 0.5 * ui * t * t + d0 * tau * (t - tau * one)
            amax = max(abs(a0), abs(ui))
            jmax = abs(d0) / tau
            dd = self._d_fly
            for j, arr, infl in ((3 * i, p, amax * dd * dd / 8.0), (3 * i + 1, v, jmax * dd * dd / 8.0),
                                 (3 * i + 2, a, 0.0)):
                lo_v[j] = min(lo_v[j], float(arr.min()) - infl)
                hi_v[j] = max(hi_v[j], float(arr.max()) + infl)
            ts = taus
            exs = np.exp(-ts / tau)
            ones = -np.expm1(-ts / tau)
            entries[i, :, 2] = ui + d0 * exs
            entries[i, :, 1] = v0 + ui * ts + d0 * tau * ones
            entries[i, :, 0] = p0 + v0 * ts + 0.5 * ui * ts * ts + d0 * tau * (ts - tau * ones)
            rates[i] = (float(np.max(np.abs(v))), amax, jmax)
        A = hold.brake_accel
        # the horizontal Hold, per sampled fly duration
        v1 = entries[:2, :, 1]  # (2, S)
        speed = np.hypot(v1[0], v1[1])  # (S,)
        e1 = -v1 * speed / (2.0 * A)  # e = p - p_t at entry
        pt = entries[:2, :, 0] - e1
        dz = rates * half  # entry state moved by at most this (nearest sample)
        h2 = self._h * self._h / 8.0
        c_max = [0.0, 0.0]
        dv = float(np.hypot(dz[0, 1], dz[1, 1]))
        de = float(np.max(speed)) * dv / A
        for i in range(m):
            law = 0 if i < 2 else 1
            Mk, P, r, G, K = self._laws[law]
            if law == 0:
                z1 = np.stack([e1[i], entries[i, :, 1], entries[i, :, 2]], axis=1)  # (S, 3)
                base = pt[i]  # p = p_t + e
                dzi = np.array([de, dz[i, 1], dz[i, 2]])
                dbase = dz[i, 0] + de
            else:  # vertical: e = z - z1 (the entry altitude is held)
                z1 = np.stack([np.zeros(len(taus)), entries[i, :, 1], entries[i, :, 2]], axis=1)
                base = entries[i, :, 0]
                dzi = np.array([0.0, dz[i, 1], dz[i, 2]])
                dbase = dz[i, 0]
            Z = _traj(Mk, z1)  # (S, N+1, 3)
            zlo, zhi = Z.min(axis=1), Z.max(axis=1)  # (S, 3)
            c = Z @ K  # (S, N+1)
            cm = float(max(-c.min(), c.max()))
            zN = Z[:, -1, :]
            rad = np.sqrt(np.maximum(0.0, np.einsum("sa,ab,sb->s", zN, P, zN)))[:, None] * r[None, :]
            # what the nearest fly-duration sample misses (entry state, through the Hold), and the tail
            spread = G @ dzi + rad.max(axis=0)  # (3,)
            c_bound = cm + abs(K[0]) * spread[0] + abs(K[1]) * spread[1]
            a_abs = float(max(-zlo[:, 2].min(), zhi[:, 2].max())) + spread[2]
            # between ticks: p'' = a with |a| <= max(|a|, |c|), v'' = a' with |a'| <= |c - a| / tau
            infl = (max(a_abs, c_bound) * h2, (c_bound + a_abs) / tau * h2, 0.0)
            for j in range(3):
                extra = spread[j] + infl[j] + (dbase if j == 0 else 0.0)
                lo_j = float((zlo[:, j] + base).min()) if j == 0 else float(zlo[:, j].min())
                hi_j = float((zhi[:, j] + base).max()) if j == 0 else float(zhi[:, j].max())
                lo_v[3 * i + j] = min(lo_v[3 * i + j], lo_j - extra)
                hi_v[3 * i + j] = max(hi_v[3 * i + j], hi_j + extra)
            if law == 0:
                c_max[i] = c_bound
            else:
                vsp_bound = hold.z_p * (float(max(-zlo[:, 0].min(), zhi[:, 0].max())) + spread[0])
                if c_bound >= hold.accel_z_limit or vsp_bound >= min(hold.z_vel_max_up, hold.z_vel_max_dn):
                    return -math.inf  # the vertical Hold would saturate: not modelled
        if math.hypot(c_max[0], c_max[1]) >= self._L:
            return -math.inf  # braking would reach the tilt limit: not modelled
        marg = math.inf
        for j in range(3 * m):
            if self._hu[j] > 0.0:
                marg = min(marg, 1.0 - self._hu[j] * hi_v[j])
            if self._hl[j] < 0.0:
                marg = min(marg, 1.0 - self._hl[j] * lo_v[j])
        return float(marg)
