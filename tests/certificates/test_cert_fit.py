"""`safesec cert fit`: the time constant and the budget identified from flight logs recover what the
simulator flew (certificates.fit)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from certificates.errors import ConfigError
from certificates.fit import fit_logs, fit_records
from guard.log.writer import McapJsonWriter
from sim.vehicle.dynamics import Disturbances, DynamicsConfig, Physics, PhysicsState


def _flight(tau: float, gust: float, noise: tuple[float, float], seed: int, periods: int = 600):
    """Truth every 10 ms and guard steps every 0.1 s of the sim's physics with random commands."""
    phys = Physics(DynamicsConfig(disturbances=Disturbances(actuator_tau=tau, gust_sigma=gust, seed=seed)))
    rng = np.random.default_rng(seed)
    s = PhysicsState(x=(0.0, 0.0, 0.0, 0.0))
    truth, steps = [], []
    t = 0.0
    for k in range(periods):
        u = rng.uniform(-2.0, 2.0, size=2) if k % 3 else np.zeros(2)
        xm = np.array(s.x) + rng.uniform(-1, 1, 4) * np.array([noise[0], noise[1], noise[0], noise[1]])
        steps.append({"k": k, "t": round(t, 9), "u": u.tolist(), "x_measured": xm.tolist()})
        for _ in range(10):
            s = phys.step(s, (float(u[0]), float(u[1])), 0.0)
            t += 0.01
            truth.append({"t": round(t, 9), "x": list(s.x), "accel": list(s.a_applied), "armed": True,
                          "mode": "OFFBOARD"})
    truth.insert(0, {"t": 0.0, "x": [0.0] * 4, "accel": [0.0, 0.0], "armed": True, "mode": "OFFBOARD"})
    return truth, steps


@pytest.mark.parametrize("tau", [0.05, 0.15, 0.3])
def test_tau_is_recovered_from_the_truth_alone(tau: float) -> None:
    truth, _ = _flight(tau, 0.0, (0.0, 0.0), seed=2, periods=200)
    fit = fit_records(truth, [], dt=0.1)
    for v in fit.tau:
        assert v == pytest.approx(tau, rel=0.10)
    assert any("no guard log" in n for n in fit.notes)


def test_with_the_guard_log_the_budget_holds_at_its_quantile() -> None:
    truth, steps = _flight(0.15, 0.1, (0.01, 0.02), seed=4)
    q = 0.99
    fit = fit_records(truth, steps, dt=0.1, quantile=q)
    assert all(v == pytest.approx(0.15, rel=0.10) for v in fit.tau)
    assert fit.samples > 500 and len(fit.process_w) == 6 and len(fit.estimate_e) == 6
    # the estimate error: the measured noise was uniform in +-1 cm, +-2 cm/s
    assert fit.estimate_e[0] == pytest.approx(0.01, rel=0.05) and fit.estimate_e[1] == pytest.approx(0.02, rel=0.05)
    assert fit.estimate_e_max[0] <= 0.01 and fit.estimate_e_max[4] <= 0.02
    # gusts only (no delay, exact lag): the residual is the gust's effect over a period, a v-bound of
    # the order of sigma * dt, and the achieved acceleration's residual is ~0
    assert 0.0 < fit.process_w[1] < 0.05 and fit.process_w[2] < 1e-9
    assert fit.process_w_max[1] >= fit.process_w[1]
    clean = fit_records(*_flight(0.15, 0.0, (0.0, 0.0), seed=4, periods=200), dt=0.1)
    assert max(clean.process_w) < 1e-9  # the model is the sim's exactly


def test_cli_reads_mcap_logs_and_writes_the_json_contract(tmp_path: Path) -> None:
    truth, steps = _flight(0.15, 0.05, (0.005, 0.01), seed=7, periods=150)
    tpath, gpath = tmp_path / "truth.mcap", tmp_path / "guard.mcap"
    with McapJsonWriter(tpath) as log:
        log.add_topic("/sim/truth", "safesec.SimTruth", {"type": "object"})
        for r in truth:
            log.write("/sim/truth", r, round(r["t"] * 1e9))
    with McapJsonWriter(gpath) as log:
        log.add_topic("/guard/step", "safesec.GuardStep", {"type": "object"})
        for r in steps:
            log.write("/guard/step", r, round(r["t"] * 1e9))
    out = tmp_path / "fit.json"
    proc = subprocess.run([sys.executable, "-m", "sim", "cert", "fit", str(tpath), str(gpath), "--json", str(out)],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "[mismatch]" in proc.stdout and "process_w = [" in proc.stdout
    obj = json.loads(out.read_text())
    assert set(obj) >= {"tau", "process_w", "estimate_e", "samples"}
    assert len(obj["tau"]) == 2 and all(v == pytest.approx(0.15, rel=0.1) for v in obj["tau"])
    assert obj["samples"] > 100
    assert fit_logs([tpath, gpath]).to_json()["tau"] == obj["tau"]


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap")
    with pytest.raises(ConfigError, match="not a readable MCAP"):
        fit_logs([bad])
    with pytest.raises(ConfigError, match="usable /sim/truth"):
        fit_records([{"t": 0.0, "x": [0, 0, 0, 0], "accel": [0, 0]}], [])
    with pytest.raises(ConfigError, match="quantile"):
        fit_records([], [], quantile=2.0)


def test_three_axes_are_fitted_per_axis() -> None:
    """A three-axis lag flight (the truth in the certificate's 9-value layout, ``accel_z``): tau per
    axis, the vertical one its own, and the budget per state, nine of each."""
    phys = Physics(DynamicsConfig(disturbances=Disturbances(actuator_tau=0.15, actuator_tau_z=0.08, seed=3)))
    rng = np.random.default_rng(3)
    s = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=-10.0)
    truth, steps, t = [], [], 0.0

    def lag_x(s: PhysicsState) -> list[float]:
        return [s.x[0], s.x[1], s.a_applied[0], s.x[2], s.x[3], s.a_applied[1], s.z + 10.0, s.vz, s.a_z]

    for k in range(300):
        u = rng.uniform(-1.5, 1.5, size=3) if k % 3 else np.zeros(3)
        xm = np.array(lag_x(s)) + rng.uniform(-1, 1, 9) * np.tile([0.01, 0.02, 0.0], 3)
        steps.append({"k": k, "t": round(t, 9), "u": u.tolist(), "x_measured": xm.tolist()})
        for _ in range(10):
            s = phys.step(s, (float(u[0]), float(u[1])), float(u[2]))
            t += 0.01
            truth.append({"t": round(t, 9), "x": lag_x(s), "accel": list(s.a_applied), "accel_z": s.a_z,
                          "armed": True, "mode": "OFFBOARD"})
    fit = fit_records(truth, steps, dt=0.1, quantile=0.99)
    assert len(fit.tau) == 3 and len(fit.process_w) == 9 and len(fit.estimate_e) == 9
    assert fit.tau[0] == pytest.approx(0.15, rel=0.1) and fit.tau[1] == pytest.approx(0.15, rel=0.1)
    assert fit.tau[2] == pytest.approx(0.08, rel=0.1)
    assert fit.estimate_e[6] == pytest.approx(0.01, rel=0.05) and fit.estimate_e[7] == pytest.approx(0.02, rel=0.05)
    assert fit.estimate_e_max[6] <= 0.01 and fit.estimate_e_max[8] == 0.0  # a_d measured exactly here
