"""``safesec status``: list every guard on the zenoh network (query ``safesec/*/guard/status``).

An observer session (identity ``observer`` with ``--keys``; the only identity the guard answers a
status query from) asks ``<prefix>/*/guard/status`` once and prints one line per guard: vehicle
id, mode, step, counts per verdict and the certificate's sha256. ``--json`` prints the replies
instead. Exit 0 if at least one guard answered, 1 if none did. ``--timeout S`` bounds the connection
(TCP, TLS handshake) and the query each, and the whole command to 2 S + 1 s whatever the far end is
(dead, another CA, plain TCP behind a tls/ endpoint): one line and exit 1 (2 for a refused open).
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import sys
import threading
from typing import Any

from certificates.errors import ConfigError

__all__ = ["configure", "format_status", "query_status", "run"]

_DEVNULL = open(os.devnull, "w")  # noqa: SIM115 (the backstop's output, for the life of the process)


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--connect", action="append", required=True, metavar="ENDPOINT",
        help="zenoh endpoint (a guard or a router) to connect to, repeatable")  # fmt: skip
    add("--keys", metavar="DIR", help="connect as identity 'observer' with mutual TLS")
    add("--prefix", default="safesec", metavar="KEY", help="namespace prefix (default safesec)")
    add("--timeout", type=float, default=2.0, metavar="S", help="wait S s for replies (default 2)")
    add("--zenoh-config", metavar="FILE", help="zenoh json5 config file merged into the session's")
    add("--json", action="store_true", help="print the replies as JSON")


def query_status(session: Any, prefix: str, timeout: float) -> dict[str, dict[str, Any]]:
    """vehicle id -> its guard's status reply (malformed replies are skipped)."""
    import zenoh

    out: dict[str, dict[str, Any]] = {}
    try:
        replies = session.get(f"{prefix}/*/guard/status", timeout=timeout,
                              target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)  # fmt: skip
        for reply in replies:
            ok = reply.ok
            if ok is None:
                continue
            parts = str(ok.key_expr).split("/")
            try:
                status = json.loads(ok.payload.to_bytes())
            except ValueError:
                continue
            if len(parts) >= 3 and isinstance(status, dict):
                out[parts[-3]] = status
    except zenoh.ZError as err:
        raise ConfigError(f"status: zenoh error: {str(err).splitlines()[0]}") from err
    return out


def format_status(vid: str, st: dict[str, Any]) -> str:
    """One line: id, mode, step, verdict counts, certificate sha (first 12 hex)."""
    counts = st.get("verdicts")
    verdicts = " ".join(f"{k} {v}" for k, v in sorted(counts.items())) if isinstance(counts, dict) else "-"
    sha = str(st.get("certificate_sha256") or "?")[:12]
    vehicle = st.get("vehicle_id") or vid
    mode, step = st.get("mode", "?"), st.get("step", "?")
    return f"{vehicle!s:<8} mode {mode!s:<9} step {step!s:>6}  {verdicts or '-'}  cert {sha}"


def _watchdog(seconds: float) -> threading.Timer:
    """Exit 1 with one line if the whole command (connect, TLS handshake, query) outlasts ``seconds``:
    zenoh bounds each of them, this bounds their sum whatever the far end does."""

    def fire() -> None:
        print(f"safesec status: error: no answer within {seconds:g} s (dead endpoint, other CA or protocol?)",
              file=sys.stderr, flush=True)  # fmt: skip
        os._exit(1)

    t = threading.Timer(seconds, fire)
    t.daemon = True
    t.start()
    # the backstop, a C thread that needs no GIL (a call into zenoh that keeps it cannot stop it)
    faulthandler.dump_traceback_later(seconds + 1.0, exit=True, file=_DEVNULL)
    return t


def run(args: argparse.Namespace) -> int:
    from guard.ai.session import open_session
    from guard.trust.keys import KeyDir

    if not 0 < args.timeout <= 60:
        raise ConfigError("--timeout must be in (0, 60]")
    # connect (bounded by --timeout), then the query (--timeout again), plus a margin to close
    watchdog = _watchdog(2 * args.timeout + 1.0)
    keys = None if args.keys is None else KeyDir.load(args.keys, identities=("observer",))
    session = open_session([], args.connect, keys=keys, role="observer", namespace=f"{args.prefix}/*",
                           user_config=args.zenoh_config, connect_timeout_ms=int(args.timeout * 1000))  # fmt: skip
    try:
        found = query_status(session, args.prefix, args.timeout)
    finally:
        session.close()
        watchdog.cancel()
        faulthandler.cancel_dump_traceback_later()
    if args.json:
        print(json.dumps(found, indent=1, sort_keys=True))
    else:
        for vid in sorted(found):
            print(format_status(vid, found[vid]))
        print(f"{len(found)} guard(s)", file=sys.stderr)
    return 0 if found else 1
