"""Lockstep over real UDP: time advances only with the next period's setpoint; deterministic."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from support.simproc import Gcs, SimProcess, set_mode_cmd

from guard.log.reader import read_messages
from sim.vehicle.dynamics import zoh_matrices

X0 = (0.1, 0.2, -0.1, 0.3)
PERIODS = 150


def inputs(k: int) -> tuple[float, float]:
    """u(k), rounded to float32 as SET_POSITION_TARGET_LOCAL_NED carries it."""
    return (float(np.float32(1.5 * np.sin(0.05 * k))), float(np.float32(-np.cos(0.08 * k))))


def next_lpos(gcs: Gcs, t_ms: int, timeout: float = 5.0) -> Any:
    return gcs.wait_for(
        lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms == t_ms, timeout
    )


def fly(tmp: Path, name: str) -> tuple[list[Any], list[dict[str, Any]], float, Gcs | None]:
    truth = tmp / f"{name}.mcap"
    sim = SimProcess("--lockstep", "--initial-state", ",".join(map(str, X0)),
                     "--truth", str(truth)).start()
    gcs = Gcs(sim.companion, sim.address, sysid=1, compid=191)
    try:
        first = next_lpos(gcs, 0)  # the 1 Hz wall-clock beacon tells the client T = 0
        assert (first.x, first.vx) == (np.float32(X0[0]), np.float32(X0[1]))
        # A setpoint stamped >= T advances one period (the vehicle is held while disarmed).
        gcs.mark()
        gcs.send(gcs.guard_setpoint(0, 0.0, 0.0))
        next_lpos(gcs, 100)
        assert gcs.command(400, 1) == 0
        assert set_mode_cmd(gcs, 6) == 0  # stream alive in simulated time
        # An *older* stamp replaces the setpoint but does not advance time.
        gcs.mark()
        gcs.send(gcs.guard_setpoint(50, 0.0, 0.0))
        gcs.poll(0.3)
        assert not [m for _, m in gcs.received[gcs.cursor:]
                    if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > 100]
        states = []
        t_ms = 100
        start = time.monotonic()
        for k in range(PERIODS):
            a_n, a_e = inputs(k)
            gcs.mark()
            gcs.send(gcs.guard_setpoint(t_ms, a_n, a_e))
            t_ms += 100
            states.append(next_lpos(gcs, t_ms))
        elapsed = time.monotonic() - start
    finally:
        gcs.close()
        assert sim.stop() == 0
    records = [m for topic, _, m in read_messages(truth) if topic == "/sim/truth"]
    return states, records, elapsed, None


def test_lockstep_flight_is_the_model_and_deterministic(tmp_path: Path) -> None:
    states, truth, elapsed, _ = fly(tmp_path, "a")
    A, B = zoh_matrices(0.1)
    x = np.array(X0)
    for k, m in enumerate(states):
        x = A @ x + B @ np.array(inputs(k))
        got = np.array([m.x, m.vx, m.y, m.vy], dtype=float)
        np.testing.assert_allclose(got, x, rtol=1e-6, atol=1e-5)  # float32 on the wire
    # The truth log: every physics step, exact model at every period boundary.
    by_step = {r["step"]: r for r in truth}
    assert sorted(by_step) == list(range(10 * (PERIODS + 1) + 1))
    x = np.array(X0)
    for k in range(PERIODS):
        x = A @ x + B @ np.array(inputs(k))
        np.testing.assert_allclose(by_step[10 * (k + 2)]["x"], x, rtol=0, atol=1e-9)
    assert all(r["mode"] == "OFFBOARD" for r in truth[-10 * PERIODS:])
    periods_per_s = PERIODS / elapsed
    print(f"lockstep: {periods_per_s:.0f} periods/s = {10 * periods_per_s:.0f} physics steps/s")
    assert periods_per_s > 20  # far faster than real time (10 periods/s) even on a loaded box

    states2, truth2, _, _ = fly(tmp_path, "b")
    assert truth2 == truth  # bit-for-bit the same flight
    assert [(m.x, m.y, m.vx, m.vy, m.time_boot_ms) for m in states2] == [
        (m.x, m.y, m.vx, m.vy, m.time_boot_ms) for m in states
    ]
