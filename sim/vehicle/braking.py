"""The PX4 Hold braking model (``--hold-model px4``): PX4's loiter point and a jerk-limited approach. Pure.

What PX4 does on entering Hold (AUTO.LOITER) in the air, multicopter:

- The navigator puts the loiter point ahead of the vehicle along its course over ground, at the
  braking distance ``d = v (v / (2 MPC_ACC_HOR) + 0.6 MPC_JERK_AUTO / MPC_JERK_AUTO)`` =
  ``v^2 / (2 a) + 0.6 s * v`` (src/modules/navigator/navigator_main.cpp,
  Navigator::calculate_breaking_stop, called through MissionBlock's
  setLoiterItemFromCurrentPositionWithBreaking by Loiter::set_loiter_position;
  src/lib/mathlib/math/TrajMath.hpp, computeBrakingDistanceFromVelocity). :func:`loiter_point`.
- The auto flight task then flies there on a jerk-limited trajectory that starts from the
  current position and velocity and *zero* acceleration when the previous mode ran no flight
  task, as OFFBOARD does (src/modules/flight_mode_manager/FlightModeManager.cpp switchTask:
  empty last setpoint; tasks/Auto/FlightTaskAuto.cpp activate: a NaN acceleration becomes 0),
  limited by MPC_JERK_AUTO and MPC_ACC_HOR, its speed toward the target bounded by
  computeMaxSpeedFromDistance (TrajMath).

The sim's version (:class:`BrakePlan`), exactly: a 1-D trajectory (s, v, a) along the unit vector
u of the entry velocity, from (0, |v0|, 0) to s = d. Every physics step h: the speed wanted is
``v_w = computeMaxSpeedFromDistance(j, a_max, d - s, 0)`` (= (-b + sqrt(b^2 + 8 a_max (d - s))) / 2,
b = 4 a_max^2 / j); the velocity that ramping the acceleration to zero now would end at is
``v_p = v + a |a| / (2 j)``; the acceleration target is -a_max if v_p > v_w + tol, +a_max if
v_p < v_w - tol, else 0 (tol = j h^2); the acceleration moves toward it by at most j h; then
(s, v) integrate exactly over h with that acceleration held; v never goes negative and s never
passes d (there the trajectory stops: s = d, v = a = 0). This is *not* PX4's PositionSmoothing
(time-synchronised VelocitySmoothing per axis); it shares its limits, its start (a = 0) and its
end point. The vehicle tracks it with the OFFBOARD position/velocity loop plus the trajectory
acceleration as feed-forward (:func:`sim.vehicle.control.demand`). Altitude: held as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["BrakePlan", "braking_distance", "loiter_point", "max_speed_from_distance"]


def braking_distance(speed: float, accel: float, jerk: float) -> float:
    """PX4's multicopter braking distance (TrajMath computeBrakingDistanceFromVelocity with
    accel_delay_max = 0.6 jerk, as calculate_breaking_stop calls it)."""
    if speed <= 0.0:
        return 0.0
    return speed * (speed / (2.0 * accel) + 0.6 * jerk / jerk)


def loiter_point(p_n: float, p_e: float, v_n: float, v_e: float, accel: float, jerk: float) -> tuple[float, float]:
    """Where PX4's navigator puts the loiter point: ``braking_distance`` ahead along the velocity."""
    speed = math.hypot(v_n, v_e)
    if speed == 0.0:
        return p_n, p_e
    d = braking_distance(speed, accel, jerk)
    return p_n + d * v_n / speed, p_e + d * v_e / speed


def max_speed_from_distance(jerk: float, accel: float, distance: float, final_speed: float = 0.0) -> float:
    """TrajMath computeMaxSpeedFromDistance: the fastest speed from which a stop (to
    ``final_speed``) within ``distance`` is possible, with an acceleration ramp of 2 accel / jerk."""
    b = 4.0 * accel * accel / jerk
    c = -2.0 * accel * max(distance, 0.0) - final_speed * final_speed
    return max(0.5 * (-b + math.sqrt(b * b - 4.0 * c)), final_speed)


@dataclass
class BrakePlan:
    """The jerk-limited approach to the loiter point (module docstring). Mutable: :meth:`advance`."""

    origin: tuple[float, float]  #: (p_n, p_e) at Hold entry
    unit: tuple[float, float]  #: direction of the entry velocity (0, 0 if at rest)
    distance: float  #: d, the loiter point's distance along ``unit``
    accel: float  #: MPC_ACC_HOR
    jerk: float  #: MPC_JERK_AUTO
    s: float = 0.0
    v: float = 0.0
    a: float = 0.0

    @classmethod
    def at_entry(cls, p_n: float, p_e: float, v_n: float, v_e: float, accel: float, jerk: float) -> BrakePlan:
        speed = math.hypot(v_n, v_e)
        unit = (v_n / speed, v_e / speed) if speed > 0.0 else (0.0, 0.0)
        return cls((p_n, p_e), unit, braking_distance(speed, accel, jerk), accel, jerk, v=speed)

    @property
    def target(self) -> tuple[float, float]:
        """The loiter point."""
        return (self.origin[0] + self.distance * self.unit[0], self.origin[1] + self.distance * self.unit[1])

    @property
    def done(self) -> bool:
        return self.s >= self.distance and self.v == 0.0 and self.a == 0.0

    def reference(self) -> tuple[float, float, float, float, float, float]:
        """(p_n, p_e, v_n, v_e, a_n, a_e) of the trajectory now."""
        (o_n, o_e), (u_n, u_e) = self.origin, self.unit
        return (o_n + self.s * u_n, o_e + self.s * u_e, self.v * u_n, self.v * u_e, self.a * u_n, self.a * u_e)

    def advance(self, h: float) -> None:
        """One step of h seconds (module docstring)."""
        if self.done:
            return
        j, amax = self.jerk, self.accel
        wanted = max_speed_from_distance(j, amax, self.distance - self.s)
        ends_at = self.v + self.a * abs(self.a) / (2.0 * j)
        tol = j * h * h
        goal = -amax if ends_at > wanted + tol else (amax if ends_at < wanted - tol else 0.0)
        step = max(-j * h, min(j * h, goal - self.a))
        a = max(-amax, min(amax, self.a + step))
        v = self.v + a * h
        s = self.s + self.v * h + 0.5 * a * h * h
        if v <= 0.0:  # at rest within the step: stop there, never reverse
            t_stop = self.v / -a if a < 0.0 else 0.0
            s = self.s + self.v * t_stop + 0.5 * a * t_stop * t_stop
            v, a = 0.0, 0.0
        if s >= self.distance or (v == 0.0 and self.distance - s < 1e-3):
            s, v, a = self.distance, 0.0, 0.0
        self.s, self.v, self.a = s, v, a
