"""``safesec sim``: run the loopback MAVLink vehicle (a SITL-free PX4 stand-in).

Flags are parsed and validated here, at the edge, into one frozen :class:`SimConfig`; a bad flag
is one line on stderr and exit code 2 (``parser.error``), a bad certificate or a port in use is
a :class:`SafesecError` (one line, exit 2 from the dispatcher). SIGINT and SIGTERM stop the
vehicle cleanly: the truth log gets its footer and a summary line is printed; exit code 0.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
from collections.abc import Callable
from dataclasses import replace
from types import FrameType
from typing import Any

import numpy as np

from certificates.errors import ConfigError
from guard.decide.axes import vehicle_axes
from guard.vehicle.signing import load_signing_key
from sim.vehicle.core import CoreConfig
from sim.vehicle.dynamics import DEFAULT_ACCEL_LIMIT, Disturbances, DynamicsConfig, PhysicsState
from sim.vehicle.link import ImpairmentConfig
from sim.vehicle.profile import (
    DELAY_SHAPES,
    NOISE_SHAPES,
    PROFILES,
    TAU_DRAWS,
    Flight,
    Shape,
    certificate_problems,
    describe_record,
    profile_names,
    resolve_flight,
)
from sim.vehicle.serialio import parse_serial
from sim.vehicle.vehicle import Address, SimConfig, SimVehicle

__all__ = ["SHAPE_FLAGS", "add_profile_arguments", "build_config", "configure", "draw_initial_state", "profile_argv",
           "profile_shape", "run"]

#: the shape flags of a vehicle profile (argparse dest -> flag)
SHAPE_FLAGS = {"tau_draw": "--tau-draw", "tau_scale": "--tau-scale", "gust_scale": "--gust-scale",
               "noise_shape": "--noise-shape", "noise_scale": "--noise-scale", "delay_shape": "--delay-shape",
               "delay_scale": "--delay-scale"}


def _address(text: str) -> Address:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad port in {text!r}") from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range in {text!r}")
    return host, number


def _floats(count: int | tuple[int, ...]) -> Callable[[str], tuple[float, ...]]:
    counts = (count,) if isinstance(count, int) else count

    def parse(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) not in counts:
            want = " or ".join(str(c) for c in counts)
            raise argparse.ArgumentTypeError(f"expected {want} comma-separated numbers")
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number in {text!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"non-finite number in {text!r}")
        return vals

    return parse


def _nonneg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def _positive(text: str) -> float:
    v = _nonneg(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _probability(text: str) -> float:
    v = _nonneg(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return v


def _mavlink_id(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"must be a MAVLink system id 1-255, got {text!r}")
    return v


def add_profile_arguments(parser: argparse.ArgumentParser) -> None:
    """``--profile NAME`` and its shape flags (``safesec sim``; ``safesec demo`` passes them to its sim)."""
    prof = parser.add_argument_group(
        "vehicle profile (a stated, bounded mismatch; see README, 'The px4 profile')",
        "profiles: " + "; ".join(p.describe() for p in PROFILES.values()))
    prof.add_argument("--profile", choices=profile_names(), metavar="NAME",
                      help=f"fly a vehicle profile ({', '.join(profile_names())}): response lag, bounded wind and "
                      "gusts, bounded estimate error and application delay, each within the bound the profile "
                      "states and its certificate's [mismatch] budget covers (a certificate that does not is refused)")
    prof.add_argument("--tau-draw", choices=TAU_DRAWS, default=None,
                      help="the response time constant: drawn per flight from --seed inside the stated range "
                      "(seed, the default) or the nominal value")
    prof.add_argument("--tau-scale", type=_positive, default=None, metavar="F",
                      help="fix tau at F x nominal (outside the stated range: the flight is beyond the profile)")
    prof.add_argument("--gust-scale", type=_nonneg, default=None, metavar="F",
                      help="gust bound and std x F (default 1; > 1 goes beyond the profile, for tests)")
    prof.add_argument("--noise-shape", choices=NOISE_SHAPES, default=None,
                      help="estimate error (position, velocity, and the acceleration ATTITUDE shows): a bounded "
                      "walk with EKF2's 0.25 s time constant (walk, the default) or independent uniform draws "
                      "within the bound at every physics step")
    prof.add_argument("--noise-scale", type=_nonneg, default=None, metavar="F",
                      help="estimate-error bounds x F (default 1; > 1 goes beyond the profile)")
    prof.add_argument("--delay-shape", choices=DELAY_SHAPES, default=None,
                      help="application delay per setpoint: uniform in [0, delay] (the default), always the "
                      "delay (fixed), or none")
    prof.add_argument("--delay-scale", type=_nonneg, default=None, metavar="F",
                      help="application delay x F (default 1; > 1 goes beyond the profile)")


def configure(parser: argparse.ArgumentParser) -> None:
    link = parser.add_argument_group("link")
    link.add_argument("--bind", type=_address, default=("127.0.0.1", 14580), metavar="HOST:PORT",
                      help="local UDP address (default 127.0.0.1:14580, as PX4 SITL)")
    link.add_argument("--companion", type=_address, default=("127.0.0.1", 14540),
                      metavar="HOST:PORT", help="companion/offboard side (default 127.0.0.1:14540)")
    link.add_argument("--gcs", type=_address, default=("127.0.0.1", 14550), metavar="HOST:PORT",
                      help="ground station side (default 127.0.0.1:14550)")
    link.add_argument("--serial", metavar="PATH[,BAUD]",
                      help="serve one peer over this serial device instead of UDP (default baud "
                      "57600; --bind/--companion/--gcs are then unused)")
    keys = link.add_mutually_exclusive_group()
    keys.add_argument("--keys", metavar="DIR",
                      help="sign with the vehicle's key in DIR (mavlink.key, or mavlink-ID.key of a fleet "
                      "directory, by --vehicle-id; from 'safesec keys init DIR'): sign all sent "
                      "messages, drop (and count) unsigned or badly signed commands and setpoints")
    keys.add_argument("--signing-key", metavar="FILE",
                      help="the same with a key file (64 hex digits or 32 raw bytes)")
    link.add_argument("--vehicle-id", default="uav1", metavar="ID",
                      help="which vehicle of a --keys directory this sim is (default uav1)")
    link.add_argument("--sysid", type=_mavlink_id, default=1, metavar="N",
                      help="MAVLink system id of this vehicle (default 1; component 1)")

    clock = parser.add_argument_group("clock")
    clock.add_argument("--lockstep", action="store_true",
                       help="advance time only when the setpoint for the next period arrives "
                       "(see README, 'Lockstep')")
    clock.add_argument("--apply-at-tick", action="store_true",
                       help="real time: apply a setpoint from the start of the physics tick it "
                       "arrived in (default: exactly at its arrival instant)")
    clock.add_argument("--rate", type=_positive, default=100.0, metavar="HZ",
                       help="physics rate (default 100); rate * dt must be an integer")

    init = parser.add_argument_group("vehicle and initial state")
    init.add_argument("--certificate", default=None, metavar="NAME|FILE",
                      help="certificate: dt and the initial/secret sets (default quadrotor_2d; with --profile "
                      "the profile's)")
    start = init.add_mutually_exclusive_group()
    start.add_argument("--initial-state", type=_floats((4, 6)), metavar="P_N,V_N,P_E,V_E[,P_D,V_D]",
                       help="initial state in the certificate's coordinates, n numbers (default 0s); "
                       "a 3-axis certificate's p_d is from the reference altitude")
    start.add_argument("--initial-set", choices=("secret", "nonsecret"),
                       help="draw the initial state uniformly from the certificate's secret set or "
                       "from its non-secret initial boxes (p_n < 0)")
    init.add_argument("--seed", type=int, default=0, help="seed for --initial-set and disturbances")
    alt = init.add_mutually_exclusive_group()
    alt.add_argument("--altitude", type=_nonneg, default=None, metavar="M",
                     help="initial altitude above home (default 10: hovering); a 3-axis certificate "
                     "starts at --reference-altitude + the initial state's -p_d instead")
    alt.add_argument("--on-ground", action="store_true",
                     help="start landed at z = 0 (EXTENDED_SYS_STATE ON_GROUND), as PX4 SITL: "
                     "arm, then MAV_CMD_NAV_TAKEOFF")
    init.add_argument("--reference-altitude", type=_positive, default=None, metavar="M",
                      help="3-axis certificate: metres above home where p_d = 0 (default 10.0, as "
                      "the guard's)")
    init.add_argument("--home", type=_floats(3), default=(47.397742, 8.545594, 488.0),
                      metavar="LAT,LON,ALT", help="home position (default PX4 SITL's)")
    init.add_argument("--com-of-loss-t", type=_positive, default=1.0, metavar="S",
                      help="COM_OF_LOSS_T: offboard loss timeout before Hold (default 1.0)")
    init.add_argument("--accel-limit", type=_positive, default=DEFAULT_ACCEL_LIMIT, metavar="M/S2",
                      help="tilt-style horizontal acceleration limit (default g*tan(45 deg))")

    px4 = parser.add_argument_group("PX4 fidelity (defaults keep the sim's earlier behaviour)")
    px4.add_argument("--px4-defaults", action="store_true",
                     help="PX4's factory failsafe values (COM_OBL_RC_ACT 0, NAV_RCL_ACT 2, COM_POS_LOW_ACT 3), "
                          "MPC_ACC_HOR 3 and no RC")
    px4.add_argument("--no-rc", action="store_true",
                     help="no manual control: COM_OBL_RC_ACT 0-2 fall back to NAV_RCL_ACT, as on PX4")
    px4.add_argument("--commander-period", type=_nonneg, default=0.0, metavar="S",
                     help="check offboard loss only every S s (PX4's commander: 0.1; default 0: every tick)")
    px4.add_argument("--hold-model", choices=("sim", "px4"), default="sim",
                     help="Hold braking: the sim's PD law (default) or PX4's loiter point and jerk-limited approach")
    px4.add_argument("--setpoint-report", choices=("apply", "px4"), default="apply",
                     help="POSITION_TARGET_LOCAL_NED: the application instant (default) or as PX4 builds it")
    px4.add_argument("--origin-above-home", type=float, default=0.0, metavar="M",
                     help="the EKF origin lies M m above home: local z = z above home + M (default 0)")
    px4.add_argument("--signing-clock-offset", type=float, default=0.0, metavar="S",
                     help="start the vehicle's MAVLink signing timestamp S s away from the wall clock (negative: "
                     "behind, as PX4's after a power cycle without GPS time; it counts +1 per packet and takes "
                     "every accepted signed packet's timestamp, as PX4's)")
    add_profile_arguments(parser)

    dist = parser.add_argument_group("disturbances (all off by default, seeded by --seed)")
    dist.add_argument("--wind", type=_floats((2, 3)), default=None, metavar="A_N,A_E[,A_D]",
                      help="constant disturbance acceleration, m/s^2 (with --profile: the constant part; the "
                      "gusts then take the rest of the profile's bound; A_D with a 3-axis certificate)")
    dist.add_argument("--gust", type=_nonneg, default=0.0, metavar="SIGMA",
                      help="gust acceleration std, m/s^2 (Gaussian, unbounded; not with --profile, whose gusts "
                      "are bounded: --gust-scale)")
    dist.add_argument("--gust-tau", type=_positive, default=None, metavar="S",
                      help="gust time constant (default 2; with --profile the profile's)")
    dist.add_argument("--actuator-tau", type=_nonneg, default=None, metavar="S",
                      help="first-order response lag a' = (u - a) / tau of the applied acceleration, exactly the "
                      "lag_double_integrator model (default 0: none; with a response-lag certificate, the "
                      "certificate's tau, on every axis it guards; with --profile: a fixed tau instead of the draw)")
    dist.add_argument("--pos-noise", type=_nonneg, default=0.0, metavar="M",
                      help="std of reported position noise (Gaussian, unbounded; truth unaffected; not with "
                      "--profile, whose estimate error is bounded)")
    dist.add_argument("--vel-noise", type=_nonneg, default=0.0, metavar="M/S")
    dist.add_argument("--loss-in", type=_probability, default=0.0, metavar="P")
    dist.add_argument("--loss-out", type=_probability, default=0.0, metavar="P")
    dist.add_argument("--latency-in", type=_nonneg, default=0.0, metavar="S")
    dist.add_argument("--latency-out", type=_nonneg, default=0.0, metavar="S")

    out = parser.add_argument_group("output")
    out.add_argument("--truth", metavar="FILE.mcap", help="record /sim/truth every physics step")
    out.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")


def draw_initial_state(cert: object, which: str, seed: int) -> tuple[float, ...]:
    """Uniform draw from the secret set, or from the non-secret initial boxes with p_n < 0 (n
    numbers, the certificate's coordinates)."""
    rng = np.random.default_rng(seed)
    secret = cert.secret_set  # type: ignore[attr-defined]
    if which == "secret":
        boxes = [secret]
    else:
        boxes = [
            b for b in cert.initial_set  # type: ignore[attr-defined]
            if not (np.array_equal(b.lower, secret.lower) and np.array_equal(b.upper, secret.upper))
        ]
        if not boxes:
            raise ConfigError("certificate has no non-secret initial box")
    for _ in range(10_000):
        box = boxes[int(rng.integers(len(boxes)))]
        x = rng.uniform(box.lower, box.upper)
        x = np.where(box.lower == box.upper, box.lower, x)
        if which == "secret" or (x[0] < 0.0 and not secret.contains(x)):
            return tuple(float(v) for v in x)
    raise ConfigError("could not draw a non-secret initial state with p_n < 0")


def profile_argv(args: argparse.Namespace) -> list[str]:
    """The ``--profile`` flags of ``args`` as a command line (what ``safesec demo`` passes its sim)."""
    if getattr(args, "profile", None) is None:
        return []
    out = ["--profile", args.profile]
    for dest, flag in SHAPE_FLAGS.items():
        v = getattr(args, dest, None)
        if v is not None:
            out += [flag, str(v)]
    return out


def profile_shape(args: argparse.Namespace) -> Shape:
    """The shape flags of ``--profile`` as a :class:`Shape` (``--wind``, ``--gust-tau`` and
    ``--actuator-tau`` take their profile meaning)."""
    def opt(name: str, default: Any) -> Any:
        v = getattr(args, name, None)
        return default if v is None else v

    return Shape(
        tau=getattr(args, "actuator_tau", None), tau_scale=getattr(args, "tau_scale", None),
        tau_draw=opt("tau_draw", "seed"), wind=getattr(args, "wind", None), gust_tau=getattr(args, "gust_tau", None),
        gust_scale=opt("gust_scale", 1.0), noise=opt("noise_shape", "walk"), noise_scale=opt("noise_scale", 1.0),
        delay=opt("delay_shape", "uniform"), delay_scale=opt("delay_scale", 1.0),
    )


def _profile_flight(args: argparse.Namespace, cert: Any, axes: int) -> Flight | None:
    """The profile flight of these flags (None without ``--profile``); one line for a bad combination."""
    if args.profile is None:
        given = [flag for dest, flag in SHAPE_FLAGS.items() if getattr(args, dest, None) is not None]
        if given:
            raise ConfigError(f"{given[0]} shapes a vehicle profile: give --profile NAME")
        return None
    profile = PROFILES[args.profile]
    for flag, value in (("--gust", args.gust), ("--pos-noise", args.pos_noise), ("--vel-noise", args.vel_noise)):
        if value:
            raise ConfigError(f"{flag} is unbounded Gaussian noise; --profile {profile.name} draws bounded "
                              "disturbances (shape them with --gust-scale, --noise-shape, --noise-scale)")
    if args.actuator_tau is not None and args.tau_scale is not None:
        raise ConfigError("--actuator-tau and --tau-scale both fix tau: give one")
    problems = certificate_problems(profile, cert)
    if problems:
        raise ConfigError(f"profile {profile.name} does not match certificate {cert.name}: {problems[0]}")
    try:
        return resolve_flight(profile, profile_shape(args), args.seed, axes)
    except ValueError as err:
        raise ConfigError(f"--profile {profile.name}: {err}") from None


def build_config(args: argparse.Namespace) -> SimConfig:
    from certificates import load_certificate
    from certificates.verify import require_verified
    from guard.trust.keys import KeyDir

    # every key file's mode and the vehicle's key, before anything else
    keydir = KeyDir.load(args.keys, (), vehicle=args.vehicle_id, mavlink=True) if args.keys else None

    if args.certificate is None:
        args.certificate = PROFILES[args.profile].certificate if args.profile else "quadrotor_2d"
    cert = load_certificate(args.certificate)
    axes = vehicle_axes(cert, args.reference_altitude)  # one line for a layout the link cannot serve
    require_verified(cert)
    flight = _profile_flight(args, cert, 3 if axes.vertical else 2)
    steps = cert.dt * args.rate
    period_steps = round(steps)
    if period_steps < 1 or abs(steps - period_steps) > 1e-9:
        raise ConfigError(f"--rate {args.rate:g} Hz does not divide the certificate's dt "
                          f"{cert.dt:g} s into whole physics steps")
    if args.initial_set:
        x0 = draw_initial_state(cert, args.initial_set, args.seed)
    else:
        x0 = tuple(args.initial_state) if args.initial_state else (0.0,) * cert.n
    if len(x0) != cert.n:
        raise ConfigError(f"--initial-state: certificate {cert.name} has n = {cert.n}, got {len(x0)} numbers")
    a0: tuple[float, ...] = (0.0,) * axes.count
    if axes.lag:  # [p, v, a] per axis: the telemetry layout [p, v] per axis, and the initial lag state
        a0 = tuple(float(v) for v in x0[2::3])
        x0 = tuple(float(v) for i, v in enumerate(x0) if i % 3 != 2)
    tau = (axes.lag_tau or 0.0) if args.actuator_tau is None else float(args.actuator_tau)
    vz0 = 0.0
    start_alt = 10.0 if args.altitude is None else args.altitude
    if axes.vertical:
        if args.altitude is not None:
            raise ConfigError("--altitude: a 3-axis certificate starts at --reference-altitude and the initial "
                              "state's p_d (z = p_d - reference altitude)")
        start_alt = -axes.z_of(x0[4])
        vz0 = x0[5]
        if start_alt < 0.0 and not args.on_ground:
            raise ConfigError(f"--initial-state: p_d {x0[4]:g} puts the vehicle below the ground")
    x0 = x0[:4]
    lag_z = axes.lag and axes.vertical  # a 3-axis response-lag certificate: the vertical lag too
    if flight is None:
        wind = args.wind or (0.0, 0.0)
        if len(wind) != 2:
            raise ConfigError("--wind: A_N,A_E (a vertical wind only with --profile and a 3-axis certificate)")
        dist = Disturbances(
            wind_n=wind[0], wind_e=wind[1], gust_sigma=args.gust,
            gust_tau=2.0 if args.gust_tau is None else args.gust_tau,
            actuator_tau=tau, seed=args.seed, actuator_tau_z=tau if lag_z else 0.0,
        )
    else:  # bounded by construction: the gust is clipped, wind + gust bound = the flight's peak
        dist = Disturbances(
            wind_n=flight.wind[0], wind_e=flight.wind[1], wind_d=flight.wind[2], gust_sigma=flight.gust_std,
            gust_tau=flight.gust_tau, gust_bound=flight.gust_bound, actuator_tau=flight.tau, seed=args.seed,
            actuator_tau_z=flight.tau if lag_z else 0.0, vertical=axes.vertical,
        )
    dyn = DynamicsConfig(physics_rate_hz=args.rate, accel_limit=args.accel_limit,
                         disturbances=dist)
    altitude = 0.0 if args.on_ground else start_alt
    if altitude == 0.0:  # landed: at rest (a drawn or given horizontal velocity is dropped)
        x0 = (x0[0], 0.0, x0[2], 0.0)
        vz0 = 0.0
    a_h = (a0[0], a0[1]) if altitude != 0.0 else (0.0, 0.0)
    a_z0 = a0[2] if (len(a0) == 3 and altitude != 0.0) else 0.0
    initial = PhysicsState(x=(x0[0], x0[1], x0[2], x0[3]), z=-altitude, vz=vz0, on_ground=altitude == 0.0,
                           a_applied=a_h, a_z=a_z0)
    core = CoreConfig(initial=initial, dynamics=dyn, com_of_loss_t=args.com_of_loss_t,
                      sysid=args.sysid, rc=not (args.no_rc or args.px4_defaults),
                      commander_period=args.commander_period, hold_model=args.hold_model)
    if args.px4_defaults:  # PX4's factory values (commander_params.yaml, mc_pos_control)
        core = replace(core, offboard_loss_action=0, nav_rcl_act=2, com_pos_low_act=3,
                       controller=replace(core.controller, brake_accel=3.0))
    key: bytes | None = None
    if keydir is not None:
        key = load_signing_key(keydir.mavlink_key, "--keys")
    elif args.signing_key:
        key = load_signing_key(args.signing_key, "--signing-key")
    return SimConfig(
        core=core,
        bind=args.bind,
        destinations=(args.companion, args.gcs),
        lockstep=args.lockstep,
        period_steps=period_steps,
        truth_path=args.truth,
        truth_certificate=cert,
        truth_z_ref=axes.z_ref,
        truth_lag=axes.lag,
        signing_key=key,
        home=tuple(args.home),
        link_in=ImpairmentConfig(loss=args.loss_in, latency=args.latency_in, seed=args.seed + 101),
        link_out=ImpairmentConfig(loss=args.loss_out, latency=args.latency_out,
                                  seed=args.seed + 202),
        pos_noise=args.pos_noise,
        vel_noise=args.vel_noise,
        noise_seed=args.seed + 303,
        exact_arrival=not args.apply_at_tick,
        serial=parse_serial(args.serial) if args.serial else None,
        setpoint_report=args.setpoint_report,
        origin_above_home=args.origin_above_home,
        signing_clock_offset=args.signing_clock_offset,
        **_profile_config(flight),
    )


def _profile_config(flight: Flight | None) -> dict[str, Any]:
    """The SimConfig fields of a profile flight: bounded estimate error, application delay, the record."""
    if flight is None:
        return {}
    pe, ve = flight.pos_error, flight.vel_error
    return {
        "estimate_bounds": (pe, pe, pe, ve, ve, ve),
        "estimate_shape": flight.shape.noise,
        "estimate_tau": flight.profile.noise_tau,
        "attitude_error": flight.accel_error,
        "apply_delay": flight.delay,
        "apply_delay_shape": "fixed" if flight.shape.delay == "fixed" else "uniform",
        "profile_record": flight.to_json(),
    }


def _setup_logging(quiet: bool) -> None:
    logger = logging.getLogger("safesec.sim")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("safesec sim: %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False
    logger.setLevel(logging.WARNING if quiet else logging.INFO)


def run(args: argparse.Namespace) -> int:
    _setup_logging(args.quiet)
    config = build_config(args)
    vehicle = SimVehicle(config)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        vehicle.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    x0 = ", ".join(f"{v:.6g}" for v in config.core.initial.x)
    dests = ", ".join(f"{h}:{p}" for h, p in config.destinations)
    where = f"{vehicle.bound[0]}:{vehicle.bound[1]}"
    if config.serial is not None:
        where, dests = f"serial {config.serial[0]} at {config.serial[1]} baud", "its one peer"
    logging.getLogger("safesec.sim").info(
        "ready on %s -> %s; %s, physics %g Hz, period %d steps; x0 = [%s]%s",
        where, dests, "lockstep" if config.lockstep else "real time",
        config.core.dynamics.physics_rate_hz, config.period_steps, x0,
        ", on the ground" if config.core.initial.on_ground else "",
    )
    if config.profile_record is not None:
        rec = config.profile_record
        logger = logging.getLogger("safesec.sim")
        line = f"{describe_record(rec)}; certificate {args.certificate}"
        (logger.warning if rec["beyond"] else logger.info)("%s", line)
    vehicle.run()
    return 0
