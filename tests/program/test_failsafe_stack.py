"""The failsafe audit end to end: a sim with PX4's factory failsafes (--px4-defaults: COM_OBL_RC_ACT 0,
NAV_RCL_ACT 2, no RC) makes the guard refuse to engage; with --set-failsafes it sets them, engages,
and a kill -9 of the guard ends in Hold, not Return (the sim's failsafe event says which)."""

from __future__ import annotations

import signal
import time

from support.stack import Stack, guard_log, wait_steps

from guard.log.reader import read_messages


def test_factory_failsafes_refuse_engagement(stack: Stack) -> None:
    stack.sim("--initial-set", "secret", "--px4-defaults")
    rc, err = stack.run_guard("--max-steps", "5", "--wait-ai", "0", timeout=60)
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if "refusing to engage" in ln]
    assert len(lines) == 1, err
    line = lines[0]
    assert "COM_OBL_RC_ACT = 0 (Position)" in line and "NAV_RCL_ACT = 2 (Return)" in line, line
    assert "COM_POS_LOW_ACT = 3 (Return)" in line and "--set-failsafes" in line, line


def test_set_failsafes_engages_and_a_guard_kill_ends_in_hold(stack: Stack) -> None:
    sim = stack.sim("--initial-set", "secret", "--seed", "4", "--px4-defaults", "--no-rc", lockstep=False)
    stack.agent("adversarial", "--seed", "4")
    guard = stack.guard("--set-failsafes", "--offboard-loss-timeout", "0.3", lockstep=False)
    assert wait_steps(stack.log, 30, timeout=60), "the guard did not fly 30 steps"
    stack.stop(guard, signal.SIGKILL)
    time.sleep(1.5)  # the sim (real time) runs out the 0.3 s loss timeout and enters the failsafe
    stack.stop(sim)
    config, steps, _ = guard_log(stack.log)
    fs = config["supervisor"]["failsafes"]
    assert fs["read"]["COM_OBL_RC_ACT"] == 0 and fs["read"]["NAV_RCL_ACT"] == 2
    assert fs["final"]["COM_OBL_RC_ACT"] == 5 and fs["final"]["NAV_RCL_ACT"] == 1
    assert fs["final"]["COM_POS_LOW_ACT"] == 2 and fs["consent"] is True
    assert len(steps) >= 30
    events = [m["text"] for topic, _t, m in read_messages(stack.truth) if topic == "/sim/event"]
    failsafes = [t for t in events if t.startswith("Failsafe:")]
    assert failsafes == ["Failsafe: offboard signal lost, switching to Hold"], events
    assert not any("Return" in t for t in events)
