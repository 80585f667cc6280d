"""The dead-man check with a 3-axis certificate (guard/deadman.py, "Three axes") against the sim's
own VehicleCore: fly the last acceleration setpoint (x/y/z) until the offboard-loss failsafe, then
the sim's Hold (horizontal stopping point, vertical altitude hold with its clips), and compare."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from guard.decide.deadman import DeadmanCheck, HoldModel
from guard.vehicle.deadman_setup import deadman_handshake
from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.setpoints import AxisSetpoint, Setpoint

CERT = load_certificate("quadrotor_3d")
Z_REF = -10.0
LO = np.array(CERT.raw["safe_set"]["H"])  # rows a_i, safe iff a_i x <= 1
CHECKS = {T: DeadmanCheck(CERT, T) for T in (0.3, 1.0)}


def sim_flight(x: list[float], u: list[float], loss_timeout: float, hold_s: float = 25.0) -> np.ndarray:
    """Rows [p_n, v_n, p_e, v_e, p_d, v_d, a_n, a_e, a_d] of the sim's flight (a: over the step
    that ended in the row's state; the first row is the start)."""
    init = PhysicsState(x=(x[0], x[1], x[2], x[3]), z=Z_REF + x[4], vz=x[5])
    core = VehicleCore(CoreConfig(initial=init, com_of_loss_t=loss_timeout))
    sp = Setpoint(0, AxisSetpoint(acc=u[0]), AxisSetpoint(acc=u[1]), AxisSetpoint(acc=u[2]))
    assert core.receive_setpoint(sp)
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.arm(True)
    rows = [(*x, 0.0, 0.0, 0.0)]
    for _ in range(round((loss_timeout + hold_s) * core.rate)):
        s = core.step()
        rows.append((*s.x, s.z - Z_REF, s.vz, *s.a_applied, s.a_z))
    assert core.mode is Mode.AUTO_LOITER
    return np.array(rows)


def excursion(rows: np.ndarray, h: float = 0.01) -> float:
    """max over the continuous trajectory of max_i a_i x (exact within each ZOH step)."""
    worst = float(np.max(LO @ rows[:, :6].T))
    prev, cur = rows[:-1], rows[1:]
    for ip, iv, ia in ((0, 1, 6), (2, 3, 7), (4, 5, 8)):
        v0, a = prev[:, iv], cur[:, ia]
        with np.errstate(all="ignore"):
            ts = np.where(a != 0.0, -v0 / np.where(a != 0.0, a, 1.0), -1.0)
            ext = prev[:, ip] - 0.5 * v0 * v0 / np.where(a != 0.0, a, 1.0)
        inner = (ts > 0.0) & (ts < h)
        if inner.any():
            e = np.zeros((int(inner.sum()), 6))
            e[:, ip] = ext[inner]
            worst = max(worst, float(np.max(LO @ e.T)))
    return worst


def near_vertical_edge(rng: np.random.Generator) -> tuple[list[float], list[float]]:
    x = [rng.uniform(-60, 60), rng.uniform(-2, 2), rng.uniform(-60, 60), rng.uniform(-2, 2),
         rng.uniform(5.0, 8.0) * rng.choice([-1, 1]), rng.uniform(-1.5, 1.5)]
    u = [*rng.uniform(-2, 2, 2).tolist(), float(rng.uniform(-1.5, 1.5))]
    return x, u


def test_the_vertical_hold_is_linear_inside_the_box_and_its_bound_is_the_clip() -> None:
    d = CHECKS[0.3]
    hm = HoldModel()
    # a = -z_vel_p (z_p e + v): at the entry tick |a| = z_vel_p |v1|, so the acceleration clip binds first
    assert d.vertical_linear_speed == pytest.approx(hm.accel_z_limit / hm.z_vel_p, rel=1e-9)
    assert d.vertical_linear_speed <= hm.accel_z_limit / hm.z_vel_p
    assert d.margin([0.0] * 6, [0.0] * 3) == pytest.approx(1.0)
    assert d.margin([0.0] * 4, [0.0] * 2) == -np.inf  # a planar state for a 3-axis check: unusable
    assert d.margin([0, 0, 0, 0, float("nan"), 0], [0, 0, 0]) == -np.inf


@pytest.mark.parametrize("T", [0.3, 1.0])
def test_safe_implies_the_sim_stays_in_the_box_and_the_check_is_tight(T: float) -> None:
    rng = np.random.default_rng(11 if T == 0.3 else 12)
    d = CHECKS[T]
    gaps, judged_safe = [], 0
    for _ in range(60):
        x, u = near_vertical_edge(rng)
        exc = excursion(sim_flight(x, u, T))
        m = d.margin(x, u)
        if d.safe(x, u):
            judged_safe += 1
            assert exc <= 1.0, (x, u)
        if np.isfinite(m):
            gaps.append((1.0 - exc) - m)
    g = np.array(gaps)
    assert judged_safe > 0 and len(g) > 0
    assert g.min() >= -1e-9  # never optimistic
    assert g.max() <= 2e-3  # tight: 16 mm of altitude or 3 mm/s of vertical speed at worst


def test_a_descent_into_the_floor_of_the_band_is_caught_by_the_vertical_part() -> None:
    d = CHECKS[0.3]
    x = [0.0, 0.0, 0.0, 0.0, 7.4, 1.2]  # 2.6 m above home, descending at 1.2 m/s
    assert not d.safe(x, [0.0, 0.0, 1.5])  # keep pushing down: out of the band before Hold stops it
    assert excursion(sim_flight(x, [0.0, 0.0, 1.5], 0.3)) > 1.0
    assert d.safe(x, [0.0, 0.0, -1.5])  # braking: safe, and the sim agrees
    assert excursion(sim_flight(x, [0.0, 0.0, -1.5], 0.3)) <= 1.0


class Params:
    """A parameter server with PX4's names; COM_OBL_RC_ACT as given."""

    def __init__(self, action: int) -> None:
        self.values: dict[str, float | int] = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": action, "MPC_Z_P": 1.0,
                                               "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_MAX_UP": 3.0,
                                               "MPC_Z_VEL_MAX_DN": 1.5, "MPC_ACC_HOR": 2.0}
        self.read: list[str] = []

    def get_param(self, name: str, timeout: float = 0.5, retries: int = 3) -> float | int:
        from certificates.errors import LinkError

        self.read.append(name)
        if name not in self.values:
            raise LinkError(f"no {name}")
        return self.values[name]

    def set_param(self, name: str, value: float, kind: int, timeout: float = 0.5, retries: int = 3) -> float | int:
        self.values[name] = float(np.float32(value))
        return self.values[name]


def test_the_handshake_reads_the_vertical_law_and_refuses_land_in_3d() -> None:
    from certificates.errors import SafesecError

    p = Params(5)
    setup = deadman_handshake(p, CERT, 0.3, axes=3)
    assert {"MPC_Z_P", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN"} <= set(p.read)
    assert setup.info["hold_params"]["MPC_Z_VEL_P_ACC"] == 4.0
    assert setup.check.axes == 3
    with pytest.raises(SafesecError, match=r"COM_OBL_RC_ACT = 4.*Land leaves the altitude band"):
        deadman_handshake(Params(4), CERT, 0.3, axes=3)
    planar = Params(4)
    deadman_handshake(planar, load_certificate("quadrotor_2d"), 0.3)  # Land brakes horizontally: fine in 2D
    assert "MPC_Z_P" not in planar.read  # and the planar handshake reads what it read before
