"""The guard as a process, for real: ``safesec sim`` (UDP MAVLink 2), ``safesec guard`` and
``safesec agent`` (zenoh peers on loopback, multicast scouting off), MCAP logs read back.

Every test gets fresh ports. Processes are started and stopped by their own pids only. Timing is
never asserted tightly: the machine is shared (2 cores), so only orderings and generous bounds
that a correct implementation meets under load are checked.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.stack import CERT, ENV, PY, Stack, guard_log, truth_log, wait_steps

from guard import Supervisor
from guard.log.reader import MCAP_MAGIC
from guard.vehicle.deadman_setup import deadman_from_info


def assert_truth_safe(truth: list[dict[str, Any]]) -> None:
    assert truth, "no truth recorded"
    X = np.array([m["x"] for m in truth])
    assert np.all(np.abs(X[:, [0, 2]]) <= 100.0), "truth left |p| <= 100"
    assert np.all(np.abs(X[:, [1, 3]]) <= 3.0), "truth left |v| <= 3"
    assert np.all(CERT.H @ X.T <= 1.0)


def assert_no_invalid_accepted(steps: list[dict[str, Any]]) -> None:
    lo, hi = CERT.input_box.lower, CERT.input_box.upper
    for rec in steps:
        if rec["verdict"] == "accepted":
            u = np.array(rec["u_ai"], dtype=float)
            assert rec["ai"] == "ok" and u.shape == (2,) and np.all(np.isfinite(u))
            assert np.all(u >= lo) and np.all(u <= hi) and rec["u"] == rec["u_ai"]
            assert rec["source"] == "measured"


def replay_in_process(config: dict[str, Any], steps: list[dict[str, Any]]) -> None:
    """The guard's decisions equal the in-process Supervisor's on the same states and inputs."""
    sup_info = config["supervisor"]
    sup = Supervisor(CERT, config["options"]["witness_policy"],
                     c1_check=sup_info["c1_check"], c2_check=sup_info["c2_check"],
                     deadman=deadman_from_info(CERT, sup_info.get("deadman")))  # fmt: skip
    sup.reset(np.array(steps[0]["x"]))
    for rec in steps:
        assert np.allclose(rec["xhat"], sup.xhat, rtol=0, atol=1e-12), rec["k"]
        d = sup.step(np.array(rec["x"]), rec["u_ai"])
        assert d.verdict == rec["verdict"], rec["k"]
        assert np.allclose(d.u, rec["u"], rtol=0, atol=1e-12), rec["k"]
        assert np.allclose(d.uhat, rec["uhat"], rtol=0, atol=1e-12), rec["k"]


# --------------------------------------------------------------------------- lockstep end-to-end


def test_lockstep_end_to_end_tracker(stack: Stack) -> None:
    sim = stack.sim("--initial-set", "secret", "--seed", "4")
    stack.agent("tracker", "--seed", "4")
    rc, err = stack.run_guard("--max-steps", "400")
    assert rc == 0, err
    stack.stop(sim)
    config, steps, events = guard_log(stack.log)
    assert config["sha256"] == CERT.sha256 and config["certificate"]["name"] == CERT.name
    assert config["options"]["lockstep"] is True
    assert [s["k"] for s in steps] == list(range(400))
    verdicts = {s["verdict"] for s in steps}
    assert "accepted" in verdicts and verdicts & {"rejected_safety", "rejected_security"}
    late = [(s["k"], s["ai"]) for s in steps if s["ai"] != "ok"]
    assert len(late) <= 4, f"the tracker answers (nearly) every step in lockstep: {late}"
    assert all(s["guarantee"] for s in steps)
    replay_in_process(config, steps)
    # Lockstep: the vehicle *is* the model, up to LOCAL_POSITION_NED's float32 rounding.
    for a, b in itertools.pairwise(steps):
        pred = CERT.A @ np.array(a["x"]) + CERT.B @ np.array(a["u"])
        assert np.allclose(b["x"], pred, rtol=1e-6, atol=1e-5), a["k"]
        assert b["time_boot_ms"] == a["time_boot_ms"] + 100
    truth = truth_log(stack.truth)
    assert_truth_safe(truth)
    assert not any(m["mode"] == "AUTO.RTL" for m in truth)
    # In lockstep the sim's clock stops with the last setpoint, so the Hold shows in the ACK.
    assert any("Hold (AUTO.LOITER) commanded" in e["text"] and "MAV_RESULT 0" in e["text"]
               for e in events)  # fmt: skip


def test_sigterm_holds_finishes_the_log_and_answers_status(stack: Stack) -> None:
    from guard.ai.session import open_session

    stack.sim("--initial-set", "secret", "--seed", "1")
    stack.agent("random", "--seed", "1")
    guard = stack.guard()
    ai = open_session([], [stack.zenoh])
    try:
        status: dict[str, Any] = {}
        end = time.monotonic() + 60
        while time.monotonic() < end and status.get("step", 0) < 50:
            for reply in ai.get("safesec/uav1/guard/status", timeout=2.0):
                if reply.ok is not None:
                    status = json.loads(reply.ok.payload.to_bytes())
            time.sleep(0.1)
        assert status.get("mode") == "engaged" and status["certificate_sha256"] == CERT.sha256
        assert sum(status["verdicts"].values()) == status["step"] >= 50
    finally:
        ai.close()
    guard.send_signal(signal.SIGTERM)
    _, err = guard.communicate(timeout=30)
    assert guard.returncode == 0, err.decode()
    assert stack.log.read_bytes().endswith(MCAP_MAGIC), "MCAP footer written"
    _config, steps, events = guard_log(stack.log)
    assert steps and any("SIGTERM" in e["text"] and "Hold" in e["text"] for e in events)


# --------------------------------------------------------------------------- start-up refusals


def test_refuses_a_certificate_that_fails_verification(stack: Stack, tmp_path: Path) -> None:
    data = json.loads(json.dumps(dict(CERT.raw)))
    data["cbf"]["c1"] = 50.0  # S no longer inside the safe set
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    rc, err = stack.run_guard("--certificate", str(bad), "--heartbeat-timeout", "1")
    lines = err.strip().splitlines()  # a header line, then one line per failing check
    assert rc == 2 and "fails verification" in lines[0] and "Traceback" not in err
    assert any("S_in_safe_set" in line for line in lines[1:])


def test_refuses_without_heartbeat(stack: Stack) -> None:
    t0 = time.monotonic()
    rc, err = stack.run_guard("--heartbeat-timeout", "1")
    assert rc == 2 and "no heartbeat within 1 s" in err and len(err.strip().splitlines()) == 1
    assert time.monotonic() - t0 < 30


def test_refuses_an_initial_state_outside_x0(stack: Stack) -> None:
    sim = stack.sim("--initial-state", "5,0,0,0")
    rc, err = stack.run_guard()
    assert rc == 2 and "initial state refused" in err and len(err.strip().splitlines()) == 1
    stack.stop(sim)
    assert not any(m["armed"] for m in truth_log(stack.truth)), "never armed"


# --------------------------------------------------------------------------- faults


def test_kill_9_the_agent_mid_flight(stack: Stack) -> None:
    stack.sim("--initial-set", "secret", "--seed", "2")
    agent = stack.agent("tracker", "--seed", "2")
    guard = stack.guard("--max-steps", "900")
    # Kill the agent once the guard has been flying on its inputs for a while.
    assert wait_steps(stack.log, 150), "the guard never engaged"
    agent.send_signal(signal.SIGKILL)
    agent.wait()
    _, err = guard.communicate(timeout=120)
    assert guard.returncode == 0, err.decode()
    _config, steps, events = guard_log(stack.log)
    assert len(steps) == 900
    ok = [s["k"] for s in steps if s["ai"] == "ok"]
    gone = [s["k"] for s in steps if s["ai"] == "ai_gone"]
    assert ok and gone and max(ok) < min(gone), "AI gone after the kill, never before"
    assert all(s["verdict"] == "no_proposal" for s in steps if s["ai"] != "ok")
    assert any("liveliness lost" in e["text"] for e in events)
    assert_truth_safe(truth_log(stack.truth))


def test_kill_9_the_guard(stack: Stack) -> None:
    sim = stack.sim("--initial-set", "secret", "--seed", "5", lockstep=False)
    stack.agent("tracker", "--seed", "5")
    guard = stack.guard(lockstep=False)
    assert wait_steps(stack.log, 15), "the guard never engaged"
    time.sleep(1.0)
    guard.send_signal(signal.SIGKILL)
    guard.wait()
    time.sleep(2.5)  # COM_OF_LOSS_T is 1 s
    stack.stop(sim)
    _config, steps, _events = guard_log(stack.log)  # readable up to the kill
    assert len(steps) >= 15
    assert [s["k"] for s in steps] == list(range(len(steps)))
    truth = truth_log(stack.truth)
    last_sp = steps[-1]["time_boot_ms"] / 1000.0  # the newest setpoint the log knows of
    offboard = [m["t"] for m in truth if m["mode"] == "OFFBOARD"]
    hold = [m for m in truth if m["mode"] == "AUTO.LOITER" and m["t"] > offboard[0]]
    assert hold, "the vehicle never went to Hold"
    assert hold[0]["failsafe"] is True, "Hold came from the vehicle's offboard-loss failsafe"
    # Hold within COM_OF_LOSS_T of the last setpoint (+ the ~1 s of log a killed guard may lose,
    # + one period): never RTL, never OFFBOARD again.
    assert hold[0]["t"] <= last_sp + 1.0 + 1.0 + 0.2
    assert all(m["mode"] != "OFFBOARD" for m in truth if m["t"] > hold[0]["t"])
    assert not any(m["mode"] == "AUTO.RTL" for m in truth)
    # Safe while the guard lived. After a kill the vehicle keeps flying the last *acceleration*
    # setpoint until COM_OF_LOSS_T expires, which no certificate covers (see the README).
    assert_truth_safe([m for m in truth if m["t"] <= last_sp])


class UdpProxy:
    """sim <-> proxy <-> guard; drops everything the sim sends while ``drop`` is set."""

    def __init__(self, sim_port: int, guard_port: int) -> None:
        self.sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sim_side.bind(("127.0.0.1", 0))  # the sim sends its companion stream here
        self.port = self.sim_side.getsockname()[1]
        self.guard_addr = ("127.0.0.1", guard_port)
        self.sim_addr = ("127.0.0.1", sim_port)
        self.drop = threading.Event()
        self.dropped = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        import select

        self.sim_side.setblocking(False)
        while not self._stop.is_set():
            r, _, _ = select.select([self.sim_side], [], [], 0.05)
            if not r:
                continue
            data, addr = self.sim_side.recvfrom(65536)
            if addr == self.guard_addr:  # guard -> sim
                self.sim_side.sendto(data, self.sim_addr)
            elif self.drop.is_set():
                self.dropped += 1
            else:
                self.sim_side.sendto(data, self.guard_addr)

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.sim_side.close()


def test_telemetry_loss_predicts_then_holds(stack: Stack) -> None:
    guard_port = stack.companion
    proxy = UdpProxy(stack.bind, guard_port)
    stack.companion = proxy.port  # the sim streams to the proxy
    try:
        sim = stack.sim("--initial-set", "secret", "--seed", "6", lockstep=False)
        stack.companion = guard_port
        stack.agent("tracker", "--seed", "6")
        guard = stack.guard("--stale-steps", "5", "--telemetry-timeout", "0.15", lockstep=False)
        assert wait_steps(stack.log, 20), "the guard never engaged"
        proxy.drop.set()  # a short outage: a few predicted steps, then back
        time.sleep(0.3)
        proxy.drop.clear()
        time.sleep(1.5)
        proxy.drop.set()  # a long one: Hold, guarantee no longer claimed
        time.sleep(2.0)
        proxy.drop.clear()
        time.sleep(1.0)
        guard.send_signal(signal.SIGINT)
        _, err = guard.communicate(timeout=30)
        assert guard.returncode == 0, err.decode()
        stack.stop(sim)
    finally:
        proxy.close()
    _config, steps, events = guard_log(stack.log)
    texts = [e["text"] for e in events]
    predicted = [s for s in steps if s["source"] == "predicted"]
    assert predicted and all(s["verdict"] == "no_proposal" for s in predicted)
    assert any("telemetry back" in t for t in texts), "the short outage recovered"
    assert any("telemetry stale for" in t for t in texts), "the long outage held"
    assert any("guarantee is no longer claimed" in t for t in texts)
    assert steps[-1]["guarantee"] is False
    held = [i for i, t in enumerate(texts) if "engaged -> holding" in t]
    assert held and not any("-> engaged" in t for t in texts[held[0] :])
    truth = truth_log(stack.truth)
    assert any(m["mode"] == "AUTO.LOITER" and m["armed"] for m in truth)
    assert_truth_safe(truth)


def hostile_flight(stack: Stack, seconds: float) -> None:
    stack.sim("--initial-set", "secret", "--seed", "7", lockstep=False)
    stack.agent("adversarial", "--seed", "7", "--malformed-rate", "0.2",
                "--flood", "3")  # fmt: skip
    rc, err = stack.run_guard("--seconds", str(seconds), lockstep=False, timeout=seconds + 90)
    assert rc == 0, err
    time.sleep(0.5)
    for p in stack.procs[:1]:
        stack.stop(p)
    _config, steps, _events = guard_log(stack.log)
    assert len(steps) == round(seconds / CERT.dt)
    ai = {s["ai"].split(":")[0] for s in steps}
    assert "ok" in ai and "malformed" in ai
    assert_no_invalid_accepted(steps)
    assert_truth_safe(truth_log(stack.truth))


def test_hostile_agent_real_time_short(stack: Stack) -> None:
    hostile_flight(stack, 6.0)  # 60 steps: each with a 0.2 chance of a malformed answer, under a flood


@pytest.mark.slow
def test_hostile_agent_real_time_60s(stack: Stack) -> None:
    hostile_flight(stack, 60.0)


# --------------------------------------------------------------------------- MAVLink signing


def test_signed_link_flies_and_an_unsigned_injector_cannot_command(stack: Stack, tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import common as mav

    key = tmp_path / "key.hex"
    key.write_text(os.urandom(32).hex() + "\n")
    sim = stack.sim("--initial-set", "secret", "--seed", "8", "--signing-key", str(key))
    stack.agent("random", "--seed", "8")
    guard = stack.guard("--max-steps", "600", "--signing-key", str(key))

    # An unsigned injector on the vehicle's port: disarm, leave OFFBOARD, a bogus setpoint.
    inj = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    m = mav.MAVLink(None, srcSystem=1, srcComponent=191)
    bogus = [
        m.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0),
        m.set_position_target_local_ned_encode(10**9, 1, 1, 1, 3387, 0, 0, -10, 0, 0, 0, 2, 2, 0, 0, 0),
    ]
    # ... and fake telemetry towards the guard, as if from the vehicle.
    g = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    fake = g.local_position_ned_encode(10**8, 55.0, 55.0, -10.0, 0.0, 0.0, 0.0)
    end = time.monotonic() + 120
    while guard.poll() is None and time.monotonic() < end:
        for msg in bogus:
            inj.sendto(msg.pack(m), ("127.0.0.1", stack.bind))
        inj.sendto(fake.pack(g), ("127.0.0.1", stack.companion))
        time.sleep(0.05)
    inj.close()
    _, err = guard.communicate(timeout=30)
    assert guard.returncode == 0, err.decode()
    stack.stop(sim)
    _config, steps, events = guard_log(stack.log)
    assert len(steps) == 600 and any(s["verdict"] == "accepted" for s in steps)
    assert all(abs(s["x"][0]) < 50 for s in steps), "fake unsigned telemetry was used"
    assert not any("left armed OFFBOARD" in e["text"] for e in events)
    truth = truth_log(stack.truth)
    flying = [m for m in truth if m["armed"]]
    assert len(flying) >= 600 * 10 and all(m["mode"] == "OFFBOARD" for m in flying), (
        "the injector disarmed the vehicle or changed its mode"
    )
    assert truth[-1]["armed"], "the unsigned forced disarm was obeyed"
    assert any("Hold (AUTO.LOITER) commanded" in e["text"] and "MAV_RESULT 0" in e["text"]
               for e in events)  # fmt: skip
    assert_truth_safe(truth)


# --------------------------------------------------------------------------- operator engagement


class Operator:
    """A GCS on the sim's port: mode changes and arming, as a pilot would."""

    def __init__(self, sim_port: int) -> None:
        from pymavlink.dialects.v20 import common as mav

        self.mav_mod = mav
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", sim_port)
        self.m = mav.MAVLink(None, srcSystem=255, srcComponent=190)

    def command(self, cmd: int, *p: float) -> None:
        args = (list(p) + [0.0] * 7)[:7]
        self.sock.sendto(self.m.command_long_encode(1, 1, cmd, 0, *args).pack(self.m), self.addr)

    def set_mode(self, main: int, sub: int = 0) -> None:
        self.command(self.mav_mod.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def arm(self) -> None:
        self.command(self.mav_mod.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def close(self) -> None:
        self.sock.close()


def test_operator_engages_and_takes_over(stack: Stack) -> None:
    """Without --arm: the guard streams, the pilot arms and selects OFFBOARD, the guard engages;
    when the pilot switches to POSCTL the guard stops claiming the guarantee (and does not
    override the pilot with Hold)."""
    sim = stack.sim(lockstep=False)  # x0 = 0, in X0
    stack.agent("random", "--seed", "3")
    args = [a for a in stack.guard_args(lockstep=False) if a != "--arm"]
    guard = stack._start(*args)
    op = Operator(stack.bind)
    try:
        time.sleep(3.0)  # the guard streams fallback setpoints meanwhile
        # A pilot asks again until the vehicle takes it: OFFBOARD is refused until the guard's stream
        # is up, and the guard's start-up (handshake, failsafe audit) may take longer than the wait.
        end = time.monotonic() + 60.0
        engaged = False
        while not engaged and time.monotonic() < end:
            op.set_mode(6)
            op.arm()
            engaged = wait_steps(stack.log, 30, timeout=2.0)
        assert engaged, "the guard never engaged on the pilot's OFFBOARD"
        op.set_mode(3)  # POSCTL: the pilot takes over
        time.sleep(2.5)  # >= one heartbeat
        guard.send_signal(signal.SIGINT)
        _, err = guard.communicate(timeout=30)
    finally:
        op.close()
    assert guard.returncode == 0, err.decode()
    stack.stop(sim)
    _config, steps, events = guard_log(stack.log)
    texts = [e["text"] for e in events]
    assert any("left armed OFFBOARD (now POSCTL" in t for t in texts)
    assert not any("Hold (AUTO.LOITER) commanded" in t for t in texts), "overrode the pilot"
    truth = truth_log(stack.truth)
    assert truth[-1]["mode"] == "POSCTL"
    assert_truth_safe(truth)
    assert steps and steps[0]["x"] == [0.0, 0.0, 0.0, 0.0]


def test_cli_errors_are_one_line_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("stale-steps = -4\n")
    for argv in (["guard", "--stale-steps", "x"], ["guard", "--config", str(bad)],
                 ["agent", "nobody"], ["agent", "random", "--malformed-rate", "2"]):  # fmt: skip
        p = subprocess.run([*PY, *argv], env=ENV, capture_output=True, timeout=60)
        lines = p.stderr.decode().strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, (argv, lines)


# --------------------------------------------------------------------------- delay compensation


def test_real_time_apply_offset_follows_the_model(stack: Stack) -> None:
    """Real time with a 30 ms application offset (--apply-offset-ms 30): the decision states x~ follow
    x~(k+1) = A x~(k) + B u(k). The tails (p99) come from scheduling stalls of this shared
    2-core machine (a send woken 10-70 ms late), so only the median and the share of on-time
    sends are asserted; the log replays exactly."""
    from guard.log.flight import read_flight
    from guard.log.replay import replay_log

    seconds = 10.0  # 100 steps: the medians and the on-time share below are over these
    stack.sim("--initial-set", "secret", "--seed", "11", lockstep=False)
    stack.agent("tracker", "--seed", "11")
    rc, err = stack.run_guard("--seconds", str(seconds), "--apply-offset-ms", "30", lockstep=False,
                              timeout=seconds + 90)
    assert rc == 0, err
    config, steps, _events = guard_log(stack.log)
    assert config["options"]["apply_offset_ms"] == 30.0
    assert all(s["apply_offset_ms"] == 30.0 for s in steps)
    measured = [s for s in steps if s["source"] == "measured"]
    assert all(len(s["x_measured"]) == 4 for s in measured)
    X = np.array([s["x"] for s in steps])
    U = np.array([s["u"] for s in steps])
    ok = np.array([a["source"] == b["source"] == "measured" for a, b in itertools.pairwise(steps)])
    R = np.abs(X[1:] - (X[:-1] @ CERT.A.T + U[:-1] @ CERT.B.T))[ok]
    assert R.shape[0] >= 0.8 * len(steps)
    # an application error e moves the next state by (u(k-1) - u(k)) e in velocity and by that
    # times ~dt in position (guard.decide.timing.TimingBound): allow the timing bound eps on top
    eps = config["options"]["timing_bound_ms"] / 1e3
    du = np.vstack([np.zeros((1, 2)), np.abs(np.diff(U, axis=0))])[:-1][ok]  # |u(k-1) - u(k)| for R[k]
    assert np.median(R[:, [1, 3]] - du * eps) < 1e-3, np.median(R, axis=0)
    assert np.median(R[:, [0, 2]] - du * eps * CERT.dt) < 1e-4, np.median(R, axis=0)
    lag = np.array([s["send_lag_us"] for s in steps if s.get("send_lag_us") is not None])
    assert lag.size >= 0.8 * len(steps) and np.mean(lag < 5000.0) >= 0.8, np.percentile(lag, [50, 90, 99])
    res = replay_log(read_flight([stack.log]))
    assert res["differences"] == [] and res["replayed"] == len(steps)


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_an_injector_pushing_the_unsigned_vehicle_out_of_s_gets_hold(stack: Stack) -> None:
    """An unsigned link's hazard: unsigned (2, 2) setpoints at 50 Hz into an --insecure vehicle. The guard cannot
    stop the injection (only signing can, see test_signed_link_...), but it must not stream fallbacks
    forever from outside S: after --outside-steps consecutive states outside S it commands Hold."""
    from pymavlink.dialects.v20 import common as mav

    stack.sim("--initial-set", "secret", "--seed", "5", lockstep=False)
    stack.agent("tracker", "--seed", "5")
    guard = stack.guard("--max-steps", "400", "--outside-steps", "3", lockstep=False)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=190)
    assert wait_steps(stack.log, 20, timeout=60), "the guard did not engage"
    try:
        t_end = time.monotonic() + 25.0
        while time.monotonic() < t_end and guard.poll() is None:
            buf = enc.set_position_target_local_ned_encode(
                0, 1, 1, 1, 3387, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0, 2.0, 2.0, 0.0, 0.0, 0.0).pack(enc)  # fmt: skip
            enc.seq = (enc.seq + 1) % 256
            sock.sendto(buf, ("127.0.0.1", stack.bind))
            time.sleep(0.02)
            _, steps_, events = guard_log(stack.log) if int(time.monotonic() * 2) % 4 == 0 else ({}, [], [])
            if any("commanding Hold" in e["text"] for e in events):
                break
    finally:
        sock.close()
    stack.stop(guard)
    _, steps_, events = guard_log(stack.log)
    texts = [e["text"] for e in events]
    assert any("outside S for 3 consecutive steps: commanding Hold" in t for t in texts), texts[-10:]
    assert any("Hold (AUTO.LOITER) commanded" in t and "MAV_RESULT 0" in t for t in texts)
    # Hold at the third consecutive step outside S, not 140 steps later: no run of such steps is longer
    # (an earlier, shorter excursion may come first; "(x, x_hat) outside S_O" does not count)
    outside = [r["k"] for r in steps_ if r["reason"].startswith(("state outside S (", "raw measurement outside"))]
    runs = [len(list(g)) for _, g in itertools.groupby(enumerate(outside), key=lambda p: p[1] - p[0])]
    assert runs and max(runs) <= 3, outside
