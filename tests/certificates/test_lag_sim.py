"""`safesec sim --actuator-tau` is the certificate's lag model exactly (sim.vehicle.dynamics), at
any physics rate and across setpoint splits."""

from __future__ import annotations

import numpy as np
import pytest

from certificates.model import lag_integrator
from sim.vehicle.dynamics import Disturbances, DynamicsConfig, Physics, PhysicsState


def _lag_state(s: PhysicsState) -> np.ndarray:
    p_n, v_n, p_e, v_e = s.x
    return np.array([p_n, v_n, s.a_applied[0], p_e, v_e, s.a_applied[1]])


@pytest.mark.parametrize(("tau", "rate"), [(0.15, 100.0), (0.05, 250.0), (0.3, 40.0)])
def test_ten_periods_of_the_sim_are_ten_steps_of_the_certificate_model(tau: float, rate: float) -> None:
    dt = 0.1
    phys = Physics(DynamicsConfig(physics_rate_hz=rate, disturbances=Disturbances(actuator_tau=tau)))
    A, B = lag_integrator(dt, tau, 2)
    s = PhysicsState(x=(0.3, -0.2, 1.0, 0.4), a_applied=(0.5, -0.25))
    x = _lag_state(s)
    rng = np.random.default_rng(5)
    per = round(rate * dt)
    for _ in range(10):
        u = rng.uniform(-2.0, 2.0, size=2)
        for _ in range(per):
            s = phys.step(s, (float(u[0]), float(u[1])), 0.0)
        x = A @ x + B @ u
        assert np.allclose(_lag_state(s), x, rtol=0, atol=1e-11)


def test_a_split_step_is_the_exact_piecewise_solution() -> None:
    tau, h = 0.15, 0.01
    phys = Physics(DynamicsConfig(disturbances=Disturbances(actuator_tau=tau)))
    s0 = PhysicsState(x=(0.0, 0.1, 0.0, -0.1), a_applied=(0.2, 0.0))
    a = phys.piece(s0, (1.0, -1.0), 0.0, 0.004, fresh_gust=True)
    b = phys.piece(a, (-0.5, 0.5), 0.0, h - 0.004, fresh_gust=False)
    A1, B1 = lag_integrator(0.004, tau, 2)
    A2, B2 = lag_integrator(h - 0.004, tau, 2)
    want = A2 @ (A1 @ _lag_state(s0) + B1 @ [1.0, -1.0]) + B2 @ [-0.5, 0.5]
    assert np.allclose(_lag_state(b), want, rtol=0, atol=1e-14)
