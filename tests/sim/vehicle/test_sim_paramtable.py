"""The parameter table (pure): encoding, PARAM_SET checks, and that the parameters change what
the vehicle core does (offboard-loss timeout and action, Hold braking constants)."""

from __future__ import annotations

import math
import struct
from types import SimpleNamespace

import pytest

from sim.vehicle.control import ControllerConfig, hold_target
from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    PARAMS,
    check_set,
    decode_wire,
    encode_wire,
    index_of,
    param_value,
)
from sim.vehicle.setpoints import MASK_GUARD, parse_setpoint

CFG = CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0)))


def sp() -> object:
    msg = SimpleNamespace(
        time_boot_ms=0, target_system=1, target_component=1, coordinate_frame=1,
        type_mask=MASK_GUARD, x=0.0, y=0.0, z=-10.0, vx=0.0, vy=0.0, vz=0.0, afx=1.0, afy=-1.0,
        afz=0.0, yaw=0.0, yaw_rate=0.0,
    )
    return parse_setpoint(msg, sysid=1, compid=1)


def test_int32_is_bytewise_and_real32_is_float32() -> None:
    wire = encode_wire(5, MAV_PARAM_TYPE_INT32)
    assert struct.pack("<f", wire) == struct.pack("<i", 5) and wire < 1e-40
    assert decode_wire(wire, MAV_PARAM_TYPE_INT32) == 5
    assert decode_wire(0.3, MAV_PARAM_TYPE_REAL32) == struct.unpack("<f", struct.pack("<f", 0.3))[0]
    name, w, kind = param_value(CFG, index_of("COM_OBL_RC_ACT") or 0)
    assert (name, decode_wire(w, kind), kind) == ("COM_OBL_RC_ACT", 5, MAV_PARAM_TYPE_INT32)


def test_defaults_are_the_sims_behaviour() -> None:
    vals = {p.name: p.get(CFG) for p in PARAMS}
    c = ControllerConfig()
    assert vals["COM_OF_LOSS_T"] == 1.0 and vals["COM_OBL_RC_ACT"] == 5
    assert vals["MPC_ACC_HOR"] == c.brake_accel == 2.0
    assert (vals["SIM_HOLD_KP"], vals["SIM_HOLD_KD"]) == (c.hold_kp, c.hold_kd) == (1.0, 1.8)
    assert vals["MPC_TILTMAX_AIR"] == pytest.approx(45.0)
    assert [p.name for p in PARAMS] == sorted(vals)


def test_set_checks() -> None:
    ok = check_set(CFG, "COM_OF_LOSS_T", 0.3, MAV_PARAM_TYPE_REAL32)
    assert ok.applied and ok.config.com_of_loss_t == decode_wire(0.3, MAV_PARAM_TYPE_REAL32)
    for wire, kind in ((0.3, MAV_PARAM_TYPE_INT32), (-0.1, MAV_PARAM_TYPE_REAL32),
                       (math.inf, MAV_PARAM_TYPE_REAL32), (math.nan, MAV_PARAM_TYPE_REAL32)):
        bad = check_set(CFG, "COM_OF_LOSS_T", wire, kind)
        assert not bad.applied and bad.config is CFG and bad.index == index_of("COM_OF_LOSS_T")
    assert check_set(CFG, "NOPE", 1.0, MAV_PARAM_TYPE_REAL32).index is None
    act = check_set(CFG, "COM_OBL_RC_ACT", encode_wire(4, MAV_PARAM_TYPE_INT32),
                    MAV_PARAM_TYPE_INT32)
    assert act.applied and act.config.offboard_loss_action == 4
    assert not check_set(CFG, "COM_OBL_RC_ACT", encode_wire(8, MAV_PARAM_TYPE_INT32),
                         MAV_PARAM_TYPE_INT32).applied
    tilt = check_set(CFG, "MPC_TILTMAX_AIR", 30.0, MAV_PARAM_TYPE_REAL32)
    assert tilt.config.dynamics.accel_limit == pytest.approx(9.80665 * math.tan(math.radians(30)))
    brake = check_set(CFG, "MPC_ACC_HOR", 4.0, MAV_PARAM_TYPE_REAL32).config
    s = PhysicsState(x=(0.0, 2.0, 0.0, 0.0))
    assert hold_target(s, brake.controller).p_n == pytest.approx(2.0 * 2.0 / (2 * 4.0))


@pytest.mark.parametrize(("action", "mode", "word"), [
    (0, Mode.POSCTL, "Position"), (4, Mode.AUTO_LAND, "Land"), (5, Mode.AUTO_LOITER, "Hold"),
    (1, Mode.AUTO_LOITER, "not modelled"), (3, Mode.AUTO_LOITER, "not modelled"),
    (6, Mode.AUTO_LOITER, "not modelled"), (7, Mode.AUTO_LOITER, "not modelled"),
])
def test_offboard_loss_enters_the_com_obl_rc_act_mode(action: int, mode: Mode, word: str) -> None:
    cfg = check_set(CFG, "COM_OF_LOSS_T", 0.2, MAV_PARAM_TYPE_REAL32).config
    cfg = check_set(cfg, "COM_OBL_RC_ACT", encode_wire(action, MAV_PARAM_TYPE_INT32),
                    MAV_PARAM_TYPE_INT32).config
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0))))
    core.reconfigure(cfg)
    core.receive_setpoint(sp())  # type: ignore[arg-type]
    core.arm(True)
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.drain_events()
    ticks = 0
    while core.mode is Mode.OFFBOARD:
        core.step()
        ticks += 1
    # first tick t_j with t_j - 0 > float32(0.2): t_j = 0.21, entered at the start of step 22
    assert ticks == 22 and core.mode is mode and core.failsafe
    assert core.hold_t == pytest.approx(0.21)
    assert any(word in e.text for e in core.drain_events() if e.level == "error")
