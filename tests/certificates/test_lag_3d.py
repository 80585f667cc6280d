"""The lag model in three axes: the shipped px4_lag_3d certificate verifies against its whole budget,
and guarded runs at the budget's extremes stay safe and opaque (campaign --budget)."""

from __future__ import annotations

from certificates import load_certificate
from certificates.model import lag_integrator
from certificates.verify import verify
from sim.program.campaign import run_campaign


def test_the_3d_profile_verifies_with_every_budget_check() -> None:
    cert = load_certificate("px4_lag_3d")
    assert (cert.n, cert.m, cert.q) == (9, 3, 3)
    A, B = lag_integrator(0.1, 0.15, 3)
    assert abs(cert.A - A).max() < 1e-12 and abs(cert.B - B).max() < 1e-12
    rep = verify(cert)
    assert rep.ok, rep.failure_lines()
    for name in ("S_mismatch_invariant", "SO_mismatch_invariant", "K_in_U_mismatch", "Ko_in_U_mismatch"):
        assert rep.check(name).passed


def test_3d_guarded_runs_at_the_budget_extremes_stay_safe_and_opaque() -> None:
    res = run_campaign("px4_lag_3d", "tracker", runs=4, steps=150, seed=5, policies=("paper",), workers=1,
                       quiet=True, budget=True)
    b = res["guarded_budget"]
    assert b["safe_pct"] == 100.0 and b["opaque_pct"] == 100.0 and b["accepted_pct"] > 5.0
    assert res["_arms"]["budget"].X.shape == (4, 151, 9)
