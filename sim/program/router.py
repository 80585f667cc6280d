"""``safesec router --listen ENDPOINT``: a zenoh router, so guards and AIs need not reach each other.

zenohd is not on PyPI; this is one zenoh session in ``router`` mode (any zenohd with the same
config behaves the same). Guards, AIs and observers then only connect (as zenoh clients, see
:func:`guard.ai.session.zenoh_config`) and the router relays between them, across hosts and
for a whole fleet (namespaces ``safesec/<id>``).

With ``--keys DIR`` the router speaks only mutual TLS, presents identity ``router`` and its access
control relays exactly the guard/ai/observer table of :mod:`guard.trust.zenoh_tls`, vehicle by
vehicle, by the common name of each link's far end (``ai-uav1`` only in ``safesec/uav1``, and in
the ROS domain bound to uav1, if any): an observer on the router never receives a state, an AI
never a decision nor another vehicle's state. Its own rights are only what relaying needs: it
takes in from an identity only what that identity may send and gives out only what the receiver
may receive; the states it relays are sealed to each vehicle's AI and the setpoints signed by it
(:mod:`guard.trust.e2e`), so even a router whose ACL is wrong reads no state and forges no setpoint.
Without ``--keys`` it refuses to start unless ``--insecure`` (then plain TCP, no ACL, with a
warning). ``--print-config`` prints the router's zenoh settings as JSON (paths -> values), for a
zenohd deployment.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from types import FrameType

from certificates.errors import ConfigError

__all__ = ["DEFAULT_FLEET_NAMESPACE", "configure", "router_settings", "run"]

#: The router relays for every vehicle by default.
DEFAULT_FLEET_NAMESPACE = "safesec/*"


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--listen", action="append", required=True, metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (tcp/HOST:PORT, or tls/HOST:PORT with --keys)")  # fmt: skip
    add("--connect", action="append", default=[], metavar="ENDPOINT", help="another router to connect to")
    add("--keys", metavar="DIR", help="mutual TLS as identity 'router' and the relaying ACL, vehicle by vehicle")
    add("--insecure", action="store_true", help="run without --keys: plain TCP, no access control (anyone may join)")
    add("--namespace", default=DEFAULT_FLEET_NAMESPACE, metavar="KEYEXPR",
        help=f"vehicle namespaces relayed with --keys (default {DEFAULT_FLEET_NAMESPACE})")  # fmt: skip
    add("--zenoh-config", metavar="FILE", help="zenoh json5 config file merged into the router's")
    add("--seconds", type=float, metavar="S", help="exit after S seconds (default: until a signal)")
    add("--print-config", action="store_true", help="print the zenoh settings as JSON and exit")


def router_settings(listen: list[str], connect: list[str], keys_dir: str | None, namespace: str) -> dict[str, object]:
    """The router's zenoh settings (path -> JSON value), as :func:`guard.ai.session.zenoh_config` builds them."""
    from guard.trust.keys import KeyDir
    from guard.trust.zenoh_tls import secure_settings

    values: dict[str, object] = {
        "mode": "router",
        "scouting/multicast/enabled": False,
        "listen/endpoints": listen,
        "connect/endpoints": connect,
    }
    if keys_dir is not None:
        keys = KeyDir.load(keys_dir, identities=("router",))
        values.update(secure_settings(keys, "router", namespace, [*listen, *connect]))
    return values


def run(args: argparse.Namespace) -> int:
    from guard.ai.session import open_session
    from guard.trust.keys import KeyDir

    keys = None if args.keys is None else KeyDir.load(args.keys, identities=("router",))  # key modes first
    if args.seconds is not None and args.seconds <= 0:
        raise ConfigError("--seconds must be > 0")
    if keys is not None and args.insecure:
        raise ConfigError("router: --insecure contradicts --keys")
    if keys is None and not args.insecure and not args.print_config:
        raise ConfigError("router: refusing to relay without keys: give --keys DIR (from 'safesec keys init DIR') "
                          "or --insecure to run open")  # fmt: skip
    if args.print_config:
        print(json.dumps(router_settings(args.listen, args.connect, args.keys, args.namespace), indent=1))
        return 0
    session = open_session(args.listen, args.connect, keys=keys, role="router", namespace=args.namespace,
                           user_config=args.zenoh_config, mode="router")  # fmt: skip
    stop = threading.Event()

    def handler(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    if keys is None:
        print("safesec router: warn: --insecure: plain TCP, no access control: anyone on the network may join",
              file=sys.stderr, flush=True)  # fmt: skip
    print(f"router {session.zid()} listening on {', '.join(args.listen)}" + (" (mTLS + ACL)" if keys else ""),
          flush=True)  # fmt: skip
    try:
        end = None if args.seconds is None else time.monotonic() + args.seconds
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic())))
    finally:
        session.close()
    return 0
