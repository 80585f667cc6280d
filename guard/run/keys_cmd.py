"""``safesec keys``: ``init DIR`` writes a deployment's keys (:func:`guard.trust.keys.init_keys`) and
says where each file goes; ``ros2-config DIR`` prints the zenoh session config of a ROS 2 node that is
the AI (:func:`guard.trust.zenoh_tls.ros2_config_text`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from certificates.errors import ConfigError
from guard.trust.keys import init_keys
from guard.trust.zenoh_tls import ros2_config_text

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """``safesec keys init DIR [--force] [--san HOST]`` and ``safesec keys ros2-config DIR --connect EP``."""
    sub = parser.add_subparsers(dest="keys_command", required=True, metavar="COMMAND")
    init = sub.add_parser("init", help="create a CA, the guard/ai/observer/router identities and mavlink.key")
    init.add_argument("dir", metavar="DIR", help="directory to create (0700)")
    init.add_argument("--force", action="store_true", help="replace existing key files")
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
        "as identity 'ai', connect-only, the ROS 2 access control). DIR needs ca.pem, ai.pem, ai.key.",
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
    ros2.add_argument("-o", "--output", metavar="FILE.json5", help="write FILE instead of printing")


def run(args: argparse.Namespace) -> int:
    """Run ``safesec keys init`` (print what was written and where each file goes) or ``ros2-config``."""
    if args.keys_command == "ros2-config":
        text = ros2_config_text(args.dir, args.connect, args.ros_domain)
        if args.output is None:
            print(text, end="")
            return 0
        try:
            Path(args.output).write_text(text, encoding="utf-8")
        except OSError as err:
            raise ConfigError(f"keys ros2-config: cannot write {args.output}: {err.strerror or err}") from err
        print(f"wrote {args.output}: ZENOH_SESSION_CONFIG_URI={Path(args.output).resolve()}")
        return 0
    paths = init_keys(args.dir, force=args.force, san=args.san)
    d = Path(args.dir)
    print(f"wrote {len(paths)} files (0600) to {d}: {' '.join(p.name for p in paths)}")
    print(f"  guard host:   {d}/{{ca.pem,guard.pem,guard.key,mavlink.key}}")
    print(f"  AI host:      {d}/{{ca.pem,ai.pem,ai.key}}")
    print(f"  observer:     {d}/{{ca.pem,observer.pem,observer.key}}")
    print(f"  zenoh router: {d}/{{ca.pem,router.pem,router.key}}  (safesec router, optional)")
    print(f"  vehicle/sim:  {d}/mavlink.key")
    print(f"  keep {d}/ca.key off-line; copy with scp -p and keep each directory 0700")
    return 0
