"""The guard's configuration: one frozen, validated value, loaded once at the edge (STYLE.md, 8).

Sources, lowest to highest priority: the defaults below, a TOML file (``--config FILE``) whose keys
are the flag names (``vehicle-id`` or ``vehicle_id``), and the command-line flags. Every value is
checked here; a bad one raises :class:`ConfigError` with a one-line message naming the key.

    cfg = load_config({"vehicle_id": "uav2", "config": "guard.toml"})   # flags given, None = unset
"""

from __future__ import annotations

import argparse
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from certificates.errors import ConfigError
from guard.trust.keys import KeyDir
from guard.vehicle.awake import KEEP_AWAKE
from guard.vehicle.signing import load_signing_key
from guard.vehicle.transport import is_serial

__all__ = [
    "DEFAULT_LISTEN",
    "DEFAULT_TLS_LISTEN",
    "MAVLINK_KEY",
    "GuardConfig",
    "add_trust_flags",
    "check_trust",
    "load_config",
]

#: The MAVLink signing key's file name in a ``--keys DIR`` (``safesec keys init DIR`` writes it).
MAVLINK_KEY = "mavlink.key"

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: With ``keys``: the guard listens for the AI with mutual TLS (zenoh access control by common name).
DEFAULT_TLS_LISTEN = "tls/127.0.0.1:7447"
_VEHICLE_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/\S+$")
_MAVLINK_URL = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):\S+:\d{1,5}$")


@dataclass(frozen=True)
class GuardConfig:
    """Every option of ``safesec guard``. Field names are the flag names with ``_`` for ``-``."""

    vehicle: str = "udpin:0.0.0.0:14540"
    certificate: str = "quadrotor_2d"
    vehicle_id: str = "uav1"
    zenoh_listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    zenoh_connect: tuple[str, ...] = ()
    #: A zenoh json5 config file merged into the guard's (a user's router, TLS, ACL, user/password).
    zenoh_config: str | None = None
    #: The AI's protocol: "json" (the safesec JSON contract) or "ros2" (PX4's ROS 2 topics over rmw_zenoh).
    ai: str = "json"
    #: ROS domain id of ``ai = "ros2"`` (the first chunk of every rmw_zenoh key expression).
    ros_domain: int = 0
    log: str | None = None
    arm: bool = False
    lockstep: bool = False
    #: Legacy spelling of the key: a key file (64 hex digits or 32 raw bytes). Prefer ``keys``.
    signing_key: str | None = None
    #: Key directory (``safesec keys init DIR``): the MAVLink link is signed with DIR/mavlink.key.
    keys: str | None = None
    #: Run the MAVLink link unsigned although it is not a serial device (the process logs a
    #: warning event). Without keys, and not serial, the guard refuses to start unless this is set.
    insecure: bool = False
    #: Pin the vehicle with this MAVLink system id (None: the first autopilot HEARTBEAT's).
    vehicle_sysid: int | None = None
    #: The AI's setpoint for step k must arrive within this fraction of the period (wall clock).
    deadline_fraction: float = 0.5
    #: Steps flown on the model's prediction while telemetry is stale, before commanding Hold.
    stale_steps: int = 5
    #: Consecutive measured states outside S (the certificate no longer covers the vehicle) before
    #: the guard commands Hold instead of streaming fallbacks that cannot help.
    outside_steps: int = 3
    #: Real time: a step's state (stamped tbm0 + k dt) arriving later than this (s) after it was
    #: due makes the step stale (flown on the prediction).
    telemetry_timeout: float = 0.05
    #: Real time: ask the vehicle for LOCAL_POSITION_NED at this rate (Hz; 0: leave it). Fresher
    #: states are the cheapest model-mismatch reduction there is (PX4's onboard default is 30 Hz).
    telemetry_rate: float = 100.0
    #: Real time: step k's input takes effect at vehicle time t_k + this (ms); the step is decided
    #: on the state predicted for that instant. Choose it larger than the AI's answer time (p99
    #: and its spikes) + the Supervisor's compute + the link latency + |send_lead_ms|, below the
    #: period, and a multiple of the vehicle's control tick if known (safesec sim: 10 ms). A late
    #: AI answer falls back. 0: no compensation (send as soon as decided). Lockstep ignores it.
    #: Default 80 ms: the step is decided ahead, on the state predicted for t_k + 80 ms, so the
    #: AI and the Supervisor have most of the 100 ms period instead of the ~10 ms before the
    #: next physics tick.
    apply_offset_ms: float = 80.0
    #: Real time: send the setpoint this long (ms, vehicle clock) before its application instant.
    #: A vehicle that applies a setpoint at its next control tick after receipt (PX4) wants a few
    #: ms more than the link's jitter (> 0); safesec sim integrates each physics tick at its end
    #: with the newest setpoint in earlier versions; it now applies each setpoint at its arrival
    #: instant, so the lead is the measured send -> application latency (the stamp-to-receipt
    #: latency the clock offset does not see, plus loopback): measured with safesec sim on
    #: loopback, a 1 ms lead gave a mean application error of -0.5 ms (``apply_error_us``).
    send_lead_ms: float = 0.5
    #: Real time: the bound eps (ms) on |application instant - intended instant| folded into the
    #: safety monitor (guard.decide.timing.TimingBound); a measured error beyond it (+ the 0.5 ms
    #: rounding of the report) voids the guarantee. 0: not folded in, not checked.
    timing_bound_ms: float = 1.0
    #: Real time: the vehicle's controller period (ms): a setpoint waits at most this long after its
    #: receipt before it takes effect. Used only where the vehicle does not report the application
    #: instant (PX4: the position controller runs on each local position estimate, 100 Hz = 10 ms
    #: with EKF2's default filter period; set it to your vehicle's rate), to bound it from the link.
    #: 0 for a vehicle that applies a setpoint at its receipt (safesec sim).
    controller_period_ms: float = 10.0
    #: Real time: the send worker processes stop sleeping this long (ms) before each instant and spin
    #: the rest. An idle vCPU halts and its timer wake-up can be ms late (measured here up to 2.1 ms,
    #: p99 1.7 ms; README, "Real time"); the spin covers that and keeps the vCPU awake until the
    #: send. Costs MS per period on each CPU (4 ms: 4 % of each CPU at SCHED_FIFO).
    send_spin_ms: float = 4.0
    #: Real time: keep the CPUs from going idle for the flight (:mod:`guard.vehicle.awake`): ``qos``
    #: holds the kernel's PM QoS request (no idle state with an exit latency; the way on hardware
    #: with a cpuidle driver), ``spin`` adds one SCHED_IDLE spinner per CPU (a VM's idle vCPU halts
    #: and wakes ms late whatever PM QoS says; the spinner runs only when nothing else wants the
    #: CPU), ``off`` neither.
    keep_awake: str = "qos"
    #: Real time: run the sender (worker process, or thread) under SCHED_FIFO where permitted (else a warn event).
    realtime_priority: bool = True
    #: No HEARTBEAT within this many seconds at start-up (or for this long later): link lost.
    heartbeat_timeout: float = 10.0
    #: With --arm: give up engaging (exit 2) after this many seconds.
    engage_timeout: float = 30.0
    #: Before engaging, wait up to this many seconds for the AI's liveliness token (0: do not wait).
    wait_ai: float = 0.0
    #: End the flight after this many engaged steps / seconds (None: run until a signal).
    max_steps: int | None = None
    seconds: float | None = None
    witness_policy: str = "paper"
    #: A response-lag certificate: the achieved acceleration from the guard's inputs through the model
    #: ("model", cross-checked against ATTITUDE) or measured from ATTITUDE ("attitude"); "auto": the
    #: model where its drift over the budget stays within the certified estimate error of a
    #: (guard.decide.lag.tracker_error_bound), else the attitude.
    accel_estimate: str = "auto"
    #: Stated disturbance bound w (state units, per step) the tightened levels are sized from;
    #: None (auto, the default): the certificate's certified robust.w_bound if it states one; ():
    #: none, the AI is checked against the certificate's own levels c1, c2.
    disturbance_bound: tuple[float, ...] | None = None
    #: COM_OF_LOSS_T (s) set on the vehicle at start-up (echo checked): how long it flies the last
    #: setpoint after the guard dies, before its loss action; every accepted input is dead-man safe
    #: for it. 0.3: the smallest that tolerates two lost periods of 0.1 s.
    offboard_loss_timeout: float = 0.3
    #: z position (NED, m) held while x/y are commanded; None: hold the z measured at engagement.
    hold_z: float | None = None
    #: With --arm: take off to this altitude above home first (guard/takeoff.py); None: do not.
    takeoff_alt: float | None = None
    #: 3-axis certificate (n = 6): metres above home of p_d = 0 (z_ref = -this; guard/axes.py);
    #: None: the default 10.0. Refused with a 2-axis certificate (there the altitude is held).
    reference_altitude: float | None = None
    #: On shutdown command AUTO.LAND instead of leaving the vehicle in Hold.
    land: bool = False
    #: The operator's consent: set failsafes that could end in Return to Hold (guard/vehicle/failsafe.py).
    set_failsafes: bool = False
    #: Our MAVLink ids: a companion computer, same system, MAV_COMP_ID_ONBOARD_COMPUTER (191).
    source_system: int = 1
    source_component: int = 191

    def __post_init__(self) -> None:
        _check(self)

    @property
    def namespace(self) -> str:
        return f"safesec/{self.vehicle_id}"

    def to_json(self) -> dict[str, Any]:
        """The options as JSON-ready values (recorded in ``/guard/config``; no key material)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        if out.get("reference_altitude") is None:  # a 2-axis flight's options stay as they were
            out.pop("reference_altitude", None)
        out["signing"] = self.signed
        return out

    @property
    def signed(self) -> bool:
        """The MAVLink link is signed (``keys`` or ``signing_key`` given)."""
        return self.keys is not None or self.signing_key is not None

    def key_dir(self, identities: tuple[str, ...] = ()) -> KeyDir | None:
        """The checked ``keys`` directory of this guard's vehicle (``vehicle_id``): every key file's
        mode first, then the vehicle's MAVLink key and ``identities`` (the guard process: ``guard``),
        or None. ConfigError (one line) on any mismatch."""
        if self.keys is None:
            return None
        return KeyDir.load(self.keys, identities=identities, vehicle=self.vehicle_id, mavlink=True)

    @property
    def signing_key_path(self) -> str | None:
        """The MAVLink key file: the vehicle's in ``keys`` (DIR/mavlink-<id>.key in a fleet directory,
        DIR/mavlink.key otherwise), else ``signing_key``, else None."""
        if self.keys is not None:
            kd = self.key_dir()
            assert kd is not None
            return str(kd.mavlink_key)
        return self.signing_key

    def mavlink_key(self) -> bytes | None:
        """The 32-byte MAVLink signing key (read now; ConfigError naming the flag), or None."""
        if self.keys is not None:
            kd = self.key_dir()
            assert kd is not None
            return load_signing_key(kd.mavlink_key, "--keys")
        if self.signing_key is not None:
            return load_signing_key(self.signing_key, "--signing-key")
        return None


def _fail(key: str, why: str) -> ConfigError:
    return ConfigError(f"config: {key.replace('_', '-')} {why}")


def _check(c: GuardConfig) -> None:
    if not _MAVLINK_URL.match(c.vehicle) and not is_serial(c.vehicle):
        raise _fail(
            "vehicle", f"must be a pymavlink URL like udpin:0.0.0.0:14540 or a serial device, got {c.vehicle!r}"
        )
    if not c.certificate:
        raise _fail("certificate", "must not be empty")
    if not _VEHICLE_ID.match(c.vehicle_id):
        raise _fail("vehicle_id", f"must be 1-64 of [A-Za-z0-9_-], got {c.vehicle_id!r}")
    for key in ("zenoh_listen", "zenoh_connect"):
        for ep in getattr(c, key):
            if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                raise _fail(key, f"must be a zenoh endpoint like {DEFAULT_LISTEN}, got {ep!r}")
    if not c.zenoh_listen and not c.zenoh_connect:
        raise _fail("zenoh_listen", "or zenoh-connect must give at least one endpoint")
    if not 0.0 < c.deadline_fraction < 1.0:
        raise _fail("deadline_fraction", f"must be in (0, 1), got {c.deadline_fraction!r}")
    if c.stale_steps < 0:
        raise _fail("stale_steps", f"must be >= 0, got {c.stale_steps!r}")
    if c.outside_steps < 1:
        raise _fail("outside_steps", f"must be >= 1, got {c.outside_steps!r}")
    if c.zenoh_config is not None and not Path(c.zenoh_config).is_file():
        raise _fail("zenoh_config", f"no such file: {c.zenoh_config}")
    for key in ("telemetry_timeout", "heartbeat_timeout", "engage_timeout"):
        value = getattr(c, key)
        if not (math.isfinite(value) and value > 0.0):
            raise _fail(key, f"must be a positive number of seconds, got {value!r}")
    if not (math.isfinite(c.telemetry_rate) and 0.0 <= c.telemetry_rate <= 1000.0):
        raise _fail("telemetry_rate", f"must be in [0, 1000] Hz, got {c.telemetry_rate!r}")
    if not (math.isfinite(c.apply_offset_ms) and 0.0 <= c.apply_offset_ms < 1000.0):
        raise _fail("apply_offset_ms", f"must be in [0, 1000) ms, got {c.apply_offset_ms!r}")
    if not (math.isfinite(c.send_lead_ms) and -1000.0 < c.send_lead_ms < 1000.0):
        raise _fail("send_lead_ms", f"must be in (-1000, 1000) ms, got {c.send_lead_ms!r}")
    if c.apply_offset_ms > 0.0 and c.send_lead_ms >= c.apply_offset_ms:
        raise _fail("send_lead_ms", f"must be below apply-offset-ms ({c.apply_offset_ms:g}), got {c.send_lead_ms!r}")
    if not (math.isfinite(c.controller_period_ms) and 0.0 <= c.controller_period_ms < 100.0):
        raise _fail("controller_period_ms", f"must be in [0, 100) ms, got {c.controller_period_ms!r}")
    if not (math.isfinite(c.send_spin_ms) and 0.0 <= c.send_spin_ms < 50.0):
        raise _fail("send_spin_ms", f"must be in [0, 50) ms, got {c.send_spin_ms!r}")
    if not (math.isfinite(c.timing_bound_ms) and 0.0 <= c.timing_bound_ms < 50.0):
        raise _fail("timing_bound_ms", f"must be in [0, 50) ms, got {c.timing_bound_ms!r}")
    if not (math.isfinite(c.wait_ai) and c.wait_ai >= 0.0):
        raise _fail("wait_ai", f"must be a number of seconds >= 0, got {c.wait_ai!r}")
    if c.max_steps is not None and c.max_steps < 1:
        raise _fail("max_steps", f"must be >= 1, got {c.max_steps!r}")
    if c.seconds is not None and not (math.isfinite(c.seconds) and c.seconds > 0.0):
        raise _fail("seconds", f"must be a positive number, got {c.seconds!r}")
    if c.witness_policy not in ("paper", "central"):
        raise _fail("witness_policy", f"must be 'paper' or 'central', got {c.witness_policy!r}")
    if c.keep_awake not in KEEP_AWAKE:
        raise _fail("keep_awake", f"must be one of {', '.join(KEEP_AWAKE)}, got {c.keep_awake!r}")
    if c.accel_estimate not in ("auto", "model", "attitude"):
        raise _fail("accel_estimate", f"must be 'auto', 'model' or 'attitude', got {c.accel_estimate!r}")
    if c.disturbance_bound and (  # None: auto (the certificate's bound); (): none
        len(c.disturbance_bound) not in (1, 4) or not all(math.isfinite(w) and w >= 0.0 for w in c.disturbance_bound)
    ):
        raise _fail("disturbance_bound", f"must be 1 or 4 numbers >= 0, got {c.disturbance_bound!r}")
    if c.ai not in ("json", "ros2"):
        raise _fail("ai", f"must be 'json' or 'ros2', got {c.ai!r}")
    if isinstance(c.ros_domain, bool) or not 0 <= c.ros_domain <= 232:
        raise _fail("ros_domain", f"must be a ROS domain id (0-232), got {c.ros_domain!r}")
    if not (math.isfinite(c.offboard_loss_timeout) and 0.0 < c.offboard_loss_timeout <= 60.0):
        raise _fail("offboard_loss_timeout", f"must be in (0, 60] s, got {c.offboard_loss_timeout!r}")
    if c.hold_z is not None and not math.isfinite(c.hold_z):
        raise _fail("hold_z", f"must be finite, got {c.hold_z!r}")
    if c.reference_altitude is not None and not (
        math.isfinite(c.reference_altitude) and 0.0 < c.reference_altitude <= 500.0
    ):
        raise _fail("reference_altitude", f"must be in (0, 500] m, got {c.reference_altitude!r}")
    if c.takeoff_alt is not None:
        if not (math.isfinite(c.takeoff_alt) and 0.0 < c.takeoff_alt <= 500.0):
            raise _fail("takeoff_alt", f"must be in (0, 500] m, got {c.takeoff_alt!r}")
        if not c.arm:
            raise _fail("takeoff_alt", "needs --arm (the guard arms and takes off itself)")
        if c.lockstep:
            raise _fail("takeoff_alt", "needs real time (a lockstep vehicle's clock stands still without setpoints)")
    if not 1 <= c.source_system <= 255 or not 0 <= c.source_component <= 255:
        raise _fail("source_system", "and source-component must be MAVLink ids (1-255, 0-255)")
    if c.vehicle_sysid is not None and not 1 <= c.vehicle_sysid <= 255:
        raise _fail("vehicle_sysid", f"must be a MAVLink system id (1-255), got {c.vehicle_sysid!r}")
    if c.keys is not None and c.signing_key is not None:
        raise _fail("keys", "and signing-key both name a MAVLink key: give one")
    if c.insecure and c.signed:
        raise _fail("insecure", "contradicts keys / signing-key: give keys to sign, --insecure to run unsigned")


def check_trust(c: GuardConfig) -> None:
    """Refuse an unprotected vehicle link: without a key the guard needs ``--insecure``, unless the
    link is a serial device (physically private); with one, the key file must be a valid key.
    One-line ConfigError (exit 2)."""
    if c.signed:
        c.mavlink_key()
    elif not c.insecure and not is_serial(c.vehicle):
        raise ConfigError(
            f"config: refusing an unsigned MAVLink link to {c.vehicle}: give --keys DIR "
            "(from 'safesec keys init DIR') to sign it, or --insecure to run unprotected"
        )


def add_trust_flags(parser: argparse.ArgumentParser) -> None:
    """``--keys``, ``--insecure``, ``--vehicle-sysid`` (defaults None so ``--config`` values apply)."""
    add = parser.add_argument
    add(
        "--keys",
        metavar="DIR",
        help=f"key directory from 'safesec keys init DIR': sign MAVLink with DIR/{MAVLINK_KEY} (mavlink-ID.key of a "
        "fleet directory, by --vehicle-id), mutual TLS as this vehicle's guard, end to end with its AI",
    )
    add(
        "--insecure",
        action="store_true",
        default=None,
        help="run the vehicle link unsigned (anyone on the network can spoof it); required without --keys",
    )
    add("--vehicle-sysid", type=int, metavar="N", help="pin the vehicle with MAVLink system id N")


# --------------------------------------------------------------------------- loading

_FIELDS = {f.name: f for f in fields(GuardConfig)}
_KIND: dict[str, type] = {
    "vehicle": str,
    "certificate": str,
    "vehicle_id": str,
    "zenoh_listen": tuple,
    "zenoh_config": str,
    "zenoh_connect": tuple,
    "ai": str,
    "ros_domain": int,
    "log": str,
    "arm": bool,
    "lockstep": bool,
    "signing_key": str,
    "keys": str,
    "insecure": bool,
    "vehicle_sysid": int,
    "deadline_fraction": float,
    "stale_steps": int,
    "outside_steps": int,
    "telemetry_timeout": float,
    "heartbeat_timeout": float,
    "engage_timeout": float,
    "wait_ai": float,
    "telemetry_rate": float,
    "apply_offset_ms": float,
    "send_lead_ms": float,
    "timing_bound_ms": float,
    "send_spin_ms": float,
    "keep_awake": str,
    "controller_period_ms": float,
    "realtime_priority": bool,
    "max_steps": int,
    "seconds": float,
    "witness_policy": str,
    "accel_estimate": str,
    "disturbance_bound": list,
    "offboard_loss_timeout": float,
    "hold_z": float,
    "takeoff_alt": float,
    "reference_altitude": float,
    "land": bool,
    "set_failsafes": bool,
    "source_system": int,
    "source_component": int,
}
assert set(_KIND) == set(_FIELDS), "every GuardConfig field needs a kind"


def _coerce(key: str, value: Any) -> Any:
    """Type-check one value (TOML or flag); ints are accepted where floats are expected."""
    kind = _KIND[key]
    if kind is tuple:
        items = [value] if isinstance(value, str) else value
        if not isinstance(items, list | tuple) or not all(isinstance(v, str) for v in items):
            raise _fail(key, "must be a string or a list of strings")
        return tuple(items)
    if kind is list:  # numbers: a TOML number or array, or a flag "w" / "w1,w2,w3,w4"
        if isinstance(value, str) and value.strip().lower() in ("auto", "none"):
            # "auto": the certificate's certified bound (the default); "none": no tightening at all
            return None if value.strip().lower() == "auto" else ()
        if isinstance(value, str):
            try:
                value = [float(v) for v in value.split(",")]
            except ValueError:
                raise _fail(key, f"must be numbers separated by commas, got {value!r}") from None
        items = value if isinstance(value, list | tuple) else [value]
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in items):
            raise _fail(key, f"must be a number or a list of numbers, got {value!r}")
        return tuple(float(v) for v in items)
    if kind is bool:
        if not isinstance(value, bool):
            raise _fail(key, f"must be true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(key, f"must be an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(key, f"must be a number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise _fail(key, f"must be a string, got {value!r}")
    return value


def _read_toml(path: str) -> dict[str, Any]:
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"config {path}: cannot read ({err.strerror or err})") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"config {path}: not UTF-8 text") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config {path}: invalid TOML ({err})") from err
    out: dict[str, Any] = {}
    for raw_key, value in data.items():
        key = raw_key.replace("-", "_")
        if key not in _FIELDS:
            raise ConfigError(f"config {path}: unknown key {raw_key!r}")
        out[key] = _coerce(key, value)
    return out


def load_config(flags: Mapping[str, Any]) -> GuardConfig:
    """Merge defaults < TOML file (``flags["config"]``) < flags. A flag left at ``None`` is unset.

    An explicit ``zenoh_connect`` without any ``zenoh_listen`` (from either source) means
    "connect only": the default listen endpoint is then dropped. After every value is checked,
    :func:`check_trust`: no key and no ``insecure`` on a network link is a ConfigError.
    """
    merged: dict[str, Any] = {}
    path = flags.get("config")
    if path is not None:
        merged.update(_read_toml(str(path)))
    for key, value in flags.items():
        if key in _FIELDS and value is not None:
            merged[key] = _coerce(key, value)
    if "zenoh_connect" in merged and "zenoh_listen" not in merged:
        merged["zenoh_listen"] = ()
    elif merged.get("keys") is not None and "zenoh_listen" not in merged:
        merged["zenoh_listen"] = (DEFAULT_TLS_LISTEN,)  # with keys the AI link is mutual TLS
    cfg = replace(GuardConfig(), **merged) if merged else GuardConfig()
    check_trust(cfg)
    return cfg
