"""``safesec cert fit`` on a real flight: the px4 profile's sim, the guard and the tracker AI as
processes (lockstep, loopback, fresh ports), then ``safesec cert fit TRUTH GUARD --json F``. The fit
recovers the flight's drawn tau, and each bound it states holds the logs at the quantile it states
(checked here from the logs themselves) and stays within what the profile draws."""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.stack import ENV, PY, Stack, guard_log, truth_log

from certificates.model import lag_integrator
from guard.log.reader import read_messages
from sim.vehicle.profile import PROFILES

Q = 0.99


@pytest.fixture
def stack(tmp_path: Path) -> Any:
    s = Stack(tmp_path)
    yield s
    s.close()


def _profile_record(path: Path) -> dict[str, Any]:
    (rec,) = [m for topic, _t, m in read_messages(path) if topic == "/sim/profile"]
    return rec


def _beyond(values: np.ndarray, bound: float) -> int:
    """How many values lie beyond the bound by more than float32 rounding: the profile's errors sit
    at their clip for runs of steps, and ATTITUDE's float32 angles spread those ties by ~1e-8."""
    return int(np.sum(np.abs(values) > bound * (1.0 + 1e-6)))


def _allowed(n: int) -> int:
    """How many of n samples may lie above their q-quantile (numpy's linear interpolation: the
    quantile sits at sorted index (n - 1) q, so those above it are the ones past that index)."""
    return n - 1 - int(np.floor((n - 1) * Q + 1e-9))


def test_cert_fit_recovers_tau_and_states_bounds_that_hold_on_a_lockstep_profile_flight(stack: Stack,
                                                                                         tmp_path: Path) -> None:
    stack.sim("--certificate", "px4_lag_2d", "--initial-set", "secret", "--seed", "6", "--profile", "px4")
    stack.agent("tracker", "--certificate", "px4_lag_2d", "--seed", "6")
    rc, err = stack.run_guard("--certificate", "px4_lag_2d", "--seconds", "10", timeout=120)  # auto: a measured
    assert rc == 0, err[-2000:]
    stack.close()  # the sim closes its truth log
    _, steps, _ = guard_log(stack.log)
    assert len(steps) == 100 and all(s["covered"] for s in steps), Counter(s.get("uncovered") for s in steps)
    profile = _profile_record(stack.truth)
    assert profile["within_profile"] and profile["accel_error"] == PROFILES["px4"].accel_error

    out = tmp_path / "fit.json"
    proc = subprocess.run([*PY, "cert", "fit", str(stack.truth), str(stack.log), "--json", str(out),
                           "--quantile", str(Q)], env=ENV, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    fit = json.loads(out.read_text())
    assert fit["quantile"] == Q and fit["samples"] >= 90 and fit["estimate_samples"] >= 90
    # tau: the flight's own draw (from --seed inside the profile's range), within 10 %
    assert len(fit["tau"]) == 2 and all(v == pytest.approx(profile["tau"], rel=0.10) for v in fit["tau"])

    # the logs themselves, at the guard's instants: the truth's [p, v, a] per axis and what the guard had
    truth = {round(r["t"] * 1000): r for r in truth_log(stack.truth)}
    pairs = [(np.array(s["x_measured"]), np.array(truth[s["time_boot_ms"]]["x"]), np.array(s["u"]), s["time_boot_ms"])
             for s in steps if s["time_boot_ms"] in truth]
    assert len(pairs) >= 90 and all(len(xm) == len(xt) == 6 for xm, xt, _, _ in pairs)
    err_e = np.array([xm - xt for xm, xt, _, _ in pairs])
    stated = [profile["pos_error"], profile["vel_error"], profile["accel_error"]] * 2
    for j in range(6):
        bound = fit["estimate_e"][j]
        assert _beyond(err_e[:, j], bound) <= _allowed(len(err_e)), (j, bound)
        assert bound <= fit["estimate_e_max"][j] <= stated[j], (j, fit["estimate_e_max"][j], stated[j])
    # the attitude's error of a is measured and really there (not a guard that knew a exactly)
    assert min(fit["estimate_e"][2], fit["estimate_e"][5]) > 0.3 * profile["accel_error"]

    A, B = lag_integrator(0.1, float(np.mean(fit["tau"])), 2)
    res = np.array([xt1 - A @ xt0 - B @ u0 for (_, xt0, u0, k0), (_, xt1, _, k1) in pairwise(pairs)
                    if k1 - k0 == 100])
    assert res.shape[0] >= 85
    for j in range(6):
        bound = fit["process_w"][j]
        assert 0.0 < bound <= fit["process_w_max"][j]
        # the fit's tau, from the median of the response, may differ from this one in the last digits
        assert _beyond(res[:, j], bound * (1 + 1e-6) + 1e-9) <= _allowed(len(res)), (j, bound)
