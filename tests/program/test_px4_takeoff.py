"""``safesec guard --arm --takeoff-alt M`` against ``safesec sim --on-ground``:
real processes, real UDP MAVLink, real zenoh on loopback, the guard's MCAP and the sim's truth
read back. The guarded flight starts at engagement, on the state after the take-off."""

from __future__ import annotations

import re
import signal
import subprocess
import time

import numpy as np
from support.stack import CERT, ENV, PY, Stack, guard_log, truth_log

ALT = 3.0



def _in_x0(x: list[float]) -> bool:
    return any(b.contains(np.asarray(x)) for b in CERT.initial_set)


def test_takeoff_then_guarded_flight_then_land(stack: Stack) -> None:
    sim = stack.sim("--on-ground", "--initial-set", "secret", "--seed", "3", lockstep=False)
    stack.agent("tracker", "--seed", "3")
    code, err = stack.run_guard("--takeoff-alt", str(ALT), "--max-steps", "30", "--land", lockstep=False)
    assert code == 0, err
    assert "take-off: armed; MAV_CMD_NAV_TAKEOFF" in err
    assert re.search(r"take-off: in the air at [\d.]+ m above home after", err), err
    assert "--land: AUTO.LAND commanded" in err
    deadline = time.monotonic() + 30.0  # climb down ALT m at MPC_LAND_SPEED, then COM_DISARM_LAND
    time.sleep(ALT / 0.7 + 3.0)
    stack.stop(sim)
    assert time.monotonic() < deadline + 30.0
    _config, steps, events = guard_log(stack.log)
    truth = truth_log(stack.truth)
    modes = [m["mode"] for m in truth]
    # on the ground, disarmed; armed, AUTO.TAKEOFF, AUTO.LOITER at the altitude; OFFBOARD; AUTO.LAND
    assert truth[0]["altitude"] == 0.0 and not truth[0]["armed"]
    order: list[str] = []
    for mode in modes:
        if not order or order[-1] != mode:
            order.append(mode)
    assert order[:2] == ["AUTO.LOITER", "AUTO.TAKEOFF"], order
    assert "OFFBOARD" in order and order.index("OFFBOARD") > order.index("AUTO.TAKEOFF")
    assert order[-1] == "AUTO.LAND", order
    first_off = next(m for m in truth if m["mode"] == "OFFBOARD")
    assert abs(first_off["altitude"] - ALT) < 0.5
    # the guarded flight: engaged at x0 (in X0) measured after the take-off, 30 steps
    assert len(steps) == 30 and [s["k"] for s in steps] == list(range(30))
    assert _in_x0(steps[0]["x"])
    assert any("engaged" in e["text"] or "ENGAGED" in e["text"] for e in events)
    # after --land: touched down and disarmed itself
    assert truth[-1]["altitude"] == 0.0 and not truth[-1]["armed"], truth[-1]
    assert not any(m == "AUTO.RTL" for m in modes)


def test_a_vehicle_that_drifted_out_of_x0_during_takeoff_is_refused(stack: Stack) -> None:
    # a steady east wind pushes the climbing vehicle ~1 m east: outside X0 (|p_e| <= 0.3)
    sim = stack.sim("--on-ground", "--initial-set", "secret", "--seed", "4", "--wind", "0,1.0", lockstep=False)
    code, err = stack.run_guard("--takeoff-alt", str(ALT), "--max-steps", "10", lockstep=False)
    time.sleep(0.5)
    stack.stop(sim)
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if "initial state refused" in ln]
    assert len(lines) == 1 and "after take-off (the vehicle holds)" in lines[0], err
    truth = truth_log(stack.truth)
    assert not any(m["mode"] == "OFFBOARD" for m in truth)  # never handed to the guard
    assert truth[-1]["mode"] == "AUTO.LOITER" and truth[-1]["armed"] and truth[-1]["altitude"] > ALT - 0.5
    assert not _in_x0(truth[-1]["x"])


def test_takeoff_alt_needs_arm_and_real_time() -> None:
    bad = (["--takeoff-alt", "3"], ["--takeoff-alt", "3", "--arm", "--lockstep"], ["--takeoff-alt", "-1", "--arm"])
    for extra in bad:
        out = subprocess.run(
            [*PY, "guard", "--insecure", "--vehicle", "udpin:127.0.0.1:9", *extra],
            env=ENV, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert out.returncode == 2
        assert len(out.stderr.strip().splitlines()) == 1 and "takeoff-alt" in out.stderr, out.stderr


def test_ctrl_c_during_the_takeoff_commands_hold(stack: Stack) -> None:
    sim = stack.sim("--on-ground", "--initial-set", "secret", "--seed", "5", lockstep=False)
    guard = stack.guard("--takeoff-alt", "30", lockstep=False)
    assert guard.stderr is not None
    seen: list[str] = []
    for raw in guard.stderr:
        seen.append(raw.decode(errors="replace").rstrip())
        if "landed_state TAKEOFF" in seen[-1]:
            break
    guard.send_signal(signal.SIGINT)
    _, rest = guard.communicate(timeout=30)
    err = "\n".join(seen) + "\n" + rest.decode(errors="replace")
    assert guard.returncode == 2, err
    assert "take-off interrupted (SIGINT); Hold (AUTO.LOITER) commanded (MAV_RESULT 0)" in err
    time.sleep(0.5)
    stack.stop(sim)
    last = truth_log(stack.truth)[-1]
    assert last["mode"] == "AUTO.LOITER" and last["armed"] and 0.0 < last["altitude"] < 30.0 - 1.0


def test_takeoff_with_the_ekf_origin_above_home_reaches_the_height_above_home(stack: Stack) -> None:
    # The EKF origin lies 2 m above home: LOCAL_POSITION_NED z at 3 m above home is -1. The take-off
    # compares HOME_POSITION z - z with 3 m (like with like), so it hands over at 3 m above home.
    sim = stack.sim("--on-ground", "--initial-set", "secret", "--seed", "3", "--origin-above-home", "2",
                    lockstep=False)
    stack.agent("tracker", "--seed", "3")
    code, err = stack.run_guard("--takeoff-alt", str(ALT), "--max-steps", "10", lockstep=False)
    assert code == 0, err
    found = re.search(r"take-off: in the air at ([\d.]+) m above home after", err)
    assert found is not None and abs(float(found.group(1)) - ALT) <= 0.3, err  # ALT_TOL, above home
    stack.stop(sim)
    truth = truth_log(stack.truth)
    first_off = next(m for m in truth if m["mode"] == "OFFBOARD")
    assert abs(first_off["altitude"] - ALT) < 0.5  # the truth's altitude is above home
