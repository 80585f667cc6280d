"""Exact-arrival application: a setpoint takes effect at its arrival instant, inside a physics
step, and the state at the following ticks is the analytic piecewise-constant-acceleration one.

Pure core tests with made-up arrival instants, plus one real-UDP test against ``safesec sim``
in real time: the truth log's per-tick state, the reported application time_boot_ms and the
arrival instant agree (the switch instant is recovered from the truth, not from a clock)."""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from support.simproc import SimProcess

from guard.log.reader import read_messages
from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import Disturbances, DynamicsConfig, PhysicsState, saturate_tilt
from sim.vehicle.modes import Mode
from sim.vehicle.setpoints import MASK_GUARD, Setpoint, parse_setpoint

H = 0.01


def guard_sp(t_ms: int, a_n: float, a_e: float) -> Setpoint:
    msg = SimpleNamespace(
        time_boot_ms=t_ms, target_system=1, target_component=1, coordinate_frame=1,
        type_mask=MASK_GUARD, x=0.0, y=0.0, z=-10.0, vx=0.0, vy=0.0, vz=0.0, afx=a_n, afy=a_e,
        afz=0.0, yaw=0.0, yaw_rate=0.0,
    )
    sp = parse_setpoint(msg, sysid=1, compid=1)
    assert isinstance(sp, Setpoint)
    return sp


def flying(x0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
           a0: tuple[float, float] = (0.0, 0.0), **dyn: Any) -> VehicleCore:
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=x0, z=-10.0),
                                  dynamics=DynamicsConfig(**dyn)))
    core.receive_setpoint(guard_sp(0, *a0))
    core.arm(True)
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.drain_applied()
    return core


def analytic(x0: tuple[float, ...], pieces: list[tuple[float, tuple[float, float]]]) -> np.ndarray:
    """Exact solution of p'' = u for piecewise-constant u: pieces of (duration, (a_n, a_e))."""
    p_n, v_n, p_e, v_e = x0
    for d, (an, ae) in pieces:
        p_n, v_n = p_n + d * v_n + 0.5 * d * d * an, v_n + d * an
        p_e, v_e = p_e + d * v_e + 0.5 * d * d * ae, v_e + d * ae
    return np.array([p_n, v_n, p_e, v_e])


def test_mid_tick_setpoint_gives_the_analytic_state_at_the_next_ticks() -> None:
    x0 = (0.3, -0.2, 0.1, 0.4)
    a0, a1 = (0.5, -0.25), (-1.5, 2.0)
    core = flying(x0, a0)
    for _ in range(5):
        core.step()
    tau = 0.05 + 0.0037  # arrives 3.7 ms into the tick [0.05, 0.06)
    assert core.receive_setpoint(guard_sp(50, *a1), at=tau)
    assert core.setpoint is not None and core.setpoint.n.acc == a0[0]  # not yet: pending
    for k in range(1, 4):
        core.step()
        want = analytic(x0, [(tau, a0), (0.05 + k * H - tau, a1)])
        assert np.allclose(core.state.vector(), want, rtol=0, atol=1e-12), k
    applied = core.drain_applied()
    assert [a.t for a in applied] == [tau] and applied[0].setpoint.n.acc == a1[0]
    assert core.setpoint_t == tau and core.last_setpoint_t == tau


def test_several_switches_in_one_step_and_one_in_the_past() -> None:
    core = flying()
    core.step()  # t = 0.01
    cmds = [(0.0120, (1.0, 0.0)), (0.0151, (0.0, -2.0)), (0.0188, (3.0, 3.0))]
    for tau, a in cmds:
        core.receive_setpoint(guard_sp(10, *a), at=tau)
    core.step()  # t = 0.02: three pieces after the initial zero piece
    want = analytic((0.0, 0.0, 0.0, 0.0), [(0.012, (0.0, 0.0)), (0.0031, (1.0, 0.0)),
                                          (0.0037, (0.0, -2.0)), (0.0012, (3.0, 3.0))])
    assert np.allclose(core.state.vector(), want, rtol=0, atol=1e-12)
    assert [a.t for a in core.drain_applied()] == [t for t, _ in cmds]
    core.receive_setpoint(guard_sp(10, 0.0, 0.0), at=0.001)  # in the past: applies now
    assert core.drain_applied()[0].t == pytest.approx(0.02)


def test_tilt_saturation_applies_per_piece() -> None:
    limit = 2.0
    core = flying(accel_limit=limit)
    big = (3.0, 4.0)  # norm 5 -> scaled to norm 2 along the same direction
    core.receive_setpoint(guard_sp(0, *big), at=0.0042)
    core.step()
    sat = saturate_tilt(*big, limit)
    want = analytic((0.0, 0.0, 0.0, 0.0), [(0.0042, (0.0, 0.0)), (H - 0.0042, sat)])
    assert np.allclose(core.state.vector(), want, rtol=0, atol=1e-12)
    assert math.hypot(*core.state.a_applied) == pytest.approx(limit)


def test_actuator_lag_is_consistent_across_a_split() -> None:
    """The lag state after the pieces equals an unsplit step's: 1 - e^-s/tau e^-(h-s)/tau."""
    tau_a = 0.05
    split = flying(disturbances=Disturbances(actuator_tau=tau_a))
    plain = flying(disturbances=Disturbances(actuator_tau=tau_a))
    split.receive_setpoint(guard_sp(0, 1.0, -1.0), at=1e-12)  # switch right at the start
    plain.receive_setpoint(guard_sp(0, 1.0, -1.0))
    split.step()
    plain.step()
    assert split.state.a_applied == pytest.approx(plain.state.a_applied, abs=1e-9)
    # With a real mid-step switch the lag moves over the first piece towards the old command.
    core = flying(disturbances=Disturbances(actuator_tau=tau_a))
    core.receive_setpoint(guard_sp(0, 1.0, 0.0), at=0.004)
    core.step()
    k = 1.0 - math.exp(-(H - 0.004) / tau_a)
    assert core.state.a_applied[0] == pytest.approx(k * 1.0, abs=1e-15)


def test_gust_sequence_does_not_depend_on_splits() -> None:
    dist = Disturbances(gust_sigma=0.5, seed=7)
    a, b = flying(disturbances=dist), flying(disturbances=dist)
    for k in range(10):
        a.receive_setpoint(guard_sp(k * 10, 0.1 * k, 0.0), at=k * H + 0.0033)
        b.receive_setpoint(guard_sp(k * 10, 0.1 * k, 0.0))
        a.step()
        b.step()
        assert a.state.gust == b.state.gust


def test_without_switches_the_step_is_unchanged_and_runs_are_deterministic() -> None:
    def run() -> list[tuple[float, ...]]:
        core = flying((0.1, 0.2, 0.3, 0.4), (0.7, -0.3))
        out: list[tuple[float, ...]] = []
        for k in range(30):
            if k % 7 == 3:
                core.receive_setpoint(guard_sp(k * 10, -0.2 * k, 0.05 * k), at=k * H + 0.0061)
            core.step()
            out.append(core.state.x)
        return out

    assert run() == run()
    core = flying((0.1, 0.2, 0.3, 0.4), (0.7, -0.3))
    core.step()
    assert core.state.x[1] == 0.2 + 0.01 * 0.7  # the plain exact-ZOH step, bit for bit


# ---------------------------------------------------------------------- real UDP, real time
def test_real_time_sim_reports_the_instant_each_setpoint_took_effect(tmp_path: Path) -> None:
    truth = tmp_path / "truth.mcap"
    with SimProcess("--truth", str(truth)) as sim:
        applied = _fly_switches(sim)
    _check_switches(applied, truth)


def _fly_switches(sim: SimProcess) -> list[Any]:
    m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim.bind}", source_system=255,
                                   source_component=190)
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.companion}")
    try:
        assert rx.wait_heartbeat(timeout=10) is not None
        cmds = [(0.4, -0.2), (-0.6, 0.5), (0.3, 0.3), (0.0, -0.4), (0.2, 0.1)]

        def send(a: tuple[float, float]) -> None:
            m.mav.set_position_target_local_ned_send(
                0, 1, 1, 1, MASK_GUARD, 0, 0, -10.0, 0, 0, 0, a[0], a[1], 0, 0, 0)

        send(cmds[0])
        m.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        m.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + 15
        seen: dict[int, Any] = {}
        i = 0
        while time.monotonic() < deadline and len(seen) < len(cmds) + 1:
            send(cmds[min(i, len(cmds) - 1)])
            i += 1
            end = time.monotonic() + 0.137  # off the 10 ms grid on purpose
            while time.monotonic() < end:
                msg = rx.recv_match(type="POSITION_TARGET_LOCAL_NED", blocking=True, timeout=0.02)
                if msg is not None and msg.type_mask == MASK_GUARD:
                    seen.setdefault(msg.time_boot_ms, msg)
        applied = sorted(seen.values(), key=lambda x: x.time_boot_ms)
    finally:
        m.close()
        rx.close()
    return applied


def _check_switches(applied: list[Any], truth: Path) -> None:
    """Recover each switch instant from the truth (v+ = v + s a0 + (h - s) a1) and compare it
    with the reported time_boot_ms (nearest ms)."""
    assert len(applied) >= 4
    rows = [r for topic, _, r in read_messages(truth) if topic == "/sim/truth"]
    by_step = {r["step"]: r for r in rows}
    checked = 0
    for prev, cur in itertools.pairwise(applied):
        a0 = np.array([prev.afx, prev.afy], dtype=np.float32).astype(float)
        a1 = np.array([cur.afx, cur.afy], dtype=np.float32).astype(float)
        if abs(a1[0] - a0[0]) < 0.1:
            continue
        t_ms = cur.time_boot_ms
        j = int(t_ms // 10)  # the step [j h, (j+1) h) contains the switch (up to rounding)
        found = False
        for step in (j, j - 1, j + 1):  # rounding to ms may put t_ms on a neighbouring tick
            r0, r1 = by_step.get(step), by_step.get(step + 1)
            if r0 is None or r1 is None or r0["mode"] != "OFFBOARD":
                continue
            dv = r1["x"][1] - r0["x"][1]
            s = (dv - H * a1[0]) / (a0[0] - a1[0])  # v+ = v + s a0 + (h - s) a1
            if -1e-9 <= s <= H + 1e-9:
                t_switch = step * H + s
                assert abs(t_switch * 1000 - t_ms) <= 0.5 + 1e-6, (t_switch, t_ms)
                # the east axis agrees with the same switch instant
                dve = r1["x"][3] - r0["x"][3]
                assert dve == pytest.approx(s * a0[1] + (H - s) * a1[1], abs=1e-9)
                found = True
                break
        assert found, t_ms
        checked += 1
    assert checked >= 2


def test_failsafe_counts_only_setpoints_received_by_the_tick() -> None:
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=-10.0),
                                  com_of_loss_t=0.1))
    core.receive_setpoint(guard_sp(0, 0.2, 0.0))
    core.arm(True)
    assert core.request_mode(Mode.OFFBOARD).accepted
    for _ in range(11):
        core.step()
    assert core.mode is Mode.OFFBOARD and core.t == pytest.approx(0.11)
    # Arrives 3.5 ms after the tick t_j = 0.11 at which the stream is 0.11 s > 0.1 s old: the
    # failsafe fires at t_j; the late setpoint is stored at its instant, not flown.
    core.receive_setpoint(guard_sp(110, 1.0, 0.0), at=0.1135)
    assert core.offboard_alive()  # a mode request would see it
    core.step()
    assert core.mode is Mode.AUTO_LOITER and core.failsafe
    assert core.hold_t == pytest.approx(0.11)
    assert [a.t for a in core.drain_applied()][-1] == 0.1135


def test_offboard_entered_on_a_pending_setpoint_does_not_trip_the_failsafe() -> None:
    """Real time: the mode request is handled at tick t after a setpoint that arrived at
    tau in (t, t + h); the entry is justified by it, so no failsafe on that tick."""
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=-10.0)))
    for _ in range(100):
        core.step()
    core.receive_setpoint(guard_sp(1000, 1.0, 0.0), at=1.0043)
    core.arm(True)
    assert core.request_mode(Mode.OFFBOARD).accepted
    for _ in range(5):
        core.step()
        assert core.mode is Mode.OFFBOARD and not core.failsafe
        core.receive_setpoint(guard_sp(1000, 1.0, 0.0), at=core.t + 0.004)
    assert core.state.x[1] == pytest.approx(1.0 * (0.05 - 0.0043), abs=1e-12)


def test_apply_at_tick_flag() -> None:
    import argparse

    from sim.vehicle.cli import build_config, configure

    parser = argparse.ArgumentParser()
    configure(parser)
    assert build_config(parser.parse_args([])).exact_arrival is True
    assert build_config(parser.parse_args(["--apply-at-tick"])).exact_arrival is False
