"""Algorithm 1: the Supervisor's decisions and guarantees."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from certificates import load_certificate
from guard import EPS_B, Supervisor
from guard.decide.opacity import witness_check

CERT = load_certificate("quadrotor_2d")
SECRET = CERT.secret_set
NONSECRET = CERT.initial_set[0]

valid_u = st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=2, max_size=2)
hostile_u = st.one_of(
    st.none(),
    st.just([math.nan, 0.0]),
    st.just([math.inf, 1.0]),
    st.just([0.0]),
    st.just([0.0, 0.0, 0.0]),
    st.just("2.0,2.0"),
    st.just({"a": 1}),
    st.just([True, False]),
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=4),
    st.lists(st.floats(-1e9, 1e9), min_size=2, max_size=2),
)
proposal = st.one_of(valid_u, valid_u, valid_u, hostile_u)


def point_in(box, fr: list[float]) -> np.ndarray:  # type: ignore[no-untyped-def]
    return box.lower + (box.upper - box.lower) * np.asarray(fr)


fractions = st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    fr=fractions,
    secret=st.booleans(),
    policy=st.sampled_from(["paper", "central"]),
    props=st.lists(proposal, min_size=1, max_size=150),
    greedy=st.booleans(),
)
def test_any_inputs_keep_safety_and_opacity(fr, secret, policy, props, greedy) -> None:  # type: ignore[no-untyped-def]
    """For any AI input sequence and any start in X0: x stays in S, (x, x_hat) in S_O, witness valid."""
    x = point_in(SECRET if secret else NONSECRET, fr)
    sup = Supervisor(CERT, policy)
    xhat0 = sup.reset(x)
    xs, uhats = [x], []
    for i, p in enumerate(props):
        if greedy and i % 2:  # push hard toward the fence along the current velocity
            p = [2.0 * math.copysign(1.0, x[1] or 1.0), 2.0 * math.copysign(1.0, x[3] or 1.0)]
        d = sup.step(x, p)
        assert CERT.input_box.contains(d.u)
        assert CERT.input_box.contains(d.uhat)
        if d.verdict == "accepted":
            assert np.array_equal(d.u, np.asarray(p, dtype=float))
        x = CERT.A @ x + CERT.B @ d.u
        assert sup.barrier(x) <= 0.0
        assert sup.barrier_o(x, sup.xhat) <= 0.0
        xs.append(x)
        uhats.append(d.uhat)
    if sup.secret_start:
        res = witness_check(CERT, np.array(xs), xhat0, np.array(uhats))
        assert res.ok, res.reason


def test_long_flight_toward_the_fence_stays_safe() -> None:
    for policy in ("paper", "central"):
        sup = Supervisor(CERT, policy)
        x = SECRET.upper.copy()
        xhat0 = sup.reset(x)
        xs, uh, verdicts = [x], [], set()
        for _ in range(3000):  # 300 s of full acceleration north-east
            d = sup.step(x, [2.0, 2.0])
            verdicts.add(d.verdict)
            x = CERT.A @ x + CERT.B @ d.u
            xs.append(x)
            uh.append(d.uhat)
            assert sup.barrier(x) <= 0 and sup.barrier_o(x, sup.xhat) <= 0
        assert {"accepted", "rejected_safety"} <= verdicts
        assert witness_check(CERT, np.array(xs), xhat0, np.array(uh)).ok


@pytest.mark.parametrize(
    "bad, verdict",
    [
        (None, "no_proposal"),
        ([math.nan, 0.0], "rejected_invalid"),
        ([0.0, math.inf], "rejected_invalid"),
        ([0.5], "rejected_invalid"),
        ([0.5, 0.5, 0.5], "rejected_invalid"),
        ([2.5, 0.0], "rejected_invalid"),
        ("0.5,0.5", "rejected_invalid"),
        ([True, 0.0], "rejected_invalid"),
        (object(), "rejected_invalid"),
        (np.array([0.1, -0.1]), "accepted"),
    ],
)
def test_invalid_proposals_are_never_applied(bad: object, verdict: str) -> None:
    sup = Supervisor(CERT)
    x = np.array([0.2, 0.1, 0.0, -0.1])
    sup.reset(x)
    d = sup.step(x, bad)
    assert d.verdict == verdict
    if verdict != "accepted":
        assert np.allclose(d.u, CERT.K @ x)
        assert d.reason


def test_fallback_is_the_certified_advisor() -> None:
    sup = Supervisor(CERT)
    x = np.array([0.4, 0.8, 0.2, 0.8])
    sup.reset(x)
    xh = sup.xhat
    d = sup.step(x, None)
    assert np.allclose(d.u, CERT.K @ x)
    assert np.allclose(d.uhat, CERT.Ko @ np.concatenate([x, xh]))
    assert np.allclose(sup.xhat, CERT.A @ xh + CERT.B @ d.uhat)


def test_safety_monitor_rejects_a_step_out_of_S() -> None:
    sup = Supervisor(CERT)
    x0 = np.array([0.5, 0.85, 0.3, 0.85])
    sup.reset(x0)
    # a state right at the velocity fence, pushing further out
    x = np.array([0.0, 2.97, 0.0, 0.0])
    d = sup.step(x, [2.0, 0.0])
    assert d.verdict == "rejected_safety"
    assert d.barrier is not None and d.barrier > 0


def test_security_monitor_rejects_when_the_witness_cannot_follow() -> None:
    """The adversarial agent drives x away from the witness: the security monitor must step in."""
    from sim.agents import make_agent

    for policy in ("paper", "central"):
        sup = Supervisor(CERT, policy)
        x = np.array([0.5, 0.85, 0.3, 0.85])
        sup.reset(x)
        agent = make_agent("adversarial")
        agent.reset(x, 0)
        seen = []
        for k in range(600):
            d = sup.step(x, agent.act(k, x, sup.xhat))
            seen.append(d.verdict)
            x = CERT.A @ x + CERT.B @ d.u
            assert sup.barrier(x) <= 0.0 and sup.barrier_o(x, sup.xhat) <= 0.0
        assert {"rejected_safety", "rejected_invalid", "accepted"} <= set(seen)
        if policy == "paper":  # the central witness stays deep inside S_O and is rarely cornered
            assert "rejected_security" in seen


def test_solver_answer_is_rechecked(monkeypatch: pytest.MonkeyPatch) -> None:
    """A solver that lies (returns an infeasible point) cannot get an input accepted."""
    sup = Supervisor(CERT, "central")
    x = np.array([0.5, 0.85, 0.0, 0.0])
    sup.reset(x)

    class Lying:
        x = np.array([-2.0, 2.0])  # corner far from the minimiser

    sup._op._enum = None  # OSQP answers (as for m > 4 or an ill-conditioned F'F)
    monkeypatch.setattr(sup._op._osqp, "solve", lambda **kw: Lying())
    for _ in range(40):
        d = sup.step(x, [2.0, 0.0])
        if d.verdict == "accepted":
            nxt = CERT.A @ x + CERT.B @ d.u
            assert sup.barrier_o(nxt, sup.xhat) <= -EPS_B
        x = CERT.A @ x + CERT.B @ d.u


def test_paper_op_matches_a_reference_solver() -> None:
    cp = pytest.importorskip("cvxpy")
    rng = np.random.default_rng(3)
    sup = Supervisor(CERT, "paper")
    x = np.array([0.5, 0.85, 0.3, -0.85])
    sup.reset(x)
    checked = 0
    for _ in range(400):
        u_ai = rng.uniform(-2, 2, 2)
        xh = sup.xhat
        d = sup.step(x, u_ai)
        if d.verdict == "accepted" and checked < 25:
            xp = CERT.A @ x + CERT.B @ u_ai
            uh = cp.Variable(2)
            z = cp.hstack([xp, CERT.A @ xh + CERT.B @ uh])
            T = np.block([[np.eye(4), np.zeros((4, 4))], [np.eye(4), -np.eye(4)]])
            W = T @ CERT.Qo @ T.T
            Winv = np.linalg.inv((W + W.T) / 2)
            Winv = (Winv + Winv.T) / 2
            cons = [cp.quad_form(T @ z, Winv) <= CERT.c2 - EPS_B, uh >= -2, uh <= 2]
            obj = cp.Minimize(cp.norm(CERT.C @ xp - CERT.C @ (CERT.A @ xh + CERT.B @ uh)))
            prob = cp.Problem(obj, cons)
            prob.solve(solver="CLARABEL")
            ours = np.linalg.norm(CERT.C @ xp - CERT.C @ (CERT.A @ xh + CERT.B @ d.uhat))
            assert ours <= prob.value + 1e-6
            checked += 1
        x = CERT.A @ x + CERT.B @ d.u
    assert checked >= 10


def test_reset_handles_float32_telemetry() -> None:
    sup = Supervisor(CERT)
    # v = 0 comes back as a tiny float32 residue; p_n on the secret box corner
    x = np.array([np.float32(0.5), 1e-45, np.float32(0.3), -0.0], dtype=np.float64)
    x[0] = np.nextafter(np.float32(0.5), np.float32(1.0))  # one ulp outside X0
    xhat0 = sup.reset(x)
    assert sup.secret_start
    assert CERT.xhat0_set.contains(xhat0)
    # a non-secret start one ulp off the boundary of the first box
    x2 = np.array([-0.25, 0.0, float(np.float32(0.05)), 0.0])  # float32(0.05) > 0.05: outside X0
    assert x2[2] > CERT.initial_set[0].upper[2]
    xh2 = sup.reset(x2)
    assert not sup.secret_start
    assert CERT.initial_set[0].contains(xh2)
    with pytest.raises(ValueError, match="not in the initial set"):
        sup.reset([0.6, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        sup.reset([math.nan, 0, 0, 0])


def test_decisions_are_values_and_deterministic() -> None:
    a, b = Supervisor(CERT), Supervisor(CERT)
    x = np.array([0.1, 0.2, -0.1, 0.3])
    a.reset(x)
    b.reset(x)
    for u in ([1.0, 1.0], [2.0, -2.0], None, [0.3, 0.1]):
        da, db = a.step(x, u), b.step(x, u)
        assert da.verdict == db.verdict
        assert np.array_equal(da.u, db.u) and np.array_equal(da.uhat, db.uhat)
        with pytest.raises(AttributeError):
            da.verdict = "x"  # type: ignore[misc]
        x = CERT.A @ x + CERT.B @ da.u


def test_tightened_levels_are_respected() -> None:
    from guard.decide.robust import robust_levels

    lv = robust_levels(CERT, [5e-4, 5e-4, 5e-4, 5e-4])
    assert lv.c1_check < CERT.c1 and lv.c2_check < CERT.c2
    sup = Supervisor(CERT, c1_check=lv.c1_check, c2_check=lv.c2_check)
    x = SECRET.upper.copy()
    sup.reset(x)
    rng = np.random.default_rng(1)
    for _ in range(2000):
        d = sup.step(x, [2.0, 2.0])
        if d.verdict == "accepted":
            nxt = CERT.A @ x + CERT.B @ d.u
            assert sup.barrier(nxt) + CERT.c1 <= lv.c1_check
        x = CERT.A @ x + CERT.B @ d.u + rng.uniform(-5e-4, 5e-4, 4)
        assert sup.barrier(x) <= 0.0


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    fr=fractions,
    secret=st.booleans(),
    props=st.lists(proposal, min_size=1, max_size=200),
    signs=st.lists(st.lists(st.sampled_from([-1.0, 0.0, 1.0]), min_size=4, max_size=4), min_size=1, max_size=200),
)
def test_certified_disturbance_keeps_the_truth_safe_and_opaque(fr, secret, props, signs) -> None:  # type: ignore[no-untyped-def]
    """With the tightened levels of the certified bound, any disturbance in the box (vertices
    included) keeps the true state in S and the pair (true x, x_hat) in S_O, for any AI input."""
    from certificates.verify import certified_w_bound
    from guard.decide.robust import robust_levels

    wb = certified_w_bound(CERT)
    assert wb is not None
    lv = robust_levels(CERT, wb)
    sup = Supervisor(CERT, c1_check=lv.c1_check, c2_check=lv.c2_check)
    x = point_in(SECRET if secret else NONSECRET, fr)
    sup.reset(x)
    for i, p in enumerate(props):
        if i % 3 == 1:  # greedy pushes mixed in
            p = [2.0 * math.copysign(1.0, x[1] or 1.0), 2.0 * math.copysign(1.0, x[3] or 1.0)]
        d = sup.step(x, p)
        w = wb * np.asarray(signs[i % len(signs)])
        x = CERT.A @ x + CERT.B @ d.u + w
        assert sup.barrier(x) <= 0.0
        assert sup.barrier_o(x, sup.xhat) <= 0.0
