"""The sim's signing as PX4's (src/modules/mavlink/mavlink_sign_control.cpp and the MAVLink C
library): the messages it takes unsigned once a key is set, its signing timestamp a counter that
SETUP_SIGNING sets to initial_timestamp and every accepted signed packet raises, and
--signing-clock-offset. In-process (the sim's message handler, no network traffic)."""

from __future__ import annotations

import os
from typing import Any

from pymavlink.dialects.v20 import common as mav

from guard.vehicle.signing import enable_signing, signing_timestamp_now
from sim.vehicle.core import CoreConfig
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.vehicle import SimConfig, SimVehicle

KEY = os.urandom(32)
ADDR = ("127.0.0.1", 9)
DAY = 86_400 * 100_000


def _sim(**kw: Any) -> SimVehicle:
    core = CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=-10.0))
    return SimVehicle(SimConfig(core=core, bind=("127.0.0.1", 0), destinations=(), **kw))


def _parse(buf: bytes) -> Any:
    rx = mav.MAVLink(None)
    msgs = rx.parse_buffer(buf)
    assert msgs and len(msgs) == 1
    return msgs[0]


def _gcs(signed: bool) -> mav.MAVLink:
    m = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    if signed:
        enable_signing(m, KEY, link_id=3)
    return m


def _sent_timestamp(sim: SimVehicle) -> int:
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    sim.channels.add(ADDR)
    buf = sim.channels.pack(m.heartbeat_encode(2, 12, 0, 0, 3), sim.channels.channels[ADDR].mav)
    assert buf is not None and buf[2] & 1
    return int.from_bytes(buf[-12:-6], "little")


def test_with_a_key_only_heartbeat_and_radio_status_pass_unsigned() -> None:
    sim = _sim(signing_key=KEY)
    try:
        plain = _gcs(signed=False)
        for msg in (plain.heartbeat_encode(6, 8, 0, 0, 4), plain.radio_status_encode(1, 1, 1, 1, 1, 0, 0)):
            sim._handle_message(_parse(bytes(msg.pack(plain))), ADDR)
        assert sum(sim.counters.unsigned_dropped.values()) == 0
        cmd = plain.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        sim._handle_message(_parse(bytes(cmd.pack(plain))), ADDR)
        assert sim.counters.unsigned_dropped["unsigned"] == 1
        assert not sim.core.armed
    finally:
        sim.close()


def test_setup_signing_sets_the_timestamp_and_signed_traffic_raises_it() -> None:
    sim = _sim()
    try:
        plain = _gcs(signed=False)
        initial = 5 * DAY  # far behind the wall clock, as a key given years ago
        setup = plain.setup_signing_encode(1, 1, KEY, initial)
        sim._handle_message(_parse(bytes(setup.pack(plain))), ADDR)
        first = _sent_timestamp(sim)
        assert initial <= first < initial + 100  # a counter from initial_timestamp, not the wall clock
        assert _sent_timestamp(sim) == first + 1
        gcs = _gcs(signed=True)
        hb = gcs.heartbeat_encode(6, 8, 0, 0, 4)
        sim._handle_message(_parse(bytes(hb.pack(gcs))), ADDR)  # stamped at the GCS's wall clock
        assert _sent_timestamp(sim) >= gcs.signing.timestamp - 1  # taken over (mavlink_signature_check)
    finally:
        sim.close()


def test_signing_clock_offset_starts_the_counter_away_from_the_wall_clock() -> None:
    sim = _sim(signing_key=KEY, signing_clock_offset=-86_400.0)
    try:
        behind = signing_timestamp_now() - _sent_timestamp(sim)
        assert 0.99 * DAY < behind < 1.01 * DAY
    finally:
        sim.close()
