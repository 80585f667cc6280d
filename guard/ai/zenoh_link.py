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

Security. ``keys=KeyDir`` on :func:`guard.ai.session.open_session` (and every
session the project opens) means mutual TLS with the deployment CA and zenoh access control,
default deny, by certificate common name: see :mod:`guard.trust.zenoh_tls` for the table. With
keys, :meth:`AiLink.open` also goes end to end (:mod:`guard.trust.e2e`): the state is published
sealed to this vehicle's AI, and a setpoint counts only if it is an envelope signed by that AI for
this run's session (else ``unsigned``, ``bad_signature`` or ``wrong_session``, counted and never
applied); its ``ai_source`` is then the signing identity's common name (``ai-uav1``). Without keys
(``--insecure``) the payloads are the plain JSON above.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from certificates.errors import ConfigError, LinkError
from guard.ai.base import AiLinkBase
from guard.ai.session import JSON, MAX_PAYLOAD, open_session
from guard.trust.e2e import GuardEnd
from guard.trust.keys import KeyDir

__all__ = ["AiLink", "SetpointStatus", "parse_setpoint"]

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


class AiLink(AiLinkBase):
    """The guard's side of the zenoh link. Thread-safe: zenoh callbacks vs the guard thread."""

    def __init__(
        self,
        session: zenoh.Session,
        vehicle_id: str,
        *,
        own_session: bool = True,
        m: int = 2,
        e2e: GuardEnd | None = None,
    ) -> None:
        super().__init__(session, vehicle_id, own_session=own_session)
        self.m = int(m)  # inputs per setpoint (the certificate's m)
        self.e2e = e2e  # end to end with this vehicle's AI (None: plain JSON, --insecure)
        self._peer_cn: dict[str, str | None] = {}  # zenoh id -> certificate common name (None: no cert)
        try:
            self._state_pub = self._pub_state = session.declare_publisher(
                f"{self.ns}/state", encoding=JSON, express=True
            )
            self._entities.append(self._pub_state)
            self._entities.append(session.declare_subscriber(f"{self.ns}/ai/setpoint", self._on_setpoint))
            self._entities.append(
                session.liveliness().declare_subscriber(f"{self.ns}/ai/alive", self._on_alive, history=True)
            )
        except zenoh.ZError as err:
            self.close()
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
        if keys is not None and keys.vehicle != vehicle_id:
            raise ConfigError(f"--keys {keys.path}: its identities are vehicle {keys.vehicle}'s, not {vehicle_id}'s")
        e2e = None if keys is None else GuardEnd(keys, ns)  # its ConfigError before any session opens
        session = open_session(listen, connect, keys=keys, role="guard", namespace=ns, user_config=user_config)
        return cls(session, vehicle_id, m=m, e2e=e2e)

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
            elif self.e2e is None:
                st = parse_setpoint(payload.to_bytes(), self.m)
            else:
                st = self._open(payload.to_bytes())
            if st.accel is not None:
                source = self.source_of(sample) if self.e2e is None else self.e2e.ai_cn
        except Exception:  # a zenoh-level oddity: count it, never propagate into zenoh
            st = SetpointStatus(None, None, "unreadable")
        with self._cond:
            if st.accel is None:
                self._invalid(st.reason, st.k is None or st.k == self._open_k)
            elif self._open_k is not None and st.k == self._open_k:
                self._offer(st.accel, now, source)
            elif st.k == self._last_k and self._answered:
                self.counts["flood"] += 1  # more answers for a step already answered
            elif st.k is not None and self._last_k is not None and st.k <= self._last_k:
                self.counts["late"] += 1
            else:
                self.counts["wrong_k"] += 1

    def _open(self, data: bytes) -> SetpointStatus:
        """An envelope checked end to end, then its inner payload as :func:`parse_setpoint` does."""
        assert self.e2e is not None
        opened = self.e2e.open_setpoint(data)
        if opened.inner is None:
            return SetpointStatus(opened.k, None, opened.reason)
        st = parse_setpoint(opened.inner, self.m)
        if st.k is not None and st.k != opened.k:
            return SetpointStatus(opened.k, None, "bad_k")  # the signed k rules
        return st

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._cond:
            self._token(key, sample.kind == zenoh.SampleKind.PUT, f"AI alive ({key})")

    # ------------------------------------------------------------------ guard side

    def publish_state(self, k: int, t: float, x: Sequence[float] | np.ndarray) -> None:
        xs = [float(v) for v in x]
        if self.e2e is None:
            self._pub_state.put(json.dumps({"k": k, "t": t, "x": xs}))
        else:
            self._pub_state.put(self.e2e.seal_state(k, t, xs))
