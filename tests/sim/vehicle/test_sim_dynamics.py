"""Pure tests of the sim's dynamics and controller: exact ZOH, saturation, Hold, disturbances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.vehicle.control import ControllerConfig, demand, hold_target
from sim.vehicle.dynamics import (
    Disturbances,
    DynamicsConfig,
    Physics,
    PhysicsState,
    saturate_tilt,
    zoh_matrices,
)
from sim.vehicle.modes import Mode

A_PAPER = np.array([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.1], [0, 0, 0, 1]], dtype=float)
B_PAPER = np.array([[0.005, 0], [0.1, 0], [0, 0.005], [0, 0.1]])

finite = st.floats(-50, 50, allow_nan=False)
accel = st.floats(-2, 2, allow_nan=False)


def test_zoh_matrices_are_the_papers_ii9() -> None:
    A, B = zoh_matrices(0.1)
    assert np.array_equal(A, A_PAPER)
    np.testing.assert_allclose(B, B_PAPER, rtol=0, atol=1e-15)


def _period(x: np.ndarray, u: np.ndarray, steps: int = 10, rate: float = 100.0) -> np.ndarray:
    phys = Physics(DynamicsConfig(physics_rate_hz=rate))
    s = PhysicsState(x=tuple(x), z=-10.0)
    for _ in range(steps):
        s = phys.step(s, (float(u[0]), float(u[1])), 0.0)
    return s.vector()


@settings(max_examples=200, deadline=None)
@given(st.tuples(finite, st.floats(-3, 3), finite, st.floats(-3, 3)), st.tuples(accel, accel))
def test_ten_physics_steps_equal_a_x_plus_b_u(x: tuple[float, ...], u: tuple[float, float]) -> None:
    x0, u0 = np.array(x), np.array(u)
    np.testing.assert_allclose(_period(x0, u0), A_PAPER @ x0 + B_PAPER @ u0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rate", [50.0, 100.0, 200.0, 1000.0])
def test_zoh_exact_for_other_physics_rates(rate: float) -> None:
    x0, u0 = np.array([1.0, -0.5, 3.0, 0.25]), np.array([1.5, -2.0])
    got = _period(x0, u0, steps=round(0.1 * rate), rate=rate)
    np.testing.assert_allclose(got, A_PAPER @ x0 + B_PAPER @ u0, rtol=0, atol=1e-12)


def test_tilt_saturation_scales_the_vector() -> None:
    a_n, a_e = saturate_tilt(6.0, 8.0, 5.0)
    assert math.hypot(a_n, a_e) == pytest.approx(5.0)
    assert a_n / a_e == pytest.approx(6.0 / 8.0)  # direction kept (no per-axis clip)
    assert saturate_tilt(1.0, 1.0, 5.0) == (1.0, 1.0)
    assert saturate_tilt(float("nan"), 1.0, 5.0) == (0.0, 0.0)


def test_physics_applies_the_limit() -> None:
    phys = Physics(DynamicsConfig(accel_limit=2.0))
    s = phys.step(PhysicsState(x=(0, 0, 0, 0)), (30.0, 40.0), 0.0)
    assert math.hypot(*s.a_applied) == pytest.approx(2.0)
    assert s.x[1] / s.x[3] == pytest.approx(0.75)


def test_hold_decelerates_to_rest_and_keeps_position() -> None:
    cfg = ControllerConfig()
    phys = Physics(DynamicsConfig())
    s = PhysicsState(x=(0.0, 3.0, 0.0, -2.0), z=-10.0, vz=0.5)
    target = hold_target(s, cfg)
    for _ in range(3000):  # 30 s
        d = demand(Mode.AUTO_LOITER, s, None, target, cfg)
        s = phys.step(s, (d.a_n, d.a_e), d.a_z)
    assert abs(s.x[1]) < 1e-3 and abs(s.x[3]) < 1e-3 and abs(s.vz) < 1e-3
    assert s.x[0] == pytest.approx(target.p_n, abs=0.05)
    assert s.x[2] == pytest.approx(target.p_e, abs=0.05)
    assert s.z == pytest.approx(-10.0, abs=0.05)


def test_land_reaches_ground() -> None:
    cfg = ControllerConfig()
    phys = Physics(DynamicsConfig())
    s = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=-2.0)
    target = hold_target(s, cfg)
    for _ in range(1000):
        d = demand(Mode.AUTO_LAND, s, None, target, cfg)
        s = phys.step(s, (d.a_n, d.a_e), d.a_z)
    assert s.on_ground and s.z == 0.0 and s.vz == 0.0


def test_disturbances_are_seeded_and_off_by_default() -> None:
    assert not Disturbances().any
    dist = Disturbances(wind_n=0.3, gust_sigma=0.5, actuator_tau=0.05, seed=7)

    def fly() -> PhysicsState:
        phys = Physics(DynamicsConfig(disturbances=dist))
        s = PhysicsState(x=(0, 0, 0, 0))
        for _ in range(200):
            s = phys.step(s, (1.0, 0.0), 0.0)
        return s

    a, b = fly(), fly()
    assert a == b  # same seed, same flight
    clean = _period(np.zeros(4), np.array([1.0, 0.0]), steps=200)
    assert not np.allclose(a.vector(), clean)


def test_actuator_lag_is_first_order() -> None:
    tau = 0.1
    phys = Physics(DynamicsConfig(disturbances=Disturbances(actuator_tau=tau)))
    s = PhysicsState(x=(0, 0, 0, 0))
    for _ in range(10):  # one time constant
        s = phys.step(s, (1.0, 0.0), 0.0)
    assert s.a_applied[0] == pytest.approx(1 - math.exp(-1), rel=1e-9)
