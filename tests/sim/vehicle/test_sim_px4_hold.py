"""The PX4 Hold model (--hold-model px4): PX4's loiter point (navigator_main.cpp
calculate_breaking_stop, TrajMath computeBrakingDistanceFromVelocity), a jerk-limited approach from
zero acceleration (FlightTaskAuto activate), no overshoot; the sim's own model stays the default."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from sim.vehicle.braking import BrakePlan, braking_distance, loiter_point, max_speed_from_distance
from sim.vehicle.control import ControllerConfig, Demand
from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import Mode


def test_braking_distance_is_px4s_formula() -> None:
    # v (v / (2 a) + 0.6 j / j): 3 m/s with PX4's MPC_ACC_HOR 3, MPC_JERK_AUTO 4 -> 1.5 + 1.8 m
    assert braking_distance(3.0, 3.0, 4.0) == pytest.approx(3.3, abs=1e-12)
    assert braking_distance(3.0, 3.0, 9.0) == pytest.approx(3.3, abs=1e-12)  # the 0.6 s term ignores the jerk
    assert braking_distance(2.0, 2.0, 4.0) == pytest.approx(1.0 + 1.2, abs=1e-12)
    assert braking_distance(0.0, 3.0, 4.0) == 0.0
    n, e = loiter_point(1.0, 2.0, 3.0 * 0.6, 3.0 * 0.8, 3.0, 4.0)
    assert (n, e) == pytest.approx((1.0 + 3.3 * 0.6, 2.0 + 3.3 * 0.8), abs=1e-12)


def test_max_speed_from_distance_is_trajmaths() -> None:
    j, a = 4.0, 3.0
    b = 4 * a * a / j
    for d in (0.0, 0.5, 3.3, 20.0):
        assert max_speed_from_distance(j, a, d) == pytest.approx(0.5 * (-b + math.sqrt(b * b + 8 * a * d)), abs=1e-12)


def fly_hold(model: str, v0: tuple[float, float], accel: float = 3.0,
             seconds: float = 15.0) -> tuple[VehicleCore, list[tuple[PhysicsState, Demand]]]:
    cfg = CoreConfig(initial=PhysicsState(x=(0.0, v0[0], 0.0, v0[1]), z=-10.0), hold_model=model,
                     controller=ControllerConfig(brake_accel=accel))
    core = VehicleCore(cfg)
    core.arm(True)  # enters Hold (AUTO.LOITER) at the current state
    assert core.mode is Mode.AUTO_LOITER
    trace = [(core.state, core.current_demand())]
    for _ in range(round(seconds * core.rate)):
        core.step()
        trace.append((core.state, core.current_demand()))
    return core, trace


@pytest.mark.parametrize("v0", [(3.0, 0.0), (1.2, -2.1), (0.3, 0.4)])
def test_px4_hold_flies_to_the_loiter_point_without_overshoot(v0: tuple[float, float]) -> None:
    core, trace = fly_hold("px4", v0)
    speed = math.hypot(*v0)
    d = braking_distance(speed, 3.0, 4.0)
    u = (v0[0] / speed, v0[1] / speed)
    assert core.plan is not None and core.plan.done and core.hold is not None
    assert (core.hold.p_n, core.hold.p_e) == pytest.approx((d * u[0], d * u[1]), abs=1e-12)
    # the approach starts from zero acceleration (no step at Hold entry)
    first = trace[0][1]
    assert math.hypot(first.a_n, first.a_e) < 1e-9
    along = [s.x[0] * u[0] + s.x[2] * u[1] for s, _ in trace]
    across = [-s.x[0] * u[1] + s.x[2] * u[0] for s, _ in trace]
    assert max(along) <= d + 0.01  # never past the loiter point by more than 1 cm
    assert max(abs(c) for c in across) < 1e-9  # straight along the entry velocity
    assert along[-1] == pytest.approx(d, abs=0.01)
    s_end = trace[-1][0]
    assert math.hypot(s_end.x[1], s_end.x[3]) < 0.01


def test_px4_hold_brakes_longer_than_the_sim_model() -> None:
    # at 3 m/s: PX4 (MPC_ACC_HOR 3) stops at 3.3 m; the sim's PD law (stopping point at 2 m/s^2, 2.25 m)
    # overshoots to about 2.35 m. The dead-man check's acceptance assumes the latter (README).
    _, trace_px4 = fly_hold("px4", (3.0, 0.0), accel=3.0)
    _, trace_sim = fly_hold("sim", (3.0, 0.0), accel=2.0)
    far_px4 = max(s.x[0] for s, _ in trace_px4)
    far_sim = max(s.x[0] for s, _ in trace_sim)
    assert far_px4 == pytest.approx(3.3, abs=0.01)
    assert 2.25 < far_sim < 2.4
    assert far_px4 - far_sim > 0.9


def test_the_default_hold_is_unchanged() -> None:
    core, _ = fly_hold("sim", (2.0, 0.0), accel=2.0, seconds=0.1)
    assert core.plan is None and core.hold is not None and core.hold.p_n == pytest.approx(2.0 * 2.0 / (2 * 2.0))


def test_plan_is_made_only_for_hold() -> None:
    cfg = CoreConfig(initial=PhysicsState(x=(0.0, 2.0, 0.0, 0.0), z=-10.0), hold_model="px4")
    core = VehicleCore(replace(cfg, initial_mode=Mode.POSCTL))
    core.arm(True)
    assert core.mode is Mode.POSCTL and core.plan is None
    core.request_mode(Mode.AUTO_LAND)
    assert core.plan is None
    core.request_mode(Mode.AUTO_LOITER)
    assert isinstance(core.plan, BrakePlan)
