"""Delay compensation with a fixed application offset (guard.decide.timing.ApplyOffset, ClockOffset, GuardCore).

Pure: time is a made-up argument. The 'plant' is the exact continuous-time double integrator that
switches from u(k-1) to u(k) at t_k + delta, sampled at the t_k: the decision states x~ must then
follow the certified model x~(k+1) = A x~(k) + B u(k) exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from certificates import load_certificate
from certificates.errors import ConfigError
from guard import Supervisor
from guard.decide.step import GuardCore, GuardMode, StepOutcome
from guard.decide.timing import ApplyOffset, ClockOffset
from guard.log.records import STEP_SCHEMA, Timeline, step_record
from guard.ports import Proposal
from guard.run.config import load_config

CERT = load_certificate("quadrotor_2d")


def rec_of(out: StepOutcome) -> dict:  # type: ignore[type-arg]
    """The /guard/step record the process would write for this outcome (sent at once)."""
    return step_record(out, Timeline(round(out.t * 1000)))

DT = CERT.dt
X0 = np.array([0.3, 0.5, -0.2, -0.4])


def zoh(x: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """The exact flow of x'' = u per axis over tau (the vehicle)."""
    p_n, v_n, p_e, v_e = x
    a_n, a_e = u
    return np.array(
        [p_n + tau * v_n + tau**2 / 2 * a_n, v_n + tau * a_n, p_e + tau * v_e + tau**2 / 2 * a_e, v_e + tau * a_e]
    )


def test_phi_gamma_at_dt_are_the_certificate_model_and_scale_with_tau() -> None:
    off = ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, 0.03, -0.005)
    full = ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, DT - 1e-12)
    assert np.allclose(full.Phi, CERT.A, atol=1e-9) and np.allclose(full.Gamma, CERT.B, atol=1e-9)
    x, u = np.array([1.0, -2.0, 0.5, 3.0]), np.array([1.5, -0.7])
    assert np.allclose(off.predict(x, u), zoh(x, u, 0.03), atol=1e-15)
    zero = ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, 0.0)
    assert np.array_equal(zero.predict(x, u), x)


@pytest.mark.parametrize(
    ("A", "B", "why"),
    [
        (CERT.A, np.asarray(CERT.B) * 1.01, "not the exact ZOH"),  # a gain on the input
        (CERT.A, np.array([[0.0, 0], [DT, 0], [0, 0], [0, DT]]), "not the exact ZOH"),  # Euler
        (np.asarray(CERT.A) * 0.99, CERT.B, "not the exact ZOH"),  # damping
        (np.eye(2), np.ones((2, 1)), "not the exact ZOH"),  # one axis, but not a double integrator
        (np.eye(4), np.ones((4, 1)), "not the 1-axis double integrator"),  # shapes of no layout
    ],
)
def test_refuses_a_model_that_is_not_the_double_integrator(A: np.ndarray, B: np.ndarray, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        ApplyOffset.for_double_integrator(A, B, DT, 0.03)


@pytest.mark.parametrize("delta", [-0.001, DT, 0.2, float("nan")])
def test_refuses_an_offset_outside_the_period(delta: float) -> None:
    with pytest.raises(ValueError, match="apply offset"):
        ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, delta)


def test_send_time_is_the_application_instant_less_the_lead_on_the_local_clock() -> None:
    off = ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, 0.03, lead=0.003)
    # vehicle t_k = 12.3 s; local = vehicle + 1000 s
    assert off.send_time(12.3, 1000.0) == pytest.approx(1012.3 + 0.03 - 0.003, abs=1e-12)
    late = ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, 0.03, lead=-0.005)
    assert late.send_time(12.3, 1000.0) == pytest.approx(1012.3 + 0.035, abs=1e-12)


def test_clock_offset_is_the_windowed_minimum_of_arrival_minus_stamp() -> None:
    c = ClockOffset(window_s=1.0)
    assert c.offset is None and c.local(1.0) is None
    rng = np.random.default_rng(3)
    for i in range(300):  # 100 Hz for 3 s; latency 0.2 ms + exponential jitter, spikes
        t = i * 0.01
        lat = 0.0002 + rng.exponential(0.002) + (0.05 if i % 37 == 0 else 0.0)
        c.observe(t, 500.0 + t + lat)
    assert c.offset is not None and 500.0002 <= c.offset < 500.0006
    assert c.local(3.0) == pytest.approx(503.0 + c.offset - 500.0)
    # The window forgets: a later, larger offset (the vehicle's clock stalled 20 ms) takes over
    # after the window, not before.
    for i in range(300, 450):
        t = i * 0.01
        c.observe(t, 500.02 + t + 0.0002)
        if t < 3.9:
            assert c.offset is not None and c.offset < 500.01
    assert c.offset == pytest.approx(500.0202, abs=1e-9)
    c.observe(0.0, 10.0)  # a reboot: the vehicle clock went back
    assert c.offset == pytest.approx(10.0)


def _core(delta: float) -> GuardCore:
    offset = ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, delta)
    return GuardCore(Supervisor(CERT), offset=offset, safe_H=np.asarray(CERT.H))


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=5, max_size=25),
    st.sampled_from([0.01, 0.03, 0.05]),
)
def test_decision_states_follow_the_model_exactly_when_applied_at_the_offset(
    proposals: list[tuple[float, float]], delta: float
) -> None:
    """The vehicle flies u(k-1) on [t_k, t_k + delta) and u(k) after: x~ obeys (II.9) exactly."""
    core = _core(delta)
    core.to_mode(GuardMode.STREAMING, 0.0)
    u_stream = np.array([0.4, -0.2])  # the operator engages while the fallback stream flies
    x = X0.copy()  # the true state at t_0
    core.engage(0.0, x, u_stream)
    u_flying, prev = u_stream, None
    for k, a in enumerate(proposals):
        out = core.step(k * DT, x, Proposal(a, "ok"))
        assert rec_of(out)["x_measured"] == pytest.approx(list(x))
        assert rec_of(out)["apply_offset_ms"] == pytest.approx(delta * 1e3)
        assert np.allclose(out.x, zoh(x, u_flying, delta), atol=1e-12)
        if prev is not None:
            assert np.allclose(out.x, CERT.A @ prev[0] + CERT.B @ prev[1], atol=1e-12)
        assert core.guarantee, rec_of(out)["reason"]
        prev = (out.x, out.u)
        x = zoh(zoh(x, u_flying, delta), out.u, DT - delta)  # the vehicle over [t_k, t_k+1]
        u_flying = out.u


def test_disturbance_check_compares_predicted_states_and_a_late_switch_is_caught() -> None:
    from guard.decide.robust import robust_levels

    levels = robust_levels(CERT, [1e-4, 1e-3, 1e-4, 1e-3])
    core = GuardCore(
        Supervisor(CERT, c1_check=levels.c1_check, c2_check=levels.c2_check),
        levels=levels,
        offset=ApplyOffset.for_double_integrator(CERT.A, CERT.B, DT, 0.03),
    )
    core.to_mode(GuardMode.STREAMING, 0.0)
    x, u_flying = X0.copy(), np.zeros(2)
    core.engage(0.0, x, u_flying)
    for k in range(6):  # applied on time: no residual
        out = core.step(k * DT, x, Proposal((1.0, -1.0) if k % 2 else (-1.0, 1.0), "ok"))
        assert core.guarantee, rec_of(out)["reason"]
        x, u_flying = zoh(zoh(x, u_flying, 0.03), out.u, DT - 0.03), out.u
    late = 0.03 + 0.02  # the vehicle switched 20 ms late: a real model mismatch
    out = core.step(6 * DT, x, Proposal((-1.0, 1.0), "ok"))  # u(5) was (1, -1)
    x = zoh(zoh(x, u_flying, late), out.u, DT - late)
    out = core.step(7 * DT, x, Proposal((1.0, -1.0), "ok"))
    assert not core.guarantee and core.faults["beyond_bound"] == 1


def test_raw_measurement_outside_the_safe_set_voids_the_guarantee() -> None:
    core = _core(0.03)
    core.to_mode(GuardMode.STREAMING, 0.0)
    core.engage(0.0, X0)
    core.step(0.0, X0, Proposal(None, "silent"))
    H = np.asarray(CERT.H)
    row = int(np.argmax(np.abs(H[:, 0])))
    far = np.zeros(4)
    far[0] = 1.01 / H[row, 0]
    assert np.any(H @ far > 1.0)
    core.step(DT, far, Proposal(None, "silent"))
    assert not core.guarantee
    assert core.faults["outside_S"] + core.faults["measured_unsafe"] >= 1


def test_no_offset_is_the_old_behaviour_and_the_schema_lists_the_new_fields() -> None:
    core = GuardCore(Supervisor(CERT))
    core.to_mode(GuardMode.STREAMING, 0.0)
    core.engage(0.0, X0, np.array([1.0, 1.0]))
    out = core.step(0.0, X0, Proposal((0.1, 0.1), "ok"))
    assert np.array_equal(out.x, X0) and rec_of(out)["apply_offset_ms"] == 0.0
    props = STEP_SCHEMA["properties"]
    for key in ("x_measured", "apply_offset_ms", "send_lag_us", "latency_ready_us"):
        assert key in props
        assert key not in STEP_SCHEMA["required"]


def test_config_validates_the_offset_flags() -> None:
    cfg = load_config({"apply_offset_ms": 20, "send_lead_ms": 3, "insecure": True})
    assert cfg.apply_offset_ms == 20.0 and cfg.send_lead_ms == 3.0
    bads = ({"apply_offset_ms": -1}, {"apply_offset_ms": float("inf")}, {"apply_offset_ms": 30, "send_lead_ms": 40})
    for bad in bads:
        with pytest.raises(ConfigError, match=r"config: (apply|send)"):
            load_config(bad)
