"""Armed on the ground as PX4 (src/modules/mc_pos_control/Takeoff/Takeoff.cpp TakeoffHandling,
MulticopterPositionControl.cpp's offboard want_takeoff): an acceleration setpoint that does not
climb leaves the vehicle where it is; one that climbs lifts it off after COM_SPOOLUP_TIME, never
during it; without a take-off it disarms after COM_DISARM_PRFLT; in the air, arming changes nothing.
The pure core, made-up time."""

from __future__ import annotations

from types import SimpleNamespace

from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import MAV_RESULT_ACCEPTED, Mode
from sim.vehicle.setpoints import MASK_GUARD, parse_setpoint


def guard_sp(t_ms: int, a_n: float, z: float) -> object:
    msg = SimpleNamespace(
        time_boot_ms=t_ms, target_system=1, target_component=1, coordinate_frame=1,
        type_mask=MASK_GUARD, x=0.0, y=0.0, z=z, vx=0.0, vy=0.0, vz=0.0, afx=a_n, afy=0.0,
        afz=0.0, yaw=0.0, yaw_rate=0.0,
    )
    return parse_setpoint(msg, sysid=1, compid=1)


def ground_core(**kw: object) -> VehicleCore:
    init = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=0.0, on_ground=True)
    return VehicleCore(CoreConfig(initial=init, **kw))  # type: ignore[arg-type]


def offboard_on_the_ground(core: VehicleCore, a_n: float, z: float, seconds: float) -> None:
    for _ in range(round(seconds * core.rate)):
        core.receive_setpoint(guard_sp(core.time_boot_ms, a_n, z))  # type: ignore[arg-type]
        if core.mode is not Mode.OFFBOARD:
            assert core.request_mode(Mode.OFFBOARD).accepted
        core.step()


def test_an_acceleration_setpoint_that_does_not_climb_leaves_it_on_the_ground() -> None:
    core = ground_core(com_disarm_prflt=-1.0)
    assert core.arm(True)[0] == MAV_RESULT_ACCEPTED
    offboard_on_the_ground(core, a_n=2.0, z=0.0, seconds=3.0)  # z setpoint at the ground: no take-off wanted
    assert core.mode is Mode.OFFBOARD and core.armed
    assert core.state.on_ground and core.state.x == (0.0, 0.0, 0.0, 0.0)


def test_a_climbing_setpoint_lifts_off_after_the_spoolup_never_during_it() -> None:
    core = ground_core()
    core.arm(True)
    spool = core.config.com_spoolup_time
    offboard_on_the_ground(core, a_n=1.0, z=-3.0, seconds=spool - 0.02)
    assert core.state.on_ground and core.state.x == (0.0, 0.0, 0.0, 0.0)  # spooling up
    offboard_on_the_ground(core, a_n=1.0, z=-3.0, seconds=0.5)
    assert not core.state.on_ground and core.state.z < 0.0 and core.state.x[1] > 0.0  # taken off


def test_no_take_off_disarms_after_com_disarm_prflt() -> None:
    core = ground_core(com_disarm_prflt=2.0)
    core.arm(True)
    offboard_on_the_ground(core, a_n=2.0, z=0.0, seconds=1.9)
    assert core.armed
    offboard_on_the_ground(core, a_n=2.0, z=0.0, seconds=0.2)
    assert not core.armed and core.state.on_ground


def test_in_the_air_arming_changes_nothing() -> None:
    core = ground_core()
    core.arm(True)
    assert core.takeoff(-3.0)[0] == MAV_RESULT_ACCEPTED
    for _ in range(400):
        core.step()
    before = (core.mode, core.state, core.hold)
    assert core.arm(True)[0] == MAV_RESULT_ACCEPTED  # accepted, and a no-op
    assert (core.mode, core.state, core.hold) == before and core.armed
    for _ in range(round(core.config.com_disarm_prflt * core.rate) + 10):  # in the air: no pre-flight disarm
        core.step()
    assert core.armed


def test_a_takeoff_below_mis_takeoff_alt_climbs_to_it() -> None:
    # navigator/takeoff.cpp set_takeoff_position: at least home + MIS_TAKEOFF_ALT, whatever param7 says
    from sim.vehicle.params import check_set
    from sim.vehicle.vehicle import SimConfig, SimVehicle

    init = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=0.0, on_ground=True)
    sim = SimVehicle(SimConfig(core=CoreConfig(initial=init), bind=("127.0.0.1", 0), destinations=()))
    try:
        home_alt = sim.config.home[2]
        sim.core.arm(True)
        nan = float("nan")
        result, _ = sim.commands.command(22, [0.0, 0.0, 0.0, nan, nan, nan, home_alt + 1.0], ("127.0.0.1", 9))
        assert result == MAV_RESULT_ACCEPTED and sim.core.mode is Mode.AUTO_TAKEOFF
        assert sim.core.hold is not None and sim.core.hold.z == -2.5  # MIS_TAKEOFF_ALT's 2.5 m, not 1 m
        assert any("Using minimum takeoff altitude" in e.text for e in sim.core.drain_events())
        changed = check_set(sim.core.config, "MIS_TAKEOFF_ALT", 0.5, 9)  # REAL32, settable as on PX4
        assert changed.applied and changed.config.takeoff_alt == 0.5
    finally:
        sim.close()
