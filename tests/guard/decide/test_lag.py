"""The guard's side of a response-lag certificate: the tracker of the achieved acceleration, the
ATTITUDE cross-check, the axes layout, the apply offset on the lag model and the core's steps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from certificates import load_certificate
from certificates.errors import ConfigError
from certificates.format import with_changes
from certificates.model import lag_closed_form
from guard.decide.axes import Axes, vehicle_axes
from guard.decide.lag import (
    G,
    LagTracker,
    accel_from_attitude,
    arm_elapsed,
    attitude_mismatch,
    attitude_of_accel,
    attitude_tolerance_of,
    lag_of,
)
from guard.decide.robust import make_supervisor
from guard.decide.step import GuardCore, GuardMode
from guard.decide.timing import ApplyOffset
from guard.ports import Proposal
from sim.vehicle.dynamics import Disturbances, DynamicsConfig, Physics, PhysicsState

CERT = load_certificate("px4_lag_2d")
CERT3 = load_certificate("px4_lag_3d")
TAU = 0.15


def test_tracker_is_the_models_exact_zoh() -> None:
    """a_hat over whole steps equals the a-rows of lag_closed_form's A, B; between steps the
    exponential; on both axes and for any start."""
    A, B = lag_closed_form(0.1, TAU, 2)
    rng = np.random.default_rng(1)
    tr = LagTracker(TAU, 2)
    x = np.array([0.0, 0.0, 0.7, 0.0, 0.0, -1.1])
    tr.reset(0.0, x[2::3])
    for k in range(200):  # more than ``keep`` seconds: the fold keeps it exact
        u = rng.uniform(-2.0, 2.0, 2)
        tr.applied(0.1 * k, u)
        mid = tr.at(0.1 * k + 0.03)
        expect_mid = u + (x[2::3] - u) * math.exp(-0.03 / TAU)
        assert np.allclose(mid, expect_mid, rtol=0, atol=1e-13)
        x = A @ x + B @ u
        assert np.allclose(tr.at(0.1 * (k + 1)), x[2::3], rtol=0, atol=1e-12), k
    assert len(tr._inputs) <= 25  # folded: memory stays bounded


def test_tracker_retime_reset_and_bad_input() -> None:
    tr = LagTracker(TAU, 2)
    with pytest.raises(ValueError):
        tr.at(0.0)
    tr.reset(1.0, [0.0, 0.0])
    assert np.array_equal(tr.at(5.0), [0.0, 0.0])  # held still: a stays 0
    tr.applied(1.0, [1.0, -1.0])
    tr.retime_last(1.02)  # the measured instant: nothing moves before it
    assert np.array_equal(tr.at(1.02), [0.0, 0.0])
    assert np.allclose(tr.at(1.02 + TAU), (1 - math.exp(-1)) * np.array([1.0, -1.0]), atol=1e-14)
    with pytest.raises(ValueError):
        tr.applied(1.01, [0.0, 0.0])  # before the previous instant
    with pytest.raises(ValueError):
        tr.applied(2.0, [math.nan, 0.0])
    with pytest.raises(ValueError):
        LagTracker(0.0, 2)


def _px4_body_z(a_n: float, a_e: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """PX4's attitude for an acceleration setpoint, built as PositionControl::_accelerationControl
    and ControlMath::bodyzToAttitude build it (the body z axis, then x from the yaw): R."""
    body_z = np.array([-a_n, -a_e, G])
    body_z /= np.linalg.norm(body_z)
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    body_x = np.cross(y_c, body_z)
    body_x /= np.linalg.norm(body_x)
    body_y = np.cross(body_z, body_x)
    return np.column_stack([body_x, body_y, body_z]), body_z


@pytest.mark.parametrize("a_n,a_e,yaw", [(0.0, 0.0, 0.0), (1.5, 0.0, 0.0), (0.0, -2.0, 0.0), (1.2, -1.7, 0.0),
                                         (2.0, 2.0, 0.8), (-1.0, 0.5, -2.5)])
def test_attitude_conversion_follows_px4(a_n: float, a_e: float, yaw: float) -> None:
    """The roll/pitch/yaw of PX4's attitude matrix (ZYX) give back the acceleration, and the
    sim's formula is that attitude."""
    R, _ = _px4_body_z(a_n, a_e, yaw)
    roll = math.atan2(R[2, 1], R[2, 2])
    pitch = -math.asin(R[2, 0])
    yaw_r = math.atan2(R[1, 0], R[0, 0])
    assert math.isclose(yaw_r, yaw, abs_tol=1e-12)
    got = accel_from_attitude(roll, pitch, yaw_r)
    assert np.allclose(got, [a_n, a_e], atol=1e-12)
    r2, p2 = attitude_of_accel(a_n, a_e, yaw)
    assert math.isclose(r2, roll, abs_tol=1e-12) and math.isclose(p2, pitch, abs_tol=1e-12)


def test_sim_attitude_message_is_px4s() -> None:
    from sim.vehicle.core import CoreConfig, VehicleCore
    from sim.vehicle.encoders import Encoders

    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0), a_applied=(1.3, -0.9))))

    class _Tx:
        def attitude_encode(self, tbm: int, roll: float, pitch: float, yaw: float, *_: float) -> tuple[float, ...]:
            return roll, pitch, yaw

    enc = Encoders(_Tx(), core, (0.0, 0.0, 0.0))
    roll, pitch, yaw = enc.attitude()
    assert np.allclose(accel_from_attitude(roll, pitch, yaw), [1.3, -0.9], atol=1e-12)


def test_attitude_mismatch_names_the_error() -> None:
    tr = LagTracker(TAU, 2)
    tr.reset(0.0, [0.0, 0.0])
    tr.applied(0.0, [2.0, 0.0])
    a = tr.at(0.1)
    r, p = attitude_of_accel(float(a[0]), float(a[1]))
    ok = attitude_mismatch(tr, 0.1, r, p, 0.0, 0.05)
    assert ok.ok and ok.error < 1e-12
    r, p = attitude_of_accel(float(a[0]) + 0.2, float(a[1]))
    off = attitude_mismatch(tr, 0.1, r, p, 0.0, 0.05)
    assert not off.ok and math.isclose(off.error, 0.2, rel_tol=1e-9)
    bad = attitude_mismatch(tr, 0.1, math.pi / 2, 0.0, 0.0, 0.05)  # level with the horizon: no setpoint
    assert not bad.ok


def test_arm_elapsed_inverts_the_lag_from_rest() -> None:
    for s in (0.0, 0.005, 0.02, 0.08, 0.15):
        dv_over_u = s - TAU * (1 - math.exp(-s / TAU))
        got = arm_elapsed(dv_over_u, TAU)
        assert got is not None and math.isclose(got, s, abs_tol=1e-9)
    assert arm_elapsed(-1e-3, TAU) is None and arm_elapsed(1.0, TAU) is None


def test_axes_of_lag_certificates() -> None:
    ax = vehicle_axes(CERT)
    assert ax == Axes(2, None, lag_tau=TAU) and ax.n == 6 and ax.pv_n == 4 and ax.m == 2
    ax3 = vehicle_axes(CERT3, 12.0)
    assert ax3.n == 9 and ax3.vertical and ax3.z_ref == -12.0 and ax3.lag_tau == TAU
    x = ax3.certificate_state(np.arange(6.0), [10.0, 11.0, 12.0])
    assert x.tolist() == [0, 1, 10, 2, 3, 11, 4, 5, 12] and ax3.pv_of(x).tolist() == list(range(6))
    with pytest.raises(ConfigError, match="reference-altitude"):
        vehicle_axes(CERT, 10.0)
    other = with_changes(CERT, **{"model.tau": 0.2})  # A, B are not this tau's ZOH
    with pytest.raises(ConfigError, match="lag"):
        vehicle_axes(other)
    assert lag_of(CERT) == (TAU, 2) and lag_of(load_certificate("quadrotor_2d")) is None
    assert attitude_tolerance_of(CERT) == 0.05


def test_apply_offset_on_the_lag_model() -> None:
    off = ApplyOffset.for_lag(CERT.A, CERT.B, CERT.dt, TAU, 0.08)
    Phi, Gam = lag_closed_form(0.08, TAU, 2)
    assert np.array_equal(off.Phi, Phi) and np.array_equal(off.Gamma, Gam)
    x = np.array([1.0, 0.5, 0.3, -2.0, 0.1, -0.4])
    u = np.array([1.0, -1.0])
    P2, G2 = lag_closed_form(0.033, TAU, 2)
    assert np.allclose(off.predict(x, u, 0.033), P2 @ x + G2 @ u, atol=1e-15)
    assert np.array_equal(off.predict(x, u, 0.0), x)
    with pytest.raises(ValueError):
        ApplyOffset.for_lag(CERT.A, CERT.B, CERT.dt, 0.3, 0.08)
    with pytest.raises(ValueError):
        ApplyOffset.for_double_integrator(CERT.A, CERT.B, CERT.dt, 0.08)


def _closed_loop(tau_vehicle: float, steps: int = 150, seed: int = 3, source: str = "model",
                 attitude_every: int = 1, bang: bool = False, attitude_age: float = 0.0) -> GuardCore:
    """The core on the sim's exact physics (100 Hz, lag tau_vehicle), lockstep timing, a random AI,
    the ATTITUDE the sim would send at each state."""
    setup = make_supervisor(CERT, "paper", "auto")
    core = GuardCore(setup.sup, levels=setup.levels, safe_H=CERT.H)
    core.lag = LagTracker(TAU, 2)
    core.attitude_tolerance = attitude_tolerance_of(CERT)
    core.accel_source = source
    phys = Physics(DynamicsConfig(disturbances=Disturbances(actuator_tau=tau_vehicle)))
    s = PhysicsState(x=(0.3, 0.5, 0.1, -0.4))
    core.to_mode(GuardMode.STREAMING, 0.0)
    core.engage(0.0, np.array(s.x))
    rng = np.random.default_rng(seed)
    for k in range(steps):
        t = k * CERT.dt
        r, p = attitude_of_accel(*s.a_applied)
        sign = 1.0 if (k // 2) % 2 else -1.0
        prop = Proposal([2.0 * sign, -2.0 * sign] if bang else rng.uniform(-2, 2, 2).tolist(), "ok")
        if attitude_age > 0.0:  # an older ATTITUDE (the attitude's own value there does not matter here)
            r, p = attitude_of_accel(*core.lag.at(t - attitude_age)[:2]) if core.lag.started else (r, p)
        att = (t - attitude_age, r, p, 0.0) if k % attitude_every == 0 else None
        out = core.step(t, np.array(s.x), prop, attitude=att)
        assert core.mode is GuardMode.ENGAGED
        for _ in range(10):
            s = phys.step(s, (float(out.u[0]), float(out.u[1])), 0.0)
    return core


def test_core_flies_the_lag_model_covered_and_the_cross_check_passes() -> None:
    core = _closed_loop(TAU)
    assert core.guarantee, core.faults
    assert core.attitude_checks == 150 and core.faults.get("attitude_mismatch", 0) == 0
    assert core.verdicts["accepted"] > 0


def test_a_vehicle_with_another_lag_is_caught_by_the_cross_check() -> None:
    core = _closed_loop(0.3)
    assert not core.guarantee
    assert core.faults["attitude_mismatch"] > 10


def _exact_lag_switch(x: np.ndarray, u_prev: np.ndarray, u: np.ndarray, e: float) -> np.ndarray:
    """The next state when u takes effect e late (e < 0: early), exactly, through the lag model."""
    dt = CERT.dt
    if e >= 0.0:
        P1, G1 = lag_closed_form(e, TAU, 2) if e > 0 else (np.eye(6), np.zeros((6, 2)))
        P2, G2 = lag_closed_form(dt - e, TAU, 2)
        return P2 @ (P1 @ x + G1 @ u_prev) + G2 @ u
    P1, G1 = lag_closed_form(-e, TAU, 2)
    A, B = lag_closed_form(dt, TAU, 2)
    return A @ (x + G1 @ (u - u_prev)) + B @ u


def test_timing_bound_on_the_lag_model_bounds_the_exact_switch() -> None:
    from guard.decide.timing import TimingBound

    tb = TimingBound.for_lag(CERT.Q, CERT.dt, 0.002, TAU)
    L = np.linalg.cholesky(CERT.Q)
    Linv = np.linalg.inv(L)
    rng = np.random.default_rng(5)
    A, B = lag_closed_form(CERT.dt, TAU, 2)
    for _ in range(30):
        x = rng.uniform(-1, 1, 6)
        u_prev, u = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        y = A @ x + B @ u
        bound = tb.worst_quadratic(y, u_prev - u)
        dense = max(float(np.sum((Linv @ _exact_lag_switch(x, u_prev, u, e)) ** 2))
                    for e in np.linspace(-0.002, 0.002, 81))
        assert bound >= dense - 1e-12
        assert bound - dense <= 5e-3 * max(1.0, dense)  # the pieces' boxes: a little above the curve


def test_model_tracking_drifts_at_the_end_of_tau_range_and_the_measured_a_does_not() -> None:
    """tau 5 % above the certificate's (the end of its tau_range): the model-only a_hat drifts past
    estimate_e[a] under a jumpy AI (attitude_mismatch); measured from the attitude every step is
    covered (the residual check covers a as it covers p and v)."""
    model = _closed_loop(TAU * 1.05, bang=True)
    measured = _closed_loop(TAU * 1.05, bang=True, source="attitude")
    assert model.faults["attitude_mismatch"] > 0
    assert measured.guarantee, measured.faults
    assert measured.attitude_checks == 150


def test_measured_a_catches_a_slower_vehicle_by_its_residual_and_needs_a_fresh_attitude() -> None:
    slow = _closed_loop(0.3, source="attitude")
    assert slow.faults["beyond_bound"] > 0 and slow.faults.get("attitude_mismatch", 0) == 0
    gaps = _closed_loop(TAU, source="attitude", attitude_every=2)  # half the steps without an ATTITUDE
    assert gaps.faults["attitude_stale"] == 75 and gaps.attitude_checks == 75


def test_a_measured_a_needs_the_attitude_of_the_states_own_instant() -> None:
    """An ATTITUDE 10 ms older than the state is not used to measure a (carrying it through the model
    adds errors the budget's estimate error of a has no room for): every step is then not covered."""
    old = _closed_loop(TAU, steps=20, source="attitude", attitude_age=0.01)
    assert old.faults["attitude_stale"] == 20 and old.attitude_checks == 0
    same = _closed_loop(TAU, steps=20, source="attitude")
    assert same.faults.get("attitude_stale", 0) == 0 and same.attitude_checks == 20


def test_tracker_error_bound_covers_the_drift_at_the_budgets_extremes() -> None:
    """The stated drift bound of the model-only a_hat holds for a vehicle at the ends of tau_range,
    with inputs that jump across U every step and setpoints applied up to the budget's delay late;
    and it is beyond estimate_e[a] for px4_lag_2d (what the start-up warning says)."""
    from guard.decide.lag import tracker_error_bound

    bound = tracker_error_bound(CERT)
    assert bound is not None and bound > attitude_tolerance_of(CERT)
    assert tracker_error_bound(load_certificate("quadrotor_2d")) is None
    worst = 0.0
    rng = np.random.default_rng(2)
    for tau_v in (0.1425, 0.1575):
        for delay in (0.0, 0.005):
            tr = LagTracker(TAU, 1)
            tr.reset(0.0, [0.0])
            a, u_prev = 0.0, 0.0
            for k in range(300):
                u = 2.0 if k % 2 else -2.0
                if k % 7 == 0:
                    u = float(rng.uniform(-2, 2))
                tr.applied(0.1 * k, [u])
                # the vehicle: u_prev for the delay, then u, through its own lag
                a = u_prev + (a - u_prev) * math.exp(-delay / tau_v)
                a = u + (a - u) * math.exp(-(0.1 - delay) / tau_v)
                u_prev = u
                worst = max(worst, abs(a - float(tr.at(0.1 * (k + 1))[0])))
    assert 0.05 < worst <= bound


def test_auto_accel_estimate_measures_a_where_the_budget_does_not_cover_the_models_drift() -> None:
    from guard.decide.lag import resolve_accel_estimate, tracker_error_bound

    cert = load_certificate("px4_lag_2d")
    tol = attitude_tolerance_of(cert)
    drift = tracker_error_bound(cert)
    assert drift is not None and drift > tol  # the shipped budget: 0.05 m/s^2 on a, the model drifts further
    assert resolve_accel_estimate("auto", cert, tol) == "attitude"
    assert resolve_accel_estimate("auto", cert, drift) == "model"  # a budget that covers the drift
    assert resolve_accel_estimate("model", cert, tol) == "model"
    assert resolve_accel_estimate("attitude", cert, tol) == "attitude"
    assert resolve_accel_estimate("auto", load_certificate("quadrotor_2d"), tol) == "model"  # no lag budget
    with pytest.raises(ValueError, match="accel estimate"):
        resolve_accel_estimate("guess", cert, tol)


def test_tracker_error_bounds_per_axis_and_the_vertical_axis_of_the_3_axis_budget() -> None:
    """Per axis: the largest is tracker_error_bound; the vertical axis of px4_lag_3d (|u_d| <= 1.5,
    |a_d| <= 2) drifts less than the horizontal ones but still beyond its estimate_e of 0.05."""
    from guard.decide.lag import tracker_error_bound, tracker_error_bounds

    for name in ("px4_lag_2d", "px4_lag_3d"):
        cert = load_certificate(name)
        per_axis = tracker_error_bounds(cert)
        assert per_axis is not None and len(per_axis) == cert.m and max(per_axis) == tracker_error_bound(cert)
    n, e, d = tracker_error_bounds(load_certificate("px4_lag_3d"))  # type: ignore[misc]
    assert n == e and 0.05 < d < n
    assert tracker_error_bounds(load_certificate("quadrotor_2d")) is None


def test_the_running_drift_bound_holds_for_any_tau_in_range_and_late_switches() -> None:
    """LagTracker.drift_bound from the inputs actually flown: never below the true |a - a_hat| of a
    vehicle with a time constant anywhere in tau_range applying each switch up to ``late`` after
    the tracker's instant (pieces of uneven length included), and reached at an end of the range
    for one held input."""
    rng = np.random.default_rng(7)
    lo, hi, late = 0.1425, 0.1575, 0.005
    for trial in range(40):
        tau_v = (lo, hi, float(rng.uniform(lo, hi)))[trial % 3]
        tr = LagTracker(TAU, 1)
        tr.reset(0.0, [0.0])
        a, t, u_prev, e_bound = 0.0, 0.0, 0.0, 0.0
        for _ in range(60):
            h = float(rng.uniform(0.06, 0.14))  # the next state's instant
            u = float(rng.uniform(-2, 2)) if rng.random() < 0.7 else u_prev
            d_lead = float(rng.uniform(0.0, 0.03))  # the model's instant of u, after the state
            d_late = float(rng.uniform(0.0, late))  # the vehicle's, up to late after that
            tr.applied(t + d_lead, [u])
            a = u_prev + (a - u_prev) * math.exp(-(d_lead + d_late) / tau_v)
            a = u + (a - u) * math.exp(-(h - d_lead - d_late) / tau_v)
            e_bound = float(tr.drift_bound(t, t + h, [e_bound], lo, hi, late)[0])
            t += h
            u_prev = u
            assert abs(a - float(tr.at(t)[0])) <= e_bound + 1e-12
    tr = LagTracker(TAU, 1)
    tr.reset(0.0, [0.0], [2.0])  # a = 0, u = 2 held: e(0.1) exactly |phi' - phi| 2 at tau' = lo
    exact = abs(math.exp(-0.1 / lo) - math.exp(-0.1 / TAU)) * 2.0
    assert float(tr.drift_bound(0.0, 0.1, [0.0], lo, hi)[0]) == pytest.approx(exact, rel=1e-12)


def test_the_vertical_a_is_not_covered_while_its_running_bound_is_beyond_the_budget() -> None:
    """A 3-axis lag certificate: the core carries the vertical a's error bound (AccelWatch); a
    vertical input that jumps takes it beyond the budget's estimate_e of a (accel_bound, the AI
    withheld), and holding the input brings it back (covered again) only while it stays within."""
    from guard.decide.lag import accel_watch_of

    setup = make_supervisor(CERT3, "paper", "auto")
    core = GuardCore(setup.sup, levels=setup.levels, safe_H=CERT3.H)
    core.lag = LagTracker(TAU, 3)
    core.accel_source = "attitude"
    core.accel_watch = accel_watch_of(CERT3)
    assert core.accel_watch is not None and core.accel_watch.axes == (2,)
    assert accel_watch_of(CERT) is None and accel_watch_of(load_certificate("quadrotor_3d")) is None
    lim = float(core.accel_watch.limit[0])
    x = np.zeros(9)
    core.to_mode(GuardMode.STREAMING, 0.0)
    core.engage(0.0, x[[0, 1, 3, 4, 6, 7]])
    reasons, bounds = [], []
    for k in range(40):
        t = k * CERT3.dt
        a_hat = core.lag.at(t)
        att = (t, *attitude_of_accel(float(a_hat[0]), float(a_hat[1])), 0.0)
        u_d = 1.0 if k in (10, 12) else 0.0  # two vertical jumps, else held at 0
        out = core.step(t, x[[0, 1, 3, 4, 6, 7]], Proposal([0.0, 0.0, u_d], "ok"), attitude=att)
        reasons.append(out.uncovered)
        bounds.append(float(core.accel_watch.e[0]))
        assert (out.uncovered == "accel_bound") == (bounds[-1] > lim)
        if out.uncovered == "accel_bound":
            assert out.u_ai is None and "axis 2" in out.reason
        x = CERT3.A @ x + CERT3.B @ out.u  # the vehicle is the model here: a_hat is its a
    assert "accel_bound" in reasons and reasons[-1] is None  # lost, then covered again
    assert max(bounds) > lim >= bounds[-1]
