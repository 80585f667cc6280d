"""The Supervisor (Algorithm 1) on the lag model with the certificate's whole mismatch budget
(guard.decide.robust.mismatch_levels, Supervisor(estimate_e=...)): deciding on noisy measurements of a
vehicle whose response time, delay and disturbances sit at the budget's extremes, the true state
stays in S and the true pair in S_O, every residual is within the stated bound, and the start check
covers the estimate error."""

from __future__ import annotations

import numpy as np
import pytest

from certificates.format import load_certificate
from certificates.model import lag_closed_form
from certificates.verify import augmented_transform
from guard.decide.robust import make_supervisor, mismatch_levels

CERT = load_certificate("px4_lag_2d")
MM = CERT.raw["mismatch"]


def _true_step(x, u, u_prev, tau, d, w):
    A, B = lag_closed_form(CERT.dt, tau, 2)
    Bl = lag_closed_form(CERT.dt - d, tau, 2)[1]
    return A @ x + B @ u + (B - Bl) @ (u_prev - u) + w


def test_auto_takes_the_budget_and_tightens_acceptance() -> None:
    setup = make_supervisor(CERT, "paper", "auto")
    lv = setup.levels
    assert lv is not None and lv.residual_bound is not None and lv.estimate_e is not None
    assert 0 < setup.sup.c1_check < CERT.c1 and 0 < setup.sup.c2_check < CERT.c2
    assert "mismatch" in setup.info and "certified mismatch budget" in lv.basis
    assert np.all(lv.residual_bound > lv.w_bound)
    # without the budget section nothing is tightened (the default keeps today's behaviour)
    raw = dict(CERT.raw)
    raw.pop("mismatch")
    from certificates.format import parse_certificate

    plain = make_supervisor(parse_certificate(raw), "paper", "auto")
    assert plain.levels is None and plain.sup.c1_check == CERT.c1
    with pytest.raises(Exception, match="no \\(well-formed\\) mismatch"):
        mismatch_levels(parse_certificate(raw))


def test_the_start_check_covers_the_estimate_error() -> None:
    sup = make_supervisor(CERT, "paper", "auto").sup
    e = np.array(MM["estimate_e"])
    x0 = np.array([-0.25, 0.0, 0.0, 0.0, 0.0, 0.0])
    sup.reset(x0 + 0.9 * e)  # measured a little outside X0 (v = a = 0 exactly there): accepted
    with pytest.raises(ValueError, match="not in the initial set"):
        sup.reset(x0 + np.array([0, 0.1, 0, 0, 0, 0]))  # 10 cm/s off: beyond the error bound
    exact = make_supervisor(CERT, "paper", None).sup  # no budget: the exact state, as before
    with pytest.raises(ValueError, match="not in the initial set"):
        exact.reset(x0 + 0.9 * e)
    # a measured start whose error box meets the secret set is treated as secret
    sup.reset(np.array([-0.005, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert sup.secret_start


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_flying_at_the_budget_extremes_the_truth_stays_in_s_and_so(seed: int) -> None:
    setup = make_supervisor(CERT, "paper", "auto")
    sup, lv = setup.sup, setup.levels
    assert lv is not None
    rng = np.random.default_rng(seed)
    e, w = np.array(MM["estimate_e"]), np.array(MM["process_w"])
    taus, delay = MM["tau_range"], MM["delay"]
    lo, hi = CERT.input_box.lower, CERT.input_box.upper
    L = np.linalg.cholesky(CERT.Q)
    T = augmented_transform(6)
    Wz = T @ CERT.Qo @ T.T
    Lw = np.linalg.cholesky((Wz + Wz.T) / 2)
    x = np.array([rng.uniform(-0.5, 0.0), 0.0, 0.0, rng.uniform(-0.05, 0.05), 0.0, 0.0])
    xm = x + rng.choice([-1.0, 1.0], 6) * e * rng.uniform(0, 1)
    sup.reset(xm)
    u_prev = np.zeros(2)
    accepted = 0
    target = rng.uniform(-8, 8, size=2)
    worst = 0.0
    for k in range(600):
        if k % 100 == 0:
            target = rng.uniform(-8, 8, size=2)
        # an AI that flies hard towards a target, sometimes anywhere in U
        ai = np.clip(1.5 * (target - xm[[0, 3]]) - 2.0 * xm[[1, 4]], lo, hi)
        if rng.random() < 0.2:
            ai = rng.uniform(lo, hi)
        d = sup.step(xm, ai.tolist())
        accepted += d.accepted
        tau = float(rng.choice(taus))
        dl = float(rng.choice([0.0, delay]))
        x_prev_m, u = xm, d.u
        x = _true_step(x, u, u_prev, tau, dl, rng.choice([-1.0, 1.0], 6) * w)
        u_prev = u
        xm = x + rng.choice([-1.0, 1.0], 6) * e
        r = float(np.linalg.norm(np.linalg.solve(L, x)) ** 2) / CERT.c1
        ro = float(np.linalg.norm(np.linalg.solve(Lw, T @ np.concatenate([x, sup.xhat]))) ** 2) / CERT.c2
        worst = max(worst, r, ro)
        assert r <= 1.0 and ro <= 1.0, (k, r, ro)
        assert float(np.max(CERT.H @ x)) <= 1.0
        assert not lv.exceeds(xm - sup.predict(x_prev_m, u))
    assert accepted > 100  # the AI keeps its use
    assert worst > 0.5  # the flights went near the edge of the sets


def test_the_vehicle_link_flies_the_lag_layout_and_the_double_integrators_deadman_check_refuses_it() -> None:
    from guard.decide.axes import vehicle_axes
    from guard.decide.deadman import DeadmanCheck
    from guard.decide.deadman_lag import LagDeadmanCheck

    ax = vehicle_axes(CERT)  # [p, v, a] per axis, the certificate's tau
    assert ax.lag and ax.lag_tau == CERT.raw["model"]["tau"] and ax.n == CERT.n
    with pytest.raises(ValueError, match="dead-man check needs"):
        DeadmanCheck(CERT, 1.0)  # the double integrator's check: the lag model has its own
    assert LagDeadmanCheck(CERT, 0.3).tau == ax.lag_tau
