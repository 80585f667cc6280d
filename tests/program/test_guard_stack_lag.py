"""A response-lag certificate flown for real: ``safesec sim``, ``safesec guard`` and ``safesec agent
tracker`` as processes (lockstep, UDP MAVLink 2 and zenoh on loopback, fresh ports), the sim's
``--actuator-tau`` the certificate's lag, the logs read back and audited by ``safesec audit``.
"""

from __future__ import annotations

import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.stack import ENV, PY, Stack, guard_log, truth_log

from certificates import load_certificate


@pytest.fixture
def stack(tmp_path: Path) -> Any:
    s = Stack(tmp_path)
    yield s
    s.close()


def _fly(stack: Stack, cert: str, seconds: float, *sim_extra: str) -> tuple[dict[str, Any], list[dict[str, Any]],
                                                                             list[dict[str, Any]], str]:
    stack.sim("--certificate", cert, "--initial-set", "secret", "--seed", "4", *sim_extra)
    stack.agent("tracker", "--certificate", cert, "--seed", "4")
    # the model's a_hat (ATTITUDE cross-checks it), as these tests are about; auto would measure a on
    # px4_lag_2d, whose budget does not cover model-only drift at its extremes
    rc, err = stack.run_guard("--certificate", cert, "--seconds", str(seconds), "--accel-estimate", "model",
                              timeout=150)
    assert rc == 0, err[-2000:]
    stack.close()  # the sim closes its truth log
    config, steps, events = guard_log(stack.log)
    return config, steps, events, err


def _audit(stack: Stack) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*PY, "audit", str(stack.log), str(stack.truth)], env=ENV, capture_output=True,
                          text=True, timeout=120)


def _a_hat_vs_truth(steps: list[dict[str, Any]], truth: list[dict[str, Any]], cert_n: int) -> float:
    """The largest gap between the guard's state (a_hat included) and the truth at the same instant."""
    at = {round(m["t"] * 1000): m for m in truth}
    gaps = [np.max(np.abs(np.array(s["x_measured"]) - np.array(at[s["time_boot_ms"]]["x"])))
            for s in steps[1:] if s["time_boot_ms"] in at]
    assert len(gaps) > len(steps) // 2 and all(len(at[s["time_boot_ms"]]["x"]) == cert_n
                                              for s in steps[1:] if s["time_boot_ms"] in at)
    return float(max(gaps))


def test_lockstep_planar_lag_tracker_every_step_covered(stack: Stack) -> None:
    config, steps, events, _ = _fly(stack, "px4_lag_2d", 10.0, "--actuator-tau", "0.15")
    assert config["certificate"]["model"]["kind"] == "lag_double_integrator"
    assert len(steps) == 100
    assert all(s["covered"] for s in steps), Counter(s.get("uncovered") for s in steps)
    assert all(len(s["x"]) == 6 for s in steps)
    accepted = sum(s["verdict"] == "accepted" for s in steps)
    assert accepted > 0
    # a_hat is the truth's achieved acceleration (float32 telemetry aside)
    assert _a_hat_vs_truth(steps, truth_log(stack.truth), 6) < 1e-5
    stop = next(e["text"] for e in events if e["text"].startswith("stopping"))
    assert "ATTITUDE cross-check: 100 steps, 0 beyond the tolerance" in stop, stop
    res = _audit(stack)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "SAFE" in res.stdout and "valid" in res.stdout
    # the truth log alone, in the certificate's layout
    alone = subprocess.run([*PY, "audit", "--certificate", "px4_lag_2d", str(stack.truth)], env=ENV,
                           capture_output=True, text=True, timeout=120)
    assert alone.returncode == 0 and "SAFE" in alone.stdout, alone.stdout + alone.stderr
    replay = subprocess.run([*PY, "replay", str(stack.log)], env=ENV, capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0 and "identical" in replay.stdout, replay.stdout + replay.stderr


def test_lockstep_three_axis_lag(stack: Stack) -> None:
    _, steps, events, _ = _fly(stack, "px4_lag_3d", 5.0)  # no --actuator-tau: the certificate's, on all three axes
    # the vertical a_d rests on the model, and the budget does not cover its drift: said at start-up,
    # and each step whose running bound leaves the budget's is not covered
    assert len(steps) == 50 and any(s["covered"] for s in steps)
    assert {s.get("uncovered") for s in steps if not s["covered"]} <= {"accel_bound"}
    (warn,) = [e["text"] for e in events if e["text"].startswith("the vertical achieved acceleration a_d")]
    assert "may drift up to 0.381 m/s^2" in warn and "beyond the certified 0.05" in warn and "accel_bound" in warn
    assert all(len(s["x"]) == 9 for s in steps)
    assert _a_hat_vs_truth(steps, truth_log(stack.truth), 9) < 1e-5
    res = _audit(stack)
    assert res.returncode == 0, res.stdout + res.stderr


def test_a_vehicle_slower_than_the_certificate_is_caught(stack: Stack) -> None:
    """A vehicle with twice the certified lag: its attitude does not show a_hat; those steps are not
    covered, named attitude_mismatch, and counted."""
    _, steps, events, err = _fly(stack, "px4_lag_2d", 5.0, "--actuator-tau", "0.3")
    reasons = Counter(s.get("uncovered") for s in steps)
    assert reasons["attitude_mismatch"] > 10, reasons
    assert all(s["verdict"] != "accepted" for s in steps if s.get("uncovered"))
    assert "attitude shows a" in err
    stop = next(e["text"] for e in events if e["text"].startswith("stopping"))
    assert "'attitude_mismatch'" in stop and "guarantee VOID" in stop


def test_sim_takes_the_certificates_tau() -> None:
    import argparse

    from sim.vehicle.cli import build_config, configure

    p = argparse.ArgumentParser()
    configure(p)
    cfg = build_config(p.parse_args(["--certificate", "px4_lag_3d"]))
    d = cfg.core.dynamics.disturbances
    assert d.actuator_tau == 0.15 and d.actuator_tau_z == 0.15 and cfg.truth_lag
    cfg2 = build_config(p.parse_args(["--certificate", "px4_lag_2d", "--actuator-tau", "0.2"]))
    assert cfg2.core.dynamics.disturbances.actuator_tau == 0.2
    assert cfg2.core.dynamics.disturbances.actuator_tau_z == 0.0  # planar: the altitude is held
    cfg3 = build_config(p.parse_args(["--certificate", "quadrotor_2d"]))
    assert cfg3.core.dynamics.disturbances.actuator_tau == 0.0 and not cfg3.truth_lag
    assert load_certificate("px4_lag_2d").n == 6


def test_measured_acceleration_from_the_attitude(stack: Stack) -> None:
    """--accel-estimate attitude: a measured from ATTITUDE; a vehicle with twice the lag shows in the
    residual of a (beyond_bound), not as an attitude mismatch; the stop summary counts the steps."""
    stack.sim("--certificate", "px4_lag_2d", "--initial-set", "secret", "--seed", "4", "--actuator-tau", "0.3")
    stack.agent("tracker", "--certificate", "px4_lag_2d", "--seed", "4")
    rc, err = stack.run_guard("--certificate", "px4_lag_2d", "--seconds", "5", "--accel-estimate", "attitude",
                              timeout=150)
    assert rc == 0, err[-2000:]
    stack.close()
    config, steps, events = guard_log(stack.log)
    assert config["options"]["accel_estimate"] == "attitude"
    reasons = Counter(s.get("uncovered") for s in steps)
    assert reasons["beyond_bound"] > 0 and reasons["attitude_mismatch"] == 0, reasons
    stop = next(e["text"] for e in events if e["text"].startswith("stopping"))
    assert "a measured from ATTITUDE: 50 steps, 0 without a fresh one" in stop, stop
