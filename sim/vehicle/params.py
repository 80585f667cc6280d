"""The sim's parameters as PX4 names and types, pure: values, PARAM_VALUE encoding, PARAM_SET checks.

Only parameters that change what the sim does are listed (sorted by name, as PX4 lists them;
``param_index`` is the position in this order, ``param_count`` its length):

    COM_DISARM_LAND   REAL32  s      2.0   auto-disarm delay after touchdown in AUTO.LAND (< 0 never)
    COM_DISARM_PRFLT  REAL32  s      10.0  auto-disarm if not taken off this long after arming (< 0 never)
    COM_LOW_BAT_ACT   INT32   enum   0     battery failsafe (0 Warning, 2 Land, 3 Return/Land)
    COM_OBL_RC_ACT    INT32   enum   5     offboard-loss action (PX4 default 0; see core.py)
    COM_OF_LOSS_T     REAL32  s      1.0   offboard-loss timeout (or ``--com-of-loss-t``)
    COM_POS_LOW_ACT   INT32   enum   2     low position accuracy action (PX4 default 3 Return)
    COM_RCL_EXCEPT    INT32   mask   0     modes exempt from the RC-loss failsafe (bit 2 Offboard)
    COM_SPOOLUP_TIME  REAL32  s      1.0   no lift-off this long after arming (mc_pos_control Takeoff.cpp)
    GF_ACTION         INT32   enum   2     geofence action (0 None, 1 Warning, 2 Hold, 3 Return, ...)
    MIS_TAKEOFF_ALT   REAL32  m      2.5   AUTO.TAKEOFF's least height above home (navigator takeoff.cpp)
    MPC_ACC_HOR       REAL32  m/s^2  2.0   Hold stopping-point deceleration (PX4 default 3.0)
    MPC_JERK_AUTO     REAL32  m/s^3  4.0   jerk limit of the PX4 Hold model (``--hold-model px4``)
    MPC_LAND_SPEED    REAL32  m/s    0.7   AUTO.LAND descent speed
    MPC_TILTMAX_AIR   REAL32  deg    45    tilt limit: |a_xy| <= g tan(MPC_TILTMAX_AIR)
    MPC_XY_P          REAL32  1/s    0.95  OFFBOARD position -> velocity gain
    MPC_XY_VEL_MAX    REAL32  m/s    12    OFFBOARD position-mode velocity limit
    MPC_XY_VEL_P_ACC  REAL32  1/s    1.8   OFFBOARD velocity -> acceleration gain
    MPC_Z_P           REAL32  1/s    1.0   vertical position -> velocity gain (all modes)
    MPC_Z_VEL_MAX_DN  REAL32  m/s    1.5   vertical velocity limit, down
    MPC_Z_VEL_MAX_UP  REAL32  m/s    3.0   vertical velocity limit, up
    MPC_Z_VEL_P_ACC   REAL32  1/s    4.0   vertical velocity -> acceleration gain (all modes)
    SIM_HOLD_KD       REAL32  1/s    1.8   Hold PD velocity gain (sim only: PX4 has no such parameter)
    NAV_DLL_ACT       INT32   enum   0     data-link loss action (0 Disabled, 1 Hold, 2 Return, ...)
    NAV_RCL_ACT       INT32   enum   1     RC-loss action, and the no-RC offboard fallback (PX4 default 2)
    SIM_HOLD_KP       REAL32  1/s^2  1.0   Hold PD position gain (sim only)
    SIM_HOLD_MODEL    INT32   enum   0     the Hold law flown: 0 the PD law, 1 PX4's (``--hold-model``; sim only,
                                           so a guard that finds no such parameter is talking to PX4)

Defaults are PX4's except where the sim always behaved differently (kept, and marked above):
COM_OBL_RC_ACT 5 (the sim has always gone to Hold on offboard loss), NAV_RCL_ACT 1 and
COM_POS_LOW_ACT 2 (so that no failsafe of the default sim ends in Return) and MPC_ACC_HOR 2.0
(the Hold stopping point has always assumed 2 m/s^2). ``safesec sim --px4-defaults`` starts with
PX4's factory values of all of them (src/modules/commander/commander_params.yaml,
src/modules/navigator/geofence_params.yaml, mc_pos_control's MPC_ACC_HOR 3.0). The failsafe
enums' allowed values are PX4's (failsafe.h); those the sim cannot trigger (battery, geofence,
position accuracy, data link) are stored and reported only. The Hold model these feed is documented exactly in
:mod:`sim.vehicle.control`.

Encoding (as PX4, which advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): a REAL32 value
is the float itself; an INT32 value is sent *byte-wise*: its four little-endian bytes are put in
the float field unchanged (1 travels as the float 1.4e-45). MAVSDK decodes byte-wise for every
autopilot but ArduPilot; pymavlink clients must unpack themselves (``struct``). Values are float32
on the wire and stored as the float32 a PARAM_SET carried; until set, a parameter keeps the sim's
double-precision default (e.g. SIM_HOLD_KD is 1.8 exactly, reported as float32(1.8)).
A set takes effect from the next physics step; MPC_ACC_HOR only moves the stopping point of
the next Hold entry (p* is computed once, at entry).

PARAM_SET checks, in order (:func:`check_set`): unknown name -> ignored (PX4 sends nothing);
MAV_PARAM_TYPE not the parameter's -> refused; non-finite, out of [min, max] or (INT32) not an
allowed value -> refused. A refused set is answered with PARAM_VALUE carrying the *unchanged*
value, so a client that checks the echo sees the refusal at once. Upstream PX4 differs in two
ways: it sends no PARAM_VALUE on a type mismatch (only logs), and it does not range-check at all
(min/max are metadata for ground stations). The sim refuses fail-closed instead.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from sim.vehicle.core import OBL_ACTIONS, RCL_ACTIONS, CoreConfig
from sim.vehicle.dynamics import G

__all__ = [
    "MAV_PARAM_TYPE_INT32",
    "MAV_PARAM_TYPE_REAL32",
    "PARAMS",
    "ParamSpec",
    "SetResult",
    "check_set",
    "decode_wire",
    "encode_wire",
    "index_of",
    "param_value",
]

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    name: str
    kind: int  #: MAV_PARAM_TYPE_REAL32 or MAV_PARAM_TYPE_INT32
    lo: float
    hi: float
    get: Callable[[CoreConfig], float]
    put: Callable[[CoreConfig, float], CoreConfig]
    allowed: frozenset[int] | None = None  #: INT32 enums: the allowed values


def _ctl(field: str) -> tuple[Callable[[CoreConfig], float], Callable[[CoreConfig, float], CoreConfig]]:
    def get(c: CoreConfig) -> float:
        return float(getattr(c.controller, field))

    def put(c: CoreConfig, v: float) -> CoreConfig:
        changes: dict[str, Any] = {field: v}
        return replace(c, controller=replace(c.controller, **changes))

    return get, put


def _core(field: str) -> tuple[Callable[[CoreConfig], float], Callable[[CoreConfig, float], CoreConfig]]:
    def get(c: CoreConfig) -> float:
        return float(getattr(c, field))

    def put(c: CoreConfig, v: float) -> CoreConfig:
        changes: dict[str, Any] = {field: int(v) if isinstance(getattr(c, field), int) else v}
        return replace(c, **changes)

    return get, put


def _enum(name: str, field: str, allowed: frozenset[int] | set[int] | range) -> ParamSpec:
    values = frozenset(allowed)
    return ParamSpec(name, MAV_PARAM_TYPE_INT32, min(values), max(values), *_core(field), allowed=values)


_HOLD_MODELS = ("sim", "px4")


def _hold_model_get(c: CoreConfig) -> float:
    return float(_HOLD_MODELS.index(c.hold_model))


def _hold_model_put(c: CoreConfig, v: float) -> CoreConfig:
    return replace(c, hold_model=_HOLD_MODELS[int(v)])


def _tilt_get(c: CoreConfig) -> float:
    return math.degrees(math.atan(c.dynamics.accel_limit / G))


def _tilt_put(c: CoreConfig, deg: float) -> CoreConfig:
    return replace(c, dynamics=replace(c.dynamics, accel_limit=G * math.tan(math.radians(deg))))


def _real(name: str, lo: float, hi: float,
          gp: tuple[Callable[[CoreConfig], float], Callable[[CoreConfig, float], CoreConfig]]
          ) -> ParamSpec:
    return ParamSpec(name, MAV_PARAM_TYPE_REAL32, lo, hi, gp[0], gp[1])


#: Sorted by name (PX4's order); ranges are the values the sim accepts.
PARAMS: tuple[ParamSpec, ...] = (
    _real("COM_DISARM_LAND", -1.0, 20.0, _core("auto_disarm_after_land")),
    _real("COM_DISARM_PRFLT", -1.0, 60.0, _core("com_disarm_prflt")),
    _enum("COM_LOW_BAT_ACT", "com_low_bat_act", {0, 1, 2, 3}),  # 1: deprecated Return, still mapped to RTL
    ParamSpec("COM_OBL_RC_ACT", MAV_PARAM_TYPE_INT32, 0, 7, *_core("offboard_loss_action"),
              allowed=frozenset(OBL_ACTIONS)),
    _real("COM_OF_LOSS_T", 0.0, 60.0, _core("com_of_loss_t")),
    _enum("COM_POS_LOW_ACT", "com_pos_low_act", range(6)),
    _enum("COM_RCL_EXCEPT", "com_rcl_except", range(32)),
    _real("COM_SPOOLUP_TIME", 0.0, 30.0, _core("com_spoolup_time")),
    _enum("GF_ACTION", "gf_action", range(6)),
    _real("MIS_TAKEOFF_ALT", 0.0, 80.0, _core("takeoff_alt")),
    _real("MPC_ACC_HOR", 2.0, 15.0, _ctl("brake_accel")),
    _real("MPC_JERK_AUTO", 1.0, 80.0, _ctl("jerk_auto")),
    _real("MPC_LAND_SPEED", 0.2, 4.0, _ctl("land_speed")),
    ParamSpec("MPC_TILTMAX_AIR", MAV_PARAM_TYPE_REAL32, 20.0, 89.0, _tilt_get, _tilt_put),
    _real("MPC_XY_P", 0.0, 2.0, _ctl("xy_p")),
    _real("MPC_XY_VEL_MAX", 0.0, 20.0, _ctl("xy_vel_max")),
    _real("MPC_XY_VEL_P_ACC", 1.2, 5.0, _ctl("xy_vel_p")),
    _real("MPC_Z_P", 0.0, 1.5, _ctl("z_p")),
    _real("MPC_Z_VEL_MAX_DN", 0.5, 4.0, _ctl("z_vel_max_dn")),
    _real("MPC_Z_VEL_MAX_UP", 0.5, 8.0, _ctl("z_vel_max_up")),
    _real("MPC_Z_VEL_P_ACC", 2.0, 15.0, _ctl("z_vel_p")),
    _enum("NAV_DLL_ACT", "nav_dll_act", {0, 1, 2, 3, 5, 6}),
    _enum("NAV_RCL_ACT", "nav_rcl_act", set(RCL_ACTIONS)),
    _real("SIM_HOLD_KD", 0.0, 10.0, _ctl("hold_kd")),
    _real("SIM_HOLD_KP", 0.0, 10.0, _ctl("hold_kp")),
    ParamSpec("SIM_HOLD_MODEL", MAV_PARAM_TYPE_INT32, 0, 1, _hold_model_get, _hold_model_put,
              allowed=frozenset({0, 1})),
)
_BY_NAME = {p.name: p for p in PARAMS}
assert [p.name for p in PARAMS] == sorted(_BY_NAME), "PARAMS must be sorted by name"


def index_of(name: str) -> int | None:
    spec = _BY_NAME.get(name)
    return None if spec is None else PARAMS.index(spec)


def param_value(config: CoreConfig, index: int) -> tuple[str, float, int]:
    """(name, wire value, MAV_PARAM_TYPE) of parameter ``index`` (0 <= index < len(PARAMS))."""
    spec = PARAMS[index]
    return spec.name, encode_wire(spec.get(config), spec.kind), spec.kind


def encode_wire(value: float, kind: int) -> float:
    """The PARAM_VALUE.param_value float: the value (REAL32) or the int32's bytes (INT32)."""
    if kind == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return value


def decode_wire(wire: float, kind: int) -> float:
    """Inverse of :func:`encode_wire` (REAL32: the float32 value itself)."""
    if kind == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(struct.unpack("<f", struct.pack("<f", wire))[0])


@dataclass(frozen=True)
class SetResult:
    """Outcome of a PARAM_SET: the (possibly new) config, the index to echo, a refusal reason."""

    config: CoreConfig
    index: int | None  #: None: unknown name, send nothing
    reason: str = ""  #: "" = applied

    @property
    def applied(self) -> bool:
        return self.index is not None and not self.reason


def check_set(config: CoreConfig, name: str, wire: float, kind: int) -> SetResult:
    """Apply a PARAM_SET to ``config`` if valid (see the module docstring for the rules)."""
    index = index_of(name)
    if index is None:
        return SetResult(config, None, f"unknown param: {name}")
    spec = PARAMS[index]
    if kind != spec.kind:
        return SetResult(config, index, f"param types mismatch param: {name}")
    try:
        value = decode_wire(wire, kind)
    except (struct.error, OverflowError):
        return SetResult(config, index, f"unsupported param value: {name}")
    if not math.isfinite(value) or not spec.lo <= value <= spec.hi:
        return SetResult(config, index, f"param {name} out of range [{spec.lo:g}, {spec.hi:g}]")
    if spec.allowed is not None and int(value) not in spec.allowed:
        return SetResult(config, index, f"unsupported param value: {name}")
    return SetResult(spec.put(config, value), index)
