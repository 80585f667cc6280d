"""PX4 mode encoding and every (current, requested) pair of the transition table."""

from __future__ import annotations

import itertools

import pytest

from sim.vehicle.modes import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    TRANSITIONS,
    Mode,
    Rule,
    decide,
    mode_from_custom,
    mode_from_main_sub,
)


def test_custom_mode_encoding_is_px4s() -> None:
    assert Mode.POSCTL.custom_mode == 3 << 16
    assert Mode.OFFBOARD.custom_mode == 6 << 16 == 393216
    assert Mode.AUTO_LOITER.custom_mode == (4 << 16) | (3 << 24) == 50593792
    assert Mode.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24) == 100925440
    for mode in Mode:
        assert mode_from_custom(mode.custom_mode) is mode


@pytest.mark.parametrize(
    ("main", "sub"),
    [(1, 0), (2, 0), (5, 0), (7, 0), (4, 1), (4, 4), (4, 5), (3, 1), (0, 0), (99, 9)],
)
def test_unflown_modes_decode_to_none_and_are_denied(main: int, sub: int) -> None:
    assert mode_from_main_sub(main, sub) is None
    for cur in Mode:
        d = decide(cur, None, offboard_alive=True)
        assert d.result == MAV_RESULT_DENIED and d.mode is cur


def test_rtl_is_never_flown() -> None:
    assert mode_from_main_sub(4, 5) is None  # AUTO.RTL


def test_table_is_complete() -> None:
    assert set(TRANSITIONS) == set(itertools.product(Mode, Mode))


EXPECTED = {
    (cur, req): (
        Rule.NEEDS_OFFBOARD_STREAM if req is Mode.OFFBOARD and cur is not Mode.OFFBOARD
        else Rule.ALLOW
    )
    for cur, req in itertools.product(Mode, Mode)
}


@pytest.mark.parametrize(("cur", "req"), list(itertools.product(Mode, Mode)))
def test_each_pair(cur: Mode, req: Mode) -> None:
    assert TRANSITIONS[(cur, req)] is EXPECTED[(cur, req)]
    alive = decide(cur, req, offboard_alive=True)
    assert alive.result == MAV_RESULT_ACCEPTED and alive.mode is req
    dead = decide(cur, req, offboard_alive=False)
    if EXPECTED[(cur, req)] is Rule.NEEDS_OFFBOARD_STREAM:
        assert dead.result == MAV_RESULT_TEMPORARILY_REJECTED and dead.mode is cur
    else:
        assert dead.result == MAV_RESULT_ACCEPTED and dead.mode is req
