"""Opening the project's zenoh sessions: explicit endpoints only, multicast scouting off, and with a
key directory mutual TLS and access control (:mod:`guard.trust.zenoh_tls`). Every session of the
project (guard, agents, router, status, intruder) is opened here.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import zenoh

from certificates.errors import LinkError
from guard.trust.keys import KeyDir
from guard.trust.zenoh_tls import merge_config, secure_settings

__all__ = ["CLIENT_CONNECT_TIMEOUT_MS", "JSON", "MAX_PAYLOAD", "matched", "open_session", "zenoh_config"]

#: How long a client session waits at open for its router (or listening peer) to answer.
CLIENT_CONNECT_TIMEOUT_MS = 30_000
#: A client's retry while it waits: from 0.1 s, doubling to 1 s (zenoh's default, 1 s doubling to
#: 4 s, leaves an AI started just before its guard waiting up to 4 s after the guard is up).
CLIENT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2.0}

#: Largest accepted payload in bytes (DESIGN.md).
MAX_PAYLOAD = 4096
JSON = zenoh.Encoding.APPLICATION_JSON


def zenoh_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    keys: KeyDir | None = None,
    role: str = "guard",
    namespace: str = "safesec/uav1",
    user_config: str | os.PathLike[str] | None = None,
    mode: str | None = None,
    ros_domain: int | None = None,
    connect_timeout_ms: int | None = None,
) -> zenoh.Config:
    """Explicit endpoints, multicast scouting off (no discovery on the LAN).

    Mode: a session that only connects, to exactly one endpoint, is a ``client`` (its far end,
    a peer or a router, routes for it); any other is a ``peer`` (a client would keep only one
    of several connections). zenoh 1.x routers do not relay between peers (peers are expected
    to reach each other directly, through gossip, which is off with ``keys``), so two
    connect-only *peers* on one router never hear each other (measured: 0 of 5); as clients
    they do. A client waits at open up to :data:`CLIENT_CONNECT_TIMEOUT_MS` for its far end
    (so an AI may start before its guard or router), then fails in one line; once connected
    it reconnects by itself. ``mode`` overrides (``"router"``: :mod:`sim.program.router`).

    With ``keys`` (see :mod:`guard.trust.zenoh_tls`): every endpoint must be ``tls/``, TLS is
    mutual with the deployment CA, this session presents the certificate of ``role``, plain
    protocols are switched off, gossip too, and access control is on (default deny, subjects by
    certificate common name) with the rules of ``role`` in ``namespace``. ``user_config`` (a
    zenoh json5 file) is merged on top: every value it sets to something other than zenoh's
    default wins, so an existing deployment (router, ACL, user/password) works unchanged.
    ``ros_domain``: the AI is a ROS 2 node on that domain (its rules replace the JSON AI's).
    ``connect_timeout_ms``: a client's wait at open, and the bound on each link's open handshake
    (TLS included), instead of :data:`CLIENT_CONNECT_TIMEOUT_MS` (``safesec status --timeout``).
    """
    if mode is None:
        mode = "client" if len(connect) == 1 and not listen else "peer"
    values: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
    }
    if mode == "client":  # zenoh's client default fails at once
        values["connect/timeout_ms"] = CLIENT_CONNECT_TIMEOUT_MS if connect_timeout_ms is None else connect_timeout_ms
        values["connect/retry"] = dict(CLIENT_RETRY)
    if connect_timeout_ms is not None:
        values["transport/unicast/open_timeout"] = connect_timeout_ms
    if keys is not None:
        values.update(secure_settings(keys, role, namespace, [*listen, *connect], ros_domain=ros_domain))
    return merge_config(values, user_config)


def open_session(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    keys: KeyDir | None = None,
    role: str = "guard",
    namespace: str = "safesec/uav1",
    user_config: str | os.PathLike[str] | None = None,
    mode: str | None = None,
    ros_domain: int | None = None,
    connect_timeout_ms: int | None = None,
) -> zenoh.Session:
    """Open a zenoh session with :func:`zenoh_config`; a failure is one :class:`LinkError` line."""
    cfg = zenoh_config(
        listen, connect, keys=keys, role=role, namespace=namespace, user_config=user_config, mode=mode,
        ros_domain=ros_domain, connect_timeout_ms=connect_timeout_ms,
    )  # fmt: skip
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as err:
        where = ", ".join([*(f"listen {e}" for e in listen), *(f"connect {e}" for e in connect)])
        raise LinkError(f"zenoh: cannot open session ({where}): {err}".splitlines()[0]) from err


def matched(publisher: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``publisher``.

    ``Publisher.matching_status`` is a ``MatchingStatus`` object at run time (always truthy; the
    stub says bool), so read its ``matching`` attribute.
    """
    try:
        status: object = publisher.matching_status
    except zenoh.ZError:
        return False
    return bool(getattr(status, "matching", status))


