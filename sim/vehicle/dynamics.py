"""Vehicle dynamics: pure, no IO, no clock (time enters only as the fixed physics step ``h``).

Horizontal motion is the paper's double integrator per axis (II.9), integrated with an exact
zero-order hold at the physics step ``h``::

    p+ = p + h v + h^2/2 a,     v+ = v + h a            (a held constant over the step)

Composing N = dt/h such steps with the same ``a`` is again the exact ZOH over ``dt``, i.e.
``x+ = A x + B u`` with x = [p_n, v_n, p_e, v_e] (DESIGN.md) and

    A = [[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]],
    B = [[dt^2/2, 0], [dt, 0], [0, dt^2/2], [0, dt]],

so with disturbances off the simulated vehicle *is* the certified model at the certificate's dt.

A setpoint switch inside a physics step (real time: a setpoint applies at its arrival instant,
see :mod:`sim.vehicle.core`) splits the step into pieces, each an exact ZOH of constant
acceleration (:meth:`Physics.piece`). With acceleration u0 over [t, t+s] and u1 over
[t+s, t+h] (0 < s < h), per axis::

    p(t+h) = p + h v + s^2/2 u0 + s (h-s) u0 + (h-s)^2/2 u1,    v(t+h) = v + s u0 + (h-s) u1,

the exact solution of x'' = u for piecewise-constant u. Tilt saturation applies to each
piece's command (a piecewise-constant command stays piecewise constant after saturation).

The commanded horizontal acceleration saturates tilt-style: the 2-vector is scaled down to the
norm limit (a multicopter tilts its thrust vector; it cannot clip the axes independently). The
vertical axis is a position-hold loop (see :mod:`sim.vehicle.control`); only its acceleration
demand enters here, limited and integrated the same way; the ground (z = 0, NED) stops descent.

Optional disturbances, all off by default and seeded (deterministic for a given seed):
wind as a constant disturbance acceleration plus Ornstein-Uhlenbeck gusts, and a first-order
actuator lag on the applied horizontal acceleration: a' = (u - a) / tau integrated exactly over
every piece (p and v under the exponential a(t), not a held value), which is the certificate's
``lag_double_integrator`` model exactly (state [p, v, a] per axis, a = ``a_applied``). Sensor
noise and link impairments act on what is *sent*, not on the truth, and live with the IO (:mod:`sim.vehicle.link`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from certificates.model import double_integrator

__all__ = [
    "DEFAULT_ACCEL_LIMIT",
    "Disturbances",
    "DynamicsConfig",
    "G",
    "Physics",
    "PhysicsState",
    "saturate_tilt",
    "zoh_matrices",
]

Array = NDArray[np.float64]

G = 9.80665
#: g * tan(MPC_TILTMAX_AIR = 45 deg): PX4's default tilt limit as a horizontal acceleration.
DEFAULT_ACCEL_LIMIT = G * math.tan(math.radians(45.0))


def zoh_matrices(dt: float) -> tuple[Array, Array]:
    """(A, B) of the exact-ZOH double integrator, x = [p_n, v_n, p_e, v_e], u = [a_n, a_e]
    (the one model of :mod:`certificates.model`)."""
    return double_integrator(dt, 2)


def saturate_tilt(a_n: float, a_e: float, limit: float) -> tuple[float, float]:
    """Scale (a_n, a_e) down to norm <= limit, keeping its direction (non-finite -> zero)."""
    if not (math.isfinite(a_n) and math.isfinite(a_e)):
        return 0.0, 0.0
    norm = math.hypot(a_n, a_e)
    if norm <= limit or norm == 0.0:
        return a_n, a_e
    s = limit / norm
    return a_n * s, a_e * s


@dataclass(frozen=True)
class Disturbances:
    """Optional physical disturbances (all zero = off). Units m/s^2 and s."""

    wind_n: float = 0.0  #: constant disturbance acceleration, north
    wind_e: float = 0.0  #: constant disturbance acceleration, east
    gust_sigma: float = 0.0  #: stationary std of the gust acceleration (per axis)
    gust_tau: float = 2.0  #: gust correlation time
    actuator_tau: float = 0.0  #: first-order lag time constant of the applied acceleration
    #: the same lag on the vertical acceleration demand (a 3-axis response-lag certificate guards
    #: the vertical axis through it; 0: the vertical demand acts at once, as before)
    actuator_tau_z: float = 0.0
    seed: int = 0

    @property
    def any(self) -> bool:
        return bool(self.wind_n or self.wind_e or self.gust_sigma > 0 or self.actuator_tau > 0)


@dataclass(frozen=True)
class DynamicsConfig:
    physics_rate_hz: float = 100.0
    accel_limit: float = DEFAULT_ACCEL_LIMIT  #: horizontal tilt-style limit, m/s^2
    accel_z_limit: float = 6.0  #: vertical acceleration limit, m/s^2
    disturbances: Disturbances = field(default_factory=Disturbances)

    @property
    def h(self) -> float:
        return 1.0 / self.physics_rate_hz


@dataclass(frozen=True)
class PhysicsState:
    """The true state. z is NED down (altitude = -z); ``a_applied`` is the horizontal acceleration
    that acted over the last step (commanded, saturated, lagged; without the disturbance)."""

    x: tuple[float, float, float, float]  #: [p_n, v_n, p_e, v_e]
    z: float = -10.0
    vz: float = 0.0
    a_applied: tuple[float, float] = (0.0, 0.0)
    a_z: float = 0.0
    gust: tuple[float, float] = (0.0, 0.0)
    on_ground: bool = False

    @property
    def altitude(self) -> float:
        return -self.z

    def vector(self) -> Array:
        return np.array(self.x, dtype=np.float64)


class Physics:
    """Integrates :class:`PhysicsState` one physics step at a time. Deterministic per seed."""

    def __init__(self, config: DynamicsConfig) -> None:
        self.config = config
        self._rng = np.random.default_rng(config.disturbances.seed)

    def step(self, s: PhysicsState, a_cmd: tuple[float, float], az_cmd: float) -> PhysicsState:
        """One step of length h with the controller's horizontal and vertical demands."""
        return self.piece(s, a_cmd, az_cmd, self.config.h, fresh_gust=True)

    def piece(
        self,
        s: PhysicsState,
        a_cmd: tuple[float, float],
        az_cmd: float,
        duration: float,
        *,
        fresh_gust: bool,
    ) -> PhysicsState:
        """Integrate ``duration`` s (0 < duration <= h) with the demands held constant.

        A physics step split at a setpoint switch is two or more pieces whose durations sum to
        h; ``fresh_gust`` is True for the first piece only, so the gust draws one random number
        per physics step whether or not the step is split (same seed, same sequence). Per piece:
        the command is tilt-saturated, then (with ``actuator_tau``) the lag state moves by
        ``1 - exp(-duration / tau)`` towards it and that value is held over the piece, exactly as
        an unsplit step does over h; the held acceleration plus the disturbance is integrated
        exactly (ZOH of x'' = u over the piece). One piece of length h is bit-for-bit the
        unsplit step.
        """
        cfg = self.config
        dist = cfg.disturbances
        h = duration
        a_n, a_e = saturate_tilt(a_cmd[0], a_cmd[1], cfg.accel_limit)
        # With the lag, p and v move under a(t) = u + (a0 - u) e^(-t/tau) over the piece, exactly:
        # the certificate's lag model (certificates.model.lag_closed_form), so the extra terms
        # lp (a0 - u) on p and lv (a0 - u) on v below.
        lp = lv = 0.0
        d0n = d0e = 0.0
        if dist.actuator_tau > 0.0:
            tau = dist.actuator_tau
            k = -math.expm1(-h / tau)  # 1 - e^(-h/tau)
            lp, lv = tau * tau * (h / tau - k), tau * k
            d0n, d0e = s.a_applied[0] - a_n, s.a_applied[1] - a_e
            u_n, u_e = a_n, a_e
            a_n = s.a_applied[0] + k * (u_n - s.a_applied[0])
            a_e = s.a_applied[1] + k * (u_e - s.a_applied[1])
        gust = s.gust
        if dist.gust_sigma > 0.0 and fresh_gust:
            w = self._rng.standard_normal(2)
            decay = math.exp(-cfg.h / dist.gust_tau)
            spread = dist.gust_sigma * math.sqrt(1.0 - decay * decay)
            gust = (gust[0] * decay + spread * float(w[0]), gust[1] * decay + spread * float(w[1]))
        d_n = dist.wind_n + gust[0]
        d_e = dist.wind_e + gust[1]
        az = az_cmd if math.isfinite(az_cmd) else 0.0
        az = max(-cfg.accel_z_limit, min(cfg.accel_z_limit, az))
        lpz = lvz = d0z = 0.0
        uz = az
        if dist.actuator_tau_z > 0.0:  # the vertical lag, the same exact ZOH as the horizontal one
            tz = dist.actuator_tau_z
            kz = -math.expm1(-h / tz)
            lpz, lvz = tz * tz * (h / tz - kz), tz * kz
            d0z = s.a_z - uz
            az = s.a_z + kz * (uz - s.a_z)

        p_n, v_n, p_e, v_e = s.x
        z, vz = s.z, s.vz
        if s.on_ground and az >= 0.0:
            # Resting on the ground: nothing moves until the controller asks to climb.
            return replace(s, a_applied=(a_n, a_e), a_z=0.0, gust=gust, vz=0.0)
        hh = 0.5 * h * h
        if dist.actuator_tau > 0.0:
            un, ue = u_n + d_n, u_e + d_e
            p_n, v_n = p_n + h * v_n + hh * un + lp * d0n, v_n + h * un + lv * d0n
            p_e, v_e = p_e + h * v_e + hh * ue + lp * d0e, v_e + h * ue + lv * d0e
        else:
            un, ue = a_n + d_n, a_e + d_e
            p_n, v_n = p_n + h * v_n + hh * un, v_n + h * un
            p_e, v_e = p_e + h * v_e + hh * ue, v_e + h * ue
        if dist.actuator_tau_z > 0.0:
            z, vz = z + h * vz + hh * uz + lpz * d0z, vz + h * uz + lvz * d0z
        else:
            z, vz = z + h * vz + hh * az, vz + h * az
        on_ground = False
        if z >= 0.0:  # touchdown: the ground stops the vehicle
            z, vz, v_n, v_e, on_ground = 0.0, 0.0, 0.0, 0.0, True
        return PhysicsState(
            x=(p_n, v_n, p_e, v_e),
            z=z,
            vz=vz,
            a_applied=(a_n, a_e),
            a_z=az,
            gust=gust,
            on_ground=on_ground,
        )
