"""The safety level per step on a mismatch budget: sound for the true vehicle, and never looser
than the Supervisor's level nor tighter than the worst case."""

from __future__ import annotations

import math

import numpy as np
import pytest

from certificates import load_certificate
from certificates.model import lag_closed_form
from guard.decide.robust import StepLevels, certified_mismatch, make_supervisor
from guard.decide.step import supervise
from guard.decide.supervisor import EPS_B

CERTS = ("px4_lag_2d", "px4_lag_3d")


def _setup(name: str):
    cert = load_certificate(name)
    worst = make_supervisor(cert, "paper", "auto").sup
    setup = make_supervisor(cert, "paper", "auto", per_step=True)
    assert setup.levels is not None and setup.levels.per_step is not None
    return cert, worst, setup


def _in_S(cert, rng: np.random.Generator, r: float) -> np.ndarray:
    """A state at ||x||_P = r sqrt(c1), in a random direction."""
    L = np.linalg.cholesky(cert.Q)
    d = rng.standard_normal(cert.n)
    return L @ (d / np.linalg.norm(d)) * r * math.sqrt(cert.c1)


@pytest.mark.parametrize("name", CERTS)
def test_the_level_lies_between_the_worst_case_and_the_supervisors(name: str) -> None:
    cert, worst, setup = _setup(name)
    ps = setup.levels.per_step
    assert setup.sup.c1_check == pytest.approx(ps.loosest, rel=0, abs=0)
    assert ps.loosest > worst.c1_check  # something to gain
    rng = np.random.default_rng(1)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    for _ in range(300):
        x = _in_S(cert, rng, rng.uniform(0.0, 1.0))
        u = rng.uniform(lo, hi)
        u_prev = None if rng.random() < 0.2 else rng.uniform(lo, hi)
        lev = ps.level(x, u, u_prev)
        assert worst.c1_check - 1e-12 <= lev <= ps.loosest + 1e-15
    # u(k-1) = u and a = u: the loosest level itself
    x = np.zeros(cert.n)
    assert ps.level(x, np.zeros(cert.m), np.zeros(cert.m)) == pytest.approx(ps.loosest, rel=1e-12)


def _true_next(cert, mm, x_true, u, u_prev, tau, d, w):
    """The vehicle at the budget: time constant tau, u(k-1) flown for d, then u; plus w."""
    axes = cert.m
    if d > 0.0:
        P1, G1 = lag_closed_form(d, tau, axes)
        x1 = P1 @ x_true + G1 @ u_prev
        P2, G2 = lag_closed_form(cert.dt - d, tau, axes)
        xn = P2 @ x1 + G2 @ u
    else:
        P, G = lag_closed_form(cert.dt, tau, axes)
        xn = P @ x_true + G @ u
    return xn + w


@pytest.mark.parametrize("name", CERTS)
def test_an_input_accepted_at_the_steps_level_keeps_the_true_state_in_S(name: str) -> None:
    """At the edge of acceptance (f(x_m, u) on this step's level, found by bisection along x_m), the
    vehicle at the budget's corners (tau at either end, the delay 0 or its bound, the estimate error
    and the process disturbance at the corner that pushes x+ outwards most) stays in S."""
    cert, _, setup = _setup(name)
    ps = setup.levels.per_step
    mm = certified_mismatch(cert)
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    lo, hi = cert.input_box.lower, cert.input_box.upper
    rng = np.random.default_rng(7)
    worst_ratio = 0.0
    for _ in range(60):
        x0 = _in_S(cert, rng, 1.0)
        u = rng.uniform(lo, hi)
        u_prev = rng.uniform(lo, hi)

        def excess(s: float, x0: np.ndarray = x0, u: np.ndarray = u, u_prev: np.ndarray = u_prev) -> float:
            xm = s * x0
            y = cert.A @ xm + cert.B @ u
            return float(y @ Linv.T @ Linv @ y) - ps.level(xm, u, u_prev)

        if excess(0.0) > 0.0:
            continue  # u itself leaves no room from x = 0
        a, b = 0.0, 2.0
        if excess(b) <= 0.0:
            continue
        for _ in range(60):
            mid = (a + b) / 2.0
            a, b = (mid, b) if excess(mid) <= 0.0 else (a, mid)
        xm = a * x0
        zero = np.zeros(cert.n)
        for tau in mm.tau_range:
            for d in (0.0, mm.delay):
                # the corner of the estimate error and the disturbance that pushes x+ outwards most
                g = Linv.T @ Linv @ _true_next(cert, mm, xm, u, u_prev, tau, d, zero)
                M = np.column_stack([_true_next(cert, mm, ei, 0 * u, 0 * u_prev, tau, d, zero)
                                     for ei in np.eye(cert.n)])  # d x+ / d x_true  # fmt: skip
                e = np.asarray(mm.estimate_e) * np.where(M.T @ g > 0, -1.0, 1.0)
                w = np.asarray(mm.process_w) * np.where(g > 0, 1.0, -1.0)
                xn = _true_next(cert, mm, xm - e, u, u_prev, tau, d, w)
                q = float(np.sum((Linv @ xn) ** 2)) / cert.c1
                worst_ratio = max(worst_ratio, q)
                assert q <= 1.0 + 1e-9, f"true x+ outside S: {q}"
    assert worst_ratio > 0.9  # the test reached the edge of S


def test_supervise_rejects_what_only_the_loose_level_would_take() -> None:
    """A proposal inside the Supervisor's (loosest) level but beyond this step's is rejected_safety,
    with the fallback applied; the same proposal is accepted where this step's level allows it."""
    cert, _, setup = _setup("px4_lag_2d")
    ps = setup.levels.per_step
    sup = setup.sup
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    rng = np.random.default_rng(3)
    seen_reject = seen_accept = 0
    for _ in range(400):
        x = _in_S(cert, rng, rng.uniform(0.6, 0.95))
        u = rng.uniform(cert.input_box.lower, cert.input_box.upper)
        u_prev = rng.uniform(cert.input_box.lower, cert.input_box.upper)
        sup.reset(np.zeros(cert.n))
        y = cert.A @ x + cert.B @ u
        b = float(np.sum((Linv @ y) ** 2))
        lev = ps.level(x, u, u_prev)
        d = supervise(sup, x, u, None, u_prev, ps)
        if lev + EPS_B < b < sup.c1_check - EPS_B:
            assert d.verdict == "rejected_safety"
            assert "this step's mismatch" in d.reason
            assert np.allclose(d.u, cert.K @ x)
            seen_reject += 1
        elif b < lev - EPS_B and d.verdict == "accepted":
            assert np.array_equal(d.u, u)
            seen_accept += 1
    assert seen_reject > 0 and seen_accept > 0


def test_without_a_budget_nothing_changes() -> None:
    cert = load_certificate("quadrotor_2d")
    a = make_supervisor(cert, "paper", "auto")
    b = make_supervisor(cert, "paper", "auto", per_step=True)
    assert a.sup.c1_check == b.sup.c1_check
    assert StepLevels.for_certificate(cert) is None
    assert b.levels is None or b.levels.per_step is None
