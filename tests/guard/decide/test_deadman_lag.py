"""The dead-man check on the response-lag model against the sim itself: u flown until the sim's own
offboard-loss failsafe, then its Hold, every acceleration through the lag (``--actuator-tau``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from certificates import load_certificate
from certificates.errors import ConfigError
from guard.decide.deadman import HoldModel
from guard.decide.deadman_lag import LagDeadmanCheck
from guard.vehicle.deadman_setup import deadman_from_info
from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import Disturbances, DynamicsConfig, PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.setpoints import AxisSetpoint, Setpoint

CERT = load_certificate("px4_lag_2d")
TAU = 0.15
T = 0.3
CHECK = LagDeadmanCheck(CERT, T)


def sim_rows(x: list[float], u: list[float], loss_timeout: float = T, hold_s: float = 25.0) -> np.ndarray:
    """The sim's VehicleCore flying u from x = [p_n, v_n, a_n, p_e, v_e, a_e] (never refreshed, so its
    failsafe enters Hold), the lag on: rows of the lag state at every physics tick."""
    dyn = DynamicsConfig(disturbances=Disturbances(actuator_tau=TAU))
    init = PhysicsState(x=(x[0], x[1], x[3], x[4]), a_applied=(x[2], x[5]))
    core = VehicleCore(CoreConfig(initial=init, com_of_loss_t=loss_timeout, dynamics=dyn))
    sp = Setpoint(0, AxisSetpoint(acc=u[0]), AxisSetpoint(acc=u[1]), AxisSetpoint(pos=-10.0))
    assert core.receive_setpoint(sp)
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.arm(True)
    core.state = init  # arming keeps the given lag state
    rows = [list(x)]
    for _ in range(round((loss_timeout + hold_s) * core.rate)):
        s = core.step()
        rows.append([s.x[0], s.x[1], s.a_applied[0], s.x[2], s.x[3], s.a_applied[1]])
    assert core.mode is Mode.AUTO_LOITER
    return np.array(rows)


def sim_margin(rows: np.ndarray) -> float:
    return float(1.0 - np.max(rows @ CERT.H.T))


def test_refusals() -> None:
    with pytest.raises(ConfigError, match="PD Hold"):
        LagDeadmanCheck(CERT, T, HoldModel(kind="px4"))
    with pytest.raises(ValueError, match="lag_double_integrator"):
        LagDeadmanCheck(load_certificate("quadrotor_2d"), T)
    assert CHECK.margin([0.0] * 5, [0.0, 0.0]) == -math.inf
    assert CHECK.margin([math.nan] + [0.0] * 5, [0.0, 0.0]) == -math.inf


def test_sound_and_tight_against_the_sim() -> None:
    """Random states inside the box and inputs in U: the check's margin is a lower bound of the
    sim's (sampled at its ticks, itself an upper bound of the continuous margin's), within 0.03."""
    rng = np.random.default_rng(7)
    lo, hi = np.array([-100, -3, -2.5] * 2), np.array([100, 3, 2.5] * 2)
    seen_safe = seen_unsafe = 0
    for i in range(40):
        x = rng.uniform(lo * 0.95, hi * 0.95)
        if i % 2:
            x[[1, 4]] *= 0.6  # speeds the Hold can brake from inside |a| <= 2.5
        u = rng.uniform(-2.0, 2.0, 2)
        m = CHECK.margin(x, u)
        ms = sim_margin(sim_rows(x.tolist(), u.tolist()))
        assert m <= ms + 1e-9, (x, u, m, ms)
        if math.isfinite(m):
            assert ms - m < 0.03, (x, u, m, ms)
        if m > CHECK.eps:
            seen_safe += 1
        else:
            seen_unsafe += 1
    assert seen_safe > 5 and seen_unsafe > 0


def test_at_the_boundary_the_check_refuses_what_the_sim_would_leave() -> None:
    """Fast toward a wall: the check is unsafe whenever the sim leaves the box."""
    for p in (95.0, 97.0, 98.5, 99.5):
        x = [p, 1.5, 0.5, 0.0, 0.0, 0.0]
        u = [1.0, 0.0]
        ms = sim_margin(sim_rows(x, u))
        m = CHECK.margin(x, u)
        assert m <= ms + 1e-9
        if ms < 0.0:
            assert not CHECK.safe(x, u)


def test_rebuilt_from_the_log_record() -> None:
    info = {"loss_timeout": T, "fly_window": list(CHECK.fly_window), "eps": 1e-6, "hold_model": "sim",
            "hold": {"MPC_ACC_HOR": 2.0, "SIM_HOLD_KP": 1.0, "SIM_HOLD_KD": 1.8, "MPC_TILTMAX_AIR": 45.0}}
    again = deadman_from_info(CERT, info)
    assert isinstance(again, LagDeadmanCheck)
    x, u = [10.0, 1.0, 0.2, -5.0, -0.5, 0.0], [1.0, -0.5]
    assert again.margin(x, u) == CHECK.margin(x, u)


def test_three_axes() -> None:
    cert3 = load_certificate("px4_lag_3d")
    chk = LagDeadmanCheck(cert3, T)
    assert chk.margin([0.0] * 9, [0.5, -0.5, 0.3]) > 0.0
    hi = chk.margin([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.4, 0.0], [0.0, 0.0, 1.5])  # fast down, pushing down
    assert hi < chk.margin([0.0] * 9, [0.0, 0.0, 0.0])
