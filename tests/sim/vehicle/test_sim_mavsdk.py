"""A real MAVSDK client (mavsdk 4.x, ``mavsdk.asyncio``) flies the sim over UDP: telemetry, arm,
offboard acceleration, the motion of the model, and the failsafe to Hold on stream loss."""

from __future__ import annotations

import asyncio
import itertools
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.simproc import Gcs, SimProcess

from guard.log.reader import read_messages

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

HOLD = (4 << 16) | (3 << 24)
A_CMD = (0.6, -0.4)
COM_OF_LOSS_T = 1.0


async def _finite_pv(tel: Any, timeout: float = 10.0) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pv = await tel.position_velocity_ned()
        if math.isfinite(pv.position.north_m):
            return pv
        await asyncio.sleep(0.05)
    raise AssertionError("no finite position telemetry")


async def _fly(port: int) -> dict[str, Any]:
    config = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    out: dict[str, Any] = {}
    async with mavsdk.Mavsdk(config) as drone:
        await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=15.0)
        assert system is not None
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        out["pv0"] = await _finite_pv(tel)
        await action.arm()
        await offboard.set_acceleration_ned(AccelerationNed(A_CMD[0], A_CMD[1], 0.0))
        await offboard.start()
        t_start = time.monotonic()
        await asyncio.sleep(2.0)
        out["pv1"] = await tel.position_velocity_ned()
        out["t_fly"] = time.monotonic() - t_start
        out["mode"] = FlightMode(int(await tel.flight_mode()))
    out["t_stop"] = time.monotonic()  # MAVSDK gone: its 20 Hz setpoint stream has stopped
    return out


def test_mavsdk_offboard_acceleration_and_failsafe(tmp_path: Path) -> None:
    truth = tmp_path / "t.mcap"
    sim = SimProcess("--truth", str(truth), "--com-of-loss-t", str(COM_OF_LOSS_T)).start()
    gcs = Gcs(sim.gcs, sim.address)
    try:
        result = asyncio.run(asyncio.wait_for(_fly(sim.companion), 60))
        hb = gcs.wait_for(  # the failsafe heartbeat: Hold, CRITICAL
            lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == HOLD
            and m.system_status == 5, 5.0
        )
        t_hold = next(t for t, m in gcs.received if m is hb)
        texts = [str(m.text) for _, m in gcs.received if m.get_type() == "STATUSTEXT"]
        time.sleep(1.0)
    finally:
        gcs.close()
        assert sim.stop() == 0

    assert result["mode"] is FlightMode.OFFBOARD  # MAVSDK decodes PX4's custom_mode
    pv0, pv1 = result["pv0"], result["pv1"]
    assert (pv0.velocity.north_m_s, pv0.velocity.east_m_s) == (0.0, 0.0)
    # The motion is the model's: v = a t along the commanded direction.
    v1 = np.array([pv1.velocity.north_m_s, pv1.velocity.east_m_s])
    assert v1[1] / v1[0] == pytest.approx(A_CMD[1] / A_CMD[0], rel=1e-3)
    assert np.linalg.norm(v1) == pytest.approx(np.hypot(*A_CMD) * result["t_fly"], rel=0.25)
    # Failsafe to Hold within COM_OF_LOSS_T of the stream stopping (generous slack for load).
    lag = t_hold - result["t_stop"]
    print(f"MAVSDK: Hold seen {lag:.2f} s after the setpoint stream stopped")
    assert 0.3 < lag < COM_OF_LOSS_T + 1.0, lag
    assert hb.system_status == 5 and any("Failsafe" in t for t in texts)

    rows = [m for topic, _, m in read_messages(truth) if topic == "/sim/truth"]
    flying = [r for r in rows if r["mode"] == "OFFBOARD" and r["armed"]]
    assert len(flying) > 150
    a32 = [float(np.float32(a)) for a in A_CMD]
    assert all(r["accel"] == a32 for r in flying[1:])  # exactly what MAVSDK sent
    for prev, cur in itertools.pairwise(flying[1:]):  # exact ZOH per physics step
        assert cur["x"][1] - prev["x"][1] == pytest.approx(a32[0] * 0.01, abs=1e-12)
        assert cur["x"][3] - prev["x"][3] == pytest.approx(a32[1] * 0.01, abs=1e-12)
    hold = [r for r in rows if r["failsafe"]]
    assert hold and hold[0]["mode"] == "AUTO.LOITER"
    speed = [math.hypot(r["x"][1], r["x"][3]) for r in hold]
    assert speed[-1] < 0.5 * speed[0]  # decelerating to rest
    assert all(abs(r["altitude"] - 10.0) < 0.2 for r in rows)
