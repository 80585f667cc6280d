"""``safesec guard``: its flags and its runner, which opens the real links and runs the process.

    safesec guard --arm --log flight.mcap       (flags, or --config guard.toml with the same names)

Start-up, in order, each failure one line and exit 2: the configuration (:mod:`guard.run.config`), the
certificate and its verification, the Supervisor with its acceptance levels (:mod:`guard.decide.robust`),
the vehicle link (a heartbeat; with ``--takeoff-alt``, the take-off of :mod:`guard.vehicle.takeoff`; then a
LOCAL_POSITION_NED inside X0), the parameter handshake and the dead-man check
(:mod:`guard.vehicle.deadman_setup`), the zenoh AI link, the MCAP
log with its ``/guard/config`` record. Then :class:`guard.run.process.GuardProcess` flies; SIGINT and
SIGTERM end the flight (Hold; AUTO.LAND after it with ``--land``), and the links and the log are
closed whatever happened.
"""

from __future__ import annotations

import argparse
import gc
import importlib.metadata
import signal
import sys
import time
from types import FrameType

import numpy as np

from certificates import load_certificate
from certificates.errors import ConfigError, LinkError, SafesecError
from certificates.format import Certificate
from certificates.verify import require_verified
from guard.ai.ros2_link import PX4_RELEASE, Ros2Link
from guard.ai.zenoh_link import AiLink
from guard.decide.axes import Axes, vehicle_axes
from guard.decide.robust import make_supervisor
from guard.decide.timing import ApplyOffset, TimingBound
from guard.log.recorder import McapRecorder, NullRecorder
from guard.ports import AiPort, Event, RecorderPort
from guard.run.config import GuardConfig, add_trust_flags, load_config
from guard.run.process import GuardProcess
from guard.trust.zenoh_tls import check_ros_domain
from guard.vehicle.awake import KEEP_AWAKE
from guard.vehicle.deadman_setup import deadman_handshake
from guard.vehicle.failsafe import failsafe_audit
from guard.vehicle.link import VehicleLink
from guard.vehicle.signing import TimestampStore
from guard.vehicle.takeoff import land, read_home, run_takeoff
from guard.view.live import LiveRecorder, LiveServer, parse_endpoint
from guard.view.scene import SceneBuilder

__all__ = ["apply_offset", "configure", "flight_axes", "run", "timing_bound", "version"]


def version() -> str:
    try:
        return importlib.metadata.version("safesec")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - not installed
        return "0+unknown"


def configure(parser: argparse.ArgumentParser) -> None:
    """Flags of ``safesec guard``; every default is None so that ``--config`` values can apply."""
    d = GuardConfig()
    add = parser.add_argument
    add("--config", metavar="FILE", help="TOML file with the same names as these flags")
    add("--vehicle", metavar="URL", help=f"pymavlink URL of the vehicle (default {d.vehicle})")
    add("--certificate", metavar="NAME|FILE", help=f"certificate (default {d.certificate})")
    add("--vehicle-id", metavar="ID", help=f"zenoh namespace safesec/ID (default {d.vehicle_id})")
    add(
        "--zenoh-listen",
        metavar="ENDPOINT",
        action="append",
        help=f"zenoh endpoint to listen on, repeatable (default {d.zenoh_listen[0]})",
    )
    add(
        "--zenoh-connect",
        metavar="ENDPOINT",
        action="append",
        help="zenoh endpoint to connect to, repeatable (then no default listen)",
    )
    add(
        "--zenoh-config",
        metavar="FILE",
        help="zenoh json5 config merged into the guard's (your router, TLS, ACL, user/password)",
    )
    add(
        "--ai",
        choices=("json", "ros2"),
        help="the AI's protocol: the JSON contract, or PX4's ROS 2 topics "
        "over rmw_zenoh (px4_msgs " + PX4_RELEASE + ") (default json)",
    )
    add("--ros-domain", type=int, metavar="N", help=f"ROS domain id with --ai ros2 (default {d.ros_domain})")
    add("--log", metavar="FILE.mcap", help="record /guard/config, /guard/step, /guard/event")
    add(
        "--arm",
        action="store_true",
        default=None,
        help="arm and take OFFBOARD itself (default: wait for the operator)",
    )
    add(
        "--lockstep",
        action="store_true",
        default=None,
        help="step with the simulator's clock instead of the wall clock",
    )
    add("--signing-key", metavar="FILE", help="MAVLink 2 signing key (64 hex digits or 32 bytes)")
    add_trust_flags(parser)
    add(
        "--deadline-fraction",
        type=float,
        metavar="F",
        help=f"AI deadline as a fraction of the period (default {d.deadline_fraction})",
    )
    add(
        "--stale-steps",
        type=int,
        metavar="N",
        help=f"stale-telemetry steps flown on the prediction before Hold (default {d.stale_steps})",
    )
    add(
        "--outside-steps",
        type=int,
        metavar="N",
        help=f"consecutive measured states outside S before Hold (default {d.outside_steps})",
    )
    add(
        "--telemetry-timeout",
        type=float,
        metavar="S",
        help=f"real time: a step's state arriving S s after it was due makes the step stale "
        f"(default {d.telemetry_timeout:g})",
    )
    add(
        "--telemetry-rate",
        type=float,
        metavar="HZ",
        help=f"real time: request LOCAL_POSITION_NED at HZ, 0 to leave it (default {d.telemetry_rate:g})",
    )
    add(
        "--apply-offset-ms",
        type=float,
        metavar="MS",
        help="real time: the vehicle applies step k's input at t_k + MS (vehicle clock) and the step is "
        "decided on the state predicted for that instant; choose MS above the AI's answer time + compute + "
        "link latency + |send lead|, below the period, a multiple of the vehicle's control tick; 0: off "
        f"(default {d.apply_offset_ms:g})",
    )
    add(
        "--send-lead-ms",
        type=float,
        metavar="MS",
        help="real time: send the setpoint MS before its application instant (vehicle clock); > 0 (a few "
        "ms) for a vehicle applying at its next tick after receipt (PX4), -tick/2 for one applying from "
        f"the tick it arrives in (safesec sim before it applied at arrival: -5) (default {d.send_lead_ms:g})",
    )
    add(
        "--timing-bound-ms",
        type=float,
        metavar="MS",
        help="real time, with an apply offset: accept an AI input only if the next state stays in the certified "
        "robust level for every application error |e| <= MS; a measured error beyond MS voids the guarantee; "
        f"0: off (default {d.timing_bound_ms:g}, from the measured send and application errors, README)",
    )
    add(
        "--controller-period-ms",
        type=float,
        metavar="MS",
        help="real time: the vehicle's controller period; where the vehicle does not report when it applied a "
        "setpoint (PX4), the application instant is bounded from the link (TIMESYNC) and this; 0 for a vehicle "
        f"applying at receipt (default {d.controller_period_ms:g})",
    )
    add(
        "--send-spin-ms",
        type=float,
        metavar="MS",
        help="real time: the send workers spin the last MS before each instant instead of sleeping (an idle "
        f"vCPU wakes late from its sleep) (default {d.send_spin_ms:g})",
    )
    add(
        "--keep-awake",
        choices=KEEP_AWAKE,
        help="real time: keep the CPUs from going idle while flying, so no wake-up is late: qos (the kernel's PM "
        "QoS request), spin (qos plus a SCHED_IDLE spinner per CPU: for a VM, whose idle vCPU halts), off "
        f"(default {d.keep_awake})",
    )
    add(
        "--realtime-priority",
        action=argparse.BooleanOptionalAction,
        help="real time: SCHED_FIFO for the send worker process (or thread) where permitted (default on)",
    )
    add(
        "--heartbeat-timeout",
        type=float,
        metavar="S",
        help=f"heartbeat timeout at start-up and in flight (default {d.heartbeat_timeout})",
    )
    add(
        "--engage-timeout",
        type=float,
        metavar="S",
        help=f"with --arm, give up engaging after S seconds (default {d.engage_timeout})",
    )
    add(
        "--wait-ai",
        type=float,
        metavar="S",
        help="before engaging, wait up to S s for the AI's liveliness token (default 0)",
    )
    add("--max-steps", type=int, metavar="N", help="end the flight after N engaged steps")
    add("--seconds", type=float, metavar="S", help="end the flight after S seconds of flight")
    add("--witness-policy", choices=("paper", "central"), help="witness input (default paper)")
    add(
        "--accel-estimate",
        choices=("auto", "model", "attitude"),
        help="response-lag certificate: the achieved acceleration from the guard's own inputs through the model, "
        "cross-checked against ATTITUDE (model), or measured from ATTITUDE and carried to each state through the "
        "model, its residual checked like p and v (attitude); auto (the default): the model where its drift over "
        "the certificate's budget stays within the certified error of a, else the attitude",
    )
    add(
        "--disturbance-bound",
        metavar="W[,W,W,W]",
        help="per-step disturbance bound (one, or per state component) sizing the tightened "
        "acceptance levels c1' < c1, c2' < c2; a measured residual beyond it voids the guarantee "
        "(default auto: the certificate's certified robust.w_bound; 'none': no tightening)",
    )
    add("--foxglove", metavar="HOST:PORT", help="serve the log's channels live over Foxglove's WebSocket protocol")
    add("--foxglove-allow-remote", action="store_true", help="let --foxglove bind a host other than 127.0.0.1")
    add(
        "--offboard-loss-timeout",
        type=float,
        metavar="S",
        help="COM_OF_LOSS_T set on the vehicle at start-up (echo checked); every accepted AI input is "
        f"dead-man safe for it (default {d.offboard_loss_timeout:g})",
    )
    add(
        "--hold-z",
        type=float,
        metavar="Z",
        help="z (NED, m) to hold; default: the z measured at start-up",
    )
    add(
        "--takeoff-alt",
        type=float,
        metavar="M",
        help="with --arm: arm, MAV_CMD_NAV_TAKEOFF to M m above home, wait for IN_AIR at M, then engage "
        "(a 3-axis certificate: M must be the reference altitude; it is settled to within 4 cm of it)",
    )
    add(
        "--reference-altitude",
        type=float,
        metavar="M",
        help="3-axis certificate (n = 6): metres above home where p_d = 0 (p_d = z_NED + M); refused for a "
        "planar certificate (default 10.0, quadrotor_3d's)",
    )
    add(
        "--land",
        action="store_true",
        default=None,
        help="on shutdown command AUTO.LAND (default: leave the vehicle in Hold)",
    )
    add(
        "--set-failsafes",
        action="store_true",
        default=None,
        help="consent: set every failsafe that could end in Return or an uncertified mode to Hold (and check "
        "the echo); without it such a value refuses engagement",
    )


def run(args: argparse.Namespace) -> int:
    cfg = load_config({k: v for k, v in vars(args).items() if k != "command"})
    fox = getattr(args, "foxglove", None)
    live = None if fox is None else parse_endpoint(fox, bool(getattr(args, "foxglove_allow_remote", False)))
    return run_guard(cfg, foxglove=live)


def apply_offset(cfg: GuardConfig, cert: Certificate) -> ApplyOffset | None:
    """The delay compensation of ``--apply-offset-ms`` (None in lockstep or at 0)."""
    if cfg.lockstep or cfg.apply_offset_ms <= 0.0:
        return None
    delta, lead = cfg.apply_offset_ms / 1e3, cfg.send_lead_ms / 1e3
    if delta - lead >= cert.dt:
        raise ConfigError(
            f"config: apply-offset-ms {cfg.apply_offset_ms:g} - send-lead-ms {cfg.send_lead_ms:g} must be "
            f"below the period ({cert.dt * 1e3:g} ms)"
        )
    try:
        tau = lag_tau(cert)
        if tau is not None:
            return ApplyOffset.for_lag(cert.A, cert.B, cert.dt, tau, delta, lead)
        return ApplyOffset.for_double_integrator(cert.A, cert.B, cert.dt, delta, lead)
    except ValueError as err:
        raise ConfigError(
            f"certificate {cert.name}: --apply-offset-ms needs the double-integrator model: {err} "
            "(use --apply-offset-ms 0)"
        ) from err


def lag_tau(cert: Certificate) -> float | None:
    """The response lag's tau of a ``lag_double_integrator`` certificate, else None."""
    model = cert.raw.get("model")
    if isinstance(model, dict) and model.get("kind") == "lag_double_integrator":
        tau = model.get("tau")
        return float(tau) if isinstance(tau, int | float) and not isinstance(tau, bool) else None
    return None


def timing_bound(cfg: GuardConfig, cert: Certificate, offset: ApplyOffset | None) -> TimingBound | None:
    """The application-timing bound of ``--timing-bound-ms`` (None without an apply offset or at 0)."""
    if offset is None or cfg.timing_bound_ms <= 0.0:
        return None
    try:
        tau = lag_tau(cert)
        if tau is not None:
            return TimingBound.for_lag(cert.Q, cert.dt, cfg.timing_bound_ms / 1e3, tau)
        return TimingBound.for_certificate(cert.Q, cert.dt, cfg.timing_bound_ms / 1e3)
    except ValueError as err:
        raise ConfigError(f"config: {err}") from err


def flight_axes(cfg: GuardConfig, cert: Certificate) -> Axes:
    """The axes the vehicle link serves for ``cert`` (:func:`guard.decide.axes.vehicle_axes`), with the
    flags that only make sense for one layout checked: ConfigError (one line) otherwise."""
    axes = vehicle_axes(cert, cfg.reference_altitude)
    if axes.vertical:
        ref = axes.reference_altitude
        if cfg.hold_z is not None:
            raise ConfigError(f"config: hold-z does not apply to the 3-axis certificate {cert.name} "
                              "(the vertical axis is guarded; see --reference-altitude)")
        if cfg.takeoff_alt is not None and cfg.takeoff_alt != ref:
            raise ConfigError(f"config: takeoff-alt {cfg.takeoff_alt:g} m is not the reference altitude {ref:g} m "
                              f"of the 3-axis certificate {cert.name} (x0 must lie in X0 at p_d = 0)")
    return axes


def run_guard(cfg: GuardConfig, foxglove: tuple[str, int] | None = None) -> int:
    """Start-up checks, the real links, the flight; returns the exit code. ``foxglove``: (host,
    port) to serve the channels live on (:mod:`guard.view.live`)."""
    sys.setswitchinterval(0.0005)  # the hot path waits on other threads: hand the GIL over fast
    keys = cfg.key_dir(("guard",))  # every key file's mode and this vehicle's identity, before anything else
    if keys is not None and cfg.ai != "ros2":
        keys.e2e_public("ai")  # end to end needs this vehicle's AI certificate (one line if not)
    if keys is not None and cfg.ai == "ros2":
        check_ros_domain(keys, cfg.ros_domain)
    cert = load_certificate(cfg.certificate)
    axes = flight_axes(cfg, cert)  # one line for a certificate the vehicle link cannot serve
    require_verified(cert)  # CertificateNotVerified: one line per failing check
    bound = "auto" if cfg.disturbance_bound is None else cfg.disturbance_bound
    setup = make_supervisor(cert, cfg.witness_policy, bound, per_step="signed")  # type: ignore[arg-type]
    key = cfg.mavlink_key()
    offset = apply_offset(cfg, cert)
    timing = timing_bound(cfg, cert, offset)
    link = VehicleLink(
        cfg.vehicle,
        source_system=cfg.source_system,
        source_component=cfg.source_component,
        signing_key=key,
        vehicle_sysid=cfg.vehicle_sysid,
        axes=axes,
        signing_store=None if key is None else TimestampStore.beside(str(cfg.signing_key_path)),
    )
    ai: AiPort | None = None
    recorder: RecorderPort = NullRecorder()
    try:
        link.wait_heartbeat(cfg.heartbeat_timeout)
        home = None
        if axes.vertical or cfg.takeoff_alt is not None:
            # heights are above home, LOCAL_POSITION_NED's z is from the EKF origin: read where home is
            home = read_home(link, time.monotonic() + cfg.heartbeat_timeout)
            if axes.vertical:
                axes = axes.with_home(home.z)
                link.axes = axes
        mark = link.newest_state()
        if cfg.takeoff_alt is not None:  # the guarded flight starts at engagement, x0 checked below
            run_takeoff(link, cfg.takeoff_alt, cfg.engage_timeout, settle=axes.vertical, home=home)
        s0 = link.wait_state(0 if mark is None else mark.seq, cfg.heartbeat_timeout)  # one in today's axes
        if s0 is None:
            raise LinkError(
                f"vehicle link {cfg.vehicle}: heartbeat but no LOCAL_POSITION_NED within {cfg.heartbeat_timeout:g} s"
            )
        audit = failsafe_audit(link, cfg.set_failsafes)
        dms = deadman_handshake(link, cert, cfg.offboard_loss_timeout, axes=axes.count)
        setup = make_supervisor(cert, cfg.witness_policy, bound, deadman=dms.check, per_step="signed")  # type: ignore[arg-type]
        setup.info["deadman"].update(dms.info)
        setup.info["failsafes"] = audit.info
        for level, text in audit.events + dms.events:
            if level != "info":
                print(f"safesec guard: {level}: {text}", file=sys.stderr, flush=True)
        try:
            # the start-up check of x0 in X0 (a lag certificate: at a = 0, held still or hovering); reset
            # again at engagement
            setup.sup.reset(axes.certificate_state(s0.x, np.zeros(axes.count)) if axes.lag else s0.x)
        except ValueError as err:
            after = " after take-off (the vehicle holds)" if cfg.takeoff_alt is not None else ""
            raise SafesecError(f"initial state refused{after}: {err}") from err
        listen, connect, zcfg = cfg.zenoh_listen, cfg.zenoh_connect, cfg.zenoh_config
        if cfg.ai == "ros2":
            ai = Ros2Link.open(
                cfg.ros_domain, cfg.vehicle_id, listen, connect, keys=keys, user_config=zcfg, axes=axes
            )
        else:
            ai = AiLink.open(cfg.vehicle_id, listen, connect, keys=keys, user_config=zcfg, m=axes.m)
        if cfg.log is not None:
            recorder = McapRecorder(
                cfg.log, library=f"safesec-guard {version()}", hmac_key=key, scene=SceneBuilder(cert)
            )
        if foxglove is not None:
            recorder = LiveRecorder(recorder, LiveServer(*foxglove), cert)
        config_record: dict[str, object] = {
            "certificate": dict(cert.raw),
            "sha256": cert.sha256,
            "version": version(),
            "options": cfg.to_json(),
            "supervisor": setup.info,
            "vehicle": {"target": list(link.target), "signed": link.signed},
        }
        if axes.vertical:  # p_d = z_NED + reference_altitude (audit, Foxglove read it)
            config_record["reference_altitude_m"] = axes.reference_altitude
            config_record["home_z_m"] = axes.home_z  # HOME_POSITION z; reference_altitude_m is above the origin
        recorder.write("/guard/config", config_record)
        for level, text in audit.events + dms.events:
            recorder.write("/guard/event", Event(s0.time_boot_ms / 1000.0, level, text).to_json())
        process = GuardProcess(cfg, cert, setup, link, ai, recorder, s0, offset=offset, timing=timing)

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            process.stop(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        # Latency: move everything allocated at start-up (pymavlink's dialect, scipy, zenoh)
        # out of the collector's reach, so a full collection cannot stall a step.
        gc.collect()
        gc.freeze()
        return process.run()
    finally:
        try:
            recorder.close()
        finally:
            if ai is not None:
                ai.close()
            if cfg.land:
                land(link)
            link.close()
