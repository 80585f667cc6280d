"""The security OP's exact box minimum (m = 1 to 4) against an independent solver, and in the
Supervisor against OSQP's answer on campaign steps (3-D paper OP, 2-D central witness)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from certificates import load_certificate
from guard.decide.op import SecurityOP
from guard.decide.supervisor import Supervisor
from sim.agents import make_agent


def _obj(H: np.ndarray, g: np.ndarray, u: np.ndarray) -> float:
    return float(u @ H @ u - 2.0 * g @ u)


@settings(max_examples=150, deadline=None)
@given(m=st.sampled_from([1, 2, 3, 4]), seed=st.integers(0, 2**32 - 1))
def test_box_min_is_the_minimum_over_the_box(m: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    F = rng.normal(size=(2 * m + 2, m)) * rng.uniform(0.1, 10.0, size=m)
    lo, hi = -rng.uniform(0.2, 3.0, m), rng.uniform(0.2, 3.0, m)
    op = SecurityOP(F, np.eye(m), lo, hi)
    assert op._enum is not None
    H = F.T @ F
    g = rng.normal(size=m) * rng.choice([0.1, 10.0, 1000.0])
    u = op._box_min(g)
    assert u is not None and np.all(u >= lo) and np.all(u <= hi)
    ref = minimize(lambda v: _obj(H, g, v), np.zeros(m), jac=lambda v: 2.0 * (H @ v - g),
                   bounds=list(zip(lo, hi, strict=True)), method="L-BFGS-B",
                   options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10_000})
    scale = 1.0 + abs(_obj(H, g, np.clip(ref.x, lo, hi)))
    assert _obj(H, g, u) <= _obj(H, g, np.clip(ref.x, lo, hi)) + 1e-9 * scale
    # and no vertex or face centre of the box does better (a check that cannot be fooled by L-BFGS-B)
    corners = np.array(np.meshgrid(*[[lo[i], 0.0, hi[i]] for i in range(m)])).reshape(m, -1).T
    assert all(_obj(H, g, u) <= _obj(H, g, c) + 1e-9 * scale for c in corners)


@pytest.mark.parametrize(("cert_name", "policy"), [("quadrotor_3d", "paper"), ("quadrotor_2d", "central")])
def test_the_supervisor_decides_as_with_osqp_and_its_witness_inputs_agree(cert_name: str, policy: str) -> None:
    cert = load_certificate(cert_name)
    exact, osqp_ = Supervisor(cert, policy), Supervisor(cert, policy)  # type: ignore[arg-type]
    osqp_._op._enum = None  # the same OP answered by OSQP
    agent = make_agent("adversarial", input_box=(cert.input_box.lower, cert.input_box.upper))
    rng = np.random.default_rng(2)
    x = rng.uniform(cert.secret_set.lower, cert.secret_set.upper)
    exact.reset(x)
    osqp_.reset(x)
    agent.reset(x, seed=4)
    calls = []
    inner = exact._op._box_min
    exact._op._box_min = lambda g: calls.append(1) or inner(g)  # type: ignore[method-assign]
    for k in range(400):
        u_ai = agent.act(k, x, exact.xhat)
        d1, d2 = exact.step(x, u_ai), osqp_.step(x, u_ai)
        assert d1.verdict == d2.verdict, k
        assert np.allclose(d1.uhat, d2.uhat, atol=1e-5), (k, d1.uhat, d2.uhat)
        osqp_._xhat = exact.xhat.copy()  # keep the two on one witness path
        x = cert.A @ x + cert.B @ d1.u
    assert len(calls) > 10  # the steps where u_t was not a witness went through the exact minimum
