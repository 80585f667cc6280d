"""The guard's link to a ROS 2 node as the AI, over rmw_zenoh (``safesec guard --ai ros2``).

The node sees the guard as PX4's uXRCE-DDS bridge would look to it on the ROS 2 Zenoh RMW:

    /fmu/out/vehicle_local_position  guard -> node  px4_msgs/msg/VehicleLocalPosition, at the start of step k
    /fmu/out/vehicle_status          guard -> node  px4_msgs/msg/VehicleStatus, with every state
    /fmu/in/trajectory_setpoint      node -> guard  px4_msgs/msg/TrajectorySetpoint: the proposal
    /fmu/in/offboard_control_mode    node -> guard  read, counted and logged, never forwarded
    /fmu/in/vehicle_command          node -> guard  read, counted and logged, never forwarded

The guard owns arming and modes: nothing the node sends reaches the vehicle except, through the
Supervisor, the two horizontal accelerations of a valid TrajectorySetpoint (and its vertical one,
acceleration[2], for a 3-axis certificate: m = 3; the VehicleLocalPosition then carries z and vz
in true NED, z = p_d + z_ref, not the certificate's p_d).

Wire format (rmw_zenoh_cpp, ROS 2 Jazzy; ``docs/design.md`` of ros2/rmw_zenoh):

* data key ``<domain>/<topic without leading slash>/<pkg>::msg::dds_::<Type>_/RIHS01_<sha256 hex>``;
* payload: CDR, little-endian encapsulation header ``00 01 00 00``, then the fields in order, each
  aligned to its own size relative to the end of the header (:class:`CdrLayout`);
* attachment: int64 sequence number, int64 source timestamp (ns), then the 16-byte publisher gid
  as zenoh-ext serializes a fixed array (a LEB128 length byte 16, then the bytes): 33 bytes;
* liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/
  <node>/<topic>/<type>/<hash>/<qos>`` with ``/`` in names replaced by ``%``; kind ``NN`` node,
  ``MP`` publisher, ``MS`` subscription. A publisher token (``MP``) of the right domain, topic
  ``/fmu/in/trajectory_setpoint``, type and type hash is "AI alive"; one with another type hash is
  reported once and not counted.

Type hashes. The px4_msgs definitions are shipped in ``guard/ai/msg`` with the field lists of
PX4 :data:`PX4_RELEASE` (the hash depends on field names, types and order only: comments and
constants do not enter it). The RIHS01 hash is computed from those files with ``rosbags`` when it is
importable, else the values pinned in :data:`PINNED_TYPE_HASHES` (computed with rosbags 0.11.9 from
the same files; a test recomputes them) are used.

Defensive reception (as :mod:`guard.ai.zenoh_link`): :func:`parse_trajectory_setpoint` is pure and
never raises; it checks the size, the encapsulation, the exact CDR length, that position and
velocity are all NaN (PX4's offboard acceleration convention) and that acceleration x, y are
finite (and z with m = 3). A failing sample is counted under its reason (``malformed:<reason>`` for
the step it arrived in). Only samples arriving while a step is open count; the newest wins
(``superseded``), ones between steps are ``between_steps``. Jerk, yaw and yawspeed are ignored, and
with a 2-axis certificate acceleration z too: the guard holds z and heading itself.
"""

from __future__ import annotations

import math
import os
import re
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from certificates.errors import ConfigError, LinkError
from guard.ai.base import AiLinkBase
from guard.ai.session import MAX_PAYLOAD, open_session
from guard.decide.axes import Axes
from guard.trust.keys import KeyDir
from guard.trust.zenoh_tls import check_ros_domain

__all__ = [
    "ADMIN_SPACE",
    "MSG_DIR",
    "PINNED_TYPE_HASHES",
    "PX4_RELEASE",
    "CdrLayout",
    "Ros2Link",
    "TrajectoryStatus",
    "attachment",
    "dds_type",
    "mangle",
    "parse_attachment",
    "parse_trajectory_setpoint",
    "topic_key",
    "type_hash",
]

PX4_RELEASE = "v1.15"
MSG_DIR = Path(__file__).resolve().parent / "msg"
ADMIN_SPACE = "@ros2_lv"
CDR_LE = b"\x00\x01\x00\x00"
GID_SIZE = 16
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")

#: RIHS01 hashes of the shipped definitions (rosbags 0.11.9 ``hash_rihs01``), used without rosbags.
PINNED_TYPE_HASHES: dict[str, str] = {
    "px4_msgs/msg/TrajectorySetpoint": "RIHS01_9a7deb0cb7db5e52b441169a284b90188c4efdf06b302d55cb1db33ca0358c1a",
    "px4_msgs/msg/VehicleLocalPosition": "RIHS01_1b8f6770fb15a434e9447e08dde351b2c4826622ea116454457ee56c658ae063",
    "px4_msgs/msg/VehicleStatus": "RIHS01_598f188dc4b378ed541f6c5ea801830023b5006eaa1376c02065ea62d5c558dd",
}

TRAJECTORY = "px4_msgs/msg/TrajectorySetpoint"
LOCAL_POSITION = "px4_msgs/msg/VehicleLocalPosition"
STATUS = "px4_msgs/msg/VehicleStatus"
TOPIC_SETPOINT = "/fmu/in/trajectory_setpoint"
TOPIC_LOCAL_POSITION = "/fmu/out/vehicle_local_position"
TOPIC_STATUS = "/fmu/out/vehicle_status"
IGNORED_TOPICS = ("/fmu/in/offboard_control_mode", "/fmu/in/vehicle_command")
NODE_NAME = "safesec_guard"
#: rmw_zenoh QoS string: best effort, volatile, keep-last 1 (empty = rmw_zenoh's default).
QOS = "2::,1:,:,:,,"

_PRIMITIVES: dict[str, tuple[str, int]] = {
    "bool": ("?", 1), "byte": ("B", 1), "char": ("B", 1), "int8": ("b", 1), "uint8": ("B", 1),
    "int16": ("h", 2), "uint16": ("H", 2), "int32": ("i", 4), "uint32": ("I", 4),
    "int64": ("q", 8), "uint64": ("Q", 8), "float32": ("f", 4), "float64": ("d", 8),
}  # fmt: skip
_FIELD = re.compile(r"^([a-z0-9]+)(?:\[(\d+)\])?\s+([a-z][a-z0-9_]*)\s*$")


def _definition(typename: str) -> str:
    return (MSG_DIR / f"{typename.rsplit('/', 1)[1]}.msg").read_text(encoding="utf-8")


def mangle(name: str) -> str:
    """A ROS name as one key-expression chunk: ``/`` becomes ``%``."""
    return name.replace("/", "%")


def dds_type(typename: str) -> str:
    """``px4_msgs/msg/TrajectorySetpoint`` -> ``px4_msgs::msg::dds_::TrajectorySetpoint_``."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(typename: str) -> str:
    """RIHS01 hash of a shipped definition: rosbags when importable, else :data:`PINNED_TYPE_HASHES`."""
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        return PINNED_TYPE_HASHES[typename]
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(_definition(typename), typename))
    return str(store.hash_rihs01(typename))


def topic_key(domain: int, topic: str, typename: str, thash: str) -> str:
    """The data key expression ``<domain>/<topic>/<dds type>/<type hash>``."""
    return f"{domain}/{topic.lstrip('/')}/{dds_type(typename)}/{thash}"


class CdrLayout:
    """Little-endian CDR (XCDR1) of a message of primitives and fixed arrays, from its .msg text.

    Each primitive is aligned to its size, counted from the end of the 4-byte encapsulation header.
    """

    def __init__(self, definition: str) -> None:
        self.fields: list[tuple[str, str, int | None]] = []  # (name, type, array length)
        fmt, pos = "<", 0
        for raw in definition.splitlines():
            line = raw.split("#", 1)[0].strip()
            if not line or "=" in line:  # blank, comment, or a constant
                continue
            m = _FIELD.match(line)
            if m is None or m.group(1) not in _PRIMITIVES:
                raise ValueError(f"unsupported field line {raw!r}")
            code, size = _PRIMITIVES[m.group(1)]
            n = int(m.group(2)) if m.group(2) else None
            pad = -pos % size
            fmt += "x" * pad + code * (n or 1)
            pos += pad + size * (n or 1)
            self.fields.append((m.group(3), m.group(1), n))
        self._struct = struct.Struct(fmt)
        self.size = self._struct.size  # body bytes, without the header

    @classmethod
    def of(cls, typename: str) -> CdrLayout:
        return cls(_definition(typename))

    def encode(self, values: Mapping[str, Any]) -> bytes:
        """Header + body; a field not in ``values`` is zero (NaN for floats)."""
        flat: list[Any] = []
        for name, typ, n in self.fields:
            default: Any = math.nan if typ.startswith("float") else (False if typ == "bool" else 0)
            v = values.get(name, [default] * n if n else default)
            flat.extend(v if n else [v])
        return CDR_LE + self._struct.pack(*flat)

    def decode(self, body: bytes) -> dict[str, Any]:
        """The fields of exactly :attr:`size` body bytes (raises struct.error otherwise)."""
        flat = iter(self._struct.unpack(body))
        return {name: (tuple(next(flat) for _ in range(n)) if n else next(flat)) for name, _, n in self.fields}


def attachment(seq: int, timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's publication attachment (33 bytes)."""
    return _ATTACHMENT.pack(seq, timestamp_ns, GID_SIZE, gid)


def parse_attachment(raw: bytes | None) -> tuple[int, int, bytes] | None:
    """(sequence number, source timestamp ns, gid), or None when absent or not rmw_zenoh's."""
    if raw is None or len(raw) != _ATTACHMENT.size:
        return None
    seq, ts, n, gid = _ATTACHMENT.unpack(raw)
    return (seq, ts, gid) if n == GID_SIZE else None


@dataclass(frozen=True)
class TrajectoryStatus:
    """What :func:`parse_trajectory_setpoint` made of one payload."""

    accel: tuple[float, ...] | None
    reason: str  # "ok" or why it was dropped


_TRAJ_LAYOUT = CdrLayout.of(TRAJECTORY)


def parse_trajectory_setpoint(payload: bytes, m: int = 2) -> TrajectoryStatus:
    """Validate one ``/fmu/in/trajectory_setpoint`` CDR payload; the proposal is acceleration[:m]
    (m = 2: x, y; m = 3: x, y, z, NED, gravity-compensated as PX4's). Pure; never raises."""
    if len(payload) > MAX_PAYLOAD:
        return TrajectoryStatus(None, "oversized")
    if len(payload) < 4 or payload[:2] != CDR_LE[:2]:
        return TrajectoryStatus(None, "bad_encapsulation")
    body = payload[4:]
    if not _TRAJ_LAYOUT.size <= len(body) < _TRAJ_LAYOUT.size + 4:  # up to 3 bytes of final padding
        return TrajectoryStatus(None, "bad_length")
    msg = _TRAJ_LAYOUT.decode(body[: _TRAJ_LAYOUT.size])
    if not all(math.isnan(v) for v in msg["position"]):
        return TrajectoryStatus(None, "position_set")
    if not all(math.isnan(v) for v in msg["velocity"]):
        return TrajectoryStatus(None, "velocity_set")
    acc = tuple(float(v) for v in msg["acceleration"][: 3 if m == 3 else 2])
    if not all(math.isfinite(v) for v in acc):
        return TrajectoryStatus(None, "non_finite")
    return TrajectoryStatus(acc, "ok")


class Ros2Link(AiLinkBase):
    """The guard's side of the rmw_zenoh link (an AiPort). Thread-safe: zenoh callbacks vs the guard."""

    def __init__(
        self,
        session: zenoh.Session,
        domain: int,
        vehicle_id: str,
        *,
        own_session: bool = True,
        axes: Axes | None = None,
    ) -> None:
        super().__init__(session, vehicle_id, own_session=own_session)
        self.domain = domain
        self.axes = Axes(2) if axes is None else axes
        self._foreign: set[str] = set()
        self._seq = 0
        self._gid = os.urandom(GID_SIZE)
        self._hash = {t: type_hash(t) for t in (TRAJECTORY, LOCAL_POSITION, STATUS)}
        self._lp = CdrLayout.of(LOCAL_POSITION)
        self._vs = CdrLayout.of(STATUS)
        ents = self._entities
        try:
            zid = str(session.info.zid())
            lv = session.liveliness()
            ents.append(lv.declare_token(f"{ADMIN_SPACE}/{domain}/{zid}/0/0/NN/%/%/{NODE_NAME}"))
            self._state_pub = self._pub_lp = session.declare_publisher(
                self._key(TOPIC_LOCAL_POSITION, LOCAL_POSITION),
                encoding=zenoh.Encoding("application/cdr"),
                express=True,
            )
            self._pub_vs = session.declare_publisher(
                self._key(TOPIC_STATUS, STATUS), encoding=zenoh.Encoding("application/cdr")
            )
            ents += [self._pub_lp, self._pub_vs]
            for eid, (kind, topic, typ) in enumerate(
                (
                    ("MP", TOPIC_LOCAL_POSITION, LOCAL_POSITION),
                    ("MP", TOPIC_STATUS, STATUS),
                    ("MS", TOPIC_SETPOINT, TRAJECTORY),
                ),
                start=1,
            ):
                ents.append(lv.declare_token(self._token_key(zid, eid, kind, topic, typ)))
            ents.append(session.declare_subscriber(f"{domain}/{TOPIC_SETPOINT.lstrip('/')}/**", self._on_setpoint))
            for topic in IGNORED_TOPICS:
                ents.append(session.declare_subscriber(f"{domain}/{topic.lstrip('/')}/**", self._ignored(topic)))
            ents.append(lv.declare_subscriber(f"{ADMIN_SPACE}/{domain}/**", self._on_alive, history=True))
        except zenoh.ZError as err:
            self.close()
            raise LinkError(f"zenoh: cannot declare the ROS 2 entities of domain {domain}: {err}") from err

    @classmethod
    def open(
        cls,
        domain: int,
        vehicle_id: str,
        listen: Sequence[str],
        connect: Sequence[str],
        *,
        keys: KeyDir | None = None,
        user_config: str | os.PathLike[str] | None = None,
        axes: Axes | None = None,
    ) -> Ros2Link:
        """Open the guard's session (peer, explicit endpoints, no multicast) and declare the link;
        ``axes``: the certificate layout (3 axes: the vertical acceleration is the node's too).

        With ``keys``: mutual TLS and the ROS 2 access control of :mod:`guard.trust.zenoh_tls`
        for ``domain`` (only this vehicle's ``ai`` identity gets the state and is heard; its
        ``observer`` keeps the decisions). The messages stay CDR (ROS 2 nodes are unmodified): a
        directory's vehicle must be ``vehicle_id``, and ``domain`` the one it is bound to, if any.
        """
        ns = f"safesec/{vehicle_id}"
        if keys is not None:
            if keys.vehicle != vehicle_id:
                raise ConfigError(
                    f"--keys {keys.path}: its identities are vehicle {keys.vehicle}'s, not {vehicle_id}'s"
                )
            check_ros_domain(keys, domain)
        session = open_session(
            listen, connect, keys=keys, role="guard", namespace=ns, user_config=user_config, ros_domain=domain
        )
        return cls(session, domain, vehicle_id, axes=axes)

    def _key(self, topic: str, typename: str) -> str:
        return topic_key(self.domain, topic, typename, self._hash[typename])

    def _token_key(self, zid: str, eid: int, kind: str, topic: str, typename: str) -> str:
        return (
            f"{ADMIN_SPACE}/{self.domain}/{zid}/0/{eid}/{kind}/%/%/{NODE_NAME}/"
            f"{mangle(topic)}/{dds_type(typename)}/{self._hash[typename]}/{QOS}"
        )

    # ------------------------------------------------------------------ zenoh callbacks

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        source: str | None = None
        try:
            key = str(sample.key_expr)
            payload = sample.payload
            if key != self._key(TOPIC_SETPOINT, TRAJECTORY):
                st = TrajectoryStatus(None, "type_hash")
            elif len(payload) > MAX_PAYLOAD:
                st = TrajectoryStatus(None, "oversized")
            else:
                st = parse_trajectory_setpoint(payload.to_bytes(), self.axes.m)
            att = sample.attachment
            meta = parse_attachment(att.to_bytes() if att is not None else None)
            if meta is not None:
                source = f"ros2:gid={meta[2].hex()}"
        except Exception:  # a zenoh-level oddity: count it, never propagate into zenoh
            st = TrajectoryStatus(None, "unreadable")
        with self._cond:  # a TrajectorySetpoint carries no step: it is for the step open now
            if st.accel is None:
                self._invalid(st.reason, True)
            elif self._open_k is None:
                self.counts["flood" if self._answered else "between_steps"] += 1
            else:
                self._offer(st.accel, now, source)

    def _ignored(self, topic: str) -> Callable[[zenoh.Sample], None]:
        name = f"ignored:{topic.rsplit('/', 1)[1]}"

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                size = len(sample.payload)
            except Exception:
                size = -1
            with self._cond:
                self.counts[name] += 1
                n = self.counts[name]
                if n & (n - 1) == 0:  # the 1st, 2nd, 4th, 8th, ... : logged without flooding the log
                    self._events.append(
                        ("warn", f"ROS 2 node sent {topic} ({size} bytes, {n} so far): not forwarded, "
                                 "the guard owns arming and modes")
                    )  # fmt: skip

        return on_sample

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        parts = key.split("/")
        if len(parts) < 13 or parts[5] != "MP" or parts[9] != mangle(TOPIC_SETPOINT):
            return
        with self._cond:
            if parts[10] != dds_type(TRAJECTORY) or parts[11] != self._hash[TRAJECTORY]:
                if sample.kind == zenoh.SampleKind.PUT and key not in self._foreign:
                    self._foreign.add(key)
                    self._events.append(
                        ("error", f"ROS 2 publisher on {TOPIC_SETPOINT} with type {parts[10]} {parts[11]}, "
                                  f"not {self._hash[TRAJECTORY]} (px4_msgs {PX4_RELEASE}): ignored")
                    )  # fmt: skip
                return
            put = sample.kind == zenoh.SampleKind.PUT
            self._token(key, put, f"AI alive (ROS 2 node {parts[8]} publishes {TOPIC_SETPOINT})")

    # ------------------------------------------------------------------ guard side

    def _put(self, pub: zenoh.Publisher, payload: bytes) -> None:
        self._seq += 1
        pub.put(payload, attachment=attachment(self._seq, time.time_ns(), self._gid))

    def publish_state(self, k: int, t: float, x: Sequence[float] | np.ndarray) -> None:
        """x = [p_n, v_n, p_e, v_e] as VehicleLocalPosition (z unknown here: NaN, not valid), then
        VehicleStatus; a 3-axis x = [.., p_d, v_d] gives z = p_d + z_ref and vz = v_d (true NED), valid.
        A response-lag certificate's x ([p, v, a] per axis): p, v as above and a in ax, ay (, az)."""
        us = max(0, int(t * 1e6))
        acc: list[float] = []
        if self.axes.lag and len(x) == self.axes.n:
            acc = [float(v) for v in list(x)[2::3]]
            x = self.axes.pv_of(np.asarray(x, dtype=np.float64))
        p_n, v_n, p_e, v_e = (float(v) for v in x[:4])
        lp = {
            "timestamp": us, "timestamp_sample": us, "xy_valid": True, "v_xy_valid": True,
            "x": p_n, "y": p_e, "vx": v_n, "vy": v_e, "delta_xy": [0.0, 0.0], "delta_z": 0.0,
            "delta_vxy": [0.0, 0.0], "delta_vz": 0.0, "delta_heading": 0.0, "ref_timestamp": 0,
        }  # fmt: skip
        if self.axes.vertical and len(x) >= 6:
            lp.update(z=self.axes.z_of(float(x[4])), vz=float(x[5]), z_valid=True, v_z_valid=True)
        if acc:
            lp.update(ax=acc[0], ay=acc[1], **({"az": acc[2]} if len(acc) == 3 else {}))
        self._put(self._pub_lp, self._lp.encode(lp))
        with self._status_lock:
            st = dict(self._status)
        engaged = st.get("mode") == "engaged"
        vs = {
            "timestamp": us, "armed_time": 0, "takeoff_time": 0, "nav_state_timestamp": 0,
            "arming_state": 2 if st.get("vehicle_armed") or engaged else 1,
            "nav_state": 14 if engaged else 4, "nav_state_user_intention": 14 if engaged else 4,
            "vehicle_type": 1, "system_type": 2, "system_id": 1, "component_id": 1,
            "pre_flight_checks_pass": True,
        }  # fmt: skip
        self._put(self._pub_vs, self._vs.encode(vs))
