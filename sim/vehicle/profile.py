"""Vehicle profiles for ``safesec sim --profile NAME``: a stated, bounded mismatch to fly. Pure, no IO.

A profile says how the simulated vehicle differs from the ideal double integrator, with a bound on
every source, so that a certificate whose ``[mismatch]`` budget contains those bounds can be tested
against it (:func:`certificate_problems` checks the containment; a profile that does not fit the
certificate is refused in one line). Every disturbance the sim draws under a profile respects the
profile's bound by construction (:class:`BoundedProcess`, the clipped gust in
:mod:`sim.vehicle.dynamics`), unless a shape flag deliberately goes beyond it (``--gust-scale 3``,
``--tau-scale 1.2``); :attr:`Flight.beyond` then names what is beyond, and the sim says so at start.

The ``px4`` profile, value by value, with the PX4 facts it follows
---------------------------------------------------------------------
Response lag, tau = 0.15 s known to +-5 % (``[0.1425, 0.1575]``; per flight drawn uniformly from
the seed inside that range, or the nominal value: ``--tau-draw``). PX4 reaches an acceleration
setpoint through its attitude loop: mc_pos_control turns it into a thrust vector (an attitude
setpoint), mc_att_control closes the tilt error with a P law, desired rate = MC_ROLL_P / MC_PITCH_P
times the error (6.5 1/s in src/modules/mc_att_control/mc_att_control_params.c; one later
mc_att_control_params.yaml defaults to 4.0), and mc_rate_control tracks that rate at the gyro loop
rate (IMU_GYRO_RATEMAX, 400 Hz by default, src/modules/sensors/vehicle_angular_velocity/
imu_gyro_parameters.yaml). With a fast rate loop the tilt, hence the horizontal acceleration,
follows its setpoint as a first-order response with time constant 1 / MC_ROLL_P = 0.154 s. The
attitude response identified on a PX4 quadrotor with motion capture was 0.14-0.15 s, 0.17 s in PX4's
Gazebo SITL (a vehicle of that kind needs its own tau_range). The sim integrates this response
exactly (:mod:`sim.vehicle.dynamics`): it is the certificate's ``lag_double_integrator`` model.

Wind and gusts, |wind_i + gust_i(t)| <= 0.1 m/s^2 on every axis at every instant. The disturbance
acceleration is a constant wind (``--wind``, default none) plus a gust: an Ornstein-Uhlenbeck process
per axis, time constant 2 s (``--gust-tau``), stationary std half of its bound, clipped at the
bound 0.1 - max |wind_i|. A disturbance acceleration bounded by D moves the velocity by at most
D dt and the position by at most D dt^2 / 2 within a step of dt, so the per-step process
disturbance is within (D dt^2 / 2, D dt, 0) per axis [p, v, a]: 0.5 mm and 1 cm/s at dt = 0.1 s, the
certificate's process_w (its 0.02 m/s^2 on a is left for what the first-order model misses on a
real vehicle; the sim's response is exactly first order, so the sim uses none of it).

Estimate error, |e_p| <= 1 cm and |e_v| <= 2 cm/s per axis (what LOCAL_POSITION_NED reports minus
the truth). EKF2 fuses position and velocity with a measurement noise of at least 0.01 m and
0.01 m/s (the minimum of EKF2_GPS_P_NOISE, EKF2_EVP_NOISE, EKF2_EVV_NOISE in
src/modules/ekf2/params_gnss.yaml and params_external_vision.yaml; the defaults, 0.5 m and 0.3 m/s
for GNSS, are an uncorrected receiver), so 1 cm and 2 cm/s is the RTK or motion-capture / vision
class. The error is a bounded process per reported coordinate: by default ("walk") an
Ornstein-Uhlenbeck process with time constant 0.25 s (EKF2_TAU_POS and EKF2_TAU_VEL, the output
predictor's smoothing time constants in src/modules/ekf2/module.yaml), std half the bound, clipped
at the bound; or ("uniform", ``--noise-shape``) independent and uniform within the bound at every
physics step, the harder case for a residual check. Both are drawn within the bound less 1e-4 of
it, the room LOCAL_POSITION_NED's float32 fields need (1e-6 m at |p| < 16 m), so what a guard
receives is within the bound.

Attitude estimate error, |a_attitude - a| <= 0.05 m/s^2 per horizontal axis: the acceleration a
guard recovers from the reported ATTITUDE (inverting PX4's thrust-to-attitude map, body z =
normalize(-a_n, -a_e, g); :func:`guard.decide.lag.accel_from_attitude`) minus the true achieved
acceleration. PX4 reports its estimated attitude, not the true one: EKF2 (or attitude_estimator_q)
estimates the tilt from the gyro, corrected through the accelerometer and the velocity fusion. EKF2
declares its tilt aligned once the tilt's std is below 3 deg (the ECL's tilt-alignment check in
control.cpp; the quaternion covariance is converted to a rotation-vector variance so that tilt is
separated from yaw); in flight, with velocity fused, it converges well below that, and a board
mounted off level by more than its level calibration (SENS_BOARD_X_OFF / SENS_BOARD_Y_OFF) adds its
residual offset directly. The profile states the tilt to 5 mrad, a well-calibrated IMU with RTK or
vision velocity aiding (the class of its 2 cm/s), not what any PX4 vehicle guarantees. At g, d a / d
tilt = g / cos^2: 0.05 m/s^2 of horizontal acceleration is 0.05 / 9.80665 = 5.1 mrad (0.29 deg) of
tilt, so the certificate's estimate_e of 0.05 m/s^2 on a states a tilt estimate good to about 5
mrad. The sim draws the error in acceleration per horizontal axis, with the position and velocity
errors' shape (walk with their time constant, or uniform), within the bound less 1e-4 of it (5e-6
m/s^2 kept for the float32 angles of the message), and reports the attitude of a + error. The
vertical acceleration is not reported (ATTITUDE carries no thrust; the guard's a_d rests on the
model), so there is no thrust error to report.

Application delay, each setpoint applies within 5 ms of its arrival (``--delay-shape``: drawn
uniformly in [0, 5 ms] per setpoint, always 5 ms, or none). On PX4, mc_pos_control runs on each
vehicle_local_position update (src/modules/mc_pos_control/MulticopterPositionControl.cpp registers
the callback; 100 Hz nominal), and EKF2 publishes it when its filter updates, every
EKF2_PREDICT_US (10000 us by default, so 100 Hz; 1000-20000 allowed). A setpoint arriving at a
random phase waits up to one such period before it takes effect: up to 10 ms with the defaults,
5 ms with EKF2_PREDICT_US = 5000 (with IMU_INTEG_RATE 200 Hz, its default, EKF2 cannot update
faster). The profile's 5 ms is therefore the 200 Hz configuration, or a sender that times its
setpoints to the controller's cycle; the default 10 ms is beyond this profile's budget. The profile
``px4-100hz`` is the same vehicle with that default: delay 10 ms, flown with the certificate
``px4_lag_2d_100hz`` (certificates/specs/px4_lag_2d_100hz.toml, the same budget with delay 0.01).

Controller rate: the guard decides every dt = 0.1 s (the certificate's period); the sim's physics
runs at 100 Hz (mc_pos_control's nominal rate), and a setpoint takes effect at its own instant
inside a physics step (the step is split there), so the delay above is exactly what the sim applies.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.mismatch import mismatch_problems, model_info, parse_mismatch
from certificates.model import LAG_DOUBLE_INTEGRATOR

__all__ = [
    "DELAY_SHAPES",
    "NOISE_SHAPES",
    "PROFILES",
    "TAU_DRAWS",
    "BoundedProcess",
    "Flight",
    "Profile",
    "Shape",
    "certificate_problems",
    "describe_record",
    "profile_names",
    "resolve_flight",
]

Array = NDArray[np.float64]

NOISE_SHAPES = ("walk", "uniform")
DELAY_SHAPES = ("uniform", "fixed", "none")
TAU_DRAWS = ("seed", "nominal")
_TOL = 1e-12  #: relative slack of the containment checks (the budget's own numbers, rounded)


@dataclass(frozen=True)
class Profile:
    """A vehicle profile: the bound of every mismatch source (module docstring)."""

    name: str
    summary: str
    certificate: str  #: the certificate it is flown with by default (planar)
    certificates: tuple[str, ...]  #: every shipped certificate made for it (planar, 3-axis)
    tau: float  #: s, nominal response time constant
    tau_tolerance: float  #: relative: the true tau lies in tau (1 -+ tolerance)
    accel_bound: float  #: m/s^2 per axis: |wind + gust| at every instant
    gust_tau: float  #: s, gust time constant (default shape)
    gust_std_fraction: float  #: gust std as a fraction of its bound, before clipping
    pos_error: float  #: m, |reported - true| position per axis
    vel_error: float  #: m/s, |reported - true| velocity per axis
    noise_tau: float  #: s, time constant of the "walk" estimate error
    delay: float  #: s, every setpoint applies within this of its arrival
    #: m/s^2 per horizontal axis: |acceleration recovered from ATTITUDE - true a| (the tilt estimate)
    accel_error: float = 0.0

    @property
    def tau_range(self) -> tuple[float, float]:
        return self.tau * (1.0 - self.tau_tolerance), self.tau * (1.0 + self.tau_tolerance)

    def describe(self) -> str:
        lo, hi = self.tau_range
        return (f"{self.name}: response lag tau {self.tau:g} s +-{self.tau_tolerance * 100:g} % "
                f"[{lo:.4g}, {hi:.4g}], wind + gusts <= {self.accel_bound:g} m/s^2 per axis, estimate error "
                f"<= {self.pos_error * 100:g} cm, {self.vel_error * 100:g} cm/s and {self.accel_error:g} m/s^2 "
                f"(attitude), delay <= {self.delay * 1000:g} ms; "
                f"certificate {' or '.join(self.certificates)}")


PX4 = Profile(
    name="px4",
    summary="PX4-like multicopter: attitude-loop lag, bounded wind and gusts, RTK/vision-class estimate, 5 ms delay",
    certificate="px4_lag_2d",
    certificates=("px4_lag_2d", "px4_lag_3d"),
    tau=0.15,
    tau_tolerance=0.05,
    accel_bound=0.1,
    gust_tau=2.0,
    gust_std_fraction=0.5,
    pos_error=0.01,
    vel_error=0.02,
    noise_tau=0.25,
    delay=0.005,
    accel_error=0.05,
)

#: The same vehicle at PX4's default position-control cycle (EKF2_PREDICT_US 10 ms): a setpoint waits
#: up to 10 ms (module docstring, "Application delay"); its certificate states that delay.
PX4_100HZ = replace(
    PX4, name="px4-100hz",
    summary="the px4 profile at PX4's default 100 Hz position-control cycle: delay up to 10 ms",
    certificate="px4_lag_2d_100hz", certificates=("px4_lag_2d_100hz",), delay=0.01,
)

PROFILES: dict[str, Profile] = {PX4.name: PX4, PX4_100HZ.name: PX4_100HZ}


def profile_names() -> tuple[str, ...]:
    return tuple(PROFILES)


@dataclass(frozen=True)
class Shape:
    """How one flight draws its disturbances within (or, for tests, beyond) the profile's bounds."""

    tau: float | None = None  #: a fixed tau (s); None: drawn or nominal by ``tau_draw``
    tau_scale: float | None = None  #: a fixed tau = scale * nominal
    tau_draw: str = "seed"  #: "seed" (uniform in the range, per flight) | "nominal"
    wind: tuple[float, ...] | None = None  #: constant part (m/s^2) per axis; None: none
    gust_tau: float | None = None  #: s; None: the profile's
    gust_scale: float = 1.0  #: gust bound (and std) times this; > 1 goes beyond the profile
    noise: str = "walk"  #: "walk" | "uniform" (NOISE_SHAPES)
    noise_scale: float = 1.0  #: estimate-error bounds times this; > 1 goes beyond the profile
    delay: str = "uniform"  #: "uniform" | "fixed" | "none" (DELAY_SHAPES)
    delay_scale: float = 1.0  #: delay times this; > 1 goes beyond the profile

    def problems(self) -> list[str]:
        out: list[str] = []
        if self.tau is not None and self.tau_scale is not None:
            out.append("give a fixed tau or a tau scale, not both")
        for name, v in (("tau", self.tau), ("tau scale", self.tau_scale), ("gust time constant", self.gust_tau)):
            if v is not None and not (math.isfinite(v) and v > 0):
                out.append(f"{name} must be a finite number > 0, got {v!r}")
        for name, v in (("gust scale", self.gust_scale), ("noise scale", self.noise_scale),
                        ("delay scale", self.delay_scale)):
            if not (math.isfinite(v) and v >= 0):
                out.append(f"{name} must be a finite number >= 0, got {v!r}")
        if self.wind is not None and not all(math.isfinite(w) for w in self.wind):
            out.append("wind must be finite")
        if self.tau_draw not in TAU_DRAWS:
            out.append(f"tau draw must be one of {', '.join(TAU_DRAWS)}, got {self.tau_draw!r}")
        if self.noise not in NOISE_SHAPES:
            out.append(f"noise shape must be one of {', '.join(NOISE_SHAPES)}, got {self.noise!r}")
        if self.delay not in DELAY_SHAPES:
            out.append(f"delay shape must be one of {', '.join(DELAY_SHAPES)}, got {self.delay!r}")
        return out


@dataclass(frozen=True)
class Flight:
    """One flight's resolved draw under a profile: the values the sim flies (all bounds per axis)."""

    profile: Profile
    shape: Shape
    axes: int  #: 2 (planar) or 3
    tau: float
    wind: tuple[float, float, float]
    gust_bound: float  #: m/s^2, each gust component is clipped to this
    gust_std: float  #: m/s^2, its stationary std before clipping
    gust_tau: float
    pos_error: float
    vel_error: float
    delay: float
    accel_error: float = 0.0  #: m/s^2 per horizontal axis: |a from ATTITUDE - true a|
    beyond: tuple[str, ...] = field(default=())  #: what this flight puts beyond the profile's bounds

    @property
    def accel_peak(self) -> float:
        """The largest disturbance acceleration this flight can apply on one axis (m/s^2)."""
        return max(abs(w) for w in self.wind[: self.axes]) + self.gust_bound

    def to_json(self) -> dict[str, Any]:
        lo, hi = self.profile.tau_range
        return {
            "profile": self.profile.name,
            "axes": self.axes,
            "tau": self.tau,
            "tau_range": [lo, hi],
            "tau_draw": "fixed" if (self.shape.tau is not None or self.shape.tau_scale is not None)
            else self.shape.tau_draw,
            "wind": list(self.wind[: self.axes]),
            "gust_bound": self.gust_bound,
            "gust_std": self.gust_std,
            "gust_tau": self.gust_tau,
            "accel_bound": self.profile.accel_bound,
            "accel_peak": self.accel_peak,
            "pos_error": self.pos_error,
            "vel_error": self.vel_error,
            "accel_error": self.accel_error,
            "noise_shape": self.shape.noise,
            "noise_tau": self.profile.noise_tau,
            "delay": self.delay,
            "delay_shape": self.shape.delay,
            "within_profile": not self.beyond,
            "beyond": list(self.beyond),
        }


def describe_record(rec: Mapping[str, Any]) -> str:
    """One line for a flight's record (:meth:`Flight.to_json`): the sim's start-up line, the demo summary."""
    wind = ", ".join(f"{float(w):g}" for w in rec["wind"])
    text = (f"profile {rec['profile']}: tau {rec['tau']:.4g} s ({rec['tau_draw']}), wind [{wind}] + gusts <= "
            f"{rec['gust_bound']:.3g} m/s^2 (time constant {rec['gust_tau']:g} s), estimate error <= "
            f"{rec['pos_error'] * 100:.3g} cm / {rec['vel_error'] * 100:.3g} cm/s / "
            f"{float(rec.get('accel_error', 0.0)):.3g} m/s^2 attitude ({rec['noise_shape']}), delay "
            f"{rec['delay_shape']} <= {rec['delay'] * 1000:.3g} ms")
    if rec["beyond"]:
        text += "; BEYOND the profile's bounds: " + "; ".join(rec["beyond"])
    return text


def resolve_flight(profile: Profile, shape: Shape, seed: int, axes: int) -> Flight:
    """The values one flight flies (deterministic in the seed), and what of it is beyond the profile.

    Raises ValueError (one line) for a malformed shape."""
    bad = shape.problems()
    if bad:
        raise ValueError(bad[0])
    if axes not in (2, 3):
        raise ValueError(f"a profile flies 2 or 3 axes, got {axes}")
    lo, hi = profile.tau_range
    if shape.tau is not None:
        tau = float(shape.tau)
    elif shape.tau_scale is not None:
        tau = profile.tau * float(shape.tau_scale)
    elif shape.tau_draw == "seed":
        tau = float(np.random.default_rng([0x7A0, int(seed) & 0xFFFFFFFF]).uniform(lo, hi))
    else:
        tau = profile.tau
    wind_in = tuple(shape.wind) if shape.wind is not None else ()
    if len(wind_in) > axes:
        raise ValueError(f"wind has {len(wind_in)} components, the flight has {axes} axes")
    wind = tuple(float(w) for w in wind_in) + (0.0,) * (3 - len(wind_in))
    w_max = max((abs(w) for w in wind[:axes]), default=0.0)
    nominal_gust = max(0.0, profile.accel_bound - w_max)
    gust_bound = nominal_gust * shape.gust_scale
    beyond: list[str] = []
    if not lo * (1 - _TOL) <= tau <= hi * (1 + _TOL):
        beyond.append(f"tau {tau:.4g} s outside the stated range [{lo:.4g}, {hi:.4g}]")
    peak = w_max + gust_bound
    if peak > profile.accel_bound * (1 + _TOL):
        beyond.append(f"wind + gusts up to {peak:.3g} m/s^2, beyond the stated {profile.accel_bound:g}")
    if shape.noise_scale > 1 + _TOL:
        beyond.append(f"estimate error up to {shape.noise_scale:g} x the stated bound")
    if shape.delay_scale > 1 + _TOL and shape.delay != "none":
        beyond.append(f"delay up to {profile.delay * shape.delay_scale * 1000:.3g} ms, beyond the stated "
                      f"{profile.delay * 1000:g}")
    return Flight(
        profile=profile, shape=shape, axes=axes, tau=tau, wind=(wind[0], wind[1], wind[2]),
        gust_bound=gust_bound, gust_std=gust_bound * profile.gust_std_fraction,
        gust_tau=float(shape.gust_tau) if shape.gust_tau is not None else profile.gust_tau,
        pos_error=profile.pos_error * shape.noise_scale, vel_error=profile.vel_error * shape.noise_scale,
        accel_error=profile.accel_error * shape.noise_scale,
        delay=0.0 if shape.delay == "none" else profile.delay * shape.delay_scale, beyond=tuple(beyond),
    )


def certificate_problems(profile: Profile, cert: Any) -> list[str]:
    """Why ``cert`` does not cover ``profile`` (empty: it does). One line each, naming the key.

    The certificate must be a response-lag model whose ``[mismatch]`` budget contains every bound of
    the profile: tau_range contains the profile's tau range; process_w contains, per axis [p, v],
    (D dt^2 / 2, D dt) for the profile's disturbance bound D; estimate_e contains its position and
    velocity errors and, on the horizontal axes, its attitude's error of a; delay is at least the
    profile's."""
    raw: Mapping[str, Any] = cert.raw if isinstance(getattr(cert, "raw", None), Mapping) else {}
    name = getattr(cert, "name", "?")
    model = raw.get("model") if isinstance(raw.get("model"), Mapping) else {}
    assert isinstance(model, Mapping)
    if model.get("kind") != LAG_DOUBLE_INTEGRATOR:
        return [f"certificate {name} has no response lag in its model (model.kind {model.get('kind', 'linear')!r}, "
                f"the profile needs {LAG_DOUBLE_INTEGRATOR!r})"]
    budget = raw.get("mismatch")
    if budget is None:
        return [f"certificate {name} states no mismatch budget ([mismatch]); the profile needs one"]
    info = model_info(model, int(cert.n))
    bad = mismatch_problems(budget, int(cert.n), info, certificate=True)
    if bad:
        return [f"certificate {name}: {bad[0]}"]
    mm = parse_mismatch(budget)
    out: list[str] = []
    lo, hi = profile.tau_range
    tr = mm.tau_range if mm.tau_range is not None else ((info.tau or 0.0), (info.tau or 0.0))
    if not (tr[0] <= lo * (1 + _TOL) and hi <= tr[1] * (1 + _TOL)):
        out.append(f"mismatch.tau_range [{tr[0]:g}, {tr[1]:g}] of {name} does not contain the profile's "
                   f"[{lo:.4g}, {hi:.4g}]")
    dt = float(cert.dt)
    axes = int(info.axes or 0)
    need_w = {0: profile.accel_bound * dt * dt / 2.0, 1: profile.accel_bound * dt}
    need_e = {0: profile.pos_error, 1: profile.vel_error, 2: profile.accel_error}
    for key, vec, need in (("process_w", mm.process_w, need_w), ("estimate_e", mm.estimate_e, need_e)):
        for i in range(axes):
            # the attitude shows the horizontal a: its estimate error is the profile's on axes 1-2
            cols = ((0, "p"), (1, "v"), (2, "a")) if key == "estimate_e" and i < 2 else ((0, "p"), (1, "v"))
            for j, what in cols:
                k = 3 * i + j
                if need[j] > float(vec[k]) * (1 + _TOL) + 1e-15:
                    out.append(f"mismatch.{key}[{k}] ({what} of axis {i + 1}) of {name} is {float(vec[k]):g}, "
                               f"the profile needs {need[j]:g}")
    if profile.delay > mm.delay * (1 + _TOL) + 1e-15:
        out.append(f"mismatch.delay of {name} is {mm.delay:g} s, the profile needs {profile.delay:g}")
    return out


class BoundedProcess:
    """A per-coordinate random process that never leaves [-bound_i, bound_i]. Deterministic per seed.

    ``walk``: Ornstein-Uhlenbeck with time constant ``tau`` and stationary std ``std_fraction * bound``,
    exact over a step h (x+ = x e^(-h/tau) + std sqrt(1 - e^(-2h/tau)) N(0, 1)), then clipped to the
    bound. ``uniform``: independent draws, uniform in [-bound, bound], at every step."""

    def __init__(self, bounds: Array | list[float], shape: str, tau: float, rng: np.random.Generator,
                 std_fraction: float = 0.5) -> None:
        if shape not in NOISE_SHAPES:
            raise ValueError(f"shape must be one of {', '.join(NOISE_SHAPES)}, got {shape!r}")
        self.bounds = np.asarray(bounds, dtype=np.float64)
        if not np.all(np.isfinite(self.bounds)) or np.any(self.bounds < 0):
            raise ValueError("bounds must be finite and >= 0")
        if shape == "walk" and not (math.isfinite(tau) and tau > 0):
            raise ValueError("a walk needs a time constant > 0")
        self.shape = shape
        self.tau = tau
        self.std = self.bounds * std_fraction
        self._rng = rng
        self.value = np.zeros_like(self.bounds)

    def step(self, h: float) -> Array:
        if self.shape == "uniform":
            self.value = self._rng.uniform(-1.0, 1.0, self.bounds.shape) * self.bounds
        else:
            decay = math.exp(-h / self.tau)
            spread = math.sqrt(max(0.0, 1.0 - decay * decay))
            x = self.value * decay + self.std * spread * self._rng.standard_normal(self.bounds.shape)
            self.value = np.clip(x, -self.bounds, self.bounds)
        return self.value
