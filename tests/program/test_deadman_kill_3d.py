"""kill -9 of the guard flying the 3-axis certificate (real time): the vehicle flies the last x/y/z
acceleration for COM_OF_LOSS_T, then its Hold (horizontal braking, altitude hold), and the sim's
truth must stay in the certificate's safe box on all six coordinates, the altitude band and the
vertical speed limit included (guard/deadman.py, "Three axes")."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from support.stack import Stack, guard_log, sigkill_guard_at, truth_log

from certificates import load_certificate

CERT3 = load_certificate("quadrotor_3d")
AFTER_KILL_S = 5.0  # COM_OF_LOSS_T + braking + settling


def kill_flight(stack: Stack, seed: int, kill_step: int, frac: float) -> tuple[dict, list[dict], list[dict]]:
    sim = stack.sim("--certificate", "quadrotor_3d", "--initial-set", "secret", "--seed", str(seed), lockstep=False)
    stack.agent("adversarial", "--certificate", "quadrotor_3d", "--seed", str(seed))
    guard = stack.guard("--certificate", "quadrotor_3d", lockstep=False)
    sigkill_guard_at(stack.log, guard, kill_step, frac)
    time.sleep(AFTER_KILL_S)
    stack.stop(sim)
    config, steps, _events = guard_log(stack.log)
    return config, steps, truth_log(stack.truth)


def test_kill_9_in_3d_stays_in_the_box_and_the_band(tmp_path: Path) -> None:
    rng = np.random.default_rng(int(os.environ.get("SAFESEC_KILL_SEED", "13")))
    for i in range(2):
        seed, k, frac = int(rng.integers(1, 10_000)), int(rng.integers(15, 100)), float(rng.random())
        (tmp_path / f"kill{i}").mkdir()
        stack = Stack(tmp_path / f"kill{i}")
        try:
            config, steps, truth = kill_flight(stack, seed, k, frac)
        finally:
            stack.close()
        dm = config["supervisor"]["deadman"]
        assert "MPC_Z_VEL_P_ACC" in dm["hold_params"]  # the vertical Hold law was read from the vehicle
        assert steps and all(len(r["x"]) == 6 for r in steps)
        assert any(m["mode"] == "AUTO.LOITER" and m.get("failsafe") for m in truth), "no offboard-loss Hold"
        X = np.array([m["x"] for m in truth])
        worst = float(np.max(CERT3.H @ X.T))
        assert worst <= 1.0, f"seed {seed} killed at step {k}+{frac:.2f}: max H x = {worst:.6f}"
        print(f"\nkill -9 at step {k}+{frac:.2f} (seed {seed}): truth max H x = {worst:.4f}, "
              f"max |p_d| {np.max(np.abs(X[:, 4])):.3f} m, max |v_d| {np.max(np.abs(X[:, 5])):.3f} m/s")
        # the vertical axis was in play: the adversary drove it, the Hold stopped it in the band
        assert np.max(np.abs(X[:, 5])) > 0.1
