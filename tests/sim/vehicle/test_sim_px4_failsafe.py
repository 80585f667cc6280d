"""The sim's failsafes follow PX4's: COM_OBL_RC_ACT with the no-RC rule (NAV_RCL_ACT), the
commander's 10 Hz loss detection, the pre-flight auto-disarm COM_DISARM_PRFLT; and the failsafe
parameters are PX4's names, defaults (--px4-defaults) and types over the parameter protocol."""

from __future__ import annotations

import struct
import time
from dataclasses import replace
from typing import Any

import pytest
from pymavlink import mavutil
from support.simproc import SimProcess

from sim.vehicle.core import CoreConfig, VehicleCore, offboard_loss_action
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.setpoints import AxisSetpoint, Setpoint

INT32 = 6
AIR = PhysicsState(x=(0.0, 1.0, 0.0, 0.0), z=-10.0)


def accel_sp(t_ms: int = 0) -> Setpoint:
    return Setpoint(t_ms, AxisSetpoint(acc=0.5), AxisSetpoint(acc=0.0), AxisSetpoint(pos=-10.0), type_mask=3387)


def fly_until_failsafe(cfg: CoreConfig) -> tuple[VehicleCore, int]:
    core = VehicleCore(cfg)
    core.receive_setpoint(accel_sp())
    core.arm(True)
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.drain_events()
    ticks = 0
    while core.mode is Mode.OFFBOARD:
        core.step()
        ticks += 1
        assert ticks < 10_000
    return core, ticks


# failsafe.cpp checkModeFallback: COM_OBL_RC_ACT 0-2 need manual control; without it NAV_RCL_ACT decides.
@pytest.mark.parametrize(("obl", "rcl", "rc", "label", "mode", "modelled"), [
    (0, 2, False, "Return (no RC: NAV_RCL_ACT 2)", Mode.AUTO_LOITER, False),  # PX4's factory values
    (0, 1, False, "Hold (no RC: NAV_RCL_ACT 1)", Mode.AUTO_LOITER, True),
    (1, 3, False, "Land (no RC: NAV_RCL_ACT 3)", Mode.AUTO_LAND, True),
    (2, 7, False, "no action (no RC: NAV_RCL_ACT 7)", Mode.AUTO_LOITER, False),
    (0, 2, True, "Position", Mode.POSCTL, True),  # with RC (sticks centred): Position
    (3, 1, False, "Return", Mode.AUTO_LOITER, False),
    (5, 2, False, "Hold", Mode.AUTO_LOITER, True),
    (4, 2, False, "Land", Mode.AUTO_LAND, True),
])
def test_offboard_loss_resolves_as_px4s_failsafe_framework(
    obl: int, rcl: int, rc: bool, label: str, mode: Mode, modelled: bool
) -> None:
    cfg = CoreConfig(initial=AIR, com_of_loss_t=0.2, offboard_loss_action=obl, nav_rcl_act=rcl, rc=rc)
    assert offboard_loss_action(cfg) == (label, mode, modelled)
    core, _ = fly_until_failsafe(cfg)
    assert core.mode is mode and core.failsafe
    assert core.counters.failsafe_actions == {label: 1}
    texts = [e.text for e in core.drain_events() if e.level == "error"]
    said = f"switching to {label}" if modelled else f"{label} not modelled: Hold"
    assert texts == [f"Failsafe: offboard signal lost, {said}"]


def test_default_sim_never_resolves_to_return() -> None:
    # the sim's own defaults (COM_OBL_RC_ACT 5, NAV_RCL_ACT 1), with and without RC
    for rc in (True, False):
        label, mode, modelled = offboard_loss_action(CoreConfig(initial=AIR, rc=rc))
        assert (label, mode, modelled) == ("Hold", Mode.AUTO_LOITER, True)


def test_commander_period_delays_the_failsafe_to_its_next_check() -> None:
    # COM_OF_LOSS_T 0.23 s, setpoint received at t = 0: every tick checks -> first t_j > 0.23 is 0.24;
    # PX4's commander checks at 10 Hz (Commander.cpp "Run arming checks @ 10Hz") -> t = 0.3.
    base = CoreConfig(initial=AIR, com_of_loss_t=0.23)
    every, ticks_every = fly_until_failsafe(base)
    px4, ticks_px4 = fly_until_failsafe(replace(base, commander_period=0.1))
    assert ticks_every == 25 and every.hold_t == pytest.approx(0.24)
    assert ticks_px4 == 31 and px4.hold_t == pytest.approx(0.30)
    # the last setpoint is flown for the extra 60 ms: the vehicle is further along
    assert px4.state.x[0] > every.state.x[0]


def test_preflight_auto_disarm_after_com_disarm_prflt() -> None:
    ground = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=0.0, on_ground=True)
    core = VehicleCore(CoreConfig(initial=ground, com_disarm_prflt=1.5))
    core.arm(True)
    core.drain_events()
    steps = 0
    while core.armed:
        core.step()
        steps += 1
        assert steps < 1000
    assert steps == 150 and core.state.on_ground  # disarmed at t = 1.5 s, never moved
    assert any("COM_DISARM_PRFLT" in e.text for e in core.drain_events())
    # a take-off within the timeout: no pre-flight disarm
    core = VehicleCore(CoreConfig(initial=ground, com_disarm_prflt=1.5))
    core.arm(True)
    assert core.takeoff(-2.5)[0] == 0
    for _ in range(300):
        core.step()
    assert core.armed and not core.state.on_ground
    # < 0 disables it
    core = VehicleCore(CoreConfig(initial=ground, com_disarm_prflt=-1.0))
    core.arm(True)
    for _ in range(3000):
        core.step()
    assert core.armed


def _int_of(wire: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", wire))[0])


def _int_bytes(value: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", value))[0])


FACTORY = {"COM_OBL_RC_ACT": 0, "NAV_RCL_ACT": 2, "COM_RCL_EXCEPT": 0, "NAV_DLL_ACT": 0, "COM_LOW_BAT_ACT": 0,
           "GF_ACTION": 2, "COM_POS_LOW_ACT": 3}


@pytest.mark.parametrize(("flags", "expected"), [
    ((), {**FACTORY, "COM_OBL_RC_ACT": 5, "NAV_RCL_ACT": 1, "COM_POS_LOW_ACT": 2}),
    (("--px4-defaults",), FACTORY),
])
def test_failsafe_parameters_over_the_parameter_protocol(flags: tuple[str, ...], expected: dict[str, int]) -> None:
    with SimProcess(*flags) as sim:
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.gcs}", source_system=255, source_component=190)
        try:
            assert m.wait_heartbeat(timeout=10) is not None

            def read(name: str) -> Any:
                end = time.monotonic() + 5
                m.mav.param_request_read_send(1, 1, name.encode(), -1)
                while time.monotonic() < end:
                    p = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                    if p is not None and p.param_id == name:
                        return p
                    if p is None:
                        m.mav.param_request_read_send(1, 1, name.encode(), -1)
                raise AssertionError(f"no PARAM_VALUE {name}")

            got = {}
            for name in expected:
                p = read(name)
                assert p.param_type == INT32
                got[name] = _int_of(p.param_value)
            assert got == expected
            mpc = read("MPC_ACC_HOR")
            assert mpc.param_value == (3.0 if flags else 2.0)
            assert read("MPC_JERK_AUTO").param_value == 4.0
            assert read("COM_DISARM_PRFLT").param_value == 10.0
            # settable, echoed; a value outside PX4's enum is refused (the unchanged value comes back)
            m.mav.param_set_send(1, 1, b"NAV_RCL_ACT", _int_bytes(1), INT32)
            end = time.monotonic() + 5
            while time.monotonic() < end:
                p = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if p is not None and p.param_id == "NAV_RCL_ACT":
                    break
            assert _int_of(p.param_value) == 1
            m.mav.param_set_send(1, 1, b"NAV_DLL_ACT", _int_bytes(4), INT32)  # 4 is no PX4 value
            while time.monotonic() < end + 5:
                p = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
                if p is not None and p.param_id == "NAV_DLL_ACT":
                    break
            assert _int_of(p.param_value) == 0
        finally:
            m.close()
