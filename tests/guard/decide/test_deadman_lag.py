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


CERT3 = load_certificate("px4_lag_3d")
CHECK3 = LagDeadmanCheck(CERT3, T)
Z_REF = -10.0


def sim_rows_3d(x: list[float], u: list[float], loss_timeout: float = T, hold_s: float = 25.0) -> np.ndarray:
    """As :func:`sim_rows` on three axes, the lag on the vertical too: rows of [p, v, a] per axis
    (p_d = z - z_ref, NED)."""
    dyn = DynamicsConfig(disturbances=Disturbances(actuator_tau=TAU, actuator_tau_z=TAU))
    init = PhysicsState(x=(x[0], x[1], x[3], x[4]), z=Z_REF + x[6], vz=x[7], a_applied=(x[2], x[5]), a_z=x[8])
    core = VehicleCore(CoreConfig(initial=init, com_of_loss_t=loss_timeout, dynamics=dyn))
    sp = Setpoint(0, AxisSetpoint(acc=u[0]), AxisSetpoint(acc=u[1]), AxisSetpoint(acc=u[2]))
    assert core.receive_setpoint(sp)
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.arm(True)
    core.state = init
    rows = [list(x)]
    for _ in range(round((loss_timeout + hold_s) * core.rate)):
        s = core.step()
        rows.append([s.x[0], s.x[1], s.a_applied[0], s.x[2], s.x[3], s.a_applied[1], s.z - Z_REF, s.vz, s.a_z])
    assert core.mode is Mode.AUTO_LOITER
    return np.array(rows)


def _edge_state(rng: np.random.Generator, axes: int) -> tuple[np.ndarray, np.ndarray]:
    """A state near the velocity or acceleration limits (where the Hold phase binds), the
    achieved acceleration often larger than the velocity (the tables' second chart)."""
    x = np.zeros(3 * axes)
    for i in range(axes):
        vmax, amax = (1.5, 2.0) if i == 2 else (3.0, 2.5)
        x[3 * i] = rng.uniform(-60.0, 60.0) if i < 2 else rng.uniform(-7.5, 7.5)
        x[3 * i + 1] = rng.uniform(-1.0, 1.0) * vmax * rng.choice([0.2, 0.6, 0.9])
        x[3 * i + 2] = rng.uniform(-1.0, 1.0) * amax * rng.choice([0.3, 0.95])
    u = rng.uniform(-1.0, 1.0, axes) * np.array([2.0, 2.0, 1.5][:axes])
    return x, u


def test_tables_sound_near_the_limits_against_the_sim() -> None:
    """The tabulated margin is a lower bound of the sim's near the velocity and acceleration limits
    (both charts of the tables), on two and three axes, and within 0.03 of it where finite."""
    rng = np.random.default_rng(11)
    for axes, chk, run in ((2, CHECK, sim_rows), (3, CHECK3, sim_rows_3d)):
        cert = CERT if axes == 2 else CERT3
        chart2 = finite = 0
        for _ in range(25):
            x, u = _edge_state(rng, axes)
            m = chk.margin(x, u)
            ms = float(1.0 - np.max(run(x.tolist(), u.tolist()) @ cert.H.T))
            assert m <= ms + 1e-9, (x, u, m, ms)
            if math.isfinite(m):
                finite += 1
                assert ms - m < 0.03, (x, u, m, ms)
            chart2 += int(any(abs(x[3 * i + 2]) > abs(x[3 * i + 1]) for i in range(axes)))
        assert finite > 10 and chart2 > 5


def test_tables_agree_with_the_sampled_form() -> None:
    """Both forms are lower bounds of the same margin (module docstring); on random states and
    inputs they agree to 0.02 and on the verdict away from the boundary."""
    rng = np.random.default_rng(3)
    for axes, chk in ((2, CHECK), (3, CHECK3)):
        box = np.tile([100.0, 3.0, 2.5], axes)
        if axes == 3:
            box[6:] = [8.0, 1.5, 2.0]
        for _ in range(300):
            x = rng.uniform(-1.0, 1.0, 3 * axes) * box * rng.choice([0.3, 0.7, 0.95])
            u = rng.uniform(-2.0, 2.0, axes)
            a, b = chk.margin(x, u), chk.margin_sampled(x, u)
            assert math.isfinite(a) == math.isfinite(b), (x, u, a, b)
            if math.isfinite(a):
                assert abs(a - b) < 0.02, (x, u, a, b)
                if min(a, b) > 0.02:
                    assert chk.safe(x, u) and a > chk.eps


def test_beyond_the_tables_the_sampled_form() -> None:
    """An entry speed beyond the tables (far outside the box): the sampled form answers; malformed
    input is unusable in both."""
    x, u = [0.0, 9.0, 0.0, 0.0, 9.0, 0.0], [2.0, 2.0]
    assert CHECK.margin(x, u) == CHECK.margin_sampled(x, u) < 0.0
    assert CHECK.margin(np.zeros((6, 1)), np.zeros((2, 1))) == CHECK.margin_sampled(np.zeros(6), np.zeros(2))
    assert CHECK.margin(["a"] * 6, [0.0, 0.0]) == -math.inf
    assert CHECK.margin([0.0] * 6, [math.inf, 0.0]) == -math.inf


def test_interpolated_tables_bound_the_hold_trajectory() -> None:
    """Between the grid points the interpolated sups (infs) are above (below) the Hold tick
    trajectory's own extremes, computed directly, on both charts and both signs."""
    from guard.decide.deadman_lag import _interp

    rng = np.random.default_rng(5)
    for chk in (CHECK, CHECK3):
        for law, (Mk, _G_inf, _G, K) in enumerate(chk._laws):
            tab1, tab2, r01, dr, r02, dq = chk._fast[law][:6]
            Y3 = Mk.reshape(-1, 3, 3)
            for _ in range(200):
                chart = int(rng.integers(1, 3))
                r = rng.uniform(0.0, chk._r_max) if chart == 1 else rng.uniform(-chk._r_max, chk._r_max)
                q = rng.uniform(-1.0, 1.0)
                f = rng.uniform(-3.0, 3.0)
                w = np.array([-r, 1.0, q]) if chart == 1 else np.array([-r, q, 1.0])
                Z = f * (Y3 @ w)  # (N+1, 3)
                c = K[0] * Z[:, 0] + K[1] * Z[:, 1]
                exact = [Z[:, 0].max(), Z[:, 0].min(), Z[:, 1].max(), Z[:, 1].min(), Z[:, 2].max(), Z[:, 2].min(),
                         c.max(), c.min()]
                n1, n2, nq = chk._dims
                tab, nr, r0 = (tab1, n1, r01) if chart == 1 else (tab2, n2, r02)
                b = _interp(tab, nr, (r - r0) / dr, (q + 1.0) / dq, f)
                for j in range(0, 8, 2):
                    assert b[j] >= exact[j] - 1e-12 and b[j + 1] <= exact[j + 1] + 1e-12, (law, chart, r, q, f, j)
                assert len(tab) == nr * nq
