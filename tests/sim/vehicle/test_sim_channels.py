"""Per-destination channels: the companion and the GCS side each get their own MAVLink sequence
numbers and stream rates; SET_MESSAGE_INTERVAL from one side changes only that side's rates."""

from __future__ import annotations

import itertools
import statistics
import time
from typing import Any

from pymavlink import mavutil
from support.simproc import SimProcess

LOCAL_POSITION_NED = 32


def ack(conn: Any, cmd: int, timeout: float = 5.0) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        if m is not None and m.command == cmd:
            return m
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def interval(conn: Any) -> int:
    conn.mav.command_long_send(1, 1, 510, 0, LOCAL_POSITION_NED, 0, 0, 0, 0, 0, 0)
    assert ack(conn, 510).result == 0
    end = time.monotonic() + 5
    while time.monotonic() < end:
        m = conn.recv_match(type="MESSAGE_INTERVAL", blocking=True, timeout=0.1)
        if m is not None and m.message_id == LOCAL_POSITION_NED:
            return int(m.interval_us)
    raise AssertionError("no MESSAGE_INTERVAL")


def collect(conn: Any, n: int, timeout: float = 10.0) -> list[Any]:
    out: list[Any] = []
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        m = conn.recv_msg()
        if m is None:
            time.sleep(0.002)
            continue
        if m.get_type() != "BAD_DATA":
            out.append(m)
    return out


def test_rates_and_sequence_numbers_are_per_destination() -> None:
    with SimProcess() as sim:
        comp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.companion}",
                                          source_system=1, source_component=191)
        gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.gcs}",
                                         source_system=255, source_component=190)
        try:
            assert comp.wait_heartbeat(timeout=10) and gcs.wait_heartbeat(timeout=10)
            comp.mav.command_long_send(1, 1, 511, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0, 0)
            assert ack(comp, 511).result == 0
            assert interval(comp) == 10_000
            assert interval(gcs) == 33_333  # the GCS side keeps PX4's 30 Hz
            comp.mav.param_request_list_send(1, 1)  # replies on the companion channel only
            msgs_g = collect(gcs, 150)
            msgs_c = collect(comp, 300)
        finally:
            comp.close()
            gcs.close()
    for msgs in (msgs_g, msgs_c):
        seqs = [m.get_seq() for m in msgs]
        gaps = sum((b - a) % 256 != 1 for a, b in itertools.pairwise(seqs))
        assert gaps == 0, seqs  # loopback loses nothing: each channel's seq is contiguous
    assert not any(m.get_type() == "PARAM_VALUE" for m in msgs_g)

    def spacing(msgs: list[Any]) -> float:
        t = [m.time_boot_ms for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
        return statistics.median(b - a for a, b in itertools.pairwise(t))

    assert spacing(msgs_c) == 10  # simulated-time spacing: 100 Hz on the companion side
    assert spacing(msgs_g) >= 30  # unchanged on the GCS side
