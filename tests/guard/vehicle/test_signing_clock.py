"""Signing timestamps as the MAVLink signing spec and PX4 keep them (guard/vehicle/signing.py): one
local signing timestamp per system, raised by every accepted signed packet; the guard's kept in a
file beside its key so that neither its own timestamps nor an accepted packet's repeat across a
restart; PX4's a counter that SETUP_SIGNING resets."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from certificates.errors import ConfigError
from guard.vehicle.signing import (
    NEW_STREAM_TOO_OLD,
    REPLAYED,
    STORE_AHEAD,
    SignatureCheck,
    SigningClock,
    TimestampStore,
    enable_signing,
    refresh_timestamp,
)

KEY = os.urandom(32)
DAY = 86_400 * 100_000  # 10 us units


class Wall:
    def __init__(self, t: int) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def _tx(link_id: int = 1, clock: SigningClock | None = None) -> mav.MAVLink:
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    enable_signing(m, KEY, link_id=link_id, clock=clock)
    return m


def _hb(m: mav.MAVLink, clock: SigningClock | None) -> bytes:
    refresh_timestamp(m, clock)
    return bytes(m.heartbeat_encode(2, 12, 0, 0, 3).pack(m))


def _ts(buf: bytes) -> int:
    return int.from_bytes(buf[-12:-6], "little")


def test_own_timestamps_never_repeat_across_a_restart_whose_wall_clock_went_back(tmp_path: Path) -> None:
    store = TimestampStore(tmp_path / "mavlink.key.stamp")
    wall = Wall(10 * DAY)
    clock = SigningClock(now=wall, store=store)
    m = _tx(clock=clock)
    sent = [_ts(_hb(m, clock)) for _ in range(5)]
    wall.t += 5 * 100_000
    sent += [_ts(_hb(m, clock)) for _ in range(5)]
    assert sent == sorted(sent) and len(set(sent)) == len(sent)
    assert store.load() > max(sent)  # stored ahead of every timestamp handed out
    wall.t -= DAY  # the companion's clock jumped back a day, then the guard restarted
    clock2 = SigningClock(now=wall, store=store)
    m2 = _tx(clock=clock2)
    assert _ts(_hb(m2, clock2)) > max(sent)


def test_a_packet_seen_before_a_restart_is_refused_after_it(tmp_path: Path) -> None:
    store = TimestampStore(tmp_path / "k.stamp")
    wall = Wall(20 * DAY)
    vehicle = _tx(link_id=0)
    vehicle.signing.timestamp = wall.t  # the vehicle stamps at the guard's wall time
    old = _hb(vehicle, None)
    clock = SigningClock(now=wall, store=store)
    check = SignatureCheck(KEY, clock=clock, floor=clock.stored_floor)
    assert check.verify(old, old[2], 1, 1) == ""
    # The guard restarts 10 s later: within the spec's one-minute window for a new stream, the
    # recorded packet is still refused, because it lies below the stored timestamp.
    wall.t += 10 * 100_000
    clock2 = SigningClock(now=wall, store=store)
    check2 = SignatureCheck(KEY, clock=clock2, floor=clock2.stored_floor)
    assert check2.verify(old, old[2], 1, 1) == REPLAYED
    vehicle.signing.timestamp = clock2.current() + 1  # the vehicle took our timestamp: fresh again
    fresh = _hb(vehicle, None)
    assert check2.verify(fresh, fresh[2], 1, 1) == ""
    assert check2.verify(fresh, fresh[2], 1, 1) == REPLAYED  # and per stream, monotonic


def test_an_accepted_packet_raises_the_local_timestamp_and_our_next_stamp() -> None:
    wall = Wall(30 * DAY)
    clock = SigningClock(now=wall)
    check = SignatureCheck(KEY, clock=clock)
    ahead = _tx(link_id=0)
    ahead.signing.timestamp = wall.t + DAY  # a vehicle whose clock is a day ahead
    buf = _hb(ahead, None)
    assert check.verify(buf, buf[2], 1, 1) == ""
    assert clock.current() >= wall.t + DAY
    ours = _tx(link_id=191, clock=clock)
    assert _ts(_hb(ours, clock)) >= wall.t + DAY  # the vehicle will not find our new stream too old


def test_a_vehicle_far_behind_is_too_old_until_it_takes_our_timestamp() -> None:
    wall = Wall(40 * DAY)
    guard_clock = SigningClock(now=wall)
    check = SignatureCheck(KEY, clock=guard_clock)
    px4_clock = SigningClock(follow_wall=False, start=wall.t - DAY)  # after a power cycle
    px4_check = SignatureCheck(KEY, clock=px4_clock)
    px4 = _tx(link_id=0, clock=px4_clock)
    hb = _hb(px4, px4_clock)
    assert check.verify(hb, hb[2], 1, 1) == NEW_STREAM_TOO_OLD
    ours = mav.MAVLink(None, srcSystem=1, srcComponent=191)
    enable_signing(ours, KEY, link_id=191, clock=guard_clock)
    wake = _hb(ours, guard_clock)
    assert px4_check.verify(wake, wake[2], 1, 191) == ""  # ahead of PX4's: accepted, and taken over
    hb = _hb(px4, px4_clock)
    assert _ts(hb) >= _ts(wake)  # its next stamp starts at ours (mavlink_signature_check)
    assert check.verify(hb, hb[2], 1, 1) == ""


def test_px4_clock_counts_per_packet_and_setup_signing_resets_it() -> None:
    clock = SigningClock(follow_wall=False, start=1000)
    m = _tx(clock=clock)
    stamps = [_ts(_hb(m, clock)) for _ in range(3)]
    assert stamps == [1000, 1001, 1002]  # no wall clock in it: +1 per packet
    clock.reset(500)  # SETUP_SIGNING's initial_timestamp, even a lower one
    m2 = _tx(clock=clock)
    assert _ts(_hb(m2, clock)) == 500


def test_the_store_is_never_lowered_and_a_damaged_one_is_refused(tmp_path: Path) -> None:
    store = TimestampStore(tmp_path / "mavlink.key.stamp")
    assert store.load() == 0
    store.save(5 * STORE_AHEAD)
    store.save(STORE_AHEAD)
    assert store.load() == 5 * STORE_AHEAD
    assert (store.path.stat().st_mode & 0o777) == 0o600
    store.path.write_text("garbage\n")
    with pytest.raises(ConfigError, match="not a 48-bit timestamp"):
        store.load()
    with pytest.raises(ConfigError):
        SigningClock(store=store)
