"""What the vehicle is asked: commands, SET_MODE, the parameter and the mission protocols. IO-free logic.

:class:`Commands` turns one received COMMAND_LONG / COMMAND_INT / SET_MODE / PARAM_* / MISSION_*
message into calls on the vehicle core and replies on the sender's channel
(:mod:`sim.vehicle.channels`); it reads no socket and no clock.

Parameters and missions
-----------------------
PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name with param_index -1, or by index) and PARAM_SET
for the parameters of :mod:`sim.vehicle.params` (PX4 names and types, byte-wise INT32). Lists
and reads are answered to the requester; a PARAM_SET's PARAM_VALUE echo goes to every
destination and peer (the MAVLink parameter protocol broadcasts it). An applied set changes the
vehicle from the next physics step (COM_OF_LOSS_T at once). Missions: the vehicle has none;
MISSION_REQUEST_LIST gets MISSION_COUNT 0 for mission_type 0 (mission), 1 (fence), 2 (rally),
MISSION_CLEAR_ALL is accepted, and a mission upload (MISSION_COUNT > 0) is refused with
MISSION_ACK MAV_MISSION_UNSUPPORTED.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.channels import Address, Channels
from sim.vehicle.core import ARM_FORCE_MAGIC, VehicleCore
from sim.vehicle.encoders import MODE_FLAG_CUSTOM, Encoders
from sim.vehicle.modes import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    Mode,
    mode_from_custom,
    mode_from_main_sub,
)
from sim.vehicle.params import PARAMS, check_set, index_of
from sim.vehicle.streams import MSG_IDS

__all__ = ["Commands"]

MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
CMD_NAV_RTL = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_ARM_DISARM = 400
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MSG_AUTOPILOT_VERSION = 148
MISSION_TYPES = (0, 1, 2)  #: MAV_MISSION_TYPE mission, fence, rally


def _int_param(value: float) -> int | None:
    if not math.isfinite(value) or value != int(value):
        return None
    return int(value)


class Commands:
    """The command, mode, parameter and mission handlers of one vehicle."""

    def __init__(
        self,
        core: VehicleCore,
        channels: Channels,
        enc: Encoders,
        home: tuple[float, float, float],
        stream_message: Callable[[str], Any],
        after_core: Callable[[], None],
    ) -> None:
        self.core = core
        self.channels = channels
        self.enc = enc
        self.home = home
        self._stream_message = stream_message
        self._after_core = after_core

    def _ack(self, m: Any, addr: Address, command: int, result: int) -> None:
        hdr = m.get_header()
        self.channels.reply(
            self.enc.tx.command_ack_encode(command, result, 0, 0, hdr.srcSystem, hdr.srcComponent),
            addr,
        )

    def on_command(self, m: Any, addr: Address) -> None:
        sysid, compid = self.core.config.sysid, self.core.config.compid
        if m.target_system not in (0, sysid) or m.target_component not in (0, compid):
            return  # for someone else: PX4 does not answer either
        cmd = int(m.command)
        if m.get_type() == "COMMAND_LONG":
            p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
        else:
            p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
        result, then = self.command(cmd, p, addr)
        self._ack(m, addr, cmd, result)
        if then is not None:
            self.channels.reply(then, addr)
        self._after_core()

    def command(self, cmd: int, p: list[float], addr: Address) -> tuple[int, Any]:
        """(MAV_RESULT, message to send after the ACK or None). Stream rates are per channel:
        SET/GET_MESSAGE_INTERVAL act on the channel of the sender's address only."""
        core = self.core
        if cmd == CMD_ARM_DISARM:
            arm = _int_param(p[0])
            if arm not in (0, 1):
                return MAV_RESULT_DENIED, None
            result, reason = core.arm(arm == 1, force=_int_param(p[1]) == ARM_FORCE_MAGIC)
            if result != MAV_RESULT_ACCEPTED:
                core.note("warn", reason, statustext=True)
            return result, None
        if cmd == CMD_DO_SET_MODE:
            base, main, sub = _int_param(p[0]), _int_param(p[1]), _int_param(p[2])
            if base is None or not base & MODE_FLAG_CUSTOM or main is None:
                return MAV_RESULT_DENIED, None
            return core.request_mode(mode_from_main_sub(main, sub or 0)).result, None
        if cmd == CMD_NAV_LAND:
            return core.request_mode(Mode.AUTO_LAND).result, None
        if cmd == CMD_NAV_TAKEOFF:
            # param7: altitude AMSL (m); PX4's navigator (src/modules/navigator/takeoff.cpp,
            # set_takeoff_position) climbs to at least home + MIS_TAKEOFF_ALT: a lower or missing
            # altitude is raised to that ("Using minimum takeoff altitude")
            alt0 = self.home[2]
            z_min = -core.config.takeoff_alt
            z_target = -(p[6] - alt0) if math.isfinite(p[6]) else z_min
            if z_target > z_min:
                core.note("warn", f"Using minimum takeoff altitude: {core.config.takeoff_alt:.2f} m", statustext=True)
                z_target = z_min
            result, reason = core.takeoff(z_target)
            if result != MAV_RESULT_ACCEPTED:
                core.note("warn", reason, statustext=True)
            return result, None
        if cmd == CMD_NAV_RTL:
            core.note("warn", f"command {cmd} refused (no RTL)", statustext=True)
            return MAV_RESULT_DENIED, None
        if cmd in (CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = MSG_AUTOPILOT_VERSION if cmd != CMD_REQUEST_MESSAGE else _int_param(p[0])
            if msg_id == MSG_AUTOPILOT_VERSION:
                return MAV_RESULT_ACCEPTED, self.enc.autopilot_version()
            name = next((n for n, i in MSG_IDS.items() if i == msg_id), None)
            if name is None:
                return MAV_RESULT_UNSUPPORTED, None
            return MAV_RESULT_ACCEPTED, self._stream_message(name)
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            msg_id = _int_param(p[0])
            if msg_id is None or not math.isfinite(p[1]):
                return MAV_RESULT_DENIED, None
            ch = self.channels.channels.get(addr)
            if ch is None:
                return MAV_RESULT_DENIED, None
            ok = ch.schedule.set_interval_us(msg_id, p[1], self.core.t)
            return (MAV_RESULT_ACCEPTED if ok else MAV_RESULT_UNSUPPORTED), None
        if cmd == CMD_GET_MESSAGE_INTERVAL:
            msg_id = _int_param(p[0])
            ch = self.channels.channels.get(addr)
            iv = ch.schedule.interval_us(msg_id) if msg_id is not None and ch else None
            if iv is None:
                return MAV_RESULT_UNSUPPORTED, None
            return MAV_RESULT_ACCEPTED, self.enc.tx.message_interval_encode(msg_id, iv)
        return MAV_RESULT_UNSUPPORTED, None

    def _for_us(self, m: Any) -> bool:
        cfg = self.core.config
        return bool(m.target_system in (0, cfg.sysid) and m.target_component in (0, cfg.compid))

    def on_param(self, m: Any, kind: str, addr: Address) -> None:
        """PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET (see :mod:`sim.vehicle.params`)."""
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET") or not self._for_us(m):
            return
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(PARAMS)):
                self.channels.reply(self.enc.param_value(i), addr)
            return
        name = str(m.param_id).rstrip("\x00")
        if kind == "PARAM_REQUEST_READ":
            index = index_of(name) if m.param_index < 0 else int(m.param_index)
            if index is None or not 0 <= index < len(PARAMS):
                what = name if m.param_index < 0 else f"index {m.param_index}"
                self.core.note("warn", f"param request: unknown param {what}")
            else:
                self.channels.reply(self.enc.param_value(index), addr)
            self._after_core()
            return
        result = check_set(self.core.config, name, float(m.param_value), int(m.param_type))
        if result.index is None:
            self.core.note("warn", f"[pm] {result.reason}", statustext=True)
        elif result.reason:
            self.core.note("warn", f"[pm] {result.reason}", statustext=True)
            self.channels.broadcast(self.enc.param_value(result.index))  # the unchanged value
        else:
            self.core.reconfigure(result.config)
            value = PARAMS[result.index].get(result.config)
            self.core.note("info", f"param {name} set to {value:g}")
            self.channels.broadcast(self.enc.param_value(result.index))
        self._after_core()

    def on_mission(self, m: Any, kind: str, addr: Address) -> None:
        """The mission protocol with an empty mission (no mission, fence or rally points)."""
        if kind not in ("MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL", "MISSION_COUNT"):
            return
        if not self._for_us(m):
            return
        hdr = m.get_header()
        mtype = int(getattr(m, "mission_type", 0))
        src = (hdr.srcSystem, hdr.srcComponent)
        if kind == "MISSION_REQUEST_LIST" and mtype in MISSION_TYPES:
            self.channels.reply(self.enc.tx.mission_count_encode(*src, 0, mtype), addr)
            return
        ok = kind == "MISSION_CLEAR_ALL" or (kind == "MISSION_COUNT" and int(m.count) == 0)
        ok = ok and mtype in (*MISSION_TYPES, mavlink2.MAV_MISSION_TYPE_ALL)
        result = mavlink2.MAV_MISSION_ACCEPTED if ok else mavlink2.MAV_MISSION_UNSUPPORTED
        self.channels.reply(self.enc.tx.mission_ack_encode(*src, result, mtype), addr)

    def on_set_mode(self, m: Any, addr: Address) -> None:
        if m.target_system not in (0, self.core.config.sysid):
            return
        if not m.base_mode & MODE_FLAG_CUSTOM:
            result = MAV_RESULT_DENIED
        else:
            result = self.core.request_mode(mode_from_custom(int(m.custom_mode))).result
        self._ack(m, addr, CMD_DO_SET_MODE, result)
        self._after_core()
