"""Dead-man safety: does the last command stay safe if the guard dies right after sending it? Pure.

If the guard is killed after sending u, the vehicle keeps flying u until the offboard stream is
declared lost (COM_OF_LOSS_T), then enters Hold (AUTO.LOITER) and brakes to rest. A command is
*dead-man safe* at x when that whole continuous trajectory stays in the certificate's safe set
{x : a_i' x <= 1} (II.4). This module decides that exactly (up to a documented, conservative
tabulation of the braking phase) in plain floats, a few microseconds per call.

Model (the sim's, :mod:`sim.vehicle.core` / ``control`` / ``dynamics``; no IO here, no sim import)
-------------------------------------------------------------------------------------------------
x = [p_n, v_n, p_e, v_e] (DESIGN.md), x is the state at the instant u starts acting.

1. Fly phase. The last setpoint applies from its arrival; the failsafe fires at the first physics
   tick t_j with t_j - t_rx > COM_OF_LOSS_T (+1e-9), so u is flown for some tau in the window
   ``[T, T + detect_period]`` (:meth:`HoldModel.fly_window`, T = COM_OF_LOSS_T, detect_period = one
   tick, 0.01 s). The window covers both timing rules of the sim: a setpoint applied from the tick
   it arrived in (tau = (floor((T + 1e-9) / h) + 1) h, 0.31 s for T = 0.3 s) and a setpoint applied
   at its exact arrival instant inside a tick (T < tau <= T + h). Hold always starts at a tick.
   u is first tilt-saturated (norm scaled to g tan MPC_TILTMAX_AIR, as the sim does). Per axis this
   is the exact ZOH of p'' = u (II.9): p(t) = p0 + v0 t + u t^2/2, v(t) = v0 + u t, checked
   exactly up to the end of the window: v at both ends, p at both ends and at t* = -v0/u.
2. Hold phase, entered at state (p1, v1). The target is the stopping point
   p_t = p1 + v1 |v1| / (2 MPC_ACC_HOR); at every physics tick the demand is
   a = SIM_HOLD_KP (p_t - p) - SIM_HOLD_KD v per axis, tilt-saturated as a 2-vector, held over the
   tick (exact ZOH). No jerk limit, no lag (the sim's optional actuator lag and wind are
   disturbances, outside the model the certificate covers too). The sim flies the same horizontal
   law in POSCTL and AUTO.LAND, so this holds for COM_OBL_RC_ACT = 0, 4 or 5 (Position, Land,
   Hold); the engagement must check that the vehicle's loss action is one of them.

   Reduction to one scalar. p1 - p_t and v1 are both parallel to d = v1/|v1|, the per-axis loop is
   the same linear map on every axis and norm saturation preserves direction, so the whole Hold
   trajectory lies on the line p1 + d R: p(t) = p1 + v1 Dn(t), v(t) = v1 Vn(t), where (Dn, Vn) is
   the normalised 1-D trajectory from (0, 1) with target c = |v1| / (2 MPC_ACC_HOR). Unsaturated,
   (Dn(t), Vn(t)) is *affine in c* for every fixed t, so
       g+(c) = sup_t Dn(t; c),  g-(c) = inf_t Dn(t; c),  and the same for Vn,
   are convex (resp. concave) in c: a sup of affine functions. They are tabulated exactly on a grid
   of c (continuous time: within a tick Dn is quadratic, its interior extremum is included; Vn is
   piecewise linear). Between grid points the chord of a convex function lies above it, so linear
   interpolation is an upper bound of g+ (lower bound of g-): conservative, never optimistic.
   The infinite tail after the tabulated horizon is bounded with a Lyapunov function of the
   closed-loop tick map (z' P z is non-increasing), and folded into the table.
   Over the window, the entry state (p1, v1) and c range over intervals (p exactly as in the fly
   phase, v1 linear, |v1| by projection); g+ and vn+ being convex take their maximum over a c
   interval at an end, g- and vn- (concave) their minimum; p1 + v1 Dn and v1 Vn are then bounded by
   interval arithmetic (a product's extremes are at the corners). With a zero-width window this is
   the exact check; the window costs about h |v| + h |u| of position (a few cm).
   Saturation: the table is built only where the linear trajectory provably never reaches the
   tilt limit for every entry speed the safe box allows (then it *is* the sim's trajectory);
   parameters for which braking would saturate inside the box are refused (ConfigError).

Three axes (n = 6, m = 3, x = [p_n, v_n, p_e, v_e, p_d, v_d], u = [a_n, a_e, a_d]; p_d = z - z_ref,
guard/axes.py). The horizontal part is exactly the above (the sim saturates the horizontal
2-vector only). The vertical axis, independently (sim.vehicle.control, "Vertical"): fly phase as
above with a_d (clipped to +-accel_z_limit as the sim does); Hold then holds the entry altitude,
z* = z1, with vz_sp = clip(MPC_Z_P (z* - z), -MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN) and
a = clip(MPC_Z_VEL_P_ACC (vz_sp - vz), +-accel_z_limit) per tick. Unsaturated this is the linear
tick loop a = -kz e - dz v (kz = MPC_Z_P MPC_Z_VEL_P_ACC, dz = MPC_Z_VEL_P_ACC, e = z - z*) from
(e, v) = (0, v1), so the trajectory is *linear in v1*: e(t) = v1 Dz(t), v(t) = v1 Vz(t), and four
numbers (sup/inf of Dz and Vz over continuous time, tabulated with the same tick-exact tables and
Lyapunov tail as the horizontal ones at c = 0) bound it exactly. It stays unsaturated iff
|v1| <= v_lin = min(accel_z_limit / sup|a_norm|, min(up, dn) / (MPC_Z_P sup|Dz|)) (v_lin = 1.5 m/s
with the defaults: 6 / 4); an entry speed beyond v_lin is judged unsafe (not modelled; the
shipped 3-axis box |v_d| <= 1.5 m/s never reaches it inside the box). The box kept is the
certificate's safe box on all six coordinates (quadrotor_3d: |p_n|, |p_e| <= 100, |v_n|, |v_e| <= 3,
the altitude band |p_d| <= 8 and |v_d| <= 1.5). COM_OBL_RC_ACT 4 (Land) descends instead of holding
the altitude, so a 3-axis check covers 0 (Position) and 5 (Hold) only (guard.vehicle.deadman_setup).

Supported safe sets: the certificate must be the double integrator (n = 4, m = 2 or n = 6, m = 3, A
and B of (II.9) at its dt, x as above) and every row of H must have at most one non-zero
entry (an axis-aligned box, possibly asymmetric, sides may be missing on positions, repeated rows
allowed: the tightest counts); every velocity must be bounded on both sides (the entry speed must
be bounded to tabulate the braking). Anything else raises ValueError. The shipped certificate's H
is |p| <= 100, |v| <= 3.

Margin: ``margin(x, u) = min over rows and over the trajectory of 1 - a_i' x(t)``; ``safe`` is
``margin > eps`` (default EPS_MARGIN = 1e-9, float rounding). For a *measured* x carried as float32
(LOCAL_POSITION_NED) use eps = 1e-6: one float32 ulp of |p| <= 100, |v| <= 3 moves the trajectory
by < 2e-5 m and < 1e-6 m/s, i.e. < 1e-6 in H-row units for the shipped box. Non-finite input is
unsafe.

Use in the guard (sketch): build once at engagement from the echoed COM_OF_LOSS_T and the Hold
parameters (``HoldModel.from_params``); in Algorithm 1, after the safety monitor (line 8) and
before the OP (line 11), reject u_ai with ``not safe(x, u_ai)`` (x = the state at the application
instant); on every fallback, log and count ``not safe(x, u_s)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from certificates.errors import ConfigError
from certificates.format import Certificate

__all__ = [
    "EPS_MARGIN",
    "PARAM_NAMES",
    "VERTICAL_PARAM_NAMES",
    "DeadmanCheck",
    "G",
    "HoldModel",
]

Array = NDArray[np.float64]
Vec = Sequence[float] | Array

G = 9.80665
#: safe iff the trajectory margin exceeds this (absorbs float rounding; margins are in H-row units).
EPS_MARGIN = 1e-9
#: the sim's slack in its offboard-alive test (sim.vehicle.core: t - last <= COM_OF_LOSS_T + 1e-9).
LOSS_SLACK = 1e-9

#: PX4-style parameter name -> HoldModel field. SIM_* are sim-specific constants (PX4's own Hold
#: is a cascade: position gain MPC_XY_P, velocity gain MPC_XY_VEL_P_ACC, with jerk limits).
PARAM_NAMES: dict[str, str] = {
    "MPC_ACC_HOR": "brake_accel",
    "SIM_HOLD_KP": "kp",
    "SIM_HOLD_KD": "kd",
    "MPC_TILTMAX_AIR": "tilt_max_deg",
}
#: The vertical Hold law's parameters (3-axis certificates only; PX4 has all four).
VERTICAL_PARAM_NAMES: dict[str, str] = {
    "MPC_Z_P": "z_p",
    "MPC_Z_VEL_P_ACC": "z_vel_p",
    "MPC_Z_VEL_MAX_UP": "z_vel_max_up",
    "MPC_Z_VEL_MAX_DN": "z_vel_max_dn",
}


@dataclass(frozen=True)
class HoldModel:
    """The vehicle's braking after offboard loss, as the sim implements it (module docstring).

    Fields and the parameter each stands for (defaults = the sim's constants):

    * ``brake_accel`` (MPC_ACC_HOR, m/s^2, 2.0): deceleration assumed for the Hold stopping point
      p_t = p + v |v| / (2 brake_accel) (sim.vehicle.control.ControllerConfig.brake_accel);
    * ``kp`` (SIM_HOLD_KP, 1/s^2, 1.0) and ``kd`` (SIM_HOLD_KD, 1/s, 1.8): the Hold PD loop
      a = kp (p_t - p) - kd v (ControllerConfig.hold_kp, hold_kd);
    * ``tilt_max_deg`` (MPC_TILTMAX_AIR, deg, 45): horizontal acceleration norm limit g tan(tilt)
      (sim.vehicle.dynamics.DEFAULT_ACCEL_LIMIT);
    * ``period`` (s, 0.01): the physics / control tick at which the demand is recomputed and held
      (1 / DynamicsConfig.physics_rate_hz);
    * ``detect_period`` (s, 0.01): how late after COM_OF_LOSS_T the loss may be acted on (the sim
      checks it at every physics tick);
    * vertical (3-axis certificates): ``z_p`` (MPC_Z_P, 1/s, 1.0), ``z_vel_p`` (MPC_Z_VEL_P_ACC,
      1/s, 4.0), ``z_vel_max_up`` / ``z_vel_max_dn`` (MPC_Z_VEL_MAX_UP / _DN, m/s, 3.0 / 1.5) and
      ``accel_z_limit`` (m/s^2, 6.0: sim.vehicle.dynamics.DynamicsConfig.accel_z_limit).
    """

    brake_accel: float = 2.0
    kp: float = 1.0
    kd: float = 1.8
    tilt_max_deg: float = 45.0
    period: float = 0.01
    detect_period: float = 0.01
    z_p: float = 1.0
    z_vel_p: float = 4.0
    z_vel_max_up: float = 3.0
    z_vel_max_dn: float = 1.5
    accel_z_limit: float = 6.0

    def __post_init__(self) -> None:
        for name in ("brake_accel", "kp", "kd", "period", "detect_period", "z_p", "z_vel_p",
                     "z_vel_max_up", "z_vel_max_dn", "accel_z_limit"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"hold model: {name} must be a finite number > 0, got {v!r}")
        t = self.tilt_max_deg
        if isinstance(t, bool) or not isinstance(t, int | float) or not (0.0 < t < 90.0):
            raise ConfigError(f"hold model: tilt_max_deg must be in (0, 90), got {t!r}")

    @classmethod
    def from_params(cls, params: Mapping[str, float], *, period: float = 0.01,
                    detect_period: float = 0.01) -> HoldModel:
        """From vehicle parameter values keyed by :data:`PARAM_NAMES` (others are ignored, missing
        ones take the sim's defaults). Raises ConfigError for a bad value."""
        kw: dict[str, float] = {}
        for pname, field_name in (PARAM_NAMES | VERTICAL_PARAM_NAMES).items():
            if pname in params:
                v = params[pname]
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ConfigError(f"hold model: parameter {pname} must be a number, got {v!r}")
                kw[field_name] = float(v)
        return cls(period=period, detect_period=detect_period, **kw)

    @property
    def accel_limit(self) -> float:
        """g tan(MPC_TILTMAX_AIR): the horizontal acceleration norm limit (m/s^2)."""
        return G * math.tan(math.radians(self.tilt_max_deg))

    def fly_window(self, loss_timeout: float) -> tuple[float, float]:
        """[lo, hi]: how long the vehicle may fly the last setpoint before Hold (s)."""
        return loss_timeout, loss_timeout + self.detect_period + LOSS_SLACK

    def tick_map(self) -> tuple[Array, Array]:
        """(M, m) of one Hold tick in 1-D: [e; v]+ = M [e; v], e = p - p_t (m is the accel row)."""
        h, kp, kd = self.period, self.kp, self.kd
        acc = np.array([-kp, -kd])
        M = np.array([[1.0, h], [0.0, 1.0]]) + np.outer([0.5 * h * h, h], acc)
        return M, acc


# ------------------------------------------------------------------------------ tables


@dataclass(frozen=True)
class _Tables:
    """g+, g-, vn+, vn- on the grid c_j = j * dc (plus per-interval slopes), and sup |a_n|."""

    dc: float
    gmax: Array
    gmin: Array
    vmax: Array
    vmin: Array
    amax: Array


def _lyapunov(M: Array) -> Array:
    """P > 0 with M' P M - P = -I (2x2, by the Kronecker form)."""
    n = M.shape[0]
    lhs = np.eye(n * n) - np.kron(M.T, M.T)
    P = np.linalg.solve(lhs, np.eye(n).reshape(-1)).reshape(n, n)
    return (P + P.T) / 2.0


def _build_tables(hold: HoldModel, c_max: float, n_grid: int) -> _Tables:
    M, acc = hold.tick_map()
    rho = float(max(abs(np.linalg.eigvals(M))))
    if not rho < 1.0 - 1e-9:
        raise ConfigError(f"hold model: the Hold loop is not stable at this tick (rho = {rho:.6g})")
    steps = int(min(400_000, math.ceil(math.log(1e-13) / math.log(rho)) + 10))
    h = hold.period
    c = np.linspace(0.0, c_max, n_grid)
    # 1-D state relative to the target: e = Dn - c, Vn; start e = -c, Vn = 1.
    e = -c.copy()
    v = np.ones_like(c)
    dmax = np.zeros_like(c)
    dmin = np.zeros_like(c)
    vmax = np.ones_like(c)
    vmin = np.ones_like(c)
    amax = np.zeros_like(c)
    (m00, m01), (m10, m11) = M.tolist()
    a0, a1 = acc.tolist()
    for _ in range(steps):
        a = a0 * e + a1 * v
        e1 = m00 * e + m01 * v
        v1 = m10 * e + m11 * v
        # interior extremum of the quadratic position within the tick (velocity changes sign)
        cross = (v * v1 < 0.0) & (a != 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            ext = np.where(cross, e - v * v / (2.0 * np.where(a != 0.0, a, 1.0)), e1)
        d_end = e1 + c
        d_ext = ext + c
        dmax = np.maximum(dmax, np.maximum(d_end, d_ext))
        dmin = np.minimum(dmin, np.minimum(d_end, d_ext))
        vmax = np.maximum(vmax, v1)
        vmin = np.minimum(vmin, v1)
        amax = np.maximum(amax, np.abs(a))
        e, v = e1, v1
    # Tail: z' P z is non-increasing along the ticks, so |e| <= sqrt(r Pinv00), |v| <= sqrt(r Pinv11)
    # at every later tick; within a tick the position moves at most h|v| + h^2/2 |a|.
    P = _lyapunov(M)
    Pinv = np.linalg.inv(P)
    r = P[0, 0] * e * e + 2.0 * P[0, 1] * e * v + P[1, 1] * v * v
    e_b = np.sqrt(np.maximum(r, 0.0) * Pinv[0, 0]) * (1 + 1e-9) + 1e-15
    v_b = np.sqrt(np.maximum(r, 0.0) * Pinv[1, 1]) * (1 + 1e-9) + 1e-15
    a_b = abs(a0) * e_b + abs(a1) * v_b
    tail = e_b + h * v_b + 0.5 * h * h * a_b
    dmax = np.maximum(dmax, c + tail)
    dmin = np.minimum(dmin, c - tail)
    vmax = np.maximum(vmax, v_b)
    vmin = np.minimum(vmin, -v_b)
    amax = np.maximum(amax, a_b)
    # Rounding of the table itself: widen by a relative hair (it is an upper bound, never tight).
    pad = 1e-12 * (1.0 + np.abs(c))
    dc = float(c[1] - c[0])
    out = _Tables(dc, dmax + pad, dmin - pad, vmax + pad, vmin - pad, amax + pad)
    # The hot path's corner shortcut needs these signs (true by construction: t = 0 is included,
    # Vn(0) = 1 and the tail bound is two-sided).
    if not (np.all(out.gmin <= 0.0) and np.all(out.gmax >= 0.0) and np.all(out.vmin < 0.0)
            and np.all(out.vmax > 0.0) and np.all(np.isfinite(out.gmax))):
        raise ConfigError("hold model: braking tables are degenerate")  # pragma: no cover
    return out


def _vertical_tables(hold: HoldModel) -> tuple[tuple[float, float, float, float], float]:
    """((sup Dz, inf Dz, sup Vz, inf Vz), v_lin) of the vertical Hold from (e, v) = (0, 1)
    (module docstring, "Three axes"): the tables of :func:`_build_tables` at c = 0 for the tick
    loop a = -MPC_Z_P MPC_Z_VEL_P_ACC e - MPC_Z_VEL_P_ACC v, and the largest entry speed for which
    neither the velocity-setpoint clip nor the acceleration clip is reached."""
    kz, dz = hold.z_p * hold.z_vel_p, hold.z_vel_p
    loop = HoldModel(brake_accel=hold.brake_accel, kp=kz, kd=dz, tilt_max_deg=hold.tilt_max_deg,
                     period=hold.period, detect_period=hold.detect_period)
    t = _build_tables(loop, 1.0, 3)  # index 0 is c = 0: the target is the entry altitude
    gp, gm, vp, vm, amax = (float(t.gmax[0]), float(t.gmin[0]), float(t.vmax[0]), float(t.vmin[0]),
                            float(t.amax[0]))
    e_max = max(gp, -gm)
    v_lin = min(hold.accel_z_limit / amax if amax > 0.0 else math.inf,
                min(hold.z_vel_max_up, hold.z_vel_max_dn) / (hold.z_p * e_max) if e_max > 0.0 else math.inf)
    return (gp, gm, vp, vm), v_lin


# ------------------------------------------------------------------------------ the check


def _box_of(cert: Certificate) -> tuple[list[float], list[float]]:
    """Per coordinate: (hu, hl) with hu >= 0 the largest positive and hl <= 0 the most negative
    coefficient of the H rows on that coordinate (0 = side not bounded). ValueError otherwise."""
    n, m = cert.n, cert.m
    if (n, m) not in ((4, 2), (6, 3)):
        raise ValueError(f"dead-man check needs the 2- or 3-axis double integrator (n=4, m=2 or n=6, m=3), "
                         f"got n={n}, m={m}")
    dt = cert.dt
    a = np.array([[1.0, dt], [0.0, 1.0]])
    b = np.array([[0.5 * dt * dt], [dt]])
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    for i in range(m):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = a
        B[2 * i:2 * i + 2, i:i + 1] = b
    if not (np.allclose(cert.A, A, rtol=0, atol=1e-12) and np.allclose(cert.B, B, rtol=0, atol=1e-12)):
        raise ValueError("dead-man check needs A, B of the double integrator (II.9), x = position/velocity "
                         "pairs per axis")
    hu = [0.0] * n
    hl = [0.0] * n
    for i, row in enumerate(np.asarray(cert.H, dtype=np.float64).tolist()):
        nz = [j for j, v in enumerate(row) if v != 0.0]
        if len(nz) > 1:
            raise ValueError(
                f"dead-man check supports axis-aligned box safe sets only: H row {i} couples "
                f"coordinates {nz}"
            )
        if not nz:
            continue  # 0 <= 1: no constraint
        j = nz[0]
        if row[j] > 0:
            hu[j] = max(hu[j], row[j])
        else:
            hl[j] = min(hl[j], row[j])
    for j, name in ((1, "v_n"), (3, "v_e"), (5, "v_d"))[:m]:
        if hu[j] <= 0.0 or hl[j] >= 0.0:
            raise ValueError(f"dead-man check needs {name} bounded on both sides in H")
    return hu, hl



def _fly_phase(p: float, v: float, u: float, T0: float, T: float) -> tuple[float, ...]:
    """One axis flying acceleration u from (p, v) for any time in [T0, T]: the position range at the
    entry into Hold (q_lo, q_hi: over entry times [T0, T]), over the whole flight (p_lo, p_hi: over
    [0, T]), the entry velocity range (w_lo, w_hi) and over the whole flight (v_lo, v_hi), and the
    velocities va, vb at T0 and T. A turning point (v = 0 at t = -v/u) inside the window counts."""
    pa = p + (v + 0.5 * u * T0) * T0
    pb = p + (v + 0.5 * u * T) * T
    va = v + u * T0
    vb = v + u * T
    q_hi, q_lo = (pa, pb) if pa >= pb else (pb, pa)
    p_hi = q_hi if q_hi > p else p
    p_lo = q_lo if q_lo < p else p
    if u != 0.0:
        ts = -v / u
        if 0.0 < ts < T:
            pe_ = p - 0.5 * v * v / u
            if pe_ > p_hi:
                p_hi = pe_
            if pe_ < p_lo:
                p_lo = pe_
            if ts > T0:
                if pe_ > q_hi:
                    q_hi = pe_
                if pe_ < q_lo:
                    q_lo = pe_
    w_hi, w_lo = (va, vb) if va >= vb else (vb, va)
    v_hi = w_hi if w_hi > v else v
    v_lo = w_lo if w_lo < v else v
    return q_hi, q_lo, p_hi, p_lo, w_hi, w_lo, v_hi, v_lo, va, vb


class DeadmanCheck:
    """Is holding u from x for the loss timeout, then Hold braking to rest, inside the safe box?

    ``loss_timeout`` is COM_OF_LOSS_T as set on the vehicle (s); the flown duration is anywhere in
    ``hold.fly_window(loss_timeout)`` unless ``fly_window`` = (lo, hi) is given (e.g. (tau, tau) with
    tau = (floor((T + 1e-9) / h) + 1) h for the exact check of a sim that applies setpoints from the
    tick they arrived in, as main's sim does today; lockstep). Build once (tables: ~0.1 s);
    :meth:`safe` and :meth:`margin` are plain-float and allocation-free.
    """

    def __init__(self, cert: Certificate, loss_timeout: float, hold: HoldModel | None = None,
                 *, n_grid: int = 1025, fly_window: tuple[float, float] | None = None,
                 eps: float = EPS_MARGIN) -> None:
        hold = HoldModel() if hold is None else hold
        if isinstance(loss_timeout, bool) or not isinstance(loss_timeout, int | float) \
                or not math.isfinite(loss_timeout) or loss_timeout < 0:
            raise ValueError(f"loss_timeout must be a finite number >= 0, got {loss_timeout!r}")
        if n_grid < 3:
            raise ValueError("n_grid must be at least 3")
        if not (math.isfinite(eps) and eps >= 0.0):
            raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
        self.eps = float(eps)
        self.cert = cert
        self.hold = hold
        self.loss_timeout = float(loss_timeout)
        win = hold.fly_window(self.loss_timeout) if fly_window is None else fly_window
        lo_w, hi_w = (float(v) for v in win)
        if not (math.isfinite(lo_w) and math.isfinite(hi_w) and 0.0 <= lo_w <= hi_w):
            raise ValueError(f"fly_window must be 0 <= lo <= hi, finite, got {fly_window!r}")
        self.fly_window = (lo_w, hi_w)
        hu, hl = _box_of(cert)
        self._hu, self._hl = hu[:4], hl[:4]  # the horizontal axes (the planar hot path unpacks four)
        #: vertical (3 axes): H coefficients on p_d (upper, lower) and v_d (upper, lower)
        self._hz = (hu[4], hl[4], hu[5], hl[5]) if len(hu) == 6 else (0.0, 0.0, 0.0, 0.0)
        # Largest entry speed inside the box: |v_i| <= max(1/hu, -1/hl).
        vn = max(1.0 / hu[1], -1.0 / hl[1])
        ve = max(1.0 / hu[3], -1.0 / hl[3])
        self.max_entry_speed = math.hypot(vn, ve) * (1.0 + 1e-9)
        self._inv2b = 1.0 / (2.0 * hold.brake_accel)
        c_max = self.max_entry_speed * self._inv2b
        t = _build_tables(hold, c_max, n_grid)
        # Saturation: on [c_j, c_j+1] the demand norm is <= 2 b c_j+1 * max(amax_j, amax_j+1).
        c = np.linspace(0.0, c_max, n_grid)
        s_hi = 2.0 * hold.brake_accel * c[1:]
        a_hi = np.maximum(t.amax[:-1], t.amax[1:])
        worst = float(np.max(s_hi * a_hi))
        if worst >= hold.accel_limit:
            raise ConfigError(
                f"hold model: braking would reach the tilt limit ({worst:.3g} >= "
                f"{hold.accel_limit:.3g} m/s^2) inside the safe box; not modelled"
            )
        self._tables = t
        self._inv_dc = 1.0 / t.dc
        self._k = self._inv2b * self._inv_dc
        self._last = n_grid - 2
        rows = []
        for j in range(n_grid - 1):
            rows.append((
                float(t.gmax[j]), float(t.gmax[j + 1] - t.gmax[j]),
                float(t.gmin[j]), float(t.gmin[j + 1] - t.gmin[j]),
                float(t.vmax[j]), float(t.vmax[j + 1] - t.vmax[j]),
                float(t.vmin[j]), float(t.vmin[j + 1] - t.vmin[j]),
            ))
        self._rows = rows
        self._L = hold.accel_limit
        self.axes = cert.m
        self._vz: tuple[float, float, float, float] | None = None
        self.vertical_linear_speed = math.inf
        if self.axes == 3:
            self._vz, self.vertical_linear_speed = _vertical_tables(hold)

    # ------------------------------------------------------------------ hot path

    def safe(self, x: Vec, u: Vec) -> bool:
        """True iff the dead-man trajectory from x under u stays in the box (margin > eps)."""
        return self.margin(x, u) > self.eps

    def margin(self, x: Vec, u: Vec) -> float:
        """min over the trajectory and the H rows of 1 - a_i' x(t) (a lower bound; -inf if unusable).

        ``x`` = [p_n, v_n, p_e, v_e], ``u`` = [a_n, a_e] (3 axes: x = [.., p_d, v_d], u = [.., a_d]),
        any float sequences (numpy arrays too).
        """
        if self._vz is None:
            return self._margin_planar(x, u)
        try:
            if len(x) != 6 or len(u) != 3:
                return -math.inf
            mh = self._margin_planar(x[:4], u[:2])
            mv = self._margin_vertical(float(x[4]), float(x[5]), float(u[2]))
        except (TypeError, ValueError, OverflowError):
            return -math.inf
        return mh if mh < mv else mv

    def _margin_vertical(self, pd: float, vd: float, ud: float) -> float:
        """The vertical axis (module docstring, "Three axes"): fly a_d over the window, then the
        linear Hold of the entry altitude; -inf if the entry speed would saturate the Hold loop."""
        s = pd + vd + ud
        if s - s != 0.0:
            return -math.inf
        assert self._vz is not None
        lim = self.hold.accel_z_limit
        ud = lim if ud > lim else (-lim if ud < -lim else ud)
        T0, T = self.fly_window
        hup, hlp, huv, hlv = self._hz
        q_hi, q_lo, p_hi, p_lo, w_hi, w_lo, v_hi, v_lo, _, _ = _fly_phase(pd, vd, ud, T0, T)
        m = min(1.0 - hup * p_hi, 1.0 - hlp * p_lo, 1.0 - huv * v_hi, 1.0 - hlv * v_lo)
        if max(w_hi, -w_lo) > self.vertical_linear_speed:
            return -math.inf  # the Hold loop would saturate: not modelled, judged unsafe
        gp, gm, vp, vm = self._vz  # gm <= 0 <= gp, vm < 0 < vp
        p_max = q_hi + max(w_hi * gp, w_lo * gm)
        p_min = q_lo + min(w_lo * gp, w_hi * gm)
        v_max = max(w_hi * vp, w_lo * vm)
        v_min = min(w_lo * vp, w_hi * vm)
        return min(m, 1.0 - hup * p_max, 1.0 - hlp * p_min, 1.0 - huv * v_max, 1.0 - hlv * v_min)

    def _margin_planar(self, x: Vec, u: Vec) -> float:
        """:meth:`margin` of the horizontal axes, x = [p_n, v_n, p_e, v_e], u = [a_n, a_e]."""
        try:
            x0, x1, x2, x3 = x
            u0, u1 = u
            pn = float(x0)
            vn = float(x1)
            pe = float(x2)
            ve = float(x3)
            un = float(u0)
            ue = float(u1)
        except (TypeError, ValueError, OverflowError):
            return -math.inf
        s = pn + vn + pe + ve + un + ue
        if s - s != 0.0:  # NaN or inf somewhere (or an overflowing sum): unsafe
            return -math.inf
        L = self._L
        nrm = math.hypot(un, ue)
        if nrm > L:
            un, ue = un * L / nrm, ue * L / nrm
        T0, T = self.fly_window
        hu0, hu1, hu2, hu3 = self._hu
        hl0, hl1, hl2, hl3 = self._hl
        # per axis: fly phase over [0, T] (covers every shorter flight), entry ranges over [T0, T]
        qn_hi, qn_lo, p_hi, p_lo, wn_hi, wn_lo, v_hi, v_lo, van, vbn = _fly_phase(pn, vn, un, T0, T)
        mn = min(1.0 - hu0 * p_hi, 1.0 - hl0 * p_lo, 1.0 - hu1 * v_hi, 1.0 - hl1 * v_lo)
        qe_hi, qe_lo, p_hi, p_lo, we_hi, we_lo, v_hi, v_lo, vae, vbe = _fly_phase(pe, ve, ue, T0, T)
        me = min(1.0 - hu2 * p_hi, 1.0 - hl2 * p_lo, 1.0 - hu3 * v_hi, 1.0 - hl3 * v_lo)
        m = mn if mn < me else me
        # Entry speed over the window: max at an end (convex); min by projection onto the segment.
        s_hi = math.hypot(vbn, vbe)
        s_0 = math.hypot(van, vae)
        if s_0 > s_hi:
            s_hi = s_0
        dn, de = vbn - van, vbe - vae
        dd = dn * dn + de * de
        lam = -(van * dn + vae * de) / dd if dd > 0.0 else 0.0
        lam = 0.0 if lam < 0.0 else (1.0 if lam > 1.0 else lam)
        s_lo = math.hypot(van + lam * dn, vae + lam * de)
        k = self._k
        last = self._last
        rows = self._rows
        # (g+, g-, vn+, vn-) at c_hi and c_lo by chord interpolation (conservative: convexity).
        idx = s_hi * k
        j = int(idx)
        if j > last:
            if idx > last + 1:
                return m if m < 0.0 else -math.inf  # entry speed outside the box: fly phase failed
            j = last
        w = idx - j
        g1, dg1, g0, dg0, w1, dw1, w0, dw0 = rows[j]
        gmax, gmin, vmx, vmn = g1 + w * dg1, g0 + w * dg0, w1 + w * dw1, w0 + w * dw0
        idx = s_lo * k
        j = int(idx)
        if j > last:
            if idx > last + 1:
                return -math.inf  # pragma: no cover  (s_lo <= s_hi)
            j = last
        w = idx - j
        g1, dg1, g0, dg0, w1, dw1, w0, dw0 = rows[j]
        lgmax, lgmin, lvmx, lvmn = g1 + w * dg1, g0 + w * dg0, w1 + w * dw1, w0 + w * dw0
        # g+, vn+ convex in c: max over [c_lo, c_hi] at an end; g-, vn- concave: min at an end.
        if lgmax > gmax:
            gmax = lgmax
        if lgmin < gmin:
            gmin = lgmin
        if lvmx > vmx:
            vmx = lvmx
        if lvmn < vmn:
            vmn = lvmn
        # Hold phase per axis: p = p1 + v1 Dn, v = v1 Vn, each factor in an interval. As
        # g- <= 0 <= g+ and vn- < 0 < vn+ (tables), of the four corner products the largest is
        # max(w_hi g+, w_lo g-) and the smallest min(w_lo g+, w_hi g-) (the same for Vn).
        c1, c2 = wn_hi * gmax, wn_lo * gmin
        c3, c4 = wn_lo * gmax, wn_hi * gmin
        d1, d2 = wn_hi * vmx, wn_lo * vmn
        d3, d4 = wn_lo * vmx, wn_hi * vmn
        r = 1.0 - hu0 * (qn_hi + (c1 if c1 > c2 else c2))
        if r < mn:
            mn = r
        r = 1.0 - hl0 * (qn_lo + (c3 if c3 < c4 else c4))
        if r < mn:
            mn = r
        r = 1.0 - hu1 * (d1 if d1 > d2 else d2)
        if r < mn:
            mn = r
        r = 1.0 - hl1 * (d3 if d3 < d4 else d4)
        if r < mn:
            mn = r
        c1, c2 = we_hi * gmax, we_lo * gmin
        c3, c4 = we_lo * gmax, we_hi * gmin
        d1, d2 = we_hi * vmx, we_lo * vmn
        d3, d4 = we_lo * vmx, we_hi * vmn
        r = 1.0 - hu2 * (qe_hi + (c1 if c1 > c2 else c2))
        if r < me:
            me = r
        r = 1.0 - hl2 * (qe_lo + (c3 if c3 < c4 else c4))
        if r < me:
            me = r
        r = 1.0 - hu3 * (d1 if d1 > d2 else d2)
        if r < me:
            me = r
        r = 1.0 - hl3 * (d3 if d3 < d4 else d4)
        if r < me:
            me = r
        return mn if mn < me else me

    # ------------------------------------------------------------------ diagnostics (not hot)

    def trajectory(self, x: Vec, u: Vec, hold_seconds: float = 40.0,
                   fly_ticks: int | None = None) -> Array:
        """The sim's tick-by-tick trajectory (fly ``fly_ticks`` ticks, default the longest flight of
        the window, then Hold), rows [t, p_n, v_n, p_e, v_e, a_n, a_e] where (a_n, a_e) is the
        acceleration held over the tick that starts at t. For diagnostics."""
        pn, vn, pe, ve = (float(v) for v in x)
        un, ue = (float(v) for v in u)
        hm = self.hold
        h, L = hm.period, hm.accel_limit
        n_fly = math.floor(self.fly_window[1] / h + 1e-6) if fly_ticks is None else fly_ticks
        n_hold = math.ceil(hold_seconds / h)
        out = np.empty((n_fly + n_hold + 1, 7))
        tn = te = 0.0
        for k in range(n_fly + n_hold + 1):
            if k < n_fly:
                an, ae = un, ue
            else:
                if k == n_fly:
                    sp = math.hypot(vn, ve)
                    kk = sp / (2.0 * hm.brake_accel)
                    tn, te = pn + kk * vn, pe + kk * ve
                an = hm.kp * (tn - pn) - hm.kd * vn
                ae = hm.kp * (te - pe) - hm.kd * ve
            nrm = math.hypot(an, ae)
            if nrm > L:
                an, ae = an * L / nrm, ae * L / nrm
            out[k] = (k * h, pn, vn, pe, ve, an, ae)
            pn, vn = pn + h * vn + 0.5 * h * h * an, vn + h * an
            pe, ve = pe + h * ve + 0.5 * h * h * ae, ve + h * ae
        return out

    def first_unsafe_time(self, x: Vec, u: Vec, hold_seconds: float = 40.0,
                          fly_ticks: int | None = None) -> float | None:
        """Start time (s after u starts) of the first tick during which the box is left, or None.

        Simulates the sim's tick equations (:meth:`trajectory`); within a tick the exact position
        extremum is included. Resolution: one tick. Independent of the tables (a cross-check)."""
        tr = self.trajectory(x, u, hold_seconds, fly_ticks)
        h = self.hold.period
        hu, hl = self._hu, self._hl
        for t, pn, vn, pe, ve, an, ae in tr.tolist():
            for p, v, a, ip, iv in ((pn, vn, an, 0, 1), (pe, ve, ae, 2, 3)):
                p1, v1 = p + h * v + 0.5 * h * h * a, v + h * a
                lo, hi = min(p, p1), max(p, p1)
                if a != 0.0 and 0.0 < -v / a < h:
                    ex = p - 0.5 * v * v / a
                    lo, hi = min(lo, ex), max(hi, ex)
                if (hu[ip] * hi > 1.0 or hl[ip] * lo > 1.0
                        or hu[iv] * max(v, v1) > 1.0 or hl[iv] * min(v, v1) > 1.0):
                    return float(t)
        return None
