"""The simulated flight controller: mode + setpoint + true state -> acceleration demands. Pure.

A PX4-like cascade with PX4's default gains (MPC_XY_P, MPC_XY_VEL_P_ACC, MPC_Z_P,
MPC_Z_VEL_P_ACC), collapsed to what the double integrator needs:

- OFFBOARD, horizontal: acceleration setpoints pass straight through (so the certified input u is
  what the vehicle applies); velocity setpoints go through the velocity P loop; position setpoints
  through position P -> velocity P.
- OFFBOARD, vertical: z position -> vertical velocity (limited) -> acceleration; vz -> P; az direct.
- AUTO.LOITER (Hold) and POSCTL with centred sticks: on entry the target is the stopping point
  (where braking at ``brake_accel`` brings the vehicle to rest) and altitude is held; a PD loop
  then decelerates the vehicle to rest there and keeps it (exact model below).
- AUTO.LAND: hold the horizontal position, descend at ``land_speed``.
- AUTO.TAKEOFF: hold the horizontal position (the Hold PD law below, on the point of entry),
  climb to the take-off altitude z* (the hold target's z) with the Hold vertical law, its climb
  rate limited to MPC_TKO_SPEED instead of MPC_Z_VEL_MAX_UP.

Tilt saturation is applied by :mod:`sim.vehicle.dynamics`, not here.

With ``--hold-model px4`` AUTO.LOITER flies PX4's loiter point on a jerk-limited trajectory
instead of the PD law below (:mod:`sim.vehicle.braking`); POSCTL, AUTO.LAND and AUTO.TAKEOFF
keep the law below.

The Hold braking model, exactly (parameter names: :mod:`sim.vehicle.params`)
--------------------------------------------------------------------------
Entry: Hold (AUTO.LOITER; also POSCTL and the horizontal part of AUTO.LAND) is entered at a
physics tick t_e = j h (h = 1 / physics rate; a mode request, arming outside OFFBOARD, or the
offboard-loss failsafe at the first tick t_j with t_j - t_rx > COM_OF_LOSS_T + 1e-9, t_rx the
receive instant of the last accepted setpoint received by t_j). From the true state at t_e, p = (p_n, p_e),
v = (v_n, v_e), z::

    p* = p + v |v| / (2 MPC_ACC_HOR)        (the stopping point under constant deceleration)
    z* = z                                  (altitude held)

Then at every tick t_k = t_e + k h, from the state at t_k, per horizontal axis::

    a_cmd = SIM_HOLD_KP (p* - p(t_k)) - SIM_HOLD_KD v(t_k)        (1.0 and 1.8 by default)

the 2-vector a_cmd is scaled down to norm <= g tan(MPC_TILTMAX_AIR) (direction kept; 45 deg:
9.80665 m/s^2), passed through the optional actuator lag (off by default), and held constant
over [t_k, t_k + h) (exact ZOH of p'' = a + disturbance; disturbances off by default).
Vertical, independently: vz_sp = clip(MPC_Z_P (z* - z), -MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN),
a_z = clip(MPC_Z_VEL_P_ACC (vz_sp - vz), -6, 6) m/s^2, held over the tick the same way. No jerk
limit (PX4's MPC_JERK_AUTO trajectory is not modelled) and no velocity limit in Hold. With the
defaults the closed loop per axis is e'' = -1.8 e' - 1.0 e (e = p - p*), sampled at h: damping
ratio 0.9, natural frequency 1 rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.vehicle.braking import BrakePlan
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.setpoints import Setpoint

__all__ = ["ControllerConfig", "Demand", "HoldTarget", "controller_setpoint", "demand", "hold_target"]


@dataclass(frozen=True)
class ControllerConfig:
    xy_p: float = 0.95  #: MPC_XY_P
    xy_vel_p: float = 1.8  #: MPC_XY_VEL_P_ACC
    xy_vel_max: float = 12.0  #: MPC_XY_VEL_MAX
    z_p: float = 1.0  #: MPC_Z_P
    z_vel_p: float = 4.0  #: MPC_Z_VEL_P_ACC
    z_vel_max_up: float = 3.0  #: MPC_Z_VEL_MAX_UP
    z_vel_max_dn: float = 1.5  #: MPC_Z_VEL_MAX_DN
    land_speed: float = 0.7  #: MPC_LAND_SPEED
    brake_accel: float = 2.0  #: MPC_ACC_HOR: deceleration assumed for the Hold stopping point
    hold_kp: float = 1.0  #: SIM_HOLD_KP: Hold PD position gain (1/s^2)
    hold_kd: float = 1.8  #: SIM_HOLD_KD: Hold PD velocity gain (1/s)
    tko_speed: float = 1.5  #: MPC_TKO_SPEED: take-off climb rate (m/s)
    jerk_auto: float = 4.0  #: MPC_JERK_AUTO: jerk limit of the PX4 Hold model (m/s^3)


@dataclass(frozen=True)
class HoldTarget:
    p_n: float
    p_e: float
    z: float


@dataclass(frozen=True)
class Demand:
    a_n: float
    a_e: float
    a_z: float


def hold_target(s: PhysicsState, cfg: ControllerConfig) -> HoldTarget:
    """The stopping point from the current state (braking at cfg.brake_accel), current altitude."""
    p_n, v_n, p_e, v_e = s.x
    speed = math.hypot(v_n, v_e)
    k = speed / (2.0 * cfg.brake_accel) if cfg.brake_accel > 0 else 0.0
    return HoldTarget(p_n + k * v_n, p_e + k * v_e, s.z)


def _z_from_position(z_sp: float, s: PhysicsState, cfg: ControllerConfig, up: float | None = None) -> float:
    vz_sp = cfg.z_p * (z_sp - s.z)
    vz_sp = max(-(cfg.z_vel_max_up if up is None else up), min(cfg.z_vel_max_dn, vz_sp))
    return cfg.z_vel_p * (vz_sp - s.vz)


def _clip_norm(a: float, b: float, limit: float) -> tuple[float, float]:
    n = math.hypot(a, b)
    if n <= limit or n == 0.0:
        return a, b
    return a * limit / n, b * limit / n


def demand(
    mode: Mode,
    s: PhysicsState,
    sp: Setpoint | None,
    hold: HoldTarget | None,
    cfg: ControllerConfig,
    plan: BrakePlan | None = None,
) -> Demand:
    """Acceleration demands for one physics step. ``hold`` is required outside OFFBOARD; ``plan``:
    the PX4 Hold model's trajectory (:mod:`sim.vehicle.braking`), flown in AUTO.LOITER."""
    p_n, v_n, p_e, v_e = s.x
    if mode is Mode.AUTO_LOITER and plan is not None and hold is not None:
        # PX4's auto flight task: the position controller tracks the trajectory (position P ->
        # velocity P, trajectory acceleration as feed-forward), MPC_XY_P and MPC_XY_VEL_P_ACC.
        r_n, r_e, rv_n, rv_e, ra_n, ra_e = plan.reference()
        a_n = ra_n + cfg.xy_vel_p * (rv_n + cfg.xy_p * (r_n - p_n) - v_n)
        a_e = ra_e + cfg.xy_vel_p * (rv_e + cfg.xy_p * (r_e - p_e) - v_e)
        return Demand(a_n, a_e, _z_from_position(hold.z, s, cfg))
    if mode is Mode.OFFBOARD and sp is not None:
        if sp.n.acc is not None and sp.n.pos is None and sp.n.vel is None:
            a_n, a_e = sp.n.acc, sp.e.acc if sp.e.acc is not None else 0.0
        else:
            if sp.n.pos is not None and sp.e.pos is not None:
                vn_sp = cfg.xy_p * (sp.n.pos - p_n) + (sp.n.vel or 0.0)
                ve_sp = cfg.xy_p * (sp.e.pos - p_e) + (sp.e.vel or 0.0)
                vn_sp, ve_sp = _clip_norm(vn_sp, ve_sp, cfg.xy_vel_max)
            else:
                vn_sp, ve_sp = sp.n.vel or 0.0, sp.e.vel or 0.0
            a_n = cfg.xy_vel_p * (vn_sp - v_n) + (sp.n.acc or 0.0)
            a_e = cfg.xy_vel_p * (ve_sp - v_e) + (sp.e.acc or 0.0)
        if sp.d.pos is not None:
            a_z = _z_from_position(sp.d.pos, s, cfg) + (sp.d.acc or 0.0)
        elif sp.d.vel is not None:
            a_z = cfg.z_vel_p * (sp.d.vel - s.vz) + (sp.d.acc or 0.0)
        else:
            a_z = sp.d.acc or 0.0
        return Demand(a_n, a_e, a_z)

    target = hold if hold is not None else hold_target(s, cfg)
    a_n = cfg.hold_kp * (target.p_n - p_n) - cfg.hold_kd * v_n
    a_e = cfg.hold_kp * (target.p_e - p_e) - cfg.hold_kd * v_e
    landing = mode is Mode.AUTO_LAND
    up = cfg.tko_speed if mode is Mode.AUTO_TAKEOFF else None
    a_z = cfg.z_vel_p * (cfg.land_speed - s.vz) if landing else _z_from_position(target.z, s, cfg, up)
    return Demand(a_n, a_e, a_z)


NAN = float("nan")


def controller_setpoint(
    mode: Mode,
    s: PhysicsState,
    sp: Setpoint | None,
    hold: HoldTarget | None,
    cfg: ControllerConfig,
    plan: BrakePlan | None = None,
) -> tuple[float, ...]:
    """The controller's setpoint as PX4's position controller publishes it
    (vehicle_local_position_setpoint, PositionControl::getLocalPositionSetpoint): (x, y, z, vx, vy,
    vz, ax, ay, az, yaw, yaw_rate), NaN where the loop does not control that quantity; the
    acceleration is the controller's output (finite on every axis). Yaw: the sim holds no yaw
    setpoint (NaN) unless the offboard setpoint carries one."""
    d = demand(mode, s, sp, hold, cfg, plan)
    p_n, _v_n, p_e, _v_e = s.x
    if mode is Mode.OFFBOARD and sp is not None:
        x = sp.n.pos if sp.n.pos is not None else NAN
        y = sp.e.pos if sp.e.pos is not None else NAN
        z = sp.d.pos if sp.d.pos is not None else NAN
        if sp.n.pos is not None and sp.e.pos is not None:
            vx, vy = _clip_norm(cfg.xy_p * (sp.n.pos - p_n) + (sp.n.vel or 0.0),
                                cfg.xy_p * (sp.e.pos - p_e) + (sp.e.vel or 0.0), cfg.xy_vel_max)
        else:
            vx = sp.n.vel if sp.n.vel is not None else NAN
            vy = sp.e.vel if sp.e.vel is not None else NAN
        if sp.d.pos is not None:
            vz = max(-cfg.z_vel_max_up, min(cfg.z_vel_max_dn, cfg.z_p * (sp.d.pos - s.z)))
        else:
            vz = sp.d.vel if sp.d.vel is not None else NAN
        yaw = sp.yaw if sp.yaw is not None else NAN
        yaw_rate = sp.yaw_rate if sp.yaw_rate is not None else NAN
        return (x, y, z, vx, vy, vz, d.a_n, d.a_e, d.a_z, yaw, yaw_rate)
    target = hold if hold is not None else hold_target(s, cfg)
    if mode is Mode.AUTO_LAND:
        return (target.p_n, target.p_e, NAN, 0.0, 0.0, cfg.land_speed, d.a_n, d.a_e, d.a_z, NAN, NAN)
    up = cfg.tko_speed if mode is Mode.AUTO_TAKEOFF else cfg.z_vel_max_up
    vz = max(-up, min(cfg.z_vel_max_dn, cfg.z_p * (target.z - s.z)))
    if mode is Mode.AUTO_LOITER and plan is not None:
        r_n, r_e, rv_n, rv_e, _, _ = plan.reference()
        return (r_n, r_e, target.z, rv_n, rv_e, vz, d.a_n, d.a_e, d.a_z, NAN, NAN)
    return (target.p_n, target.p_e, target.z, 0.0, 0.0, vz, d.a_n, d.a_e, d.a_z, NAN, NAN)
