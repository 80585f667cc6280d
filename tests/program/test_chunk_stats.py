"""Per-run state statistics and witness checks of a chunk do not depend on which runs share it."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from sim.program import chunks


@pytest.mark.parametrize("cert_name", ["quadrotor_2d", "px4_lag_3d"])
def test_state_stats_and_witness_checks_are_each_runs_own(cert_name: str) -> None:
    """70 runs x 121 states: blocks of runs, long-array products; 3 runs alone: short ones. For
    n = 9 (px4_lag_3d) numpy's own row sum of squares would round these two differently."""
    cert = load_certificate(cert_name)
    rng = np.random.default_rng(21)
    R, T1, n, m = 70, 121, cert.n, cert.m
    assert R * T1 > 2 * chunks.LIN_LONG_ROWS and 3 * T1 < chunks.LIN_LONG_ROWS
    X = rng.uniform(-1.0, 1.0, (R, T1, n)) * rng.choice([1e-3, 1.0, 30.0], size=(R, 1, n))
    whole = chunks._state_stats(cert, X)
    for a in (0, 31, 67):
        part = chunks._state_stats(cert, X[a : a + 3])
        for w, p in zip(whole, part, strict=True):
            assert np.array_equal(w[a : a + 3], p)
    XH0 = X[:, 0] + rng.normal(size=(R, n)) * 1e-3
    UH = rng.uniform(cert.input_box.lower, cert.input_box.upper, (R, T1 - 1, m))
    ok = chunks.witness_ok(cert, X, XH0, UH)
    for a in (0, 31, 67):
        assert np.array_equal(ok[a : a + 3], chunks.witness_ok(cert, X[a : a + 3], XH0[a : a + 3], UH[a : a + 3]))
