"""The audit judges coverage on the truth: at every covered step the state the guard measured must
be within the budget's estimate error of the truth at that instant."""

from __future__ import annotations

import numpy as np

from certificates import load_certificate
from guard.log.audit import _budget_on_truth


def _flight(cert, errors: dict[int, tuple[int, float]], uncovered: set[int] = frozenset()):
    """Ten steps at t = 1.0, 1.1, ...; truth at every 10 ms; step k measured with errors[k] = (state,
    error) added to the truth."""
    rng = np.random.default_rng(0)
    truth, states = [], []
    for i in range(120):
        x = rng.uniform(-0.5, 0.5, cert.n)
        truth.append({"t": 1.0 + i * 0.01})
        states.append(x)
    states = np.array(states)
    steps = []
    for k in range(10):
        i = 10 * k
        xm = states[i].copy()
        if k in errors:
            j, err = errors[k]
            xm[j] += err
        steps.append({"k": k, "t": round(1.0 + i * 0.01, 6), "x_measured": xm.tolist(), "covered": k not in uncovered})
    return steps, truth, states


def test_within_the_budget_every_covered_step_is_checked() -> None:
    cert = load_certificate("px4_lag_2d")
    steps, truth, states = _flight(cert, {3: (2, 0.049), 5: (0, -0.0099)})
    b = _budget_on_truth(cert, steps, truth, states)
    assert b is not None and b["checked"] == 10 and b["beyond"] == 0
    assert b["states"] == ["p_n", "v_n", "a_n", "p_e", "v_e", "a_e"]
    assert b["max_ratio"][2] == 0.98 and b["max_ratio"][0] == 0.99


def test_a_covered_step_beyond_the_estimate_error_is_named() -> None:
    cert = load_certificate("px4_lag_3d")
    steps, truth, states = _flight(cert, {4: (8, 0.054), 6: (1, 0.5)}, uncovered={6})
    b = _budget_on_truth(cert, steps, truth, states)
    assert b is not None and b["checked"] == 9 and b["beyond"] == 1  # the uncovered step is not judged
    f = b["first"][0]
    assert f["k"] == 4 and b["states"][f["state"]] == "a_d" and abs(f["error"] - 0.054) < 1e-12 and f["bound"] == 0.05


def test_without_a_budget_or_a_truth_of_the_instant_nothing_is_judged() -> None:
    cert = load_certificate("quadrotor_2d")
    steps, truth, states = _flight(cert, {})
    assert _budget_on_truth(cert, steps, truth, states) is None
    cert = load_certificate("px4_lag_2d")
    steps, truth, states = _flight(cert, {})
    for s in steps:
        s["t"] += 0.0005  # between truth records
    assert _budget_on_truth(cert, steps, truth, states) is None
