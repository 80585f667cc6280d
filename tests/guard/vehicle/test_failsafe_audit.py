"""The failsafe audit at engagement (guard/vehicle/failsafe.py) against an in-memory parameter port."""

from __future__ import annotations

from collections.abc import Mapping

import pytest

from certificates.errors import LinkError, SafesecError
from guard.vehicle.failsafe import FAILSAFE_PARAMS, MAV_PARAM_TYPE_INT32, failsafe_audit

#: PX4's factory values (commander_params.yaml, geofence_params.yaml)
FACTORY = {"COM_OBL_RC_ACT": 0, "NAV_RCL_ACT": 2, "COM_RCL_EXCEPT": 0, "NAV_DLL_ACT": 0, "COM_LOW_BAT_ACT": 0,
           "GF_ACTION": 2, "COM_POS_LOW_ACT": 3}
SAFE = {**FACTORY, "COM_OBL_RC_ACT": 5, "NAV_RCL_ACT": 1, "COM_POS_LOW_ACT": 2}


class Port:
    def __init__(self, values: Mapping[str, int | float], refuse: frozenset[str] = frozenset()) -> None:
        self.values: dict[str, int | float] = dict(values)
        self.refuse = refuse
        self.sets: list[tuple[str, float, int]] = []

    def get_param(self, name: str, timeout: float = 0.5, retries: int = 3) -> float | int:
        if name not in self.values:
            raise LinkError(f"no PARAM_VALUE for {name}")
        return self.values[name]

    def set_param(self, name: str, value: float, kind: int, timeout: float = 0.5, retries: int = 3) -> float | int:
        self.sets.append((name, value, kind))
        if name not in self.refuse:
            self.values[name] = int(value)
        return self.values[name]


def test_factory_values_refuse_in_one_line_naming_each_parameter() -> None:
    port = Port(FACTORY)
    with pytest.raises(SafesecError) as err:
        failsafe_audit(port, set_failsafes=False)
    text = str(err.value)
    assert "\n" not in text and text.startswith("refusing to engage: failsafes can end in Return")
    assert "NAV_RCL_ACT = 2 (Return)" in text and "COM_OBL_RC_ACT = 0 (Position)" in text
    assert "COM_POS_LOW_ACT = 3 (Return)" in text and "--set-failsafes" in text
    for fine in ("NAV_DLL_ACT", "COM_LOW_BAT_ACT", "GF_ACTION", "COM_RCL_EXCEPT"):
        assert fine not in text
    assert port.sets == []  # nothing set without consent


def test_consent_sets_hold_and_checks_the_echo() -> None:
    port = Port(FACTORY)
    audit = failsafe_audit(port, set_failsafes=True)
    assert port.sets == [("NAV_RCL_ACT", 1, MAV_PARAM_TYPE_INT32), ("COM_OBL_RC_ACT", 5, MAV_PARAM_TYPE_INT32),
                         ("COM_POS_LOW_ACT", 2, MAV_PARAM_TYPE_INT32)]
    assert audit.info["final"] == SAFE and audit.info["read"] == FACTORY and audit.info["consent"]
    assert audit.info["set"]["NAV_RCL_ACT"] == {"read": 2, "set": 1, "echo": 1}
    assert any(t.startswith("failsafe audit: no failsafe ends in Return") for _, t in audit.events)


def test_safe_values_pass_untouched() -> None:
    for consent in (False, True):
        port = Port(SAFE)
        audit = failsafe_audit(port, set_failsafes=consent)
        assert port.sets == [] and audit.info["set"] == {}


def test_position_is_accepted_only_with_a_hold_rc_fallback() -> None:
    assert failsafe_audit(Port({**SAFE, "COM_OBL_RC_ACT": 0}), set_failsafes=False).info["set"] == {}
    with pytest.raises(SafesecError, match="COM_OBL_RC_ACT = 0"):
        failsafe_audit(Port({**SAFE, "COM_OBL_RC_ACT": 0, "NAV_RCL_ACT": 7}), set_failsafes=False)


@pytest.mark.parametrize(("name", "value"), [
    ("COM_OBL_RC_ACT", 3), ("COM_OBL_RC_ACT", 1), ("COM_OBL_RC_ACT", 6), ("NAV_RCL_ACT", 0), ("NAV_RCL_ACT", 3),
    ("NAV_DLL_ACT", 2), ("NAV_DLL_ACT", 3), ("COM_LOW_BAT_ACT", 2), ("COM_LOW_BAT_ACT", 3), ("GF_ACTION", 3),
    ("GF_ACTION", 5), ("COM_POS_LOW_ACT", 5),
])
def test_each_unsafe_value_is_named_and_fixed(name: str, value: int) -> None:
    with pytest.raises(SafesecError, match=f"{name} = {value} "):
        failsafe_audit(Port({**SAFE, name: value}), set_failsafes=False)
    port = Port({**SAFE, name: value})
    audit = failsafe_audit(port, set_failsafes=True)
    fix = next(r.fix for r in FAILSAFE_PARAMS if r.name == name)
    assert port.sets == [(name, fix, MAV_PARAM_TYPE_INT32)] and audit.info["final"][name] == fix


def test_a_refused_set_or_a_missing_parameter_refuses() -> None:
    with pytest.raises(SafesecError, match=r"refused NAV_RCL_ACT = 1 \(Hold; echoed 2\)"):
        failsafe_audit(Port(FACTORY, refuse=frozenset({"NAV_RCL_ACT"})), set_failsafes=True)
    values = dict(SAFE)
    del values["GF_ACTION"]
    with pytest.raises(SafesecError, match="does not report GF_ACTION"):
        failsafe_audit(Port(values), set_failsafes=True)
    with pytest.raises(SafesecError, match=r"NAV_DLL_ACT = 1\.5 \(not an INT32\)"):
        failsafe_audit(Port({**SAFE, "NAV_DLL_ACT": 1.5}), set_failsafes=False)
