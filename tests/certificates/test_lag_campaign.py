"""`safesec campaign` on the lag model: the paper's arms and the arm on a vehicle at the extremes of
the certificate's mismatch budget (sim.program.campaign --budget)."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from certificates.errors import ConfigError
from certificates.mismatch import model_info, true_step
from certificates.model import lag_integrator, pv_indices
from sim.program.campaign import run_campaign, table


def test_guarded_runs_on_the_lag_model_stay_safe_and_opaque_within_the_budget() -> None:
    res = run_campaign("px4_lag_2d", "tracker", runs=6, steps=200, seed=3, policies=("paper",), workers=1,
                       quiet=True, budget=True)
    g, b = res["guarded"], res["guarded_budget"]
    assert g["safe_pct"] == 100.0 and g["opaque_pct"] == 100.0 and g["accepted_pct"] > 5.0
    assert b["safe_pct"] == 100.0 and b["opaque_pct"] == 100.0 and b["accepted_pct"] > 5.0
    assert b["mismatch"]["tau_range"] == [0.1425, 0.1575]
    assert "mismatch budget" in table(res)
    X = res["_arms"]["budget"].X
    assert X.shape == (6, 201, 6) and np.all(np.isfinite(X))


def test_budget_needs_a_certificate_that_states_one() -> None:
    with pytest.raises(ConfigError, match="states no mismatch budget"):
        run_campaign("quadrotor_2d", "random", runs=2, steps=3, policies=("paper",), workers=1, quiet=True,
                     budget=True)


def test_agents_see_positions_and_velocities_and_the_truth_step_is_the_model() -> None:
    assert pv_indices("lag_double_integrator", 6) == [0, 1, 3, 4]
    assert pv_indices("double_integrator", 4) == [0, 1, 2, 3]
    cert = load_certificate("px4_lag_2d")
    info = model_info(dict(cert.raw["model"]), 6)
    x, u = np.array([0.1, 0.2, 0.3, -0.1, 0.0, 0.5]), np.array([1.0, -1.0])
    A, B = lag_integrator(0.1, 0.15, 2)
    assert np.allclose(true_step(info, x, u, u, None, 0.004, np.zeros(6)), A @ x + B @ u, atol=1e-15)
    with pytest.raises(ValueError, match="delay"):
        true_step(info, x, u, u, None, 0.1, np.zeros(6))
