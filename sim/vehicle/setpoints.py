"""SET_POSITION_TARGET_LOCAL_NED parsed as PX4 does (mavlink_receiver + PositionControl checks).

Pure: takes the decoded fields (any object with the MAVLink field names, e.g. a pymavlink
message) and returns a :class:`Setpoint` or a :class:`Rejected` value; it never raises on input.

Rules, in order (a rejected setpoint is counted and logged by the caller, never applied):

1. target_system must be our system or 0, target_component ours or 0 (PX4 ignores others).
2. coordinate_frame MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_BODY_NED (8) only (body: velocity and
   acceleration are rotated by the vehicle's yaw; position stays local).
3. type_mask per axis: a set IGNORE bit means "not controlled"; every used field must be finite
   (PX4 would silently treat NaN as "not controlled"; the sim fails closed and rejects).
4. FORCE_SET (bit 10) together with any used acceleration is rejected (no force control).
5. Each of x, y, z needs at least one of position, velocity, acceleration; x and y must be of
   the same kind (position with position, ...), as PositionControl::_inputValid requires.

Masks that matter (POSITION_TARGET_TYPEMASK bits: 1 x, 2 y, 4 z, 8 vx, 16 vy, 32 vz, 64 ax,
128 ay, 256 az, 512 force, 1024 yaw, 2048 yaw rate):

    3387  guard (DESIGN.md): use Z, AX, AY      -> x/y acceleration, z position
    3135  MAVSDK set_acceleration_ned: AX AY AZ
    2552  MAVSDK set_position_ned: X Y Z (+ yaw)
    2503  MAVSDK set_velocity_ned: VX VY VZ (+ yaw)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = [
    "FRAME_BODY_NED",
    "FRAME_LOCAL_NED",
    "MASK_GUARD",
    "MASK_MAVSDK_ACCEL",
    "MASK_MAVSDK_POSITION",
    "MASK_MAVSDK_VELOCITY",
    "AxisSetpoint",
    "Rejected",
    "Setpoint",
    "parse_setpoint",
]

FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8

X_IGNORE, Y_IGNORE, Z_IGNORE = 1, 2, 4
VX_IGNORE, VY_IGNORE, VZ_IGNORE = 8, 16, 32
AX_IGNORE, AY_IGNORE, AZ_IGNORE = 64, 128, 256
FORCE_SET = 512
YAW_IGNORE, YAW_RATE_IGNORE = 1024, 2048

MASK_GUARD = 3387
MASK_MAVSDK_ACCEL = 3135
MASK_MAVSDK_POSITION = 2552
MASK_MAVSDK_VELOCITY = 2503

_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")
_BITS = (X_IGNORE, Y_IGNORE, Z_IGNORE, VX_IGNORE, VY_IGNORE, VZ_IGNORE, AX_IGNORE, AY_IGNORE,
         AZ_IGNORE)


@dataclass(frozen=True)
class AxisSetpoint:
    """Per axis: position, velocity and acceleration, None where not controlled."""

    pos: float | None = None
    vel: float | None = None
    acc: float | None = None

    @property
    def kind(self) -> tuple[bool, bool, bool]:
        return (self.pos is not None, self.vel is not None, self.acc is not None)


@dataclass(frozen=True)
class Setpoint:
    """An accepted setpoint in the local NED frame (body-frame inputs already rotated)."""

    time_boot_ms: int
    n: AxisSetpoint
    e: AxisSetpoint
    d: AxisSetpoint
    yaw: float | None = None
    yaw_rate: float | None = None
    type_mask: int = 0
    frame: int = FRAME_LOCAL_NED

    @property
    def horizontal_kind(self) -> str:
        """'position' | 'velocity' | 'acceleration' (the highest derivative-free term used)."""
        if self.n.pos is not None:
            return "position"
        if self.n.vel is not None:
            return "velocity"
        return "acceleration"


@dataclass(frozen=True)
class Rejected:
    reason: str
    time_boot_ms: int = 0


def _int(msg: Any, name: str) -> int | None:
    value = getattr(msg, name, None)
    if isinstance(value, bool) or not isinstance(value, int):
        return None
    return value


def parse_setpoint(msg: Any, *, sysid: int, compid: int, yaw: float = 0.0) -> Setpoint | Rejected:
    """Parse a SET_POSITION_TARGET_LOCAL_NED. ``yaw`` is the vehicle's yaw (for BODY_NED)."""
    t = _int(msg, "time_boot_ms")
    mask = _int(msg, "type_mask")
    frame = _int(msg, "coordinate_frame")
    tsys = _int(msg, "target_system")
    tcomp = _int(msg, "target_component")
    if t is None or mask is None or frame is None or tsys is None or tcomp is None:
        return Rejected("malformed message")
    if tsys not in (0, sysid) or tcomp not in (0, compid):
        return Rejected(f"target {tsys}/{tcomp} is not this vehicle", t)
    if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
        return Rejected(f"frame {frame} not supported (LOCAL_NED or BODY_NED only)", t)

    used: dict[str, float | None] = {}
    for name, bit in zip(_FIELDS, _BITS, strict=True):
        if mask & bit:
            used[name] = None
            continue
        value = getattr(msg, name, None)
        if isinstance(value, bool) or not isinstance(value, int | float):
            return Rejected(f"field {name} malformed", t)
        value = float(value)
        if not math.isfinite(value):
            return Rejected(f"field {name} is not finite", t)
        used[name] = value

    accel_used = any(used[k] is not None for k in ("afx", "afy", "afz"))
    if mask & FORCE_SET and accel_used:
        return Rejected("force setpoints are not supported", t)

    n = AxisSetpoint(used["x"], used["vx"], used["afx"])
    e = AxisSetpoint(used["y"], used["vy"], used["afy"])
    d = AxisSetpoint(used["z"], used["vz"], used["afz"])
    for label, axis in (("x", n), ("y", e), ("z", d)):
        if not any(axis.kind):
            return Rejected(f"axis {label} has no setpoint", t)
    if n.kind != e.kind:
        return Rejected("x and y setpoints must be of the same kind", t)

    if frame == FRAME_BODY_NED:
        c, s = math.cos(yaw), math.sin(yaw)

        def rot(a: float | None, b: float | None) -> tuple[float | None, float | None]:
            if a is None or b is None:
                return a, b
            return c * a - s * b, s * a + c * b

        vn, ve = rot(n.vel, e.vel)
        an, ae = rot(n.acc, e.acc)
        n = AxisSetpoint(n.pos, vn, an)
        e = AxisSetpoint(e.pos, ve, ae)

    extra: dict[str, float | None] = {"yaw": None, "yaw_rate": None}
    for name, bit in (("yaw", YAW_IGNORE), ("yaw_rate", YAW_RATE_IGNORE)):
        if mask & bit:
            continue
        value = getattr(msg, name, None)
        if isinstance(value, bool) or not isinstance(value, int | float):
            return Rejected(f"field {name} malformed", t)
        if not math.isfinite(value):
            return Rejected(f"field {name} is not finite", t)
        extra[name] = float(value)
    yaw_sp, yaw_rate_sp = extra["yaw"], extra["yaw_rate"]
    return Setpoint(t, n, e, d, yaw_sp, yaw_rate_sp, mask, frame)
