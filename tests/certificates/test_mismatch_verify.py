"""The verifier against the whole mismatch budget (certificates.verify, certificates.mismatch):
a budget just beyond the certified one fails and just inside passes (bisection), the bound is the
exact one where it can be computed exactly, and a Monte Carlo of the true closed loop (continuous lag
with the extreme time constants, the delay, the estimate error and the process disturbance at their
bounds) never leaves S or S_O."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from certificates.format import Box, load_certificate, parse_certificate, with_changes
from certificates.mismatch import Mismatch, fallback_uncertainty, model_info
from certificates.model import lag_closed_form
from certificates.verify import augmented_transform, mismatch_invariance, robust_invariance, verify

CERT = load_certificate("px4_lag_2d")
MISMATCH_CHECKS = ("S_mismatch_invariant", "SO_mismatch_invariant", "K_in_U_mismatch", "Ko_in_U_mismatch")


def _scaled(s: float):
    """The shipped certificate claiming s times its budget (tau range about tau scaled too)."""
    raw = copy.deepcopy(dict(CERT.raw))
    mm = raw["mismatch"]
    tau = raw["model"]["tau"]
    mm["process_w"] = [s * v for v in mm["process_w"]]
    mm["estimate_e"] = [s * v for v in mm["estimate_e"]]
    mm["delay"] = s * mm["delay"]
    mm["tau_range"] = [tau - s * (tau - mm["tau_range"][0]), tau + s * (mm["tau_range"][1] - tau)]
    return parse_certificate(raw)


def _passes(s: float) -> bool:
    rep = verify(_scaled(s))
    return all(rep.check(name).passed for name in MISMATCH_CHECKS)


def test_the_shipped_profile_certificate_verifies_with_every_budget_check() -> None:
    rep = verify(CERT)
    assert rep.ok, rep.failure_lines()
    names = [c.name for c in rep.checks]
    for name in (*MISMATCH_CHECKS, "model_zoh"):
        assert name in names
    assert rep.check("model_zoh").ref == "lag"
    assert 0 < rep.check("S_mismatch_invariant").margin < 0.05  # reported, and the budget is tight


def test_just_beyond_the_certified_budget_fails_and_just_inside_passes() -> None:
    lo, hi = 1.0, 1.0
    assert _passes(lo)
    while _passes(hi):
        hi *= 1.5
        assert hi < 50
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _passes(mid) else (lo, mid)
    assert hi / lo < 1.001
    assert _passes(lo * 0.999)
    rep = verify(_scaled(hi * 1.001))
    assert not rep.ok
    assert {c.name for c in rep.failed} <= set(MISMATCH_CHECKS)
    assert any("mismatch" in line for line in rep.failure_lines())


def test_a_certificate_for_a_smaller_budget_fails_the_larger_one() -> None:
    raw = copy.deepcopy(dict(CERT.raw))
    raw["mismatch"]["estimate_e"] = [3 * v for v in raw["mismatch"]["estimate_e"]]
    rep = verify(parse_certificate(raw))
    assert not rep.check("S_mismatch_invariant").passed or not rep.check("SO_mismatch_invariant").passed


def test_a_malformed_budget_or_a_wrong_tau_fails_with_its_key() -> None:
    raw = copy.deepcopy(dict(CERT.raw))
    raw["mismatch"]["delay"] = 0.5
    rep = verify(parse_certificate(raw))
    assert [c.name for c in rep.failed] == ["mismatch_budget"]
    assert "mismatch.delay" in rep.check("mismatch_budget").text
    bad = with_changes(CERT, **{"model.tau": 0.17})
    rep = verify(bad)
    assert "model_zoh" in [c.name for c in rep.failed]


def test_the_grouped_bound_is_the_exact_one_for_one_group() -> None:
    """With one group and no tau range, the bound is the trust-region maximum itself."""
    c = load_certificate("quadrotor_2d")
    w = np.array([0.002, 0.01, 0.002, 0.01])
    L = np.linalg.cholesky(c.Q)
    exact = robust_invariance(L, c.A + c.B @ c.K, Box(-w, w).vertices(), c.c1)
    unc = fallback_uncertainty(c.A, c.B, c.K, model_info(c.raw["model"], 4), Mismatch(w, np.zeros(4)),
                               np.array([4.0, 4.0]))
    val, fig = mismatch_invariance(np.array(c.Q), c.c1, unc)
    assert val == pytest.approx(exact, rel=1e-9) and fig["groups"] == 1.0


def _true_step(x: np.ndarray, u: np.ndarray, u_prev: np.ndarray, tau: float, d: float, w: np.ndarray,
               dt: float) -> np.ndarray:
    """The lag model with time constant tau, u_prev acting for d s, then u; plus w."""
    A, B = lag_closed_form(dt, tau, 2)
    Bl = lag_closed_form(dt - d, tau, 2)[1] if d < dt else np.zeros_like(B)
    return A @ x + B @ u + (B - Bl) @ (u_prev - u) + w


def test_monte_carlo_with_extreme_disturbances_never_leaves_s_or_so() -> None:
    c = CERT
    mm = c.raw["mismatch"]
    w, e = np.array(mm["process_w"]), np.array(mm["estimate_e"])
    taus, delay, dt = mm["tau_range"], mm["delay"], c.dt
    lo, hi = c.input_box.lower, c.input_box.upper
    L = np.linalg.cholesky(c.Q)
    T = augmented_transform(6)
    Wz = T @ c.Qo @ T.T
    Lw = np.linalg.cholesky((Wz + Wz.T) / 2)
    rng = np.random.default_rng(11)
    worst_s = worst_o = 0.0
    bound_s, bound_o = verify(c).figures["rho_S_mismatch"], verify(c).figures["rho_SO_mismatch"]
    for _run in range(60):
        y = rng.normal(size=6)
        x = L @ (y / np.linalg.norm(y)) * np.sqrt(c.c1) * 0.9999  # on the boundary of S
        yo = rng.normal(size=12)
        wv = Lw @ (yo / np.linalg.norm(yo)) * np.sqrt(c.c2) * 0.9999
        z = np.linalg.solve(T, wv)  # on the boundary of S_O
        xo, xhat = z[:6], z[6:]
        u_prev = u_prev_o = rng.choice([-1.0, 1.0], size=2) * hi
        for _k in range(40):
            tau = float(rng.choice(taus))
            d = float(rng.choice([0.0, delay]))
            sgn = lambda: rng.choice([-1.0, 1.0], size=6)  # noqa: E731
            u = np.clip(c.K @ (x + sgn() * e), lo, hi)
            x = _true_step(x, u, u_prev, tau, d, sgn() * w, dt)
            u_prev = rng.choice([-1.0, 1.0], size=2) * hi  # the next step may follow any input in U
            r = float(np.linalg.norm(np.linalg.solve(L, x)) / np.sqrt(c.c1))
            worst_s = max(worst_s, r)
            assert r <= 1.0
            em = sgn() * e
            zm = np.concatenate([xo + em, xhat])
            uo = np.clip(c.K @ (xo + em), lo, hi)
            uh = np.clip(c.Ko @ zm, lo, hi)
            xo = _true_step(xo, uo, u_prev_o, tau, d, sgn() * w, dt)
            xhat = c.A @ xhat + c.B @ uh
            u_prev_o = rng.choice([-1.0, 1.0], size=2) * hi
            ro = float(np.linalg.norm(np.linalg.solve(Lw, T @ np.concatenate([xo, xhat]))) / np.sqrt(c.c2))
            worst_o = max(worst_o, ro)
            assert ro <= 1.0
            assert float(np.max(c.H @ x)) <= 1.0
    # the verifier's figures bound what was seen (the first step from the boundary is the worst case)
    assert worst_s <= bound_s and worst_o <= bound_o
    assert worst_s > 0.9 and worst_o > 0.9
