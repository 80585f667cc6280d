"""The failsafe audit at engagement: no failsafe of the vehicle may end in Return or an uncertified mode.

Return flies to home, the start, which may be the very secret the guard keeps (Return reveals
it); Altitude, Stabilized, Terminate or Disarm leave the certified Hold behaviour. On PX4
(src/modules/commander/failsafe/failsafe.cpp, failsafe.h; defaults from
src/modules/commander/commander_params.yaml and src/modules/navigator/geofence_params.yaml) these
parameters choose such an end, and this audit reads each one (INT32, byte-wise) before
engagement:

    parameter        safe values               set to  why
    COM_OBL_RC_ACT   4 Land, 5 Hold            5       offboard loss; 0-2 need RC, else NAV_RCL_ACT
                                                       decides (checkModeFallback), 3 Return
    NAV_RCL_ACT      1 Hold                    1       RC loss (also while in Hold after an offboard
                                                       loss) and the no-RC offboard fallback;
                                                       factory 2 = Return; 0/7 give no action
    NAV_DLL_ACT      0 Disabled, 1 Hold        0       data-link loss; 2 Return, 3 Land, 5/6; 0 since
                                                       a vehicle without a GCS link would otherwise
                                                       hold COM_DL_LOSS_T after engagement
    COM_LOW_BAT_ACT  0 Warning                 0       PX4 has no Hold here: 2 Land, 3 Return/Land
    GF_ACTION        0 None, 1 Warning, 2 Hold 2       3 Return, 4 Terminate, 5 Land
    COM_POS_LOW_ACT  0 None, 1 Warning, 2 Hold 2       factory 3 = Return, and it acts in AUTO.LOITER,
                                                       i.e. in the Hold after an offboard loss

COM_OBL_RC_ACT 0 (Position) is accepted too when NAV_RCL_ACT is 1: with RC the pilot has Position
(sticks centred it holds), without RC PX4 falls back to NAV_RCL_ACT = Hold. COM_RCL_EXCEPT is read
and recorded; with NAV_RCL_ACT = 1 an RC loss ends in Hold whether or not OFFBOARD is exempt
(bit 2), so it needs no value. Which braking the dead-man check covers is decided after this
audit (:mod:`guard.vehicle.deadman_setup`; e.g. Land is refused with three axes).

Without the operator's consent (``--set-failsafes``) any unsafe value is a refusal to engage: one
line naming each such parameter with its value and PX4's meaning. With it, each unsafe parameter
is set to the value in the table and its PARAM_VALUE echo must carry exactly that value, else the
guard refuses (one line). A parameter the vehicle does not report is a refusal either way (fail
closed: an older PX4 without it must be checked by hand). Not audited (each needs a trigger the
companion flight does not enable by default, see the README): COM_WIND_MAX_ACT, COM_FLTT_LOW_ACT,
COM_ACT_FAIL_ACT, COM_GNSSLOSS_ACT, COM_PARACHUTE, COM_TRAFF_AVOID, COM_ARM_ODID,
COM_FLT_TIME_MAX, COM_QC_ACT (VTOL).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from certificates.errors import LinkError, SafesecError
from guard.vehicle.deadman_setup import ParamPort

__all__ = ["FAILSAFE_PARAMS", "FailsafeAudit", "FailsafeRule", "failsafe_audit"]

#: MAV_PARAM_TYPE_INT32 (as guard.vehicle.link; not imported: no pymavlink needed here)
MAV_PARAM_TYPE_INT32 = 6


@dataclass(frozen=True)
class FailsafeRule:
    name: str
    labels: dict[int, str]  #: PX4's value -> meaning (failsafe.h / the parameter metadata)
    safe: frozenset[int]
    fix: int  #: the value ``--set-failsafes`` sets


FAILSAFE_PARAMS: tuple[FailsafeRule, ...] = (
    FailsafeRule("NAV_RCL_ACT", {0: "Disabled: no action", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate",
                                 6: "Disarm", 7: "Hold outside a failsafe: no action"}, frozenset({1}), 1),
    FailsafeRule("COM_OBL_RC_ACT", {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land",
                                    5: "Hold", 6: "Terminate", 7: "Disarm"}, frozenset({4, 5}), 5),
    FailsafeRule("NAV_DLL_ACT", {0: "Disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm"},
                 frozenset({0, 1}), 0),
    FailsafeRule("COM_LOW_BAT_ACT", {0: "Warning", 1: "Return", 2: "Land", 3: "Return, then Land"},
                 frozenset({0}), 0),
    FailsafeRule("GF_ACTION", {0: "None", 1: "Warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"},
                 frozenset({0, 1, 2}), 2),
    FailsafeRule("COM_POS_LOW_ACT", {0: "None", 1: "Warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"},
                 frozenset({0, 1, 2}), 2),
)
#: Read and recorded, no required value (module docstring).
RECORDED = ("COM_RCL_EXCEPT",)


@dataclass
class FailsafeAudit:
    """What was read, what was set (for ``/guard/config``) and the events to log."""

    info: dict[str, Any]
    events: list[tuple[str, str]] = field(default_factory=list)


def _meaning(rule: FailsafeRule, value: int | float) -> str:
    return rule.labels.get(int(value), "unknown") if isinstance(value, int) else "not an INT32"


def _unsafe(rule: FailsafeRule, value: int | float, values: dict[str, int | float]) -> bool:
    if not isinstance(value, int):
        return True
    if rule.name == "COM_OBL_RC_ACT" and value == 0 and values.get("NAV_RCL_ACT") == 1:
        return False  # Position with RC; without RC PX4 falls back to NAV_RCL_ACT = Hold
    return value not in rule.safe


def failsafe_audit(link: ParamPort, set_failsafes: bool, *, timeout: float = 0.5, retries: int = 3) -> FailsafeAudit:
    """Run the audit (module docstring). SafesecError (one line) for a refusal to engage."""
    values: dict[str, int | float] = {}
    missing: list[str] = []
    for name in [r.name for r in FAILSAFE_PARAMS] + list(RECORDED):
        try:
            values[name] = link.get_param(name, timeout, retries)
        except LinkError:
            missing.append(name)
    if missing:
        raise SafesecError(f"refusing to engage: the vehicle does not report {', '.join(missing)} (failsafe audit)")
    unsafe = [r for r in FAILSAFE_PARAMS if _unsafe(r, values[r.name], values)]
    events: list[tuple[str, str]] = []
    info: dict[str, Any] = {"read": dict(values), "set": {}, "consent": set_failsafes}
    if unsafe and not set_failsafes:
        named = ", ".join(f"{r.name} = {values[r.name]!r} ({_meaning(r, values[r.name])})" for r in unsafe)
        text = (f"failsafes can end in Return or an uncertified mode: {named}; pass --set-failsafes to set "
                "them to Hold")
        events.append(("warn", text))
        raise SafesecError(f"refusing to engage: {text}")
    for rule in unsafe:  # NAV_RCL_ACT first: COM_OBL_RC_ACT 0 depends on it
        before = values[rule.name]
        try:
            echo = link.set_param(rule.name, rule.fix, MAV_PARAM_TYPE_INT32, timeout, retries)
        except LinkError as err:
            raise SafesecError(
                f"refusing to engage: the vehicle does not confirm {rule.name} = {rule.fix} ({err})"
            ) from err
        if not isinstance(echo, int) or echo != rule.fix:
            raise SafesecError(
                f"refusing to engage: the vehicle refused {rule.name} = {rule.fix} "
                f"({rule.labels[rule.fix]}; echoed {echo!r})"
            )
        info["set"][rule.name] = {"read": before, "set": rule.fix, "echo": echo}
        values[rule.name] = echo
        events.append(("info", f"{rule.name} set: {before!r} ({_meaning(rule, before)}) -> {echo} "
                               f"({rule.labels[rule.fix]}), echo checked"))
    ends = ", ".join(f"{r.name} {values[r.name]} ({_meaning(r, values[r.name])})" for r in FAILSAFE_PARAMS)
    events.append(("info", f"failsafe audit: no failsafe ends in Return: {ends}; COM_RCL_EXCEPT "
                           f"{values['COM_RCL_EXCEPT']}"))
    info["final"] = dict(values)
    return FailsafeAudit(info, events)
