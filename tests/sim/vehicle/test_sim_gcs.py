"""``safesec sim`` against a pymavlink GCS over real UDP: streams, commands, modes, refusals,
bad setpoints, a flood of malformed datagrams."""

from __future__ import annotations

import random
import struct
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.simproc import Gcs, SimProcess, set_mode_cmd

from guard.log.reader import read_messages

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
OFFBOARD = 6 << 16
HOLD = (4 << 16) | (3 << 24)
POSCTL = 3 << 16


@pytest.fixture
def sim_gcs(tmp_path: Path) -> Iterator[tuple[SimProcess, Gcs]]:
    sim = SimProcess("--truth", str(tmp_path / "truth.mcap"), "--com-of-loss-t", "0.5").start()
    gcs = Gcs(sim.gcs, sim.address)
    try:
        gcs.heartbeat()
        yield sim, gcs
    finally:
        gcs.close()
        sim.stop()


def rates(msgs: list[tuple[float, Any]], t0: float, t1: float) -> Counter[str]:
    c: Counter[str] = Counter(m.get_type() for t, m in msgs if t0 <= t < t1)
    return Counter({k: v / (t1 - t0) for k, v in c.items()})


def test_streams_identity_and_rates(sim_gcs: tuple[SimProcess, Gcs]) -> None:
    _, gcs = sim_gcs
    t0 = time.monotonic()
    msgs = gcs.poll(3.2)
    assert msgs
    for m in msgs:
        hdr = m.get_header()
        assert (hdr.srcSystem, hdr.srcComponent) == (1, 1)
        assert m.get_msgbuf()[0] == 0xFD  # MAVLink 2
    hz = rates(gcs.received, t0 + 0.2, t0 + 3.2)
    assert 30 * 0.6 <= hz["LOCAL_POSITION_NED"] <= 30 * 1.4
    assert 0.6 <= hz["HEARTBEAT"] <= 1.7
    for name in ("ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS", "EXTENDED_SYS_STATE"):
        assert hz[name] > 2, name
    assert any(m.get_type() == "HOME_POSITION" for m in msgs) or gcs.command(512, 242) == 0
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (2, 12)  # MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4
    assert hb.base_mode & 1 and not hb.base_mode & 128
    assert hb.custom_mode == HOLD and hb.system_status == 3  # STANDBY
    st = next(m for m in msgs if m.get_type() == "SYS_STATUS")
    assert st.onboard_control_sensors_health & 0x10000000  # pre-arm check passed
    ext = next(m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE")
    assert ext.landed_state == 1
    gp = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert gp.lat == round(47.397742e7) and gp.relative_alt == 10_000


def test_every_command_is_acked_and_requests_answered(sim_gcs: tuple[SimProcess, Gcs]) -> None:
    _, gcs = sim_gcs
    assert gcs.command(512, 148) == ACCEPTED  # REQUEST_MESSAGE AUTOPILOT_VERSION
    gcs.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION")
    assert gcs.command(512, 242) == ACCEPTED  # HOME_POSITION
    home = gcs.wait_for(lambda m: m.get_type() == "HOME_POSITION")
    assert home.altitude == 488_000
    assert gcs.command(520, 1) == ACCEPTED  # REQUEST_AUTOPILOT_CAPABILITIES
    assert gcs.command(31010) == UNSUPPORTED  # an unknown command still gets its ACK
    assert gcs.command(512, 9999) == UNSUPPORTED
    assert gcs.command(20) == DENIED  # RTL: never
    assert gcs.command(400, float("nan")) == DENIED


def test_set_message_interval(sim_gcs: tuple[SimProcess, Gcs]) -> None:
    _, gcs = sim_gcs
    assert gcs.command(511, 32, 100_000) == ACCEPTED  # LOCAL_POSITION_NED at 10 Hz
    gcs.poll(0.3)
    t0 = time.monotonic()
    gcs.poll(2.0)
    assert 10 * 0.6 <= rates(gcs.received, t0, t0 + 2.0)["LOCAL_POSITION_NED"] <= 10 * 1.4
    assert gcs.command(510, 32) == ACCEPTED
    iv = gcs.wait_for(lambda m: m.get_type() == "MESSAGE_INTERVAL" and m.message_id == 32)
    assert iv.interval_us == 100_000
    assert gcs.command(511, 32, -1) == ACCEPTED  # disabled
    gcs.poll(0.3)
    assert not [m for m in gcs.poll(1.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert gcs.command(511, 32, 0) == ACCEPTED  # default again
    gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")
    assert gcs.command(511, 77, 1000) == UNSUPPORTED


def hb_mode(gcs: Gcs, custom: int, timeout: float = 3.0) -> Any:
    return gcs.wait_for(
        lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == custom, timeout
    )


def test_modes_arming_and_refusals(sim_gcs: tuple[SimProcess, Gcs]) -> None:
    _, gcs = sim_gcs
    assert set_mode_cmd(gcs, 6) == TEMP_REJECTED  # OFFBOARD without a stream
    gcs.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "refused" in str(m.text))
    assert set_mode_cmd(gcs, 4, 5) == DENIED  # AUTO.RTL
    assert set_mode_cmd(gcs, 1) == DENIED  # MANUAL
    assert gcs.command(176, 0.0, 3.0, 0.0) == DENIED  # no CUSTOM_MODE_ENABLED flag
    gcs.mark()
    gcs.send(gcs.mav.set_mode_encode(1, 1, POSCTL))  # SET_MODE message
    ack = gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == 176)
    assert ack.result == ACCEPTED
    hb_mode(gcs, POSCTL)
    assert gcs.command(400, 1) == ACCEPTED
    hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & 128)
    assert hb.system_status == 4  # ACTIVE
    for k in range(5):
        gcs.send(gcs.guard_setpoint(k * 100, 0.0, 0.0))
        time.sleep(0.02)
    assert set_mode_cmd(gcs, 6) == ACCEPTED
    hb_mode(gcs, OFFBOARD)
    assert gcs.command(400, 0) == DENIED  # disarm in the air
    assert set_mode_cmd(gcs, 4, 3) == ACCEPTED  # Hold
    hb_mode(gcs, HOLD)
    assert gcs.command(400, 0, 21196) == ACCEPTED  # forced disarm


def test_bad_setpoints_are_never_applied_and_do_not_keep_offboard_alive(
    sim_gcs: tuple[SimProcess, Gcs], tmp_path: Path
) -> None:
    sim, gcs = sim_gcs
    assert gcs.command(400, 1) == ACCEPTED
    for k in range(5):
        gcs.send(gcs.guard_setpoint(k * 100, 0.0, 0.0))
        time.sleep(0.02)
    assert set_mode_cmd(gcs, 6) == ACCEPTED
    nan = float("nan")
    bad = [
        gcs.guard_setpoint(0, 2.0, 2.0, frame=7),  # LOCAL_OFFSET_NED: not supported
        gcs.guard_setpoint(0, 2.0, 2.0, frame=0),  # GLOBAL
        gcs.guard_setpoint(0, nan, 2.0),  # NaN in a used field
        gcs.guard_setpoint(0, 2.0, float("inf")),
        gcs.guard_setpoint(0, 2.0, 2.0, target=(2, 1)),  # another vehicle
        gcs.guard_setpoint(0, 2.0, 2.0, target=(1, 55)),
        gcs.guard_setpoint(0, 2.0, 2.0, mask=3387 | 512),  # FORCE with acceleration
        gcs.guard_setpoint(0, 2.0, 2.0, mask=3387 & ~1 | 64),  # x position, y acceleration
    ]
    t_stop = time.monotonic()
    gcs.mark()
    while time.monotonic() - t_stop < 1.5:  # only bad setpoints from now on, at 20 Hz
        for msg in bad:
            gcs.send(msg)
        gcs.poll(0.05)
    hb_mode(gcs, HOLD, timeout=3.0)
    seen = [m for t, m in gcs.received if t >= t_stop and m.get_type() == "HEARTBEAT"]
    assert any(m.custom_mode == HOLD and m.system_status == 5 for m in seen)  # CRITICAL
    texts = [str(m.text) for t, m in gcs.received if t >= t_stop and m.get_type() == "STATUSTEXT"]
    assert any("Failsafe" in t for t in texts)
    assert sim.stop() == 0
    truth = [m for topic, _, m in read_messages(tmp_path / "truth.mcap") if topic == "/sim/truth"]
    assert max(abs(a) for m in truth for a in m["accel"]) < 1e-9  # nothing bad was ever applied
    assert "setpoint rejected" in sim.text()
    events = [m["text"] for topic, _, m in read_messages(tmp_path / "truth.mcap")
              if topic == "/sim/event"]
    assert any("not finite" in e for e in events) and any("frame 7" in e for e in events)
    assert any("Failsafe" in e for e in events)


def _malformed(rng: random.Random, gcs: Gcs) -> bytes:
    kind = rng.randrange(6)
    if kind == 0:
        return rng.randbytes(rng.randrange(1, 300))
    good = gcs.guard_setpoint(0, 2.0, 2.0).pack(gcs.mav)
    if kind == 1:
        return good[: rng.randrange(1, len(good))]  # truncated
    if kind == 2:
        b = bytearray(good)
        b[-1] ^= 0xFF  # bad CRC
        return bytes(b)
    if kind == 3:
        return b"\xfd\xff" + rng.randbytes(rng.randrange(0, 40))  # huge length, short body
    if kind == 4:
        return b"\xfd" + bytes([9, 0xFE]) + rng.randbytes(30)  # unknown incompat flags
    return struct.pack("<BBBBBBBHB", 0xFD, 5, 0, 0, 0, 1, 1, 76, 0) + rng.randbytes(7)


def test_flood_of_malformed_datagrams(sim_gcs: tuple[SimProcess, Gcs]) -> None:
    sim, gcs = sim_gcs
    rng = random.Random(1234)
    t0 = time.monotonic()
    for i in range(10_000):
        gcs.send_raw(_malformed(rng, gcs))
        if i % 500 == 0:
            gcs.poll(0.001)
    t1 = time.monotonic()
    gcs.poll(0.5)
    t2 = time.monotonic()
    gcs.poll(2.0)
    hz = rates(gcs.received, t2, t2 + 2.0)
    assert 30 * 0.6 <= hz["LOCAL_POSITION_NED"] <= 30 * 1.4
    assert sim.proc is not None and sim.proc.poll() is None  # still running
    assert gcs.command(512, 148) == ACCEPTED  # and still answering
    lps = [m for t, m in gcs.received if t >= t0 and m.get_type() == "LOCAL_POSITION_NED"]
    assert lps and lps[-1].time_boot_ms > 0
    assert sim.stop() == 0
    summary = next(line for line in sim.lines if "stopped at" in line)
    malformed = int(summary.split("malformed datagrams ")[1].split(";")[0])
    assert malformed > 5000, summary  # most were seen (the kernel may drop some) and counted
    assert t1 - t0 < 30
