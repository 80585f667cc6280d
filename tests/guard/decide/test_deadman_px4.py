"""The dead-man check on PX4's Hold (HoldModel kind "px4") against the sim's PX4 planner
(``--hold-model px4``: the navigator's braking point, a jerk-limited approach, the 10 Hz commander).

The check is a bound, not an exact model: every flight it calls safe must stay in the box, and its
margin must never exceed the flown one."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from guard.decide.deadman import PX4_COMMANDER_PERIOD, DeadmanCheck, HoldModel
from sim.vehicle.control import ControllerConfig
from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.setpoints import AxisSetpoint, Setpoint

CERT = load_certificate("quadrotor_2d")
LOSS_T = 0.3


def px4_flight(x: list[float], u: list[float], accel: float) -> np.ndarray:
    """The sim flying PX4's Hold after u was flown until its own loss check fired: rows
    [p_n, v_n, p_e, v_e, a_n, a_e] per physics step."""
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(x[0], x[1], x[2], x[3])), com_of_loss_t=LOSS_T,
                                  hold_model="px4", commander_period=PX4_COMMANDER_PERIOD,
                                  controller=ControllerConfig(brake_accel=accel)))  # fmt: skip
    assert core.receive_setpoint(Setpoint(0, AxisSetpoint(acc=u[0]), AxisSetpoint(acc=u[1]), AxisSetpoint(pos=-10.0)))
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.arm(True)
    rows = [(*x, 0.0, 0.0)]
    for _ in range(round((LOSS_T + 12.0) * core.rate)):
        s = core.step()
        rows.append((*s.x, *s.a_applied))
    assert core.mode is Mode.AUTO_LOITER
    return np.array(rows)


def flown_margin(rows: np.ndarray) -> float:
    """1 - max(|p|/100, |v|/3) over the flight (physics-step samples; the check's margin is over
    continuous time, so it may only be smaller)."""
    return 1.0 - max(float(np.max(np.abs(rows[:, [0, 2]]))) / 100.0, float(np.max(np.abs(rows[:, [1, 3]]))) / 3.0)


@pytest.mark.parametrize("accel", [2.0, 3.0])
def test_the_px4_bound_holds_for_the_sims_px4_planner(accel: float) -> None:
    check = DeadmanCheck(CERT, LOSS_T, HoldModel.from_params({"MPC_ACC_HOR": accel}, kind="px4"), eps=0.0)
    assert check.fly_window[1] >= LOSS_T + PX4_COMMANDER_PERIOD
    rng = np.random.default_rng(7)
    safe_seen = unsafe_seen = 0
    for _ in range(40):
        v = rng.uniform(-3.0, 3.0, 2)
        d = v * (np.abs(v) / (2 * accel) + 0.6)  # toward the fence, near it: where the bound matters
        p = np.sign(v) * 100.0 - d - v * rng.uniform(0.2, 0.6) - rng.uniform(-0.3, 0.3, 2)
        x = [float(p[0]), float(v[0]), float(p[1]), float(v[1])]
        u = [float(a) for a in rng.uniform(-2.0, 2.0, 2)]
        m, flown = check.margin(x, u), flown_margin(px4_flight(x, u, accel))
        assert m <= flown + 1e-12, (x, u, m, flown)
        if m > 0:
            safe_seen += 1
            assert flown > 0
        else:
            unsafe_seen += 1
    assert safe_seen and unsafe_seen  # both sides of the fence were exercised


def test_px4_brakes_further_than_the_sims_law() -> None:
    """At 2.5 m/s toward the fence, 3 m short of it: the sim's PD law stops in time, PX4's Hold
    (0.6 s v more, detected up to 0.1 s later) does not, and the checks say so."""
    x, u = [97.0, 2.5, 0.0, 0.0], [0.0, 0.0]
    sim_law = DeadmanCheck(CERT, LOSS_T, HoldModel(brake_accel=3.0))
    px4 = DeadmanCheck(CERT, LOSS_T, HoldModel.from_params({"MPC_ACC_HOR": 3.0}, kind="px4"))
    assert sim_law.safe(x, u) and not px4.safe(x, u)
    assert flown_margin(px4_flight(x, u, 3.0)) < 0.0  # and PX4's Hold, flown, does leave the box


def test_the_px4_kind_is_validated() -> None:
    with pytest.raises(Exception, match="kind"):
        HoldModel(kind="ardupilot")
    with pytest.raises(ValueError, match="sim's Hold law only"):
        DeadmanCheck(CERT, LOSS_T, HoldModel(kind="px4")).trajectory([0.0] * 4, [0.0, 0.0])
