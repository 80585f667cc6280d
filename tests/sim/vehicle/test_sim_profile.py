"""Vehicle profiles (``safesec sim --profile``): the profile fits its certificate's budget, and every
disturbance the sim draws under it stays within the bound the profile states (property tests), for
several shapes: constant wind, gust time constants, tau across the stated range, noise shapes, delay."""

from __future__ import annotations

import argparse
import math
import socket
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from certificates import load_certificate
from certificates.errors import ConfigError
from certificates.format import Certificate
from certificates.mismatch import model_info, parse_mismatch, true_step
from sim.vehicle.cli import _profile_flight, configure
from sim.vehicle.core import CoreConfig
from sim.vehicle.dynamics import Disturbances, DynamicsConfig, Physics, PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.profile import PROFILES, BoundedProcess, Shape, certificate_problems, resolve_flight
from sim.vehicle.vehicle import SimConfig, SimVehicle

PX4 = PROFILES["px4"]
DT, RATE = 0.1, 100.0
H = 1.0 / RATE
Z0 = -10.0  # NED z of the flights below (10 m up, far from the ground)


@pytest.fixture(scope="module")
def lag2() -> Certificate:
    return load_certificate("px4_lag_2d")


@pytest.fixture(scope="module")
def lag3() -> Certificate:
    return load_certificate("px4_lag_3d")


# ---------------------------------------------------------------- the profile against its certificates
def test_px4_fits_both_shipped_certificates(lag2: Certificate, lag3: Certificate) -> None:
    assert PX4.certificate == "px4_lag_2d" and set(PX4.certificates) == {"px4_lag_2d", "px4_lag_3d"}
    assert certificate_problems(PX4, lag2) == []
    assert certificate_problems(PX4, lag3) == []
    # the bounds the issue asks for at least: tau 0.15 s +-5 %, 0.1 m/s^2, 1 cm, 2 cm/s, 5 ms
    lo, hi = PX4.tau_range
    assert math.isclose(lo, 0.1425) and math.isclose(hi, 0.1575)
    assert (PX4.accel_bound, PX4.pos_error, PX4.vel_error, PX4.delay) == (0.1, 0.01, 0.02, 0.005)


def test_px4_100hz_is_the_same_vehicle_with_pxs_default_delay(lag2: Certificate) -> None:
    p = PROFILES["px4-100hz"]
    assert p.delay == 0.01 and p.certificate == "px4_lag_2d_100hz"
    assert (p.tau_range, p.accel_bound, p.pos_error, p.vel_error) == (PX4.tau_range, 0.1, 0.01, 0.02)
    wide = load_certificate("px4_lag_2d_100hz")
    assert certificate_problems(p, wide) == [] and certificate_problems(PX4, wide) == []  # 5 ms fits 10 ms
    (line,) = certificate_problems(p, lag2)
    assert line == "mismatch.delay of px4_lag_2d is 0.005 s, the profile needs 0.01"


def test_a_certificate_that_does_not_cover_the_profile_is_named(lag2: Certificate) -> None:
    (line,) = certificate_problems(PX4, load_certificate("quadrotor_2d"))
    assert "no response lag" in line and "model.kind" in line
    raw = dict(lag2.raw)
    for key, value, words in (
        ("process_w", [0.0005, 0.005, 0.02, 0.0005, 0.01, 0.02], "mismatch.process_w[1] (v of axis 1)"),
        ("estimate_e", [0.01, 0.02, 0.05, 0.005, 0.02, 0.05], "mismatch.estimate_e[3] (p of axis 2)"),
        ("delay", 0.002, "mismatch.delay"),
        ("tau_range", [0.145, 0.1575], "mismatch.tau_range"),
    ):
        budget = dict(raw["mismatch"], **{key: value})
        fake = _with_raw(lag2, dict(raw, mismatch=budget))
        problems = certificate_problems(PX4, fake)
        assert len(problems) == 1 and problems[0].startswith(words), problems
    fake = _with_raw(lag2, {k: v for k, v in raw.items() if k != "mismatch"})
    assert "states no mismatch budget" in certificate_problems(PX4, fake)[0]


def _with_raw(cert: Certificate, raw: dict) -> Certificate:
    class Fake:
        name, n, dt = cert.name, cert.n, cert.dt

    f = Fake()
    f.raw = raw  # type: ignore[attr-defined]
    return f  # type: ignore[return-value]


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    configure(parser)
    return parser.parse_args(list(argv))


def test_the_sim_refuses_a_profile_its_certificate_does_not_cover_in_one_line() -> None:
    with pytest.raises(ConfigError, match=r"^profile px4 does not match certificate quadrotor_2d: .*no response lag"):
        _profile_flight(_args("--profile", "px4"), load_certificate("quadrotor_2d"), 2)
    with pytest.raises(ConfigError, match="--gust is unbounded Gaussian noise"):
        _profile_flight(_args("--profile", "px4", "--gust", "0.1"), load_certificate("px4_lag_2d"), 2)
    with pytest.raises(ConfigError, match="--gust-scale shapes a vehicle profile: give --profile NAME"):
        _profile_flight(_args("--gust-scale", "3"), load_certificate("px4_lag_2d"), 2)


# ---------------------------------------------------------------- resolving one flight
@given(seed=st.integers(0, 2**31 - 1))
def test_tau_is_drawn_per_flight_inside_the_stated_range(seed: int) -> None:
    f = resolve_flight(PX4, Shape(), seed, 2)
    lo, hi = PX4.tau_range
    assert lo <= f.tau <= hi and f.beyond == ()
    assert resolve_flight(PX4, Shape(), seed, 2).tau == f.tau  # deterministic in the seed
    assert resolve_flight(PX4, Shape(tau_draw="nominal"), seed, 2).tau == PX4.tau


def test_shapes_within_and_beyond_the_profile_are_named() -> None:
    f = resolve_flight(PX4, Shape(wind=(0.06, -0.02)), 1, 2)
    assert math.isclose(f.gust_bound, 0.04) and math.isclose(f.accel_peak, 0.1) and f.beyond == ()
    assert resolve_flight(PX4, Shape(tau_scale=0.95), 1, 2).beyond == ()
    assert resolve_flight(PX4, Shape(tau_scale=1.05), 1, 2).beyond == ()
    (why,) = resolve_flight(PX4, Shape(tau_scale=1.2), 1, 2).beyond
    assert why.startswith("tau 0.18 s outside the stated range")
    (why,) = resolve_flight(PX4, Shape(gust_scale=3.0), 1, 2).beyond
    assert why == "wind + gusts up to 0.3 m/s^2, beyond the stated 0.1"
    (why,) = resolve_flight(PX4, Shape(wind=(0.2, 0.0)), 1, 2).beyond
    assert "0.2 m/s^2" in why
    assert "estimate error" in resolve_flight(PX4, Shape(noise_scale=2.0), 1, 2).beyond[0]
    assert "delay up to 10 ms" in resolve_flight(PX4, Shape(delay_scale=2.0), 1, 2).beyond[0]
    assert resolve_flight(PX4, Shape(delay="none"), 1, 2).delay == 0.0
    rec = resolve_flight(PX4, Shape(gust_scale=3.0), 1, 2).to_json()
    assert rec["within_profile"] is False and rec["profile"] == "px4"
    with pytest.raises(ValueError, match="wind has 3 components"):
        resolve_flight(PX4, Shape(wind=(0.0, 0.0, 0.01)), 1, 2)
    with pytest.raises(ValueError, match="noise shape"):
        resolve_flight(PX4, Shape(noise="gauss"), 1, 2)


# ---------------------------------------------------------------- the physics respects the bound
def _vec(s: PhysicsState, axes: int) -> np.ndarray:
    """The lag certificate's state [p, v, a] per axis (vertical: p_d from Z0)."""
    x = [s.x[0], s.x[1], s.a_applied[0], s.x[2], s.x[3], s.a_applied[1]]
    if axes == 3:
        x += [s.z - Z0, s.vz, s.a_z]
    return np.array(x)


def _period(phys: Physics, s: PhysicsState, u_prev: np.ndarray, u: np.ndarray, d: float,
            peaks: list[float] | None, wind: tuple[float, ...]) -> PhysicsState:
    """One control period as the sim's core flies it: u_prev for the first d s, then u (step split at d)."""
    def az(v: np.ndarray) -> float:
        return float(v[2]) if len(v) == 3 else 0.0

    for j in range(round(DT / H)):
        if j == 0 and d > 0.0:
            s = phys.piece(s, (float(u_prev[0]), float(u_prev[1])), az(u_prev), d, fresh_gust=True)
            s = phys.piece(s, (float(u[0]), float(u[1])), az(u), H - d, fresh_gust=False)
        else:
            s = phys.step(s, (float(u[0]), float(u[1])), az(u))
        if peaks is not None:
            g = [s.gust[0], s.gust[1], s.gust_d]
            peaks.append(max(abs(wind[i] + g[i]) for i in range(len(u))))
    return s


def _dist(f: object, axes: int, seed: int, on: bool) -> Disturbances:
    if not on:  # the certified model only: the same response lag, no wind
        return Disturbances(actuator_tau=f.tau, actuator_tau_z=f.tau if axes == 3 else 0.0,  # type: ignore[attr-defined]
                            vertical=axes == 3)
    return Disturbances(wind_n=f.wind[0], wind_e=f.wind[1], wind_d=f.wind[2], gust_sigma=f.gust_std,  # type: ignore[attr-defined]
                        gust_tau=f.gust_tau, gust_bound=f.gust_bound, actuator_tau=f.tau,  # type: ignore[attr-defined]
                        seed=seed, vertical=axes == 3, actuator_tau_z=f.tau if axes == 3 else 0.0)  # type: ignore[attr-defined]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    axes=st.sampled_from([2, 3]),
    wind=st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3),
    wind_on=st.booleans(),
    gust_tau=st.sampled_from([0.05, 0.3, 2.0, 10.0]),
    tau_scale=st.floats(0.95, 1.05),
    delay=st.sampled_from(["uniform", "fixed", "none"]),
)
def test_the_per_step_process_disturbance_stays_within_the_certificates_process_w(
    seed: int, axes: int, wind: list[float], wind_on: bool, gust_tau: float, tau_scale: float, delay: str,
) -> None:
    """Per control period, the truth minus the certified model step from the same state (same
    inputs, same tau, same delay) is the process disturbance w; it must stay within process_w,
    and the disturbance acceleration within the profile's bound at every physics step."""
    shape = Shape(wind=tuple(wind[:axes]) if wind_on else None, gust_tau=gust_tau, tau_scale=tau_scale, delay=delay)
    f = resolve_flight(PX4, shape, seed, axes)
    assert f.beyond == ()
    cert = load_certificate("px4_lag_3d" if axes == 3 else "px4_lag_2d")
    bound = parse_mismatch(cert.raw["mismatch"]).process_w
    real = Physics(DynamicsConfig(physics_rate_hz=RATE, disturbances=_dist(f, axes, seed, True)))
    model = Physics(DynamicsConfig(physics_rate_hz=RATE, disturbances=_dist(f, axes, seed, False)))
    rng = np.random.default_rng(seed)
    s = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=Z0)
    u_prev = np.zeros(axes)
    peaks: list[float] = []
    worst = np.zeros(3 * axes)
    for _ in range(40):
        u = rng.uniform(-1.5, 1.5, axes)
        d = {"none": 0.0, "fixed": f.delay}.get(delay, float(rng.uniform(0.0, f.delay)))
        nxt = _period(real, s, u_prev, u, d, peaks, f.wind)
        ref = _period(model, replace(s, gust=(0.0, 0.0), gust_d=0.0), u_prev, u, d, None, f.wind)
        w = _vec(nxt, axes) - _vec(ref, axes)
        worst = np.maximum(worst, np.abs(w))
        s, u_prev = nxt, u
    assert max(peaks) <= PX4.accel_bound * (1 + 1e-12)
    assert np.all(worst <= bound * (1 + 1e-9) + 1e-15), (worst, bound)
    assert np.all(worst[2::3] == 0.0)  # the response itself is exact: nothing on a


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), axes=st.sampled_from([2, 3]), tau_scale=st.floats(0.95, 1.05),
       d=st.floats(0.0, 0.005))
def test_without_wind_the_sim_is_the_certificates_model_with_its_delay(seed: int, axes: int, tau_scale: float,
                                                                       d: float) -> None:
    """The sim's lag and delay are the budget's exactly: x+ = A(tau') x + B(tau') u + Gamma(d) (u_prev - u)."""
    cert = load_certificate("px4_lag_3d" if axes == 3 else "px4_lag_2d")
    info = model_info(cert.raw["model"], cert.n)
    tau = PX4.tau * tau_scale
    dist = Disturbances(actuator_tau=tau, actuator_tau_z=tau if axes == 3 else 0.0)
    phys = Physics(DynamicsConfig(physics_rate_hz=RATE, disturbances=dist))
    rng = np.random.default_rng(seed)
    s = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=Z0)
    u_prev = np.zeros(axes)
    for _ in range(20):
        u = rng.uniform(-2.0, 2.0, axes)
        x = _vec(s, axes)
        s = _period(phys, s, u_prev, u, d, None, (0.0, 0.0, 0.0))
        want = true_step(info, x, u, u_prev, tau, d, np.zeros(cert.n))
        np.testing.assert_allclose(_vec(s, axes), want, rtol=0, atol=1e-11)
        u_prev = u


def test_beyond_the_bound_the_gust_does_exceed_it() -> None:
    """The test above is not vacuous: with --gust-scale 3 the same physics goes past 0.1 m/s^2."""
    f = resolve_flight(PX4, Shape(gust_scale=3.0, gust_tau=0.3), 5, 2)
    real = Physics(DynamicsConfig(physics_rate_hz=RATE, disturbances=_dist(f, 2, 5, True)))
    s = PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=Z0)
    peaks: list[float] = []
    for _ in range(100):
        s = _period(real, s, np.zeros(2), np.zeros(2), 0.0, peaks, f.wind)
    assert PX4.accel_bound < max(peaks) <= 0.3 * (1 + 1e-12)


# ---------------------------------------------------------------- bounded estimate error
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shape=st.sampled_from(["walk", "uniform"]),
       bounds=st.lists(st.floats(0.0, 0.5), min_size=1, max_size=6), tau=st.floats(0.01, 5.0),
       h=st.sampled_from([0.001, 0.01, 0.1]))
def test_the_estimate_error_never_leaves_its_bound(seed: int, shape: str, bounds: list[float], tau: float,
                                                   h: float) -> None:
    p = BoundedProcess(bounds, shape, tau, np.random.default_rng(seed))
    b = np.array(bounds)
    for _ in range(500):
        assert np.all(np.abs(p.step(h)) <= b)


@pytest.mark.parametrize("shape", ["walk", "uniform"])
def test_the_estimate_error_uses_its_bound(shape: str) -> None:
    """Bounded, but not timid: over 60 s at 100 Hz the error comes within 5 % of its bound."""
    p = BoundedProcess([0.01, 0.02], shape, PX4.noise_tau, np.random.default_rng(3))
    peak = np.max(np.abs(np.array([p.step(H) for _ in range(6000)])), axis=0)
    assert np.all(peak >= 0.95 * np.array([0.01, 0.02])) and np.all(peak <= [0.01, 0.02])


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _vehicle(**extra: object) -> SimVehicle:
    core = CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0), z=Z0),
                      dynamics=DynamicsConfig(disturbances=Disturbances(actuator_tau=PX4.tau)))
    dest = (("127.0.0.1", _free_port()),)
    return SimVehicle(SimConfig(core=core, bind=("127.0.0.1", 0), destinations=dest, **extra))  # type: ignore[arg-type]


@pytest.mark.parametrize("shape", ["walk", "uniform"])
def test_the_sims_reported_state_is_within_the_estimate_bound(shape: str) -> None:
    b = (0.01, 0.01, 0.01, 0.02, 0.02, 0.02)
    v = _vehicle(estimate_bounds=b, estimate_shape=shape, estimate_tau=PX4.noise_tau)
    try:
        v.core.arm(True)
        worst = np.zeros(6)
        for _ in range(1500):
            v._physics_step()
            s = v.core.state
            # as the guard receives it: LOCAL_POSITION_NED's float32 fields
            err = np.array(v._measured, dtype=np.float32).astype(np.float64) - np.array(
                [s.x[0], s.x[2], s.z, s.x[1], s.x[3], s.vz])
            worst = np.maximum(worst, np.abs(err))
        assert np.all(worst <= np.array(b)) and np.all(worst >= 0.5 * np.array(b))
    finally:
        v.close()


@pytest.mark.parametrize("shape", ["uniform", "fixed"])
def test_lockstep_setpoints_apply_within_the_delay(shape: str) -> None:
    """Lockstep: a setpoint for the period starting at T takes effect at T + d, d within the delay."""
    v = _vehicle(lockstep=True, apply_delay=PX4.delay, apply_delay_shape=shape)
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    try:
        v.core.arm(True)
        delays = []
        for k in range(30):
            msg = tx.set_position_target_local_ned_encode(100 * k, 1, 1, 1, 3387, 0.0, 0.0, Z0, 0.0, 0.0, 0.0,
                                                          0.5, -0.5, 0.0, 0.0, 0.0)
            t0 = v.core.t
            v._on_setpoint(msg)
            if k == 0:
                assert v.core.request_mode(Mode.OFFBOARD).accepted
            applied = v.core.setpoint_t
            assert applied is not None and math.isclose(v.core.t, t0 + DT)
            delays.append(applied - t0)
        d = np.array(delays)
        assert np.all(d >= 0.0) and np.all(d <= PX4.delay + 1e-12)
        if shape == "fixed":
            np.testing.assert_allclose(d, PX4.delay, atol=1e-12)
        else:
            assert d.max() - d.min() > 0.002  # drawn per setpoint
    finally:
        v.close()


# ---------------------------------------------------------------- the attitude's estimate error of a
def _recovered_accel(v: SimVehicle) -> tuple[float, float]:
    """The acceleration a guard recovers from the ATTITUDE the sim sends now (packed: float32 angles)."""
    from guard.decide.lag import accel_from_attitude

    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    wire = v.enc.attitude().pack(tx)
    msg = mavlink2.MAVLink(None).decode(bytearray(wire))
    return accel_from_attitude(msg.roll, msg.pitch, msg.yaw)


def _profile_vehicle(*argv: str) -> SimVehicle:
    from sim.vehicle.cli import build_config

    port = _free_port()
    cfg = build_config(_args("--bind", "127.0.0.1:0", "--companion", f"127.0.0.1:{port}",
                             "--gcs", f"127.0.0.1:{port}", *argv))
    return SimVehicle(cfg)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), shape=st.sampled_from(["walk", "uniform"]),
       cert=st.sampled_from(["px4_lag_2d", "px4_lag_3d"]), lockstep=st.booleans(),
       u=st.lists(st.tuples(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5)), min_size=3, max_size=6))
def test_the_acceleration_recovered_from_attitude_stays_within_the_profiles_estimate_error(
        seed: int, shape: str, cert: str, lockstep: bool, u: list[tuple[float, float]]) -> None:
    """ATTITUDE under the profile is the estimated attitude: the a a guard recovers from it (float32
    angles, PX4's thrust-to-attitude map inverted) is within the profile's 0.05 m/s^2 of the true a,
    whatever the input, in two and three axes, lockstep or not; and the error is really drawn."""
    flags = ["--profile", "px4", "--certificate", cert, "--seed", str(seed), "--noise-shape", shape]
    v = _profile_vehicle(*flags, *(["--lockstep"] if lockstep else []))
    try:
        assert v.config.attitude_error == PX4.accel_error == 0.05
        assert v.config.profile_record is not None and v.config.profile_record["accel_error"] == 0.05
        v.core.arm(True)
        errors = []
        for k in range(300):
            if k % 50 == 0:  # a new acceleration setpoint (the lag moves a towards it)
                tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
                un, ue = u[(k // 50) % len(u)]
                v._on_setpoint(tx.set_position_target_local_ned_encode(
                    0, 1, 1, 1, 3135, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, un, ue, 0.0, 0.0, 0.0))
                if k == 0:
                    v.core.request_mode(Mode.OFFBOARD)
            v._physics_step()
            a_n, a_e = _recovered_accel(v)
            true_a = v.core.state.a_applied
            errors.append((a_n - true_a[0], a_e - true_a[1]))
        err = np.abs(np.array(errors))
        assert np.all(err <= PX4.accel_error), err.max()
        assert err.max() >= 0.3 * PX4.accel_error  # drawn, not zero (300 steps: 3 s)
    finally:
        v.close()


def test_the_attitude_error_is_deterministic_in_the_seed_and_scales_with_the_noise() -> None:
    def draw(*flags: str) -> list[tuple[float, float]]:
        v = _profile_vehicle("--profile", "px4", "--lockstep", *flags)
        try:
            out = []
            for _ in range(50):
                v._physics_step()
                out.append(v.enc.accel_error)
            return out
        finally:
            v.close()

    assert draw("--seed", "4") == draw("--seed", "4") != draw("--seed", "5")
    wide = np.abs(np.array(draw("--seed", "4", "--noise-scale", "2", "--noise-shape", "uniform")))
    assert wide.max() > PX4.accel_error  # beyond the profile on purpose (the flight says so)
    assert resolve_flight(PX4, Shape(noise_scale=2.0), 4, 2).accel_error == 2 * PX4.accel_error
    plain = _profile_vehicle("--lockstep")  # no profile: the attitude is the true one
    try:
        assert plain.config.attitude_error == 0.0 and plain.enc.accel_error == (0.0, 0.0)
    finally:
        plain.close()


def test_a_certificate_without_the_attitudes_error_of_a_is_named(lag2: Certificate) -> None:
    raw = dict(lag2.raw)
    budget = dict(raw["mismatch"], estimate_e=[0.01, 0.02, 0.04, 0.01, 0.02, 0.05])
    (line,) = certificate_problems(PX4, _with_raw(lag2, dict(raw, mismatch=budget)))
    assert line == "mismatch.estimate_e[2] (a of axis 1) of px4_lag_2d is 0.04, the profile needs 0.05"
