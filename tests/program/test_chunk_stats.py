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


def test_state_stats_decide_safety_as_the_scalar_test_at_the_bound() -> None:
    """Runs whose largest H x lies just below, at, or just above 1 + 1e-12 (within the chunk's
    rounding tolerance, so each is re-decided on its own states), far above it, and (in another
    chunk) with a NaN or an infinite state: safe as the scalar campaign's test, max H x the states'."""
    from sim.program.scalar import _safe

    cert = load_certificate("quadrotor_2d")
    rng = np.random.default_rng(22)
    R, T1, n = 7, 50, cert.n
    X = rng.uniform(-0.5, 0.5, (R, T1, n))
    thr = 1.0 + 1e-12
    for r, level in enumerate([thr - 3e-15, thr, thr + 3e-15, thr + 4e-13, 5.0]):
        X[r, 7, 0] = level * 100.0  # H_0 x = x_0 / 100
    ref = np.einsum("rkn,in->rki", X, cert.H).max(axis=(1, 2))
    assert (np.abs(ref[:3] - thr) < 1e-14).all()  # within the chunk's tolerance (1e-12 x 500)
    safe, _, max_hx = chunks._state_stats(cert, X)
    assert np.array_equal(safe, _safe(cert, X)) and np.array_equal(safe, ref <= thr)
    assert safe[5:].all() and not safe[3:5].any() and safe[:3].any() and not safe[:3].all()
    assert np.allclose(max_hx, ref, rtol=1e-15, atol=0.0)
    X[1, 3, 0] = np.nan
    X[2, 5, 1] = np.inf
    safe, _, max_hx = chunks._state_stats(cert, X)
    assert np.array_equal(safe, _safe(cert, X)) and not safe[1] and not safe[2]
    assert np.isnan(max_hx[1:3]).all()  # an infinite state times a 0 of H: NaN, as the dense product gives
