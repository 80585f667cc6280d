"""The dead-man guarantee on real processes: the parameter handshake, and kill -9 of the guard at random instants.

Real time (not lockstep): in lockstep the sim's clock stops with the guard, so a kill would freeze the
vehicle instead of letting it fly the last setpoint for COM_OF_LOSS_T. The sim runs on the wall
clock, the guard is killed at a seeded random instant of its flight, and the sim's own truth log
(every physics tick) is read afterwards: no sample may leave |p| <= 100, |v| <= 3.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.stack import Stack, guard_log, sigkill_guard_at, truth_log, wait_steps

from certificates.errors import LinkError
from guard.vehicle.link import VehicleLink
from guard.vehicle.px4 import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32

#: Two hostile AIs that push outward (the adversarial agent steers at full U toward the nearer fence
#: on each axis): plain, and with malformed proposals and a flood.
AGENTS: dict[str, tuple[str, ...]] = {
    "adversarial": ("adversarial",),
    "hostile": ("adversarial", "--malformed-rate", "0.2", "--flood", "3"),
}
AFTER_KILL_S = 5.0  # COM_OF_LOSS_T + braking from |v| <= 3 at MPC_ACC_HOR = 2 (1.5 s) + settling



def _param_link(port: int) -> VehicleLink:
    link = VehicleLink(f"udpin:127.0.0.1:{port}", source_system=1, source_component=190)
    link.wait_heartbeat(20.0)
    return link


def outside_box(truth: list[dict[str, Any]]) -> int:
    X = np.array([m["x"] for m in truth])
    return int(np.sum(np.any(np.abs(X[:, [0, 2]]) > 100.0, axis=1) | np.any(np.abs(X[:, [1, 3]]) > 3.0, axis=1)))


#: The sim flying PX4's Hold (navigator braking point, jerk-limited approach) and acting on the loss at
#: PX4's commander rate; the guard reads SIM_HOLD_MODEL and checks against PX4's braking.
PX4_HOLD = ("--hold-model", "px4", "--commander-period", "0.1")


def kill_flight(stack: Stack, agent: str, seed: int, kill_step: int, frac: float,
                vehicle_loss_t: float | None = None, sim_args: tuple[str, ...] = ()) -> dict[str, Any]:
    """Fly the agent under the guard in real time, kill -9 the guard at step ``kill_step`` + ``frac``
    of a period; with ``vehicle_loss_t``, a second client sets the vehicle's COM_OF_LOSS_T to it
    after the guard's handshake (the gate then no longer matches the vehicle)."""
    sim = stack.sim("--initial-set", "secret", "--seed", str(seed), *sim_args, lockstep=False)
    stack.agent(*AGENTS[agent], "--seed", str(seed))
    guard = stack.guard(lockstep=False)
    assert wait_steps(stack.log, 1, timeout=60), "the guard never engaged"
    if vehicle_loss_t is not None:
        other = _param_link(stack.gcs)
        try:
            assert other.set_param("COM_OF_LOSS_T", vehicle_loss_t, MAV_PARAM_TYPE_REAL32) == pytest.approx(
                vehicle_loss_t, rel=1e-6)
        finally:
            other.close()
    sigkill_guard_at(stack.log, guard, kill_step, frac)
    time.sleep(AFTER_KILL_S)
    stack.stop(sim)
    config, steps, _events = guard_log(stack.log)
    truth = truth_log(stack.truth)
    failsafe = [m for m in truth if m["mode"] == "AUTO.LOITER" and m.get("failsafe")]
    return {"config": config, "steps": steps, "truth": truth, "failsafe": failsafe,
            "outside": outside_box(truth), "vmax": float(np.max(np.abs([m["x"] for m in truth])[:, [1, 3]]))}


def instants(n: int, seed: int) -> list[tuple[str, int, int, float]]:
    """n (agent, seed, kill step, fraction of a period), seeded; half under each hostile AI."""
    rng = np.random.default_rng(seed)
    names = list(AGENTS)
    return [(names[i % 2], int(rng.integers(1, 10_000)), int(rng.integers(15, 120)), float(rng.random()))
            for i in range(n)]


def check_kills(tmp_path: Path, n: int, seed: int, sim_args: tuple[str, ...] = ()) -> None:
    for i, (agent, s, k, frac) in enumerate(instants(n, seed)):
        stack = Stack(tmp_path / f"kill{i}")
        (tmp_path / f"kill{i}").mkdir()
        try:
            r = kill_flight(stack, agent, s, k, frac, sim_args=sim_args)
        finally:
            stack.close()
        dm = r["config"]["supervisor"]["deadman"]
        assert dm["COM_OF_LOSS_T"]["echo"] == pytest.approx(0.3, rel=1e-6)
        assert dm["hold_model"] == ("px4" if sim_args == PX4_HOLD else "sim")
        assert r["failsafe"], f"{agent} seed {s}: the vehicle never entered its offboard-loss Hold"
        assert r["outside"] == 0, (
            f"{agent} seed {s} killed at step {k}+{frac:.2f}: {r['outside']} truth samples outside the box "
            f"(max |v| {r['vmax']:.3f})"
        )


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_kill_9_at_random_instants_stays_in_the_box(tmp_path: Path) -> None:
    check_kills(tmp_path, 3, int(os.environ.get("SAFESEC_KILL_SEED", "11")))


@pytest.mark.slow
def test_kill_9_at_20_random_instants_stays_in_the_box(tmp_path: Path) -> None:
    check_kills(tmp_path, 20, 2026)


def test_kill_9_on_px4s_hold_stays_in_the_box(tmp_path: Path) -> None:
    check_kills(tmp_path, 2, int(os.environ.get("SAFESEC_KILL_SEED", "11")) + 1, PX4_HOLD)


@pytest.mark.slow
def test_kill_9_at_20_random_instants_on_px4s_hold_stays_in_the_box(tmp_path: Path) -> None:
    check_kills(tmp_path, 20, 2026, PX4_HOLD)


@pytest.mark.slow
def test_without_a_matching_gate_a_kill_can_leave_the_box(tmp_path: Path) -> None:
    """The guard gates for 0.3 s, but the vehicle is set back to COM_OF_LOSS_T = 1.0 s behind its
    back: killed while the adversary pushes outward, the vehicle leaves |v| <= 3 (the gate is what
    keeps the kill safe, and the echo check is what makes the gate match the vehicle)."""
    left = 0
    for i, (agent, s, k, frac) in enumerate(instants(6, 99)):
        stack = Stack(tmp_path / f"nogate{i}")
        (tmp_path / f"nogate{i}").mkdir()
        try:
            r = kill_flight(stack, agent, s, k, frac, vehicle_loss_t=1.0)
        finally:
            stack.close()
        left += r["outside"] > 0
        if left:
            break
    assert left, "no kill with a 1.0 s loss timeout left the box in 6 tries"


# --------------------------------------------------------------------------- the handshake


def test_parameter_client_against_the_sim(stack: Stack) -> None:
    sim = stack.sim(lockstep=False)
    link = _param_link(stack.companion)
    try:
        assert link.get_param("COM_OBL_RC_ACT") == 5  # INT32 decoded byte-wise, an int
        assert isinstance(link.get_param("COM_OBL_RC_ACT"), int)
        assert link.get_param("COM_OF_LOSS_T") == 1.0
        echo = link.set_param("COM_OF_LOSS_T", 0.3, MAV_PARAM_TYPE_REAL32)
        assert echo == pytest.approx(0.3, rel=1e-7) and echo != 0.3  # the float32 the vehicle stores
        assert link.get_param("COM_OF_LOSS_T") == echo
        # A type mismatch is refused: the sim echoes the unchanged value (PX4 would say nothing).
        assert link.set_param("COM_OF_LOSS_T", 2, MAV_PARAM_TYPE_INT32) == echo
        assert link.set_param("COM_OBL_RC_ACT", 4, MAV_PARAM_TYPE_INT32) == 4
        with pytest.raises(LinkError, match="no PARAM_VALUE"):
            link.get_param("NO_SUCH_PARAM", timeout=0.2, retries=2)
        with pytest.raises(ValueError):
            link.set_param("COM_OBL_RC_ACT", 4.5, MAV_PARAM_TYPE_INT32)
    finally:
        link.close()
        stack.stop(sim)


def test_guard_refuses_a_loss_action_the_dead_man_check_does_not_cover(stack: Stack) -> None:
    stack.sim("--initial-set", "secret")
    other = _param_link(stack.gcs)
    try:
        assert other.set_param("COM_OBL_RC_ACT", 3, MAV_PARAM_TYPE_INT32) == 3  # RTL
    finally:
        other.close()
    rc, err = stack.run_guard("--max-steps", "5", "--wait-ai", "0", timeout=60)
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if "COM_OBL_RC_ACT" in ln]
    assert len(lines) == 1 and "refusing to engage" in lines[0] and "= 3" in lines[0], err


def test_guard_sets_the_loss_timeout_and_records_the_handshake(stack: Stack) -> None:
    sim = stack.sim("--initial-set", "secret", "--seed", "3")
    stack.agent("adversarial", "--seed", "3")
    rc, err = stack.run_guard("--max-steps", "150", "--offboard-loss-timeout", "1.0")
    assert rc == 0, err
    stack.stop(sim)
    config, steps, events = guard_log(stack.log)
    dm = config["supervisor"]["deadman"]
    assert config["options"]["offboard_loss_timeout"] == 1.0
    assert dm["COM_OF_LOSS_T"] == {"read": 1.0, "set": 1.0, "echo": 1.0} and dm["COM_OBL_RC_ACT"] == 5
    assert dm["loss_timeout"] == 1.0 and not dm["hold_params_defaulted"]
    texts = [e["text"] for e in events]
    assert any(t.startswith("COM_OF_LOSS_T set") for t in texts)
    assert any("dead-man:" in t and "rejected" in t for t in texts if t.startswith("stopping"))
    gated = [s for s in steps if s["reason"].startswith("dead-man:")]
    assert gated and all(s["verdict"] == "rejected_safety" for s in gated)


def test_offboard_loss_timeout_is_validated(stack: Stack) -> None:
    for bad in ("0", "-1", "nan", "61"):
        rc, err = stack.run_guard("--offboard-loss-timeout", bad, timeout=30)
        assert rc == 2 and "offboard-loss-timeout" in err and len(err.strip().splitlines()) == 1, err
