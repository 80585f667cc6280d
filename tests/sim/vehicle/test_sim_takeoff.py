"""Take-off from the ground and the GCS view of a flight (item 3, GPS_RAW_INT and
VFR_HUD): the core's take-off rules, then ``safesec sim --on-ground`` flown by a raw GCS socket
(arm, MAV_CMD_NAV_TAKEOFF, OFFBOARD, AUTO.LAND) whose received frames are written as a tlog and
read back by pymavlink's own tools (``mavsummarize.py``, ``mavtogpx.py`` from the venv)."""

from __future__ import annotations

import math
import re
import shutil
import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from support.simproc import Gcs, SimProcess

from sim.vehicle.core import LANDED_IN_AIR, LANDED_ON_GROUND, LANDED_TAKEOFF, CoreConfig, VehicleCore
from sim.vehicle.dynamics import PhysicsState
from sim.vehicle.modes import MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, Mode

HOME_ALT = 488.0  # the sim's default home altitude AMSL (PX4 SITL's)
BIN = Path(sys.executable).parent


def ground_core(**kw: Any) -> VehicleCore:
    return VehicleCore(CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=0.0, on_ground=True), **kw))


def run_until(core: VehicleCore, pred: Any, seconds: float) -> bool:
    for _ in range(round(seconds * core.rate)):
        core.step()
        if pred(core):
            return True
    return False


def test_takeoff_is_refused_disarmed_and_on_ground_nothing_moves() -> None:
    core = ground_core()
    assert core.landed_state == LANDED_ON_GROUND
    assert core.takeoff(-5.0)[0] == MAV_RESULT_DENIED
    core.arm(True)
    for _ in range(200):  # armed in Hold on the ground: it stays there
        core.step()
    assert core.state.on_ground and core.state.z == 0.0 and core.armed
    assert core.takeoff(0.0)[0] == MAV_RESULT_DENIED  # not above the vehicle


def test_takeoff_climbs_then_loiters_at_the_altitude_and_lands_and_disarms() -> None:
    core = ground_core()
    core.arm(True)
    assert core.takeoff(-4.0)[0] == MAV_RESULT_ACCEPTED
    assert core.mode is Mode.AUTO_TAKEOFF and core.landed_state == LANDED_ON_GROUND
    spool = core.config.com_spoolup_time  # PX4's TakeoffHandling: no lift-off while spooling up
    assert not run_until(core, lambda c: not c.state.on_ground, spool - 0.02)
    assert run_until(core, lambda c: c.landed_state == LANDED_TAKEOFF, 1.0)
    peak = 0.0
    assert run_until(core, lambda c: c.mode is Mode.AUTO_LOITER, 10.0)
    assert abs(core.state.z + 4.0) <= core.config.alt_accept and core.landed_state == LANDED_IN_AIR
    for _ in range(1000):  # Hold at the take-off altitude, not where the take-off ended
        core.step()
        peak = max(peak, -core.state.vz)
    assert abs(core.state.z + 4.0) < 0.05 and peak <= core.config.controller.tko_speed + 1e-9
    core.request_mode(Mode.AUTO_LAND)
    assert run_until(core, lambda c: c.state.on_ground, 15.0)
    assert core.armed  # COM_DISARM_LAND (2 s) after touchdown, not at once
    assert run_until(core, lambda c: not c.armed, core.config.auto_disarm_after_land + 0.1)


def test_a_touchdown_in_hold_disarms_too_but_not_a_takeoff_on_the_ground() -> None:
    core = ground_core(auto_disarm_after_land=0.5)
    core.arm(True)
    core.takeoff(-3.0)
    for _ in range(300):  # lifts off
        core.step()
    assert core.armed and not core.state.on_ground
    core.hold = replace(core.hold, z=1.0) if core.hold else None  # Hold target below ground
    core.mode = Mode.AUTO_LOITER
    assert run_until(core, lambda c: not c.armed, 20.0)


def _command(gcs: Gcs, cmd: int, *p: float) -> int:
    return gcs.command(cmd, *p)


def _position_sp(gcs: Gcs, n: float, e: float, z: float) -> Any:
    mask = 0b110111111000  # position only
    return gcs.mav.set_position_target_local_ned_encode(
        0, 1, 1, 1, mask, n, e, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    )


def _tool(name: str, *args: str, cwd: Path) -> str:
    exe = BIN / name
    if not exe.exists():
        found = shutil.which(name)
        if found is None:
            pytest.fail(f"{name} is not installed next to {sys.executable}")
        exe = Path(found)
    out = subprocess.run([sys.executable, str(exe), *args], cwd=cwd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout + out.stderr


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_on_ground_takeoff_flight_landing_seen_by_pymavlink_tools(tmp_path: Path) -> None:
    sim = SimProcess("--on-ground").start()
    gcs = Gcs(sim.gcs, sim.address)
    tlog = tmp_path / "flight.tlog"
    raw_recv = gcs.recv_once

    with tlog.open("wb") as out:

        def recording(timeout: float) -> list[Any]:  # the tlog format: 8-byte big-endian us, frame
            msgs = raw_recv(timeout)
            for m in msgs:
                out.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(m.get_msgbuf()))
            return msgs

        gcs.recv_once = recording
        try:
            gcs.heartbeat()
            ess = gcs.wait_for(lambda m: m.get_type() == "EXTENDED_SYS_STATE")
            assert ess.landed_state == LANDED_ON_GROUND
            lp = gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")
            assert lp.z == 0.0
            assert _command(gcs, 22, 0, 0, 0, math.nan, math.nan, math.nan, HOME_ALT + 5) == MAV_RESULT_DENIED
            assert _command(gcs, 400, 1) == MAV_RESULT_ACCEPTED
            assert _command(gcs, 22, 0, 0, 0, math.nan, math.nan, math.nan, HOME_ALT + 5) == MAV_RESULT_ACCEPTED
            gcs.wait_for(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == LANDED_TAKEOFF, 5)
            gcs.wait_for(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == LANDED_IN_AIR, 15)
            hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 3)
            assert hb.custom_mode == Mode.AUTO_LOITER.custom_mode
            lp = gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 2)
            assert abs(lp.z + 5.0) <= 0.8
            for _ in range(10):  # PX4 wants a live stream before OFFBOARD
                gcs.send(_position_sp(gcs, 20.0, 0.0, -5.0))
                gcs.poll(0.05)
            assert _command(gcs, 176, 1, 6, 0) == MAV_RESULT_ACCEPTED
            end = time.monotonic() + 8.0
            while time.monotonic() < end:
                gcs.send(_position_sp(gcs, 20.0, 0.0, -5.0))
                gcs.poll(0.1)
            assert _command(gcs, 21) == MAV_RESULT_ACCEPTED
            gcs.wait_for(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == LANDED_ON_GROUND, 20)
            gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and not m.base_mode & 128, 5)
        finally:
            gcs.close()
            sim.stop()
    kinds = {m.get_type() for _, m in gcs.received}
    assert {"GPS_RAW_INT", "VFR_HUD"} <= kinds
    north = max(m.x for _, m in gcs.received if m.get_type() == "LOCAL_POSITION_NED")
    assert north > 10.0

    # the tlog reads back with pymavlink's own reader ...
    log = mavutil.mavlink_connection(str(tlog))
    gps = []
    while (m := log.recv_match(type="GPS_RAW_INT")) is not None:
        gps.append(m)
    assert gps and all(g.fix_type >= 3 for g in gps)
    # ... and its tools report the flight: the distance flown, and a track at the flown altitude
    summary = _tool("mavsummarize.py", str(tlog), cwd=tmp_path)
    dist = re.search(r"Total distance\s*:\s*([\d.]+)m", summary)
    assert dist is not None, summary
    assert abs(float(dist.group(1)) - north) < 0.25 * north, summary
    assert "Num Flights : 1" in summary or "Num Flights: 1" in summary, summary
    _tool("mavtogpx.py", str(tlog), cwd=tmp_path)
    gpx = (tmp_path / "flight.tlog.gpx").read_text()
    eles = [float(e) for e in re.findall(r"<ele>([-\d.]+)</ele>", gpx)]
    assert eles and abs(max(eles) - (HOME_ALT + 5.0)) < 1.0 and min(eles) == pytest.approx(HOME_ALT, abs=0.05)
