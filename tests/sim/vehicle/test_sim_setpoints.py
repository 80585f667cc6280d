"""SET_POSITION_TARGET_LOCAL_NED parsing as PX4 does (pure)."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.vehicle.setpoints import (
    FRAME_BODY_NED,
    FRAME_LOCAL_NED,
    MASK_GUARD,
    MASK_MAVSDK_ACCEL,
    MASK_MAVSDK_POSITION,
    MASK_MAVSDK_VELOCITY,
    Rejected,
    Setpoint,
    parse_setpoint,
)


def sp(**kw: Any) -> SimpleNamespace:
    base = dict(
        time_boot_ms=100, target_system=1, target_component=1, coordinate_frame=FRAME_LOCAL_NED,
        type_mask=MASK_GUARD, x=0.0, y=0.0, z=-10.0, vx=0.0, vy=0.0, vz=0.0, afx=0.5, afy=-0.25,
        afz=0.0, yaw=0.0, yaw_rate=0.0,
    )
    base.update(kw)
    return SimpleNamespace(**base)


def parse(msg: Any) -> Setpoint | Rejected:
    return parse_setpoint(msg, sysid=1, compid=1)


def test_guard_mask_3387_is_z_ax_ay() -> None:
    assert MASK_GUARD == 3387
    out = parse(sp(x=float("nan"), vx=float("inf")))  # ignored fields may hold anything
    assert isinstance(out, Setpoint)
    assert (out.n.acc, out.e.acc, out.d.pos) == (0.5, -0.25, -10.0)
    assert out.n.pos is None and out.n.vel is None and out.d.acc is None
    assert out.horizontal_kind == "acceleration"


@pytest.mark.parametrize(
    ("mask", "kind"),
    [(MASK_MAVSDK_ACCEL, "acceleration"), (MASK_MAVSDK_POSITION, "position"),
     (MASK_MAVSDK_VELOCITY, "velocity")],
)
def test_mavsdk_masks(mask: int, kind: str) -> None:
    out = parse(sp(type_mask=mask))
    assert isinstance(out, Setpoint) and out.horizontal_kind == kind


@pytest.mark.parametrize("tsys,tcomp", [(0, 0), (1, 0), (0, 1), (1, 1)])
def test_target_ours_or_broadcast(tsys: int, tcomp: int) -> None:
    assert isinstance(parse(sp(target_system=tsys, target_component=tcomp)), Setpoint)


@pytest.mark.parametrize("tsys,tcomp", [(2, 1), (1, 2), (255, 0), (0, 190)])
def test_wrong_target_rejected(tsys: int, tcomp: int) -> None:
    assert isinstance(parse(sp(target_system=tsys, target_component=tcomp)), Rejected)


@pytest.mark.parametrize("frame", [0, 2, 3, 5, 6, 7, 9, 11, 20, 255])
def test_only_local_and_body_ned(frame: int) -> None:
    out = parse(sp(coordinate_frame=frame))
    assert isinstance(out, Rejected) and "frame" in out.reason


def test_body_ned_rotates_by_yaw() -> None:
    out = parse_setpoint(sp(coordinate_frame=FRAME_BODY_NED, afx=1.0, afy=0.0), sysid=1, compid=1,
                         yaw=math.pi / 2)
    assert isinstance(out, Setpoint)
    assert out.n.acc == pytest.approx(0.0, abs=1e-12) and out.e.acc == pytest.approx(1.0)


@pytest.mark.parametrize("field", ["afx", "afy", "z"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_used_field_rejected(field: str, bad: float) -> None:
    out = parse(sp(**{field: bad}))
    assert isinstance(out, Rejected) and field in out.reason


def test_force_with_accel_rejected() -> None:
    assert isinstance(parse(sp(type_mask=MASK_GUARD | 512)), Rejected)
    # FORCE set but acceleration ignored (position only): accepted, as PX4 does
    assert isinstance(parse(sp(type_mask=MASK_MAVSDK_POSITION | 512)), Setpoint)


def test_x_and_y_must_be_the_same_kind() -> None:
    mixed = MASK_GUARD & ~1 | 64  # x position, y acceleration
    out = parse(sp(type_mask=mixed))
    assert isinstance(out, Rejected) and "same kind" in out.reason


def test_every_axis_needs_a_setpoint() -> None:
    out = parse(sp(type_mask=MASK_GUARD | 4))  # z ignored too
    assert isinstance(out, Rejected) and "axis z" in out.reason
    assert isinstance(parse(sp(type_mask=0xFFFF)), Rejected)


def test_malformed_objects_never_raise() -> None:
    assert isinstance(parse(object()), Rejected)
    assert isinstance(parse(sp(afx="1.0")), Rejected)
    assert isinstance(parse(sp(type_mask=None)), Rejected)


@settings(max_examples=500, deadline=None)
@given(
    st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 2), st.integers(0, 2),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=11, max_size=11),
)
def test_property_parse_never_raises_and_accepts_only_finite(
    mask: int, frame: int, tsys: int, tcomp: int, vals: list[float]
) -> None:
    names = ["x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate"]
    msg = sp(type_mask=mask, coordinate_frame=frame, target_system=tsys, target_component=tcomp,
             **dict(zip(names, vals, strict=True)))
    out = parse(msg)
    if isinstance(out, Setpoint):
        for axis in (out.n, out.e, out.d):
            for v in (axis.pos, axis.vel, axis.acc):
                assert v is None or math.isfinite(v)
        assert frame in (FRAME_LOCAL_NED, FRAME_BODY_NED) and tsys in (0, 1) and tcomp in (0, 1)
