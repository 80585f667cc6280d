"""The response-lag model (certificates.model) and the spec's lag kind and mismatch budget
(certificates.spec, certificates.mismatch): exact ZOH, closed form, and every bad value named."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from certificates.mismatch import ModelInfo, delay_bound, tau_directions
from certificates.model import (
    LAG_DOUBLE_INTEGRATOR,
    double_integrator,
    lag_closed_form,
    lag_continuous,
    lag_integrator,
    lag_mismatch,
    lag_position_output,
)
from certificates.spec import build_spec, check_spec

SPEC = Path(__file__).resolve().parents[2] / "certificates" / "specs" / "px4_lag_2d.toml"


def _spec() -> dict:
    return tomllib.loads(SPEC.read_text())


@pytest.mark.parametrize(("dt", "tau", "axes"), [(0.1, 0.15, 2), (0.1, 0.05, 3), (0.02, 1.5, 1), (0.1, 0.01, 2)])
def test_expm_and_closed_form_agree_and_keep_the_per_axis_layout(dt: float, tau: float, axes: int) -> None:
    A, B = lag_integrator(dt, tau, axes)
    A2, B2 = lag_closed_form(dt, tau, axes)
    assert A.shape == (3 * axes, 3 * axes) and B.shape == (3 * axes, axes)
    assert np.max(np.abs(A - A2)) < 1e-14 and np.max(np.abs(B - B2)) < 1e-14
    assert lag_mismatch(A, B, dt, tau) is None
    assert lag_position_output(axes).tolist() == np.kron(np.eye(axes), [[1.0, 0.0, 0.0]]).tolist()
    # axis coupling: none (block diagonal), the axis of input k is states 3k..3k+2
    for k in range(axes):
        rows = np.nonzero(B[:, k])[0].tolist()
        assert rows == [3 * k, 3 * k + 1, 3 * k + 2]


def test_the_zoh_is_the_continuous_solution() -> None:
    dt, tau = 0.1, 0.15
    Ac, Bc = lag_continuous(tau, 1)
    A, B = lag_integrator(dt, tau, 1)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x0, u = rng.normal(size=3), float(rng.normal())
        sol = solve_ivp(lambda t, x, u=u: Ac @ x + Bc[:, 0] * u, (0.0, dt), x0, rtol=1e-12, atol=1e-14)
        assert np.allclose(sol.y[:, -1], A @ x0 + B[:, 0] * u, rtol=0, atol=1e-10)


def test_holding_the_achieved_acceleration_is_the_double_integrator_step() -> None:
    dt, tau = 0.1, 0.15
    A, B = lag_integrator(dt, tau, 1)
    Ad, Bd = double_integrator(dt, 1)
    p, v, a = 0.3, -0.7, 1.25
    nxt = A @ [p, v, a] + B[:, 0] * a
    assert np.allclose(nxt[:2], Ad @ [p, v] + Bd[:, 0] * a, atol=1e-15) and nxt[2] == pytest.approx(a, abs=1e-15)


def test_the_wrong_tau_is_named() -> None:
    A, B = lag_integrator(0.1, 0.15, 2)
    why = lag_mismatch(A, B, 0.1, 0.17)
    assert why is not None and "tau = 0.17" in why
    assert "3*axes" in (lag_mismatch(np.eye(4), np.zeros((4, 2)), 0.1, 0.15) or "")


def test_the_shipped_spec_checks_and_builds_the_lag_model() -> None:
    obj = _spec()
    assert check_spec(obj) == []
    spec = build_spec(obj)
    assert spec.kind == LAG_DOUBLE_INTEGRATOR and spec.tau == 0.15
    assert np.array_equal(spec.A, lag_integrator(0.1, 0.15, 2)[0])
    assert spec.mismatch is not None and spec.mismatch.delay == 0.005
    assert spec.mismatch.tau_range == (0.1425, 0.1575)
    assert spec.C.tolist() == lag_position_output(2).tolist()


def _problems_with(change) -> list[str]:
    obj = copy.deepcopy(_spec())
    change(obj)
    return check_spec(obj)


@pytest.mark.parametrize(
    ("change", "key", "rule"),
    [
        (lambda o: o["mismatch"].update(process_w=[0.1] * 4), "mismatch.process_w", "must have 6 numbers"),
        (lambda o: o["mismatch"].update(estimate_e=[0.01, -0.02, 0, 0, 0, 0]), "mismatch.estimate_e", ">= 0"),
        (lambda o: o["mismatch"].update(estimate_e=[0.01, "a", 0, 0, 0, 0]), "mismatch.estimate_e", "numbers"),
        (lambda o: o["mismatch"].pop("process_w"), "mismatch.process_w", "missing"),
        (lambda o: o["mismatch"].update(delay=0.1), "mismatch.delay", "must be < model.dt"),
        (lambda o: o["mismatch"].update(delay=-1.0), "mismatch.delay", ">= 0"),
        (lambda o: o["mismatch"].update(tau_range=[0.16, 0.2]), "mismatch.tau_range", "must contain model.tau"),
        (lambda o: o["mismatch"].update(tau_range=[0.2, 0.1]), "mismatch.tau_range", "0 < lo <= hi"),
        (lambda o: o["mismatch"].update(tau_range=[0.1]), "mismatch.tau_range", "[lo, hi]"),
        (lambda o: o["mismatch"].update(wind=1.0), "mismatch.wind", "unknown key"),
        (lambda o: o["synthesis"].update(robust_w=[0.0] * 6), "synthesis.robust_w", "not both"),
        (lambda o: o["model"].pop("tau"), "model.tau", "must be a number"),
        (lambda o: o["model"].update(tau=0.0), "model.tau", "> 0"),
        (lambda o: o["model"].update(A=np.eye(6).tolist()), "model.A/model.B", "exact ZOH of dt and tau"),
        (lambda o: o.__setitem__("mismatch", 3), "mismatch", "must be a table"),
    ],
)
def test_every_bad_budget_value_names_its_key_and_rule(change, key: str, rule: str) -> None:
    problems = _problems_with(change)
    assert any(p.startswith(f"spec: {key}: ") and rule in p for p in problems), problems


def test_tau_range_and_model_tau_only_for_the_lag_kind() -> None:
    def to_di(o: dict) -> None:
        o["model"] = {"kind": "double_integrator", "dt": 0.1, "axes": 2, "tau": 0.15}
        for k in ("safe_box",):
            o[k] = {"lower": [-100.0, -3.0, -100.0, -3.0], "upper": [100.0, 3.0, 100.0, 3.0]}
        for k in ("secret_set", "xhat0_set"):
            o[k] = {key: [v for i, v in enumerate(o[k][key]) if i % 3 != 2] for key in ("lower", "upper")}
        o["initial_set"] = [{key: [v for i, v in enumerate(b[key]) if i % 3 != 2] for key in ("lower", "upper")}
                            for b in o["initial_set"]]
        o["mismatch"] = {"process_w": [0.0] * 4, "estimate_e": [0.0] * 4, "delay": 0.001, "tau_range": [0.1, 0.2]}

    problems = _problems_with(to_di)
    assert any(p.startswith("spec: model.tau: only for") for p in problems), problems
    assert any(p.startswith("spec: mismatch.tau_range: only for") for p in problems), problems
    assert not any("mismatch.delay" in p for p in problems)  # a double integrator has a delay bound


def test_delay_bound_is_above_the_exact_effect_for_every_tau_and_delay() -> None:
    dt, tau, lo, hi, delay = 0.1, 0.15, 0.12, 0.18, 0.008
    info = ModelInfo(LAG_DOUBLE_INTEGRATOR, dt, tau, 1)
    bound = delay_bound(info, delay, np.array([4.0]), (lo, hi))
    worst = np.zeros(3)
    for t in np.linspace(lo, hi, 41):
        for d in np.linspace(0.0, delay, 17):
            gamma = lag_closed_form(dt, t, 1)[1][:, 0] - (lag_closed_form(dt - d, t, 1)[1][:, 0])
            assert np.all(gamma >= -1e-15)
            worst = np.maximum(worst, gamma * 4.0)
    assert np.all(worst <= bound) and np.all(bound <= 1.2 * worst + 1e-12)
    di = ModelInfo("double_integrator", dt, None, 1)
    assert delay_bound(di, delay, np.array([4.0])).tolist() == pytest.approx(
        [4.0 * (dt**2 - (dt - delay) ** 2) / 2, 4.0 * delay])


def test_tau_directions_bound_dc_over_the_range() -> None:
    dt, tau, lo, hi = 0.1, 0.15, 0.1425, 0.1575
    info = ModelInfo(LAG_DOUBLE_INTEGRATOR, dt, tau, 2)
    dirs = tau_directions(info, (lo, hi))
    assert sorted((i, k) for i, k, _, _ in dirs) == [(0, 0), (1, 0), (2, 0), (3, 1), (4, 1), (5, 1)]
    B0 = lag_closed_form(dt, tau, 2)[1]
    A0 = lag_closed_form(dt, tau, 2)[0]
    Ea = np.zeros((2, 6))
    Ea[0, 2] = Ea[1, 5] = 1.0
    for t in np.linspace(lo, hi, 31):
        At, Bt = lag_closed_form(dt, t, 2)
        dC = B0 - Bt
        assert np.allclose(At - A0, dC @ Ea, atol=1e-15)  # A(tau') = A + dC E_a, B(tau') = B - dC
        for i, k, a, b in dirs:
            assert a <= dC[i, k] <= b
    assert all(math.isfinite(a) and a <= 0 <= b for _, _, a, b in dirs)
