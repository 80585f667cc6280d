"""The guard's zenoh link to the AI (DESIGN.md, "zenoh"): explicit endpoints only (peer, or client when connect-only).

    <ns>/state          guard -> AI     {"k", "t", "x"}, at the start of step k (x: n numbers)
    <ns>/ai/setpoint    AI -> guard     {"k", "accel": [a_n, a_e]} (m numbers: [a_n, a_e, a_d] in 3D)
    <ns>/guard/decision guard -> any    the /guard/step record
    <ns>/ai/alive       AI              liveliness token, watched
    <ns>/guard/status   queryable       mode, step, counts per verdict, certificate sha256

Defensive reception. Every ``<ns>/ai/setpoint`` sample is checked by :func:`parse_setpoint` in
zenoh's callback thread (size first, then UTF-8, JSON, shape); a sample that fails is counted
under its reason and dropped. A valid one is kept only if its k is the step now open, and only
the newest per step (earlier ones are counted ``superseded``, ones after the guard took its
value ``flood``); one for a step that closed unanswered is ``late``, any other k ``wrong_k``.
Memory is O(1) whatever the AI sends; zenoh's own back-pressure bounds the rate the callback
has to absorb. The AI's input is never applied here: the guard loop only ever receives a pair
of finite floats, or nothing plus a reason, and who sent it (:meth:`AiLink.source_of`).

Security (issue 8). ``keys=KeyDir`` on :func:`zenoh_config`/:func:`open_session` (and every
session the project opens) means mutual TLS with the deployment CA and zenoh access control,
default deny, by certificate common name: see :mod:`guard.trust.zenoh_tls` for the table.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from certificates.errors import LinkError
from guard.decide.step import Proposal
from guard.trust.keys import KeyDir
from guard.trust.zenoh_tls import DEFAULT_TLS_LISTEN, merge_config, secure_settings

__all__ = [
    "CLIENT_CONNECT_TIMEOUT_MS",
    "DEFAULT_TLS_LISTEN",
    "MAX_PAYLOAD",
    "AiLink",
    "AiLinkBase",
    "Proposal",
    "SetpointStatus",
    "matched",
    "open_session",
    "parse_setpoint",
    "zenoh_config",
]

#: How long a client session waits at open for its router (or listening peer) to answer.
CLIENT_CONNECT_TIMEOUT_MS = 30_000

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
    """
    if mode is None:
        mode = "client" if len(connect) == 1 and not listen else "peer"
    values: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
    }
    if mode == "client":
        values["connect/timeout_ms"] = CLIENT_CONNECT_TIMEOUT_MS  # zenoh's client default fails at once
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
) -> zenoh.Session:
    """Open a zenoh session with :func:`zenoh_config`; a failure is one :class:`LinkError` line."""
    cfg = zenoh_config(
        listen, connect, keys=keys, role=role, namespace=namespace, user_config=user_config, mode=mode,
        ros_domain=ros_domain,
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


def _reject_constant(token: str) -> float:
    raise ValueError(token)


@dataclass(frozen=True)
class SetpointStatus:
    """What :func:`parse_setpoint` made of one payload."""

    k: int | None
    accel: tuple[float, ...] | None
    reason: str  # "ok" or why it was dropped


def parse_setpoint(payload: bytes, m: int = 2) -> SetpointStatus:
    """Validate one ``<ns>/ai/setpoint`` payload. Pure; never raises.

    Requires a UTF-8 JSON object of at most :data:`MAX_PAYLOAD` bytes with an integer ``k`` and
    ``accel`` exactly ``m`` finite numbers (the certificate's inputs: 2, or 3 with the vertical
    axis; booleans are not numbers). Unknown fields are ignored.
    """
    if len(payload) > MAX_PAYLOAD:
        return SetpointStatus(None, None, "oversized")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        return SetpointStatus(None, None, "not_utf8")
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except ValueError as err:  # JSONDecodeError is a ValueError; NaN/Infinity land here too
        nonfinite = str(err) in ("NaN", "Infinity", "-Infinity")
        return SetpointStatus(None, None, "non_finite" if nonfinite else "not_json")
    except RecursionError:
        return SetpointStatus(None, None, "not_json")
    if not isinstance(obj, dict):
        return SetpointStatus(None, None, "not_object")
    k = obj.get("k")
    if isinstance(k, bool) or not isinstance(k, int):
        return SetpointStatus(None, None, "bad_k")
    accel = obj.get("accel")
    if not isinstance(accel, list):
        return SetpointStatus(k, None, "bad_accel")
    if len(accel) != m:
        return SetpointStatus(k, None, "wrong_length")
    vals: list[float] = []
    for v in accel:
        if isinstance(v, bool) or not isinstance(v, int | float):
            return SetpointStatus(k, None, "bad_accel")
        try:
            f = float(v)
        except OverflowError:
            return SetpointStatus(k, None, "non_finite")
        if not math.isfinite(f):
            return SetpointStatus(k, None, "non_finite")
        vals.append(f)
    return SetpointStatus(k, tuple(vals), "ok")


class AiLinkBase:
    """What both AI links (JSON, :class:`AiLink`; ROS 2, :class:`guard.ai.ros2_link.Ros2Link`) keep the
    same way: the step's proposal slot and its counters, the AI's liveliness, events, the guard's
    status, and the public decision publisher (``_pub_decision``, declared by the subclass)."""

    _pub_decision: Any

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._answered = False
        self._slot: tuple[float, ...] | None = None
        self._slot_arrival: float | None = None
        self._slot_source: str | None = None
        self._slot_bad: str | None = None  # last invalid reason seen while the step was open
        self.counts: Counter[str] = Counter()
        self._alive_keys: set[str] = set()
        self.alive_seen = False
        self._events: list[tuple[str, str]] = []
        self._status: dict[str, Any] = {}
        self._status_lock = threading.Lock()

    def publish_decision(self, record: Mapping[str, Any]) -> None:
        self._pub_decision.put(json.dumps(record, separators=(",", ":"), allow_nan=False))

    def set_status(self, status: Mapping[str, Any]) -> None:
        with self._status_lock:
            self._status = dict(status)

    def pop_events(self) -> list[tuple[str, str]]:
        with self._cond:
            out, self._events = self._events, []
        return out

    def fault_counts(self) -> dict[str, int]:
        with self._cond:
            return dict(self.counts)


class AiLink(AiLinkBase):
    """The guard's side of the zenoh link. Thread-safe: zenoh callbacks vs the guard thread."""

    def __init__(self, session: zenoh.Session, vehicle_id: str, *, own_session: bool = True, m: int = 2) -> None:
        super().__init__()
        self.ns = f"safesec/{vehicle_id}"
        self.m = int(m)  # inputs per setpoint (the certificate's m)
        self._session = session
        self._own = own_session
        self._open_k: int | None = None
        self._last_k: int | None = None  # last step that was opened (for "late")
        self._peer_cn: dict[str, str | None] = {}  # zenoh id -> certificate common name (None: no cert)
        try:
            self._pub_state = session.declare_publisher(f"{self.ns}/state", encoding=JSON, express=True)
            self._pub_decision = session.declare_publisher(f"{self.ns}/guard/decision", encoding=JSON)
            self._sub = session.declare_subscriber(f"{self.ns}/ai/setpoint", self._on_setpoint)
            self._live = session.liveliness().declare_subscriber(f"{self.ns}/ai/alive", self._on_alive, history=True)
            self._queryable = session.declare_queryable(f"{self.ns}/guard/status", self._on_query)
        except zenoh.ZError as err:
            raise LinkError(f"zenoh: cannot declare {self.ns} entities: {err}") from err

    @classmethod
    def open(
        cls,
        vehicle_id: str,
        listen: Sequence[str],
        connect: Sequence[str],
        *,
        keys: KeyDir | None = None,
        user_config: str | os.PathLike[str] | None = None,
        m: int = 2,
    ) -> AiLink:
        """Open the guard's session (as identity ``guard`` with ``keys``) and declare the link;
        ``m``: the number of inputs every setpoint must carry (the certificate's m)."""
        ns = f"safesec/{vehicle_id}"
        session = open_session(listen, connect, keys=keys, role="guard", namespace=ns, user_config=user_config)
        return cls(session, vehicle_id, m=m)

    def source_of(self, sample: zenoh.Sample) -> str | None:
        """Who sent ``sample``: ``"<CN>@<zenoh id>"``, ``"<zenoh id>"`` without a certificate.

        The zenoh id is the one the sender put in the sample's source info (``safesec agent``
        does), checked against the sessions connected right now, whose TLS certificate gives the
        common name. Without source info, the only connected peer is named if there is exactly
        one. A claimed id that is not connected is ``"ai@<id> via router"`` when a link to a
        ``router`` certificate is up (whose ACL lets only ``ai`` put setpoints), otherwise
        ``"unverified:<id>"``; None when unknown.
        With ``--keys`` the ACL lets only common name ``ai`` put a setpoint at all.
        """
        info = sample.source_info
        zid = str(info.source_id.zid) if info is not None else None
        if zid is None or zid not in self._peer_cn:
            try:
                self._peer_cn = {str(ln.zid): ln.auth_identifier for ln in self._session.info.links()}
            except zenoh.ZError:
                return None
        if zid is None:
            if len(self._peer_cn) != 1:
                return None
            ((zid, cn),) = self._peer_cn.items()
        elif zid not in self._peer_cn:
            if "router" in self._peer_cn.values():  # through a router whose ACL lets only "ai" put setpoints
                return f"ai@{zid} via router"
            return f"unverified:{zid}"
        else:
            cn = self._peer_cn[zid]
        return f"{cn}@{zid}" if cn else zid

    # ------------------------------------------------------------------ zenoh callbacks

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        source: str | None = None
        try:
            payload = sample.payload
            if len(payload) > MAX_PAYLOAD:  # before copying it out of zenoh
                st = SetpointStatus(None, None, "oversized")
            else:
                st = parse_setpoint(payload.to_bytes(), self.m)
            if st.accel is not None:
                source = self.source_of(sample)
        except Exception:  # a zenoh-level oddity: count it, never propagate into zenoh
            st = SetpointStatus(None, None, "unreadable")
        with self._cond:
            if st.accel is None:
                self.counts[st.reason] += 1
                if self._open_k is not None and (st.k is None or st.k == self._open_k):
                    self._slot_bad = st.reason
                return
            if self._open_k is None or st.k != self._open_k:
                if st.k == self._last_k and self._answered:
                    self.counts["flood"] += 1  # more answers for a step already answered
                elif st.k is not None and self._last_k is not None and st.k <= self._last_k:
                    self.counts["late"] += 1
                else:
                    self.counts["wrong_k"] += 1
                return
            if self._slot is not None:
                self.counts["superseded"] += 1
            self._slot = st.accel
            self._slot_arrival = now
            self._slot_source = source
            self._cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                if not self._alive_keys:
                    self._events.append(("info", f"AI alive ({key})"))
                self._alive_keys.add(key)
                self.alive_seen = True
            else:
                self._alive_keys.discard(key)
                if not self._alive_keys:
                    self._events.append(("error", "AI liveliness lost: falling back every step"))
            self._cond.notify_all()

    def _on_query(self, query: zenoh.Query) -> None:
        with self._status_lock:
            text = json.dumps(self._status, separators=(",", ":"))
        with contextlib.suppress(zenoh.ZError):
            query.reply(f"{self.ns}/guard/status", text, encoding=JSON)  # own key: a fleet query tells guards apart

    # ------------------------------------------------------------------ guard side

    @property
    def alive(self) -> bool:
        """False once an AI token was seen and then lost (an AI without a token is not required)."""
        with self._cond:
            return bool(self._alive_keys) or not self.alive_seen

    @property
    def has_token(self) -> bool:
        """An AI liveliness token is declared right now."""
        with self._cond:
            return bool(self._alive_keys)

    @property
    def ready(self) -> bool:
        """An AI token is declared and someone subscribes to ``<ns>/state``."""
        return matched(self._pub_state) and self.has_token

    def open_step(self, k: int) -> None:
        """Start accepting setpoints for step k (call before publishing the state of step k)."""
        with self._cond:
            self._open_k = k
            self._last_k = k
            self._slot = None
            self._slot_arrival = None
            self._slot_source = None
            self._slot_bad = None
            self._answered = False

    def wait_setpoint(self, k: int, deadline: float, clock: Callable[[], float] = time.monotonic) -> Proposal:
        """The newest valid setpoint for step k, waiting until ``deadline`` (``clock`` time).

        Closes the step: anything for k that arrives afterwards is counted ``flood``/``late``.
        """
        with self._cond:
            while self._slot is None and (self._alive_keys or not self.alive_seen):
                left = deadline - clock()
                if left <= 0:
                    break
                self._cond.wait(left)
            accel, arrival, bad, source = self._slot, self._slot_arrival, self._slot_bad, self._slot_source
            self._answered = accel is not None
            self._open_k = None
            gone = self.alive_seen and not self._alive_keys
        return Proposal.of_slot(accel, arrival, source, bad, gone)

    def publish_state(self, k: int, t: float, x: Sequence[float] | np.ndarray) -> None:
        self._pub_state.put(json.dumps({"k": k, "t": t, "x": [float(v) for v in x]}))

    def close(self) -> None:
        for ent in (self._queryable, self._live, self._sub, self._pub_decision, self._pub_state):
            with contextlib.suppress(zenoh.ZError):
                ent.undeclare()
        if self._own:
            with contextlib.suppress(zenoh.ZError):
                self._session.close()
