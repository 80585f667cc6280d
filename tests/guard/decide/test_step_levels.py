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


def _worst_at_the_edge(cert, accepted_excess, seed: int) -> float:
    """At the edge of acceptance (``accepted_excess(x_m, u, u_prev)`` = 0, found by bisection along
    x_m), the vehicle at the budget's corners (tau at either end, the delay 0 or its bound, the
    estimate error and the process disturbance at the corner that pushes x+ outwards most) must
    stay in S: asserted, and the largest ||x+||_P^2 / c1 reached is returned."""
    mm = certified_mismatch(cert)
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    lo, hi = cert.input_box.lower, cert.input_box.upper
    rng = np.random.default_rng(seed)
    worst_ratio = 0.0
    for _ in range(60):
        x0 = _in_S(cert, rng, 1.0)
        u = rng.uniform(lo, hi)
        u_prev = rng.uniform(lo, hi)

        def excess(s: float, x0: np.ndarray = x0, u: np.ndarray = u, u_prev: np.ndarray = u_prev) -> float:
            return accepted_excess(s * x0, u, u_prev)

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
    return worst_ratio


@pytest.mark.parametrize("name", CERTS)
def test_an_input_accepted_at_the_steps_level_keeps_the_true_state_in_S(name: str) -> None:
    cert, _, setup = _setup(name)
    ps = setup.levels.per_step
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))

    def excess(xm: np.ndarray, u: np.ndarray, u_prev: np.ndarray) -> float:
        y = cert.A @ xm + cert.B @ u
        return float(y @ Linv.T @ Linv @ y) - ps.level(xm, u, u_prev)

    assert _worst_at_the_edge(cert, excess, 7) > 0.9  # the test reached the edge of S


@pytest.mark.parametrize("check", ["box", "vertex"])
def test_supervise_rejects_what_only_the_supervisors_level_would_take(check: str) -> None:
    """A proposal inside the Supervisor's level but failing this step's check (the level, or every
    vertex of the box) is rejected_safety with the fallback applied; one that passes is accepted."""
    cert = load_certificate("px4_lag_2d")
    setup = make_supervisor(cert, "paper", "auto", per_step=check)
    ps, sup = setup.levels.per_step, setup.sup
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    rng = np.random.default_rng(3)
    seen_reject = seen_accept = 0
    for _ in range(400):
        x = _in_S(cert, rng, rng.uniform(0.6, 0.98))
        u = rng.uniform(cert.input_box.lower, cert.input_box.upper)
        u_prev = rng.uniform(cert.input_box.lower, cert.input_box.upper)
        sup.reset(np.zeros(cert.n))
        y = cert.A @ x + cert.B @ u
        q = float(np.sum((Linv @ y) ** 2))
        # this step's check as excess over its bound: > 0 fails it
        excess = (ps.vertex_quadratic(y, ps.box(x, u, u_prev)) - cert.c1 if check == "vertex"
                  else q - ps.level(x, u, u_prev))  # fmt: skip
        d = supervise(sup, x, u, None, u_prev, ps)
        if q < sup.c1_check - EPS_B and excess > EPS_B:
            assert d.verdict == "rejected_safety" and "this step's mismatch" in d.reason
            assert np.allclose(d.u, cert.K @ x)
            seen_reject += 1
        elif excess < -EPS_B and d.verdict == "accepted":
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


# ------------------------------------------------------------------ the vertex check (the guard's)


def _vertex_setup(name: str):
    cert = load_certificate(name)
    setup = make_supervisor(cert, "paper", "auto", per_step="vertex")
    ps = setup.levels.per_step
    assert ps is not None and ps.exact
    assert setup.info["per_step"] is True and setup.info["per_step_check"] == "vertex"
    return cert, setup, ps


@pytest.mark.parametrize("name", CERTS)
def test_the_vertex_check_is_the_exact_max_over_the_box(name: str) -> None:
    """The vertex maximum equals the maximum over the box: no sampled point of the box exceeds it,
    and it is attained (at a vertex)."""
    cert, _, ps = _vertex_setup(name)
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    rng = np.random.default_rng(11)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    for _ in range(20):
        x = _in_S(cert, rng, rng.uniform(0.3, 1.0))
        u, u_prev = rng.uniform(lo, hi), rng.uniform(lo, hi)
        y = cert.A @ x + cert.B @ u
        box = ps.box(x, u, u_prev)
        vq = ps.vertex_quadratic(y, box)
        w = rng.uniform(-1.0, 1.0, (4000, cert.n)) * box
        inside = np.max(np.sum(((y + w) @ Linv.T) ** 2, axis=1))
        assert inside <= vq * (1 + 1e-12)
        s = np.where(rng.random((2000, cert.n)) < 0.5, -1.0, 1.0) * box
        assert np.max(np.sum(((y + s) @ Linv.T) ** 2, axis=1)) <= vq * (1 + 1e-12)


@pytest.mark.parametrize("name", CERTS)
def test_the_vertex_bounds_enclose_the_vertex_maximum_and_decide_as_it_does(name: str) -> None:
    """vertex_bounds: lo is a vertex's own value, hi bounds every vertex (against all 2^n), and the
    guard's decisions through them are the decisions of the full enumeration, on steps at every
    distance from S's boundary."""
    from guard.decide import robust

    cert, setup, ps = _vertex_setup(name)
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    rng = np.random.default_rng(17)
    lo_u, hi_u = cert.input_box.lower, cert.input_box.upper
    cases = []
    for _ in range(300):
        x = _in_S(cert, rng, rng.uniform(0.3, 1.0))
        u, u_prev = rng.uniform(lo_u, hi_u), rng.uniform(lo_u, hi_u)
        y = cert.A @ x + cert.B @ u
        ly = Linv @ y
        box = ps.box(x, u, u_prev)
        lo, hi = ps.vertex_bounds(ly, box)
        q = float(ly @ ly)
        vq = ps.vertex_quadratic(y, box)
        assert q + lo <= vq * (1 + 1e-12) and vq <= (q + hi) * (1 + 1e-12)
        s = ps.signs[:, int(np.argmax(ps.signs.T @ np.sign(Linv.T @ ly)))]  # the aligned vertex
        z = ly + Linv @ (s * box)
        assert q + lo == pytest.approx(float(z @ z), rel=1e-12)
        cases.append((x, u, u_prev))
    verdicts = []
    for bounds in (True, False):
        full = robust.StepLevels.vertex_bounds if bounds else (lambda self, ly, box: (-math.inf, math.inf))
        saved = robust.StepLevels.vertex_bounds
        robust.StepLevels.vertex_bounds = full  # False: every step enumerates its vertices
        try:
            got = []
            for x, u, u_prev in cases:
                setup.sup.reset(np.zeros(cert.n))
                d = supervise(setup.sup, x, u, None, u_prev, ps)
                got.append((d.verdict, tuple(d.u)))
        finally:
            robust.StepLevels.vertex_bounds = saved
        verdicts.append(got)
    assert verdicts[0] == verdicts[1]
    assert {v for v, _ in verdicts[0]} >= {"accepted", "rejected_safety"}


@pytest.mark.parametrize("name", CERTS)
def test_the_vertex_check_is_never_tighter_than_the_level_and_within_the_supervisors(name: str) -> None:
    cert, setup, ps = _vertex_setup(name)
    _, worst, box_setup = _setup(name)
    assert box_setup.levels.per_step.loosest < ps.loosest <= cert.c1
    assert ps.worst == worst.c1_check and box_setup.levels.per_step.worst == 0.0  # the fast path: vertex only
    assert setup.sup.c1_check == pytest.approx(ps.loosest, rel=0, abs=0)
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    rng = np.random.default_rng(5)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    looser = 0
    for _ in range(400):
        x = _in_S(cert, rng, rng.uniform(0.5, 1.0))
        u = rng.uniform(lo, hi)
        u_prev = None if rng.random() < 0.2 else rng.uniform(lo, hi)
        y = cert.A @ x + cert.B @ u
        q = float(np.sum((Linv @ y) ** 2))
        vq = ps.vertex_quadratic(y, ps.box(x, u, u_prev))
        if q <= ps.level(x, u, u_prev):  # passes the triangle level: passes every vertex
            assert vq <= cert.c1 * (1 + 1e-12)
        if vq <= cert.c1:  # passes every vertex: inside the Supervisor's level
            assert q <= ps.loosest * (1 + 1e-12)
            looser += q > ps.level(x, u, u_prev)
        if q < ps.worst - EPS_B:  # within the worst-case level: accepted by safety without the box
            setup.sup.reset(np.zeros(cert.n))
            assert supervise(setup.sup, x, u, None, u_prev, ps).verdict != "rejected_safety"
    assert looser > 0  # something to gain over the level


@pytest.mark.parametrize("name", CERTS)
def test_an_input_passing_the_vertex_check_keeps_the_true_state_in_S(name: str) -> None:
    cert, _, ps = _vertex_setup(name)

    def excess(xm: np.ndarray, u: np.ndarray, u_prev: np.ndarray) -> float:
        return ps.vertex_quadratic(cert.A @ xm + cert.B @ u, ps.box(xm, u, u_prev)) - cert.c1

    assert _worst_at_the_edge(cert, excess, 8) > 0.9


def test_a_log_without_the_check_named_replays_with_the_level() -> None:
    from guard.log.replay import _per_step

    assert _per_step({"per_step": True}) == "box"
    assert _per_step({"per_step": True, "per_step_check": "vertex"}) == "vertex"
    assert _per_step({}) is False
    with pytest.raises(ValueError, match="unknown per-step check"):
        _per_step({"per_step": True, "per_step_check": "nope"})
    with pytest.raises(Exception, match="per-step check"):
        make_supervisor(load_certificate("px4_lag_2d"), "paper", "auto", per_step="nope")


@pytest.mark.parametrize("check", ["vertex", "signed"])
def test_the_vertex_check_with_a_timing_bound_accepts_only_what_a_sound_bound_covers(check: str) -> None:
    """Real time (an application-timing bound eps): a proposal passes the safety monitor only if the
    vertex maximum plus the timing deviation's own worst case, or the level with the joint worst
    case, stays in S (signed: both of f + c_k over W'_k)."""
    from guard.decide.timing import TimingBound

    cert, setup, ps = (_vertex_setup if check == "vertex" else _signed_setup)("px4_lag_2d")
    sup = setup.sup
    tb = TimingBound.for_lag(cert.Q, cert.dt, 0.001, 0.15)
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    rng = np.random.default_rng(9)
    accepted = by_vertex = 0
    for _ in range(300):
        x = _in_S(cert, rng, rng.uniform(0.5, 0.98))
        u = rng.uniform(cert.input_box.lower, cert.input_box.upper)
        u_prev = np.clip(u + rng.uniform(-0.3, 0.3, cert.m), cert.input_box.lower, cert.input_box.upper)
        sup.reset(np.zeros(cert.n))
        d = supervise(sup, x, u, tb, u_prev, ps)
        if d.verdict == "rejected_safety" or (d.verdict == "rejected_security" and d.reason != "OP infeasible"):
            continue  # the safety monitor's rejection (or a re-check's): nothing accepted
        accepted += 1  # passed the safety monitor (the witness, from 0 here, may still refuse)
        y = cert.A @ x + cert.B @ u
        c = ps.shift(u, u_prev)
        assert (c is None) == (check == "vertex")
        y = y if c is None else y + c
        vq = ps.vertex_quadratic(y, ps.box(x, u, u_prev))
        wt = tb.worst_quadratic(np.zeros(cert.n), u_prev - u)
        vertex_ok = (math.sqrt(vq) + math.sqrt(wt)) ** 2 <= cert.c1
        level_ok = tb.worst_quadratic(y, u_prev - u) <= min(sup.c1_check, ps.level(x, u, u_prev))
        assert vertex_ok or level_ok
        by_vertex += vertex_ok and not level_ok
        assert float(np.sum((Linv @ (cert.A @ x + cert.B @ u)) ** 2)) <= sup.c1_check
    assert accepted > 0 and by_vertex > 0


def test_a_check_that_fails_refuses_the_proposal() -> None:
    """Supervisor.step's check: a proposal it refuses, or whose check raises, is rejected_safety
    with the fallback flown; one it lets through is decided as without it."""
    cert = load_certificate("px4_lag_2d")
    sup = make_supervisor(cert, "paper", "auto").sup
    x = np.zeros(cert.n)
    u = np.full(cert.m, 0.01)
    seen = []

    def refuse(ly, q, u_arr, xv):
        seen.append((ly.copy(), q, u_arr.copy(), xv.copy()))
        return "not today", 0.5

    def broken(ly, q, u_arr, xv):
        raise ZeroDivisionError

    sup.reset(x)
    plain = sup.step(x, u)
    for chk, why in ((refuse, "not today"), (broken, "safety check failed (ZeroDivisionError)")):
        sup.reset(x)
        d = sup.step(x, u, chk)
        assert d.verdict == "rejected_safety" and d.reason.startswith(why)
        assert np.array_equal(d.u, sup.fallback(x))
    ly, q, u_arr, xv = seen[0]
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    assert np.allclose(ly, Linv @ (cert.A @ x + cert.B @ u)) and q == pytest.approx(float(ly @ ly))
    assert np.array_equal(u_arr, u) and np.array_equal(xv, x)
    sup.reset(x)
    d = sup.step(x, u, lambda *a: None)
    assert (d.verdict, tuple(d.u)) == (plain.verdict, tuple(plain.u))


# ------------------------------------------------ the delay term's sign (the signed check, the guard's)


def _signed_setup(name: str):
    cert = load_certificate(name)
    setup = make_supervisor(cert, "paper", "auto", per_step="signed")
    ps = setup.levels.per_step
    assert ps is not None and ps.exact and ps.signed
    assert setup.info["per_step_check"] == "signed"
    return cert, setup, ps


def _signed_quadratic(cert, ps, xm, u, u_prev) -> float:
    y = cert.A @ xm + cert.B @ u
    c = ps.shift(u, u_prev)
    return ps.vertex_quadratic(y if c is None else y + c, ps.box(xm, u, u_prev))


@pytest.mark.parametrize("name", CERTS)
def test_the_shifted_box_holds_the_true_step(name: str) -> None:
    """x+ - f(x_m, u) - c_k lies in W'_k for a vehicle anywhere in the budget: the time constant
    anywhere in its range (its ends included), u(k-1) flown for any d in [0, delay], any estimate
    error and process disturbance in their boxes; and W'_k plus c_k lies inside the centred W_k."""
    cert, _, ps = _signed_setup(name)
    mm = certified_mismatch(cert)
    rng = np.random.default_rng(21)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    e_b, w_b = np.asarray(mm.estimate_e), np.asarray(mm.process_w)
    tight = 0.0
    for i in range(600):
        x = _in_S(cert, rng, rng.uniform(0.0, 1.0))
        u, u_prev = rng.uniform(lo, hi), rng.uniform(lo, hi)
        tau = mm.tau_range[i % 2] if i % 3 == 0 else rng.uniform(*mm.tau_range)
        d = (0.0, mm.delay)[i % 2] if i % 5 == 0 else rng.uniform(0.0, mm.delay)
        e = rng.uniform(-1.0, 1.0, cert.n) * e_b
        w = rng.uniform(-1.0, 1.0, cert.n) * w_b
        xm = x + e
        xn = _true_next(cert, mm, x, u, u_prev, tau, d, w)
        c = ps.shift(u, u_prev)
        box = ps.box(xm, u, u_prev)
        r = xn - (cert.A @ xm + cert.B @ u) - c
        assert np.all(np.abs(r) <= box), (r, box)
        tight = max(tight, float(np.max(np.abs(r) / box)))
        centred = StepLevels.for_certificate(cert, exact=True).box(xm, u, u_prev)
        assert np.all(np.abs(c) + box <= centred * (1 + 1e-12))
    assert tight > 0.5  # the draws reached into the box
    assert ps.shift(u, None) is None  # u(k-1) unknown: the sign is not known


@pytest.mark.parametrize("name", CERTS)
def test_an_input_passing_the_signed_check_keeps_the_true_state_in_S(name: str) -> None:
    cert, _, ps = _signed_setup(name)

    def excess(xm: np.ndarray, u: np.ndarray, u_prev: np.ndarray) -> float:
        return _signed_quadratic(cert, ps, xm, u, u_prev) - cert.c1

    assert _worst_at_the_edge(cert, excess, 9) > 0.9


@pytest.mark.parametrize("name", CERTS)
def test_the_signed_check_accepts_what_the_vertex_check_accepts_and_more(name: str) -> None:
    """Decided through supervise: every proposal the vertex check lets past the safety monitor the
    signed check lets past too, some only the signed one does, and each that passes it has f inside
    the Supervisor's level (at most c1)."""
    cert, setup, ps = _signed_setup(name)
    _, vsetup, vps = _vertex_setup(name)
    assert vps.loosest <= ps.loosest <= cert.c1
    assert setup.sup.c1_check == ps.loosest and ps.worst == vps.worst
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    rng = np.random.default_rng(23)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    gained = 0
    for i in range(160):
        x = _in_S(cert, rng, rng.uniform(0.5, 1.0))
        u = rng.uniform(lo, hi)
        u_prev = None if i % 10 == 0 else rng.uniform(lo, hi)
        if i % 2:  # just past the vertex check's edge along x (bisection), where the two can differ
            def vx(t: float, x: np.ndarray = x, u: np.ndarray = u, up: np.ndarray | None = u_prev) -> float:
                return vps.vertex_quadratic(cert.A @ (t * x) + cert.B @ u, vps.box(t * x, u, up)) - cert.c1
            if vx(0.0) < 0.0 < vx(2.0):
                a, b = 0.0, 2.0
                for _ in range(30):
                    a, b = ((a + b) / 2, b) if vx((a + b) / 2) <= 0.0 else (a, (a + b) / 2)
                x = b * x
        got = []
        for s in (setup, vsetup):
            s.sup.reset(np.zeros(cert.n))
            got.append(supervise(s.sup, x, u, None, u_prev, s.levels.per_step).verdict != "rejected_safety")
        assert got[0] or not got[1]
        gained += got[0] and not got[1]
        y = cert.A @ x + cert.B @ u
        if _signed_quadratic(cert, ps, x, u, u_prev) <= cert.c1:
            assert float(np.sum((Linv @ y) ** 2)) <= ps.loosest
        if u_prev is None:
            assert got[0] == got[1]  # no sign to use
    assert gained > 0


def test_a_signed_log_replays_with_the_signed_check() -> None:
    from guard.log.replay import _per_step

    assert _per_step({"per_step": True, "per_step_check": "signed"}) == "signed"
