"""``safesec keys``: ``init DIR`` writes a deployment's keys (:func:`guard.trust.keys.init_keys`) and
says where each file goes; ``ros2-config DIR`` prints the zenoh session config of a ROS 2 node that is
the AI (:func:`guard.trust.zenoh_tls.ros2_config_text`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from certificates.errors import ConfigError, LinkError
from guard.trust.keys import KeyDir, init_keys, parse_vehicles
from guard.trust.zenoh_tls import ros2_config_text

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """``safesec keys init DIR [--force] [--san HOST]`` and ``safesec keys ros2-config DIR --connect EP``."""
    sub = parser.add_subparsers(dest="keys_command", required=True, metavar="COMMAND")
    init = sub.add_parser("init", help="create a CA, the guard/ai/observer/router identities and mavlink.key")
    init.add_argument("dir", metavar="DIR", help="directory to create (0700)")
    init.add_argument("--force", action="store_true", help="replace existing key files")
    init.add_argument(
        "--vehicles",
        metavar="ID,ID,...",
        help="one guard, AI and observer identity and one MAVLink key per vehicle (ai-ID.pem, ..., mavlink-ID.key), "
        "plus a fleet-wide observer and router; default: the single-vehicle names, bound to uav1",
    )
    init.add_argument(
        "--ros-domains",
        metavar="ID=N,...",
        help="bind vehicle ID's ROS 2 AI to ROS domain N (written into its certificates; needs --vehicles)",
    )
    init.add_argument(
        "--san",
        action="append",
        default=[],
        metavar="HOST",
        help="extra host name or IP for the certificates (repeatable; localhost and 127.0.0.1 are always in)",
    )
    ros2 = sub.add_parser(
        "ros2-config",
        help="print the zenoh session config (json5) a ROS 2 node needs to be the AI of `guard --ai ros2 --keys`",
        description="The file to point rmw_zenoh at: ZENOH_SESSION_CONFIG_URI=FILE ros2 run ... (mutual TLS "
        "as the vehicle's AI identity, connect-only, the ROS 2 access control). DIR needs ca.pem and ai.pem/ai.key "
        "(ai-ID.pem/.key and fleet.json of a fleet directory, with --vehicle-id ID).",
    )
    ros2.add_argument("dir", metavar="DIR", help="key directory on the AI host (its paths go into the config)")
    ros2.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="the guard's (or a router's) tls/HOST:PORT, repeatable",
    )
    ros2.add_argument("--ros-domain", type=int, default=0, metavar="N", help="ROS domain id (default 0)")
    ros2.add_argument("--vehicle-id", metavar="ID", help="the vehicle whose AI identity to use (a fleet directory)")
    ros2.add_argument("-o", "--output", metavar="FILE.json5", help="write FILE instead of printing")
    prov = sub.add_parser(
        "provision",
        help="give a disarmed vehicle its MAVLink signing key (SETUP_SIGNING) and check it signs",
        description="Sends SETUP_SIGNING with DIR's MAVLink key to the vehicle on --vehicle (PX4 takes it "
        "unsigned while it has no key, on any link), then checks that the vehicle's heartbeats come signed "
        "with that key. Refused while the vehicle is armed.",
    )
    prov.add_argument("dir", metavar="DIR", help="key directory holding the MAVLink key")
    prov.add_argument("--vehicle", required=True, metavar="URL", help="MAVLink link to the vehicle, as guard --vehicle")
    prov.add_argument("--vehicle-id", metavar="ID", help="the vehicle whose key to give (a fleet directory)")
    prov.add_argument("--timeout", type=float, default=10.0, metavar="S", help="seconds to wait at each stage")


def run(args: argparse.Namespace) -> int:
    """Run ``safesec keys init`` (print what was written and where each file goes) or ``ros2-config``."""
    if args.keys_command == "provision":
        return provision(args.dir, args.vehicle, args.vehicle_id, args.timeout)
    if args.keys_command == "ros2-config":
        text = ros2_config_text(args.dir, args.connect, args.ros_domain, args.vehicle_id)
        if args.output is None:
            print(text, end="")
            return 0
        try:
            Path(args.output).write_text(text, encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"keys ros2-config: cannot write {args.output}: {err.strerror or err}") from err
        print(f"wrote {args.output}: ZENOH_SESSION_CONFIG_URI={Path(args.output).resolve()}")
        return 0
    vehicles = None if args.vehicles is None else parse_vehicles(args.vehicles)
    domains = _domains(args.ros_domains, vehicles)
    paths = init_keys(args.dir, force=args.force, san=args.san, vehicles=vehicles, ros_domains=domains)
    d = Path(args.dir)
    if vehicles is not None:
        print(f"wrote {len(paths)} files (0600) to {d} for vehicles {', '.join(vehicles)}")
        for v in vehicles:
            print(f"  {v} guard host:  {d}/{{ca.pem,guard-{v}.pem,guard-{v}.key,ai-{v}.pem,mavlink-{v}.key,"
                  "fleet.json}")
            print(f"  {v} AI host:     {d}/{{ca.pem,ai-{v}.pem,ai-{v}.key,guard-{v}.pem,fleet.json}}")
            print(f"  {v} vehicle/sim: {d}/{{mavlink-{v}.key,fleet.json}};  {v} observer: observer-{v}.pem/.key")
        print(f"  fleet observer: {d}/{{ca.pem,observer.pem,observer.key,fleet.json}}")
        print(f"  zenoh router:   {d}/{{ca.pem,router.pem,router.key,fleet.json}}  (safesec router)")
        print(f"  keep {d}/ca.key off-line; copy with scp -p and keep each directory 0700")
        return 0
    print(f"wrote {len(paths)} files (0600) to {d}: {' '.join(p.name for p in paths)}")
    print(f"  guard host:   {d}/{{ca.pem,guard.pem,guard.key,ai.pem,mavlink.key}}")
    print(f"  AI host:      {d}/{{ca.pem,ai.pem,ai.key,guard.pem}}")
    print(f"  observer:     {d}/{{ca.pem,observer.pem,observer.key}}")
    print(f"  zenoh router: {d}/{{ca.pem,router.pem,router.key}}  (safesec router, optional)")
    print(f"  vehicle/sim:  {d}/mavlink.key")
    print(f"  keep {d}/ca.key off-line; copy with scp -p and keep each directory 0700")
    return 0


def _domains(text: str | None, vehicles: list[str] | None) -> dict[str, int] | None:
    """``uav1=1,uav2=3`` -> {"uav1": 1, "uav2": 3} (ConfigError, one line)."""
    if text is None:
        return None
    if vehicles is None:
        raise ConfigError("keys: --ros-domains needs --vehicles")
    out: dict[str, int] = {}
    for item in text.split(","):
        vid, eq, num = item.partition("=")
        if not eq or not num.strip().isdigit():
            raise ConfigError(f"keys: bad --ros-domains item {item!r} (ID=N)")
        out[vid.strip()] = int(num)
    return out


def provision(directory: str, url: str, vehicle_id: str | None, timeout: float) -> int:
    """``safesec keys provision``: SETUP_SIGNING to a disarmed vehicle, then a signed heartbeat back.

    The initial_timestamp is above the guard's stored signing timestamp (the key file's ``.stamp``,
    :class:`guard.vehicle.signing.TimestampStore`, raised to the wall clock and stored first): the
    vehicle's stream then starts above everything this key's guard has seen, so nothing recorded
    before can be replayed to it, even across a restart of either side."""
    from guard.vehicle.link import VehicleLink  # pymavlink: only for this subcommand
    from guard.vehicle.signing import SigningClock, TimestampStore, load_signing_key

    if not (isinstance(timeout, float) and 0.0 < timeout <= 600.0):
        raise ConfigError(f"--timeout must be in (0, 600] s, got {timeout!r}")
    keys = KeyDir.load(directory, identities=(), vehicle=vehicle_id, mavlink=True)
    key = load_signing_key(keys.mavlink_key, "--keys")
    store = TimestampStore.beside(keys.mavlink_key)
    plain = VehicleLink(url)
    try:
        status = plain.wait_heartbeat(timeout)
        if status.armed:
            raise ConfigError("keys provision: the vehicle is armed; give it its key on the ground, disarmed")
        SigningClock(store=store)  # stores max(stored, wall clock) + 2 s before it returns
        initial = store.load() + 1
        plain.setup_signing(key, initial)
    finally:
        plain.close()
    signed = VehicleLink(url, signing_key=key, signing_store=store)
    try:
        signed.wait_heartbeat(timeout)  # only a heartbeat signed with the key gets through
    except LinkError as err:
        raise LinkError(f"keys provision: no heartbeat signed with {keys.mavlink_key.name} after SETUP_SIGNING "
                        f"({err}); does the vehicle accept SETUP_SIGNING on this link?") from err
    finally:
        signed.close()
    print(f"vehicle on {url} signs with {keys.mavlink_key.name} (initial timestamp {initial}, stored in "
          f"{store.path.name}): run the guard with --keys {directory}")
    return 0
