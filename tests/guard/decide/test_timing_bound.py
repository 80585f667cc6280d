"""The application-timing bound (guard.decide.timing.TimingBound) and its use in acceptance
(guard.decide.step.supervise)."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from guard.decide.robust import make_supervisor
from guard.decide.step import supervise
from guard.decide.timing import TimingBound, _double_integrator

CERT = load_certificate("quadrotor_2d")


def _zoh(x: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    phi, gamma = _double_integrator(tau)
    return np.asarray(phi @ x + gamma @ u)


@pytest.mark.parametrize("e", [0.0, 0.0007, 0.004, -0.0007, -0.004])
def test_deviation_is_the_exact_zoh_across_the_switch(e: float) -> None:
    rng = np.random.default_rng(3)
    dt = CERT.dt
    tb = TimingBound.for_certificate(CERT.Q, dt, 0.005)
    x, u_prev, u = rng.normal(size=4), rng.normal(size=2), rng.normal(size=2)
    if e >= 0:  # u(k-1) flown for e after s_k, then u(k)
        actual = _zoh(_zoh(x, u_prev, e), u, dt - e)
        model = _zoh(x, u, dt)
    else:  # u(k) flown from s_k - |e|; the model state at s_k - |e| is x, flying u(k-1) until s_k
        actual = _zoh(x, u, dt - e)
        model = _zoh(_zoh(x, u_prev, -e), u, dt)
    np.testing.assert_allclose(actual - model, tb.deviation(u_prev - u, e), atol=1e-12)


def test_worst_quadratic_is_the_maximum_over_the_interval() -> None:
    rng = np.random.default_rng(5)
    tb = TimingBound.for_certificate(CERT.Q, CERT.dt, 0.02)
    es = np.linspace(-tb.eps, tb.eps, 4001)
    for _ in range(50):
        y, du = rng.normal(size=4) * [1.0, 1.0, 1.0, 1.0], rng.normal(size=2) * 3.0
        W = np.array([tb.deviation(du, e) for e in es])  # w(e) per row
        sampled = float(np.max(np.sum(((y + W) @ tb.Linv.T) ** 2, axis=1)))
        worst = tb.worst_quadratic(y, du)
        assert sampled <= worst + 1e-9
        assert worst <= sampled + 1e-6 * max(1.0, worst)


def test_bound_must_be_below_half_a_period() -> None:
    with pytest.raises(ValueError, match="timing bound"):
        TimingBound.for_certificate(CERT.Q, CERT.dt, CERT.dt)
    with pytest.raises(ValueError, match="timing bound"):
        TimingBound.for_certificate(CERT.Q, CERT.dt, -0.001)


def _near_boundary_case(eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A state and input whose nominal next state passes the robust level but whose worst case over
    |e| <= eps does not (found by search over states scaled onto S' and inputs in U)."""
    setup = make_supervisor(CERT, "paper", "auto")
    sup = setup.sup
    tb = TimingBound.for_certificate(CERT.Q, CERT.dt, eps)
    rng = np.random.default_rng(7)
    lo, hi = CERT.input_box.lower, CERT.input_box.upper
    L = np.linalg.cholesky(CERT.Q)
    for _ in range(20000):
        d = rng.normal(size=4)
        y = L @ (d / np.linalg.norm(d)) * np.sqrt(sup.c1_check) * (1.0 - 10 ** rng.uniform(-6, -3))
        u = rng.uniform(lo, hi)
        x = np.linalg.solve(CERT.A, y - CERT.B @ u)
        u_prev = np.where(u > 0, lo, hi)
        if sup.barrier(x) > 0:
            continue
        if tb.worst_quadratic(y, u_prev - u) > sup.c1_check:
            return x, u, u_prev
    return None


def test_a_proposal_unsafe_only_under_the_timing_bound_is_rejected_safety() -> None:
    eps = 0.002
    case = _near_boundary_case(eps)
    assert case is not None, "no near-boundary case found"
    x, u, u_prev = case
    tb = TimingBound.for_certificate(CERT.Q, CERT.dt, eps)
    x0 = CERT.initial_set[0].center()
    sup_a = make_supervisor(CERT, "paper", "auto").sup
    sup_b = make_supervisor(CERT, "paper", "auto").sup
    sup_a.reset(x0)
    sup_b.reset(x0)
    d = supervise(sup_a, x, u.tolist(), tb, u_prev)
    assert d.verdict == "rejected_safety" and "timing bound" in d.reason
    np.testing.assert_allclose(d.u, sup_b.fallback(x))
    plain = supervise(sup_b, x, u.tolist(), None, u_prev)  # without the bound: not a safety rejection
    assert plain.verdict != "rejected_safety"
    if plain.verdict != "accepted":  # both fell back: the witness advanced the same way
        np.testing.assert_allclose(sup_a.xhat, sup_b.xhat)


def test_no_bound_or_no_previous_input_is_the_plain_supervisor() -> None:
    x0 = CERT.initial_set[0].center()
    a, b = make_supervisor(CERT, "paper", "auto").sup, make_supervisor(CERT, "paper", "auto").sup
    a.reset(x0)
    b.reset(x0)
    tb = TimingBound.for_certificate(CERT.Q, CERT.dt, 0.001)
    for u_ai in ([0.5, -0.5], None, [float("nan"), 0.0], [99.0, 0.0], "x"):
        da = supervise(a, x0, u_ai, tb, None)
        db = b.step(x0, u_ai)
        assert (da.verdict, da.reason) == (db.verdict, db.reason)
    d = supervise(a, x0, [99.0, 0.0], tb, np.zeros(2))  # outside U: the Supervisor's own verdict
    assert d.verdict == "rejected_invalid"


CERT3 = load_certificate("quadrotor_3d")


@pytest.mark.parametrize("e", [0.0007, -0.004])
def test_3_axis_deviation_is_the_exact_zoh_across_the_switch(e: float) -> None:
    rng = np.random.default_rng(4)
    dt = CERT3.dt
    tb = TimingBound.for_certificate(CERT3.Q, dt, 0.005)

    def zoh(x: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
        phi, gamma = _double_integrator(tau, 3)
        return np.asarray(phi @ x + gamma @ u)

    x, u_prev, u = rng.normal(size=6), rng.normal(size=3), rng.normal(size=3)
    if e >= 0:
        actual, model = zoh(zoh(x, u_prev, e), u, dt - e), zoh(x, u, dt)
    else:
        actual, model = zoh(x, u, dt - e), zoh(zoh(x, u_prev, -e), u, dt)
    np.testing.assert_allclose(actual - model, tb.deviation(u_prev - u, e), atol=1e-12)
    es = np.linspace(-tb.eps, tb.eps, 2001)
    for _ in range(20):
        y, du = rng.normal(size=6), rng.normal(size=3) * 3.0
        W = np.array([tb.deviation(du, e) for e in es])  # w(e) per row
        sampled = float(np.max(np.sum(((y + W) @ tb.Linv.T) ** 2, axis=1)))
        worst = tb.worst_quadratic(y, du)
        assert sampled <= worst + 1e-9 and worst <= sampled + 1e-6 * max(1.0, worst)


def test_3_axis_apply_offset_predicts_the_exact_zoh() -> None:
    from guard.decide.timing import ApplyOffset

    off = ApplyOffset.for_double_integrator(CERT3.A, CERT3.B, CERT3.dt, 0.08)
    assert off.axes == 3 and off.Phi.shape == (6, 6) and off.Gamma.shape == (6, 3)
    rng = np.random.default_rng(6)
    x, u = rng.normal(size=6), rng.normal(size=3)
    for tau in (0.08, 0.031):
        phi, gamma = _double_integrator(tau, 3)
        np.testing.assert_array_equal(off.predict(x, u, tau), phi @ x + gamma @ u)
    # dt of the model: one period of the offset prediction is the certificate's own step
    np.testing.assert_allclose(off.predict(x, u, CERT3.dt), CERT3.A @ x + CERT3.B @ u, atol=1e-15)


@pytest.mark.parametrize("e", [0.0, 0.0007, 0.004, -0.0007, -0.004])
def test_lag_deviation_is_the_exact_zoh_across_the_switch(e: float) -> None:
    """On the response-lag model (x = [p, v, a] per axis) w(e) is the lag model's own switch effect,
    in the same conventions as the double integrator's (the residual check subtracts it)."""
    from certificates.model import lag_closed_form

    lag = load_certificate("px4_lag_2d")
    tau, dt = float(lag.raw["model"]["tau"]), lag.dt
    tb = TimingBound.for_lag(lag.Q, dt, 0.005, tau)

    def zoh(x: np.ndarray, u: np.ndarray, s: float) -> np.ndarray:
        phi, gamma = lag_closed_form(s, tau, 2) if s > 0 else (np.eye(6), np.zeros((6, 2)))
        return np.asarray(phi @ x + gamma @ u)

    rng = np.random.default_rng(5)
    x, u_prev, u = rng.normal(size=6), rng.normal(size=2), rng.normal(size=2)
    if e >= 0:
        actual, model = zoh(zoh(x, u_prev, e), u, dt - e), zoh(x, u, dt)
    else:
        actual, model = zoh(x, u, dt - e), zoh(zoh(x, u_prev, -e), u, dt)
    w = tb.deviation(u_prev - u, e)
    assert w.shape == (6,)
    np.testing.assert_allclose(actual - model, w, atol=1e-12)
