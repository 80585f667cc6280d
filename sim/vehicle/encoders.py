"""What the vehicle says: every MAVLink message the sim builds, from the core and the measured state. Pure.

:class:`Encoders` packs nothing and sends nothing: each method returns a pymavlink message
object built from the vehicle core (:class:`sim.vehicle.core.VehicleCore`) and the *measured*
state (the true state plus any configured sensor noise); packing, sequence numbers and signing
are per channel (:mod:`sim.vehicle.channels`).

POSITION_TARGET_LOCAL_NED
-------------------------
Streamed at 10 Hz (PX4's onboard-link rate), and in addition sent once, to every destination,
the moment each accepted setpoint takes effect. In every POSITION_TARGET_LOCAL_NED the sim sends,
``time_boot_ms`` is **the instant (simulated time, ms since boot, rounded to the nearest ms) at
which the target it reports took effect**: for an offboard setpoint, the instant it became the
vehicle's current setpoint (its arrival instant tau in real time, T in lockstep); for Hold,
POSCTL or AUTO.LAND, the tick the Hold target was set (mode entry). It is *not* the send time: a
periodic repeat carries the same time_boot_ms as the one-shot message, so a client sees each
application once by its time_boot_ms changing. Fields: coordinate_frame MAV_FRAME_LOCAL_NED;
for an offboard setpoint type_mask is the setpoint's own (as received; BODY_NED inputs are
reported rotated into NED) and x..afz, yaw, yaw_rate its values (0 where ignored): the
*commanded* values, before tilt saturation. For Hold: x, y, z = the stopping point p*, z*
(type_mask 2552: position and yaw); AUTO.LAND: x, y and vz = MPC_LAND_SPEED (type_mask 2524).
An offboard setpoint received outside OFFBOARD is stored (and reported by the one-shot message)
but flown only from OFFBOARD entry; the periodic stream reports it only in OFFBOARD.

As PX4 builds it (``setpoint_report="px4"``, ``safesec sim --setpoint-report px4``;
src/modules/mavlink/streams/POSITION_TARGET_LOCAL_NED.hpp): the stream reports the position
controller's setpoint (vehicle_local_position_setpoint, :func:`sim.vehicle.control.controller_setpoint`):
time_boot_ms = the controller's publish time (the current physics tick, floored to the ms, as
PX4's ``timestamp / 1000``), type_mask = the IGNORE bit of every NaN field, the acceleration is
the controller's output, not the commanded value; no message is sent at an application instant.
A setpoint's own type_mask (3387, say) does not come back.

EKF origin versus home (``origin_above_home`` = M, ``safesec sim --origin-above-home M``): PX4's
local frame starts at the estimator's origin, home is where the vehicle was armed
(commander_params.yaml COM_HOME_EN), and the two differ in height when the origin was set
elsewhere or the barometer drifted. The sim flies in the home frame and reports local z (LOCAL_POSITION_NED,
POSITION_TARGET_LOCAL_NED, HOME_POSITION's z = M) as z above home + M; incoming local z setpoints
are taken back into the home frame (- M). GLOBAL_POSITION_INT's relative_alt stays the height above
home and the altitudes AMSL are home's. M = 0 (the default) is the sim's earlier behaviour.

Resolution: time_boot_ms has 1 ms resolution, so the reported instant is within +-0.5 ms of
the simulated one. Against a 1 ms application-error bound that quantisation is half the budget:
a guard must either fold it in (eps_measured = eps - 0.5 ms) or use a finer report. A finer
report needs no new fields: DEBUG_VECT (common.xml, id 250; time_usec uint64) named e.g.
"SP_APPLY" with time_usec = the application instant in us since boot and x, y = afx, afy would
carry it at 1 us; the sim does not send it (proposal only).
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.control import controller_setpoint
from sim.vehicle.core import VehicleCore
from sim.vehicle.dynamics import G
from sim.vehicle.modes import Mode
from sim.vehicle.params import PARAMS, param_value
from sim.vehicle.setpoints import (
    AX_IGNORE,
    AY_IGNORE,
    AZ_IGNORE,
    FRAME_LOCAL_NED,
    VX_IGNORE,
    VY_IGNORE,
    VZ_IGNORE,
    YAW_RATE_IGNORE,
    Z_IGNORE,
    Setpoint,
)

__all__ = ["MASK_HOLD", "MASK_LAND", "SEVERITY", "Encoders", "Measured", "clamp_int", "ms"]

#: (p_n, p_e, z, v_n, v_e, v_z) as reported (true state + sensor noise)
Measured = tuple[float, ...]

MODE_FLAG_CUSTOM = 1
MODE_FLAG_AUTO = 4
MODE_FLAG_GUIDED = 8
MODE_FLAG_STABILIZE = 16
MODE_FLAG_MANUAL_INPUT = 64
MODE_FLAG_ARMED = 128

#: Sensors reported present/enabled/healthy in SYS_STATUS: 3D gyro, accel, mag, abs pressure,
#: GPS, angular rate / attitude / yaw / z / xy control, motor outputs, AHRS, battery.
SENSORS = (
    0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x4000 | 0x8000
    | 0x200000 | 0x2000000
)
SENSOR_PREARM_CHECK = 0x10000000

#: MAVLink STATUSTEXT severity of each event level (guard.ports.LEVELS: one vocabulary).
SEVERITY = {"error": 2, "warn": 4, "info": 6}
#: POSITION_TARGET_LOCAL_NED type_mask for Hold (position + yaw) and AUTO.LAND (x, y, vz + yaw).
MASK_HOLD = VX_IGNORE | VY_IGNORE | VZ_IGNORE | AX_IGNORE | AY_IGNORE | AZ_IGNORE | YAW_RATE_IGNORE
MASK_LAND = Z_IGNORE | VX_IGNORE | VY_IGNORE | AX_IGNORE | AY_IGNORE | AZ_IGNORE | YAW_RATE_IGNORE
assert (MASK_HOLD, MASK_LAND) == (2552, 2524)
EARTH_RADIUS = 6_371_000.0
#: POSITION_TARGET_TYPEMASK bits of x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate (common.xml)
PX4_MASK_BITS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 1024, 2048)


def ms(t: float) -> int:
    """Simulated time in s -> time_boot_ms (nearest ms, clamped to uint32)."""
    return max(0, min(2**32 - 1, round(t * 1000.0)))


def clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return 0
    return max(lo, min(hi, round(value)))


class Encoders:
    """Message builders of one vehicle (system/component of ``tx``, home ``home``)."""

    def __init__(self, tx: Any, core: VehicleCore, home: tuple[float, float, float], px4_report: bool = False,
                 origin_above_home: float = 0.0) -> None:
        self.tx = tx  #: pymavlink message factory (``*_encode``); packs nothing
        self.core = core
        self.home = home
        self.px4_report = px4_report  #: POSITION_TARGET_LOCAL_NED as PX4 builds it
        #: m the EKF origin (local frame) lies above home: local z = z above home + this
        self.dz = origin_above_home
        #: m/s^2 (n, e): the attitude estimate's error, in the acceleration ATTITUDE shows (a profile)
        self.accel_error: tuple[float, float] = (0.0, 0.0)

    def stream_message(self, name: str, measured: Measured) -> Any:
        """The message of stream ``name`` (a key of :data:`sim.vehicle.streams.MSG_IDS`) now."""
        if name == "HEARTBEAT":
            return self.heartbeat()
        if name == "SYS_STATUS":
            return self.sys_status()
        if name == "EXTENDED_SYS_STATE":
            return self.extended_sys_state()
        if name == "ATTITUDE":
            return self.attitude()
        if name == "HOME_POSITION":
            return self.home_position()
        if name == "POSITION_TARGET_LOCAL_NED" and self.px4_report:
            return self.position_target_px4()
        build = {
            "LOCAL_POSITION_NED": self.local_position,
            "GLOBAL_POSITION_INT": self.global_position,
            "POSITION_TARGET_LOCAL_NED": self.position_target,
            "GPS_RAW_INT": self.gps_raw,
            "VFR_HUD": self.vfr_hud,
        }[name]
        return build(measured)

    def heartbeat(self) -> Any:
        core = self.core
        base = MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE | MODE_FLAG_GUIDED
        base |= MODE_FLAG_MANUAL_INPUT if core.mode is Mode.POSCTL else MODE_FLAG_AUTO
        if core.armed:
            base |= MODE_FLAG_ARMED
        return self.tx.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base,
            core.mode.custom_mode, core.system_status, 3,
        )

    def sys_status(self) -> Any:
        health = SENSORS | SENSOR_PREARM_CHECK
        return self.tx.sys_status_encode(
            SENSORS | SENSOR_PREARM_CHECK, SENSORS | SENSOR_PREARM_CHECK, health,
            100, 16_200, -1, 100, 0, 0, 0, 0, 0, 0,
        )

    def extended_sys_state(self) -> Any:
        return self.tx.extended_sys_state_encode(0, self.core.landed_state)

    def local_position(self, measured: Measured) -> Any:
        pn, pe, z, vn, ve, vz = measured
        return self.tx.local_position_ned_encode(self.core.time_boot_ms, pn, pe, z + self.dz, vn, ve, vz)

    def attitude(self) -> Any:
        # PX4 tilts the thrust along body_z = normalize(-a_n, -a_e, g) (mc_pos_control
        # PositionControl.cpp _accelerationControl: standard gravity for the tilt, whatever the
        # vertical setpoint) and makes it the body z axis at the yaw setpoint (ControlMath.cpp
        # bodyzToAttitude); at yaw 0 that is pitch = -atan2(a_n, g), roll = atan2(a_e, hypot(a_n, g)).
        # The acceleration shown is the achieved one (a_applied: after saturation and the lag), plus
        # the attitude estimate's error under a profile (sim.vehicle.profile: |error| <= its bound).
        a_n, a_e = self.core.state.a_applied
        a_n, a_e = a_n + self.accel_error[0], a_e + self.accel_error[1]
        roll = math.atan2(a_e, math.hypot(a_n, G))
        pitch = -math.atan2(a_n, G)
        return self.tx.attitude_encode(self.core.time_boot_ms, roll, pitch, 0.0, 0.0, 0.0, 0.0)

    def target_of_setpoint(self, sp: Setpoint, t: float) -> Any:
        def v(x: float | None) -> float:
            return 0.0 if x is None else x

        z = v(sp.d.pos) + self.dz if sp.d.pos is not None else 0.0
        return self.tx.position_target_local_ned_encode(
            ms(t), FRAME_LOCAL_NED, sp.type_mask & 0xFFFF,
            v(sp.n.pos), v(sp.e.pos), z, v(sp.n.vel), v(sp.e.vel), v(sp.d.vel),
            v(sp.n.acc), v(sp.e.acc), v(sp.d.acc), v(sp.yaw), v(sp.yaw_rate),
        )

    def position_target(self, measured: Measured) -> Any:
        """What the vehicle is following now (see the module docstring, POSITION_TARGET_LOCAL_NED)."""
        core = self.core
        if core.mode is Mode.OFFBOARD and core.setpoint is not None and core.setpoint_t is not None:
            return self.target_of_setpoint(core.setpoint, core.setpoint_t)
        hold = core.hold
        pn, pe, z = (hold.p_n, hold.p_e, hold.z) if hold is not None else measured[:3]
        if core.mode is Mode.AUTO_LAND:
            vz = core.config.controller.land_speed
            return self.tx.position_target_local_ned_encode(
                ms(core.hold_t), FRAME_LOCAL_NED, MASK_LAND, pn, pe, 0.0, 0.0, 0.0, vz,
                0.0, 0.0, 0.0, 0.0, 0.0,
            )
        return self.tx.position_target_local_ned_encode(
            ms(core.hold_t), FRAME_LOCAL_NED, MASK_HOLD, pn, pe, z + self.dz, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0,
        )

    def position_target_px4(self) -> Any:
        """POSITION_TARGET_LOCAL_NED as PX4's stream builds it (module docstring)."""
        core = self.core
        sp = core.setpoint if core.mode is Mode.OFFBOARD else None
        fields = controller_setpoint(core.mode, core.state, sp, core.hold, core.config.controller, core.plan)
        fields = (*fields[:2], fields[2] + self.dz, *fields[3:])
        mask = 0
        for bit, value in zip(PX4_MASK_BITS, fields, strict=True):
            if not math.isfinite(value):
                mask |= bit
        return self.tx.position_target_local_ned_encode(
            math.floor(core.t * 1000.0 + 1e-6) & 0xFFFFFFFF, FRAME_LOCAL_NED, mask, *fields,
        )

    def param_value(self, index: int) -> Any:
        name, wire, kind = param_value(self.core.config, index)
        return self.tx.param_value_encode(name.encode(), wire, kind, len(PARAMS), index)

    def latlon(self, p_n: float, p_e: float) -> tuple[int, int]:
        lat0, lon0, _ = self.home
        lat = lat0 + math.degrees(p_n / EARTH_RADIUS)
        lon = lon0 + math.degrees(p_e / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        return clamp_int(lat * 1e7, -900_000_000, 900_000_000), clamp_int(
            lon * 1e7, -1_800_000_000, 1_800_000_000
        )

    def global_position(self, measured: Measured) -> Any:
        pn, pe, z, vn, ve, vz = measured
        lat, lon = self.latlon(pn, pe)
        alt0 = self.home[2]
        i32 = (-(2**31), 2**31 - 1)
        i16 = (-(2**15), 2**15 - 1)
        return self.tx.global_position_int_encode(
            self.core.time_boot_ms, lat, lon,
            clamp_int((alt0 - z) * 1000, *i32), clamp_int(-z * 1000, *i32),
            clamp_int(vn * 100, *i16), clamp_int(ve * 100, *i16), clamp_int(vz * 100, *i16),
            0,
        )

    def gps_raw(self, measured: Measured) -> Any:
        """GPS_RAW_INT: a 3D fix at the reported position (what pymavlink's tools read)."""
        pn, pe, z, vn, ve, _vz = measured
        lat, lon = self.latlon(pn, pe)
        alt = clamp_int((self.home[2] - z) * 1000, -(2**31), 2**31 - 1)
        vel = clamp_int(math.hypot(vn, ve) * 100, 0, 65534)
        cog = clamp_int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100, 0, 35999) if vel else 65535
        return self.tx.gps_raw_int_encode(
            round(self.core.t * 1e6), mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120, vel, cog, 12,
        )

    def vfr_hud(self, measured: Measured) -> Any:
        """VFR_HUD: ground speed, heading (north: the sim does not yaw), throttle, altitude AMSL."""
        _pn, _pe, z, vn, ve, vz = measured
        ground = math.hypot(vn, ve)
        a_z = self.core.state.a_z
        throttle = clamp_int(50.0 * (1.0 - a_z / G), 0, 100) if self.core.armed else 0
        return self.tx.vfr_hud_encode(
            ground, ground, 0, throttle, self.home[2] - z, -vz,
        )

    def home_position(self) -> Any:
        alt0 = self.home[2]
        lat, lon = self.latlon(0.0, 0.0)
        return self.tx.home_position_encode(
            lat, lon, round(alt0 * 1000), 0.0, 0.0, self.dz, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            round(self.core.t * 1e6),
        )

    def autopilot_version(self) -> Any:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        )
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "PX4 v1.15.0 official"
        return self.tx.autopilot_version_encode(
            caps, version, version, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5AFE5EC000000001
        )
