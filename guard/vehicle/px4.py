"""PX4's conventions on the wire, as the guard reads and writes them: the custom_mode layout of
HEARTBEAT (px4_custom_mode.h: ``main_mode << 16 | sub_mode << 24``) and the byte-wise parameter
encoding of PARAM_VALUE / PARAM_SET (src/modules/mavlink/mavlink_parameters.cpp: an INT32's four
bytes travel in the float field). Pure: no pymavlink, so replay and audit can use it too.
"""

from __future__ import annotations

import struct

from guard.ports import MAIN_AUTO, MAIN_OFFBOARD, SUB_LOITER

__all__ = [
    "MAIN_AUTO",
    "MAIN_OFFBOARD",
    "MAV_PARAM_TYPE_INT32",
    "MAV_PARAM_TYPE_REAL32",
    "PX4_AUTO_SUB",
    "PX4_MAIN",
    "SUB_LOITER",
    "custom_mode",
    "decode_px4_mode",
    "param_decode",
    "param_encode",
]

#: MAV_PARAM_TYPE of the parameters the guard reads and sets (PX4 uses only these two).
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

#: PX4 main modes (px4_custom_mode.h) and the AUTO sub modes we name.
PX4_MAIN = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
}


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def decode_px4_mode(custom: int) -> tuple[int, int, str]:
    """(main, sub, name) of a PX4 custom_mode, e.g. ``AUTO.LOITER`` or ``OFFBOARD``."""
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    name = PX4_MAIN.get(main, f"MAIN{main}")
    if main == MAIN_AUTO:
        name += "." + PX4_AUTO_SUB.get(sub, f"SUB{sub}")
    return main, sub, name


def param_decode(wire: float, kind: int) -> float | int:
    """PARAM_VALUE.param_value as PX4 / MAVSDK mean it: INT32 byte-wise (the int32's four bytes
    in the float field), REAL32 the float32 itself. ValueError for another type."""
    raw = struct.pack("<f", wire)
    if kind == MAV_PARAM_TYPE_INT32:
        return int(struct.unpack("<i", raw)[0])
    if kind == MAV_PARAM_TYPE_REAL32:
        return float(struct.unpack("<f", raw)[0])
    raise ValueError(f"unsupported MAV_PARAM_TYPE {kind}")


def param_encode(value: float, kind: int) -> float:
    if kind == MAV_PARAM_TYPE_INT32:
        if isinstance(value, bool) or not float(value).is_integer():
            raise ValueError(f"INT32 parameter value must be an integer, got {value!r}")
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    if kind == MAV_PARAM_TYPE_REAL32:
        return float(value)
    raise ValueError(f"unsupported MAV_PARAM_TYPE {kind}")
