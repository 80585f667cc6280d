"""PX4 flight modes as data: an Enum, PX4's custom_mode encoding and a transition table.

PX4 reports its mode in HEARTBEAT.custom_mode as ``main << 16 | sub << 24`` (px4_custom_mode.h)
with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED set in base_mode. The sim flies four modes:

    POSCTL         main 3 (POSCTL), sub 0      sticks centred: holds position (no RC in the sim)
    OFFBOARD       main 6 (OFFBOARD), sub 0    follows the offboard setpoint stream
    AUTO_LOITER    main 4 (AUTO), sub 3        "Hold": decelerate to rest and keep position
    AUTO_LAND      main 4 (AUTO), sub 6        descend in place, disarm on the ground
    AUTO_TAKEOFF   main 4 (AUTO), sub 2        climb in place to the take-off altitude, then
                                               AUTO_LOITER (as PX4's navigator does)

Every other PX4 mode (MANUAL, ALTCTL, ACRO, STABILIZED, AUTO.MISSION and in
particular AUTO.RTL: the sim never flies RTL) decodes to ``None`` and is refused with DENIED.

A mode request is decided by :func:`decide` from the table :data:`TRANSITIONS` (a rule per
(current, requested) pair) and the context (is the offboard stream alive?). The failsafe
transition OFFBOARD -> AUTO_LOITER on offboard loss is not a request: the vehicle core applies it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

__all__ = [
    "MAV_RESULT_ACCEPTED",
    "MAV_RESULT_DENIED",
    "MAV_RESULT_TEMPORARILY_REJECTED",
    "TRANSITIONS",
    "Mode",
    "ModeDecision",
    "Rule",
    "decide",
    "mode_from_custom",
    "mode_from_main_sub",
]

# MAV_RESULT values (common.xml), kept here so this module needs no MAVLink import.
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2

# px4_custom_mode.h
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6


class Mode(Enum):
    """A flown mode; ``value`` is (main, sub) of PX4's custom mode."""

    POSCTL = (PX4_MAIN_POSCTL, 0)
    OFFBOARD = (PX4_MAIN_OFFBOARD, 0)
    AUTO_LOITER = (PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    AUTO_LAND = (PX4_MAIN_AUTO, PX4_AUTO_LAND)
    AUTO_TAKEOFF = (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: main << 16 | sub << 24."""
        return (self.main << 16) | (self.sub << 24)

    @property
    def label(self) -> str:
        labels = {"AUTO_LOITER": "AUTO.LOITER", "AUTO_LAND": "AUTO.LAND", "AUTO_TAKEOFF": "AUTO.TAKEOFF"}
        return labels.get(self.name, self.name)


def mode_from_main_sub(main: int, sub: int) -> Mode | None:
    """The flown mode for PX4 (main, sub); None for a mode the sim does not fly.

    As PX4 does, sub is ignored for main modes without sub modes (POSCTL sub 0 is the only
    position sub mode flown; OFFBOARD has none)."""
    if main == PX4_MAIN_OFFBOARD:
        return Mode.OFFBOARD
    if main == PX4_MAIN_POSCTL and sub == 0:
        return Mode.POSCTL
    if main == PX4_MAIN_AUTO and sub == PX4_AUTO_LOITER:
        return Mode.AUTO_LOITER
    if main == PX4_MAIN_AUTO and sub == PX4_AUTO_LAND:
        return Mode.AUTO_LAND
    if main == PX4_MAIN_AUTO and sub == PX4_AUTO_TAKEOFF:
        return Mode.AUTO_TAKEOFF
    return None


def mode_from_custom(custom_mode: int) -> Mode | None:
    """Decode HEARTBEAT/SET_MODE custom_mode (main << 16 | sub << 24)."""
    return mode_from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


class Rule(Enum):
    ALLOW = "allow"
    NEEDS_OFFBOARD_STREAM = "needs_offboard_stream"  #: else TEMPORARILY_REJECTED
    DENY = "deny"


def _table() -> dict[tuple[Mode, Mode], Rule]:
    table: dict[tuple[Mode, Mode], Rule] = {}
    for cur in Mode:
        for req in Mode:
            if req is Mode.OFFBOARD and cur is not Mode.OFFBOARD:
                table[(cur, req)] = Rule.NEEDS_OFFBOARD_STREAM
            else:
                table[(cur, req)] = Rule.ALLOW
    return table


#: (current, requested) -> rule. PX4 lets a pilot leave any of these modes for any other; only
#: entering OFFBOARD is gated (COM_OF_LOSS_T). Staying in OFFBOARD is always accepted (no-op).
TRANSITIONS: dict[tuple[Mode, Mode], Rule] = _table()


@dataclass(frozen=True)
class ModeDecision:
    result: int  #: MAV_RESULT
    mode: Mode  #: the mode after the request
    reason: str

    @property
    def accepted(self) -> bool:
        return self.result == MAV_RESULT_ACCEPTED


def decide(current: Mode, requested: Mode | None, *, offboard_alive: bool) -> ModeDecision:
    """Decide a mode request; a refusal leaves ``current`` unchanged."""
    if requested is None:
        return ModeDecision(MAV_RESULT_DENIED, current, "mode not supported by this vehicle")
    rule = TRANSITIONS[(current, requested)]
    if rule is Rule.DENY:
        reason = f"{current.label} -> {requested.label} denied"
        return ModeDecision(MAV_RESULT_DENIED, current, reason)
    if rule is Rule.NEEDS_OFFBOARD_STREAM and not offboard_alive:
        return ModeDecision(
            MAV_RESULT_TEMPORARILY_REJECTED, current, "offboard setpoint stream not alive"
        )
    return ModeDecision(MAV_RESULT_ACCEPTED, requested, "accepted")
