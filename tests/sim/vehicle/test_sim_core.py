"""The pure vehicle core with made-up time: arming, modes, offboard failsafe, setpoint kinds."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sim.vehicle.core import ARM_FORCE_MAGIC, CoreConfig, VehicleCore
from sim.vehicle.dynamics import PhysicsState, zoh_matrices
from sim.vehicle.modes import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    Mode,
)
from sim.vehicle.setpoints import MASK_GUARD, Rejected, parse_setpoint


def guard_sp(t_ms: int, a_n: float, a_e: float, z: float = -10.0) -> object:
    msg = SimpleNamespace(
        time_boot_ms=t_ms, target_system=1, target_component=1, coordinate_frame=1,
        type_mask=MASK_GUARD, x=0.0, y=0.0, z=z, vx=0.0, vy=0.0, vz=0.0, afx=a_n, afy=a_e,
        afz=0.0, yaw=0.0, yaw_rate=0.0,
    )
    return parse_setpoint(msg, sysid=1, compid=1)


def make(x0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0), **kw: object) -> VehicleCore:
    return VehicleCore(CoreConfig(initial=PhysicsState(x=x0, z=-10.0), **kw))  # type: ignore[arg-type]


def steps(core: VehicleCore, n: int) -> None:
    for _ in range(n):
        core.step()


def test_disarmed_vehicle_is_held() -> None:
    core = make((0.2, 0.5, -0.1, 0.3))
    steps(core, 100)
    assert core.state.x == (0.2, 0.5, -0.1, 0.3) and core.t == pytest.approx(1.0)


def test_offboard_needs_a_live_stream() -> None:
    core = make()
    assert core.request_mode(Mode.OFFBOARD).result == MAV_RESULT_TEMPORARILY_REJECTED
    core.receive_setpoint(guard_sp(0, 0.0, 0.0))  # type: ignore[arg-type]
    assert core.request_mode(Mode.OFFBOARD).result == MAV_RESULT_ACCEPTED
    assert core.mode is Mode.OFFBOARD


def test_offboard_flight_is_the_certified_model() -> None:
    x0 = (0.1, 0.4, -0.2, -0.3)
    core = make(x0)
    A, B = zoh_matrices(0.1)
    x = np.array(x0)
    core.receive_setpoint(guard_sp(0, 0.0, 0.0))  # type: ignore[arg-type]
    assert core.arm(True)[0] == MAV_RESULT_ACCEPTED
    assert core.request_mode(Mode.OFFBOARD).accepted
    rng = np.random.default_rng(3)
    for k in range(50):
        u = rng.uniform(-2, 2, 2)
        core.receive_setpoint(guard_sp(100 * k, float(u[0]), float(u[1])))  # type: ignore[arg-type]
        steps(core, 10)
        x = A @ x + B @ u
        np.testing.assert_allclose(core.state.vector(), x, rtol=0, atol=1e-9)
    assert core.mode is Mode.OFFBOARD and not core.failsafe


def test_offboard_loss_fails_safe_to_hold_after_com_of_loss_t() -> None:
    core = make(com_of_loss_t=0.5)
    core.receive_setpoint(guard_sp(0, 1.0, 0.0))  # type: ignore[arg-type]
    core.arm(True)
    core.request_mode(Mode.OFFBOARD)
    core.drain_events()
    steps(core, 50)  # exactly COM_OF_LOSS_T: still alive
    assert core.mode is Mode.OFFBOARD
    steps(core, 2)
    assert core.mode is Mode.AUTO_LOITER and core.failsafe and core.system_status == 5
    events = core.drain_events()
    assert any(e.level == "error" and e.statustext for e in events)
    steps(core, 1500)  # Hold: decelerate to rest and keep position
    assert abs(core.state.x[1]) < 1e-3 and abs(core.state.x[3]) < 1e-3
    p = core.state.x[0]
    steps(core, 200)
    assert core.state.x[0] == pytest.approx(p, abs=1e-3)
    assert core.request_mode(Mode.POSCTL).accepted and not core.failsafe


def test_rejected_setpoints_are_counted_never_applied() -> None:
    core = make()
    core.receive_setpoint(guard_sp(0, 0.0, 0.0))  # type: ignore[arg-type]
    good = core.setpoint
    assert not core.receive_setpoint(Rejected("frame 7 not supported"))
    assert core.setpoint is good
    assert core.counters.setpoints_rejected["frame 7 not supported"] == 1


def test_disarm_in_air_needs_force() -> None:
    core = make()
    core.arm(True)
    assert core.arm(False)[0] == MAV_RESULT_DENIED and core.armed
    assert core.arm(False, force=True)[0] == MAV_RESULT_ACCEPTED and not core.armed
    assert ARM_FORCE_MAGIC == 21196


def test_land_then_auto_disarm() -> None:
    core = make()
    core.arm(True)
    assert core.request_mode(Mode.AUTO_LAND).accepted
    steps(core, 100 * 30)
    assert core.state.on_ground and not core.armed and core.landed_state == 1


def test_time_boot_ms_is_exact() -> None:
    core = make()
    steps(core, 12345)
    assert core.time_boot_ms == 123450
