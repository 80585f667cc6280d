"""zenoh's side of the trust boundary: mutual TLS and access control by common name.

With a :class:`~guard.trust.keys.KeyDir`, a session

* speaks only ``tls/`` (``transport/link/protocols: ["tls"]``; a ``tcp/`` endpoint is refused,
  never silently upgraded), presents the certificate of its role (``guard``, ``ai`` or
  ``observer``) both when it listens and when it connects, requires the peer's certificate
  (``enable_mtls``) and checks it against the deployment CA, and checks the listener's name
  against the endpoint (``verify_name_on_connect``);
* turns gossip scouting off too, so the guard never hands one peer's locators to another;
* turns zenoh's access control on, ``default_permission: deny``, with one policy whose only
  subject is the other party by ``cert_common_names``. Every session has its own ACL, so the
  rule holds on both ends of every link (the guard's ACL filters what peers send it and what
  it sends them; the AI's and the observer's accept only the guard):

      key                  producer  consumer  zenoh messages allowed (on that key only)
      <ns>/state           guard     ai        put, declare_subscriber
      <ns>/ai/setpoint     ai        guard     put, declare_subscriber
      <ns>/ai/alive        ai        guard     liveliness_token, declare_liveliness_subscriber,
                                               liveliness_query, reply
      <ns>/guard/decision  guard     observer  put, declare_subscriber
      <ns>/guard/status    guard     observer  declare_queryable, query, reply

  Nothing else for anyone: an ``observer`` cannot subscribe to the state (which reveals the
  secret start) nor put a setpoint; an ``ai`` cannot put decisions; a peer without a CA-signed
  certificate does not get a session at all. (Peers in zenoh's peer-to-peer mode do not route
  for each other either, so a forgery through the guard is stopped twice; the observer's own
  ACL stops one on a direct link.)

Through a router (``safesec router --keys DIR``, identity ``router``, fourth certificate of
``safesec keys init``): the endpoints connect only, as zenoh clients, and each one's ACL grants
common name ``router`` what it grants the other parties (the router stands for all of them on
that one link). The router's ACL (:func:`access_control` with role ``router``) is the table
itself, by the common name of each link's far end: from ``guard`` it takes only puts on
``state``/``guard/decision``, the subscriptions and queryable the guard declares and the
replies it sends, and gives the guard only setpoints, liveliness and status queries; likewise
for ``ai`` and ``observer``. So an ``observer`` connected to the router still cannot receive
``<ns>/state``, and an ``ai`` cannot put a decision, whatever it asks. A third-party router
(zenohd) needs the same ACL: ``safesec router --print-config`` shows it.

A ROS 2 node as the AI (``safesec guard --ai ros2 --keys DIR``, :mod:`guard.ai.ros2_link`). With
``ros_domain`` the AI's three JSON rows above are replaced by rmw_zenoh's key space of that domain
(``<d>`` the domain id; the decision and status rows with ``observer`` stay):

    key                                   producer  consumer  zenoh messages allowed
    <d>/fmu/out/vehicle_local_position/** guard     ai        put, declare_subscriber
    <d>/fmu/out/vehicle_status/**         guard     ai        put, declare_subscriber
    <d>/fmu/in/trajectory_setpoint/**     ai        guard     put, declare_subscriber
    <d>/fmu/in/offboard_control_mode/**   ai        guard     put, declare_subscriber
    <d>/fmu/in/vehicle_command/**         ai        guard     put, declare_subscriber
    @ros2_lv/<d>/**                       ai        guard     the liveliness messages, both ways
    @ros2_lv/<d>/**                       guard     ai        (the ROS graph: "AI alive" and discovery)

The rest of a data key (``<type>/<RIHS01 hash>``) is left to the guard, which reports a foreign
type hash (:mod:`guard.ai.ros2_link`) instead of losing it silently. So the vehicle state reaches
only the authenticated ``ai``, only ``ai``'s setpoints, mode and command messages reach the
guard, and only ``ai``'s publisher token can make the AI alive; an ``observer`` gets no ROS 2
traffic at all. Everything else an rmw_zenoh node declares (``/rosout``, parameter services,
transient-local history queries under ``@adv``) is denied and stays local to the node. The node's
own session config (TLS with ``ai.pem``/``ai.key`` and the ``ai`` side of this table) is what
:func:`ros2_node_config` writes and ``safesec keys ros2-config`` prints.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from certificates.errors import ConfigError
from guard.trust.keys import IDENTITIES, KeyDir

__all__ = [
    "CHANNELS",
    "DEFAULT_TLS_LISTEN",
    "ENDPOINT_ROLES",
    "ROS2_TOPICS",
    "ROUTER",
    "access_control",
    "check_ros_domain",
    "merge_config",
    "ros2_channels",
    "ros2_config_text",
    "ros2_node_config",
    "secure_settings",
]

#: The guard's endpoint with ``--keys`` (the lead's default; tests use free ports).
DEFAULT_TLS_LISTEN = "tls/127.0.0.1:7447"

#: The identity of a zenoh router (``safesec router``); the other identities are endpoints.
ROUTER = "router"
#: The identities that produce or consume traffic (everything but the router).
ENDPOINT_ROLES: tuple[str, ...] = tuple(i for i in IDENTITIES if i != ROUTER)

#: (key under <ns>, producer identity, consumer identity, kind) -- the whole allowed traffic.
CHANNELS: tuple[tuple[str, str, str, str], ...] = (
    ("state", "guard", "ai", "pubsub"),
    ("ai/setpoint", "ai", "guard", "pubsub"),
    ("ai/alive", "ai", "guard", "liveliness"),
    ("guard/decision", "guard", "observer", "pubsub"),
    ("guard/status", "guard", "observer", "query"),
)

#: The JSON contract's keys of the AI, replaced by :func:`ros2_channels` for a ROS 2 node.
_JSON_AI_KEYS = ("state", "ai/setpoint", "ai/alive")

#: (topic, producer, consumer) of ``guard --ai ros2``: PX4's names, as :mod:`guard.ai.ros2_link` uses them.
ROS2_TOPICS: tuple[tuple[str, str, str], ...] = (
    ("/fmu/out/vehicle_local_position", "guard", "ai"),
    ("/fmu/out/vehicle_status", "guard", "ai"),
    ("/fmu/in/trajectory_setpoint", "ai", "guard"),
    ("/fmu/in/offboard_control_mode", "ai", "guard"),
    ("/fmu/in/vehicle_command", "ai", "guard"),
)
#: rmw_zenoh's liveliness (ROS graph) key space.
ROS2_ADMIN_SPACE = "@ros2_lv"

# kind -> (messages the producer's session sends, messages it receives); the consumer's
# session is the mirror image (send <-> receive).
_MESSAGES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "pubsub": (("put",), ("declare_subscriber",)),
    "liveliness": (("liveliness_token", "reply"), ("declare_liveliness_subscriber", "liveliness_query")),
    "query": (("declare_queryable", "reply"), ("query",)),
}


def ros2_channels(domain: int) -> tuple[tuple[str, str, str, str, str], ...]:
    """(key expression, rule label, producer, consumer, kind) of a ROS 2 AI in ``domain``.

    One ``pubsub`` row per topic of :data:`ROS2_TOPICS` over ``<domain>/<topic>/**`` (every type
    and type hash of that topic), and the domain's liveliness space ``@ros2_lv/<domain>/**`` in
    both directions (each side's tokens, subscriptions and queries).
    """
    if isinstance(domain, bool) or not isinstance(domain, int) or domain < 0:
        raise ConfigError(f"zenoh: bad ROS domain id {domain!r} (an integer >= 0)")
    rows = [
        (f"{domain}/{topic.lstrip('/')}/**", "ros2-" + topic.rsplit("/", 1)[1], producer, consumer, "pubsub")
        for topic, producer, consumer in ROS2_TOPICS
    ]
    graph = f"{ROS2_ADMIN_SPACE}/{domain}/**"
    rows += [(graph, "ros2-graph-of-ai", "ai", "guard", "liveliness"),
             (graph, "ros2-graph-of-guard", "guard", "ai", "liveliness")]  # fmt: skip
    return tuple(rows)


def _channels(
    namespace: str, ros_domain: int | str | None, *, json_ai: bool | None = None
) -> list[tuple[str, str, str, str, str]]:
    """Every row of the table as (key expression, rule label, producer, consumer, kind).

    ``json_ai``: keep the JSON AI rows (default: only without ``ros_domain``; a router relays both)."""
    keep_json = ros_domain is None if json_ai is None else json_ai
    rows = [
        (f"{namespace}/{suffix}", suffix.replace("/", "-"), producer, consumer, kind)
        for suffix, producer, consumer, kind in CHANNELS
        if keep_json or suffix not in _JSON_AI_KEYS
    ]
    if ros_domain is not None:
        rows += ros2_channels(ros_domain)  # type: ignore[arg-type]
    return rows


def _endpoint_rules(
    role: str, namespace: str, ros_domain: int | str | None = None, *, json_ai: bool | None = None
) -> dict[str, list[dict[str, Any]]]:
    """``role``'s own rules, grouped by the other party: what its session sends and receives."""
    out: dict[str, list[dict[str, Any]]] = {}
    for other in ENDPOINT_ROLES:
        for key, label, producer, consumer, kind in _channels(namespace, ros_domain, json_ai=json_ai):
            if {producer, consumer} != {role, other} or role == other:
                continue
            sends, receives = _MESSAGES[kind]
            if role == consumer:
                sends, receives = receives, sends
            for flow, messages in (("egress", sends), ("ingress", receives)):
                out.setdefault(other, []).append(
                    {
                        "id": f"{other}-{flow}-{label}",
                        "messages": list(messages),
                        "flows": [flow],
                        "permission": "allow",
                        "key_exprs": [key],
                    }
                )
                if kind == "query" and "query" in messages and "/" in namespace:
                    # a fleet-wide query <prefix>/*/guard/status (safesec status): zenoh's ACL
                    # matches a rule only if it includes the whole key expression asked
                    suffix = key[len(namespace) + 1 :]
                    fleet = f"{namespace.rsplit('/', 1)[0]}/*/{suffix}"
                    if fleet != key:
                        out[other].append(
                            {
                                "id": f"{other}-{flow}-{label}-fleet",
                                "messages": ["query"],
                                "flows": [flow],
                                "permission": "allow",
                                "key_exprs": [fleet],
                            }
                        )
    return out


def _legacy_names(role: str, _vehicle: str | None) -> tuple[str, ...]:
    return (role,)


def _fleet(
    namespace: str, keys: KeyDir | None, ros_domain: int | None = None
) -> list[tuple[str | None, str, int | None]]:
    """(vehicle, its namespace, its bound ROS domain) for each vehicle a router relays.

    Without keys the namespace (and ``ros_domain``) is taken as it is; with keys, ``<prefix>/*``
    is every vehicle of the directory, ``<prefix>/<id>`` that one."""
    if keys is None:
        return [(None, namespace, ros_domain)]
    prefix, _, last = namespace.rpartition("/")
    if not prefix:
        raise ConfigError(f"zenoh: namespace {namespace!r} must be <prefix>/* or <prefix>/<vehicle id>")
    if last == "*":
        return [(v, f"{prefix}/{v}", dom) for v, dom in keys.vehicles.items()]
    if last not in keys.vehicles:
        raise ConfigError(f"zenoh: namespace {namespace!r}: vehicle {last!r} is not in --keys {keys.path}")
    return [(last, namespace, keys.vehicles[last])]


def access_control(
    role: str, namespace: str, ros_domain: int | None = None, *, keys: KeyDir | None = None
) -> dict[str, Any]:
    """The ``access_control`` object of ``role``'s session: default deny, one rule per direction.

    ``ros_domain``: the AI is a ROS 2 node on that domain (its rows replace the JSON AI rows).
    ``keys``: the subjects are the common names of ``keys`` (``ai-uav2`` for vehicle uav2 in a
    fleet directory) and every rule lies in the namespace of that one vehicle; without, the
    roles themselves (a single-vehicle directory).

    ``guard``, ``ai``, ``observer``: the CHANNELS rules with the other party of this vehicle,
    each also granted to common name ``router`` (whatever the other parties may send or receive
    through a router; the router's own ACL then narrows it to who really sent it). An
    ``observer`` whose namespace is ``<prefix>/*`` (the fleet's) accepts every vehicle's guard.
    ``router``: per vehicle of ``keys`` (:func:`_fleet`) and per endpoint role, that vehicle's
    identity's own rules with the flows swapped (what it may send is what the router may take in
    from it, and the other way round), so a router relays exactly the table, vehicle by vehicle,
    and nothing else: ``ai-uav1`` gets no rule at all on ``safesec/uav2``. With a ROS domain bound
    to a vehicle (``keys init --ros-domains``) the router also relays that domain's ROS 2 rows
    for that vehicle's identities only; a vehicle without one gets no ROS 2 relaying.
    """
    if role not in IDENTITIES:
        raise ConfigError(f"zenoh: unknown role {role!r} (one of {', '.join(IDENTITIES)})")
    names = _legacy_names if keys is None else keys.names
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: dict[str, dict[str, Any]] = {}

    def subject_ids(cns: Sequence[str]) -> list[str]:
        for cn in cns:
            subjects.setdefault(cn, {"id": cn, "cert_common_names": [cn]})
        return list(cns)

    if role == ROUTER:
        flip = {"egress": "ingress", "ingress": "egress"}
        for vehicle, ns, dom in _fleet(namespace, keys, ros_domain):
            tag = "" if vehicle is None else f"{vehicle}-"
            json_ai = keys is not None or dom is None  # a fleet's vehicle may fly either AI
            for ident in ENDPOINT_ROLES:
                ids: list[str] = []
                for group in _endpoint_rules(ident, ns, dom, json_ai=json_ai).values():
                    for rule in group:
                        rid = f"{tag}{ident}-{rule['id']}"
                        if rid in ids:
                            continue
                        rules.append(dict(rule, id=rid, flows=[flip[f] for f in rule["flows"]]))
                        ids.append(rid)
                policies.append({"id": f"router-{tag}with-{ident}", "rules": ids,
                                 "subjects": subject_ids(names(ident, vehicle))})  # fmt: skip
    else:
        vehicle = None if keys is None else keys.vehicle
        if keys is not None and role == "observer" and namespace.endswith("/*"):
            parties: list[str | None] = list(keys.vehicles)  # the fleet observer: every vehicle's guard
        else:
            parties = [vehicle]
        via_router: list[str] = []
        for other, group in _endpoint_rules(role, namespace, ros_domain).items():
            rules.extend(group)
            ids = [r["id"] for r in group]
            via_router.extend(ids)
            cns = [cn for v in parties for cn in names(other, v)]
            policies.append({"id": f"{role}-with-{other}", "rules": ids, "subjects": subject_ids(cns)})
        if via_router:
            policies.append({"id": f"{role}-with-{ROUTER}", "rules": via_router, "subjects": subject_ids([ROUTER])})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": list(subjects.values()),
        "policies": policies,
    }


def secure_settings(
    keys: KeyDir, role: str, namespace: str, endpoints: Sequence[str], ros_domain: int | None = None
) -> dict[str, Any]:
    """The config values (zenoh paths -> JSON values) that make ``role``'s session secure.

    ``role``'s certificate is the one of ``keys``' vehicle (``ai-uav2.pem``), the ACL's subjects
    that vehicle's identities (:func:`access_control`). ``ros_domain``: the AI is a ROS 2 node on
    that domain (:func:`ros2_channels`).
    """
    for ep in endpoints:
        if not ep.startswith("tls/"):
            raise ConfigError(f"zenoh: with --keys every endpoint must be tls/ (e.g. {DEFAULT_TLS_LISTEN}), got {ep!r}")
    acl = access_control(role, namespace, ros_domain, keys=keys)
    tls = "transport/link/tls"
    return {
        "scouting/gossip/enabled": False,
        "transport/link/protocols": ["tls"],
        f"{tls}/root_ca_certificate": str(keys.ca),
        f"{tls}/listen_certificate": str(keys.cert(role)),
        f"{tls}/listen_private_key": str(keys.key(role)),
        f"{tls}/connect_certificate": str(keys.cert(role)),
        f"{tls}/connect_private_key": str(keys.key(role)),
        f"{tls}/enable_mtls": True,
        f"{tls}/verify_name_on_connect": True,
        f"{tls}/close_link_on_expiration": True,
        "access_control": acl,
    }


def check_ros_domain(keys: KeyDir, domain: int) -> None:
    """Refuse (one line) a ROS domain other than the one ``keys``' vehicle is bound to."""
    bound = keys.ros_domain
    if bound is not None and bound != domain:
        raise ConfigError(
            f"--keys {keys.path}: vehicle {keys.vehicle} is bound to ROS domain {bound}, not {domain} (--ros-domain)"
        )


def ros2_node_config(keys: KeyDir, connect: Sequence[str], domain: int, *, identity: str = "ai") -> dict[str, Any]:
    """A complete zenoh session config (nested, json5-ready) for a ROS 2 node that is the AI.

    What rmw_zenoh reads from ``ZENOH_SESSION_CONFIG_URI`` (and zenoh-ros2-sdk too): a peer that
    only connects (``connect``, ``tls/`` endpoints of the guard or of a router), listens nowhere,
    scouts nowhere, speaks only TLS with ``identity``'s certificate and the deployment CA (mutual,
    names verified), and has access control on with ``identity``'s side of the ROS 2 table of
    this module (so it accepts the vehicle state only from ``guard`` or ``router``). Values not
    set here are zenoh's defaults.
    """
    check_ros_domain(keys, domain)
    # the namespace only names JSON rows, and a ROS 2 AI's table has none with it
    settings = secure_settings(keys, identity, f"safesec/{keys.vehicle or 'ros2'}", connect, ros_domain=domain)
    values: dict[str, Any] = {
        "mode": "peer",
        "connect/endpoints": list(connect),
        "listen/endpoints": [],
        "scouting/multicast/enabled": False,
        **settings,
    }
    out: dict[str, Any] = {}
    for path, value in values.items():
        node = out
        *parents, leaf = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def merge_config(values: Mapping[str, Any], user_config: str | os.PathLike[str] | None = None) -> zenoh.Config:
    """A zenoh config from ``values`` (path -> JSON value), with ``user_config`` merged on top.

    ``user_config`` is a zenoh config file (json5, zenoh's own format). A value the file sets
    to anything but zenoh's default wins over ours; every other value of ours is applied. (A
    file that sets ``access_control`` replaces our ACL as a whole.)
    """
    if user_config is None:
        cfg = zenoh.Config()
        user_set: set[str] = set()
    else:
        try:
            cfg = zenoh.Config.from_file(os.fspath(user_config))
        except (zenoh.ZError, OSError, ValueError) as err:
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise ConfigError(f"--zenoh-config {user_config}: {first}") from err
        default = zenoh.Config()
        user_set = {k for k in values if _get(cfg, k) != _get(default, k)}
    for key, value in values.items():
        if key in user_set:
            continue
        try:
            cfg.insert_json5(key, json.dumps(value))
        except zenoh.ZError as err:
            raise ConfigError(f"zenoh config {key}: {str(err).splitlines()[0]}") from err
    return cfg


def _get(cfg: zenoh.Config, key: str) -> str | None:
    try:
        return cfg.get_json(key)
    except zenoh.ZError:
        return None


def _json5(value: object, indent: str = "") -> str:
    """JSON (valid json5) with nested objects indented and flat ones (an ACL rule) on one line."""

    def flat(v: object) -> bool:
        return not isinstance(v, dict | list) or (isinstance(v, list) and all(flat(x) for x in v))

    if isinstance(value, dict) and value and not all(flat(v) for v in value.values()):
        inner = indent + "  "
        items = [f"{inner}{json.dumps(k)}: {_json5(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and value and not all(flat(v) for v in value):
        inner = indent + "  "
        return "[\n" + ",\n".join(inner + _json5(v, inner) for v in value) + f"\n{indent}]"
    return json.dumps(value, separators=(", ", ": "))


def ros2_config_text(
    directory: str | os.PathLike[str], connect: Sequence[str], domain: int, vehicle: str | None = None
) -> str:
    """The json5 text of ``safesec keys ros2-config``: :func:`guard.trust.zenoh_tls.ros2_node_config`
    for identity ``ai`` of ``directory`` (absolute paths), with a comment saying how to use it."""
    if isinstance(domain, bool) or not 0 <= domain <= 232:
        raise ConfigError(f"--ros-domain must be a ROS domain id (0-232), got {domain!r}")
    keys = KeyDir.load(Path(directory).resolve(), identities=("ai",), vehicle=vehicle)
    cfg = ros2_node_config(keys, connect, domain)
    head = (
        "// zenoh session config of a ROS 2 node that is the AI of `safesec guard --ai ros2 --keys`\n"
        f"// (ROS domain {domain}; written by `safesec keys ros2-config`). Use it with rmw_zenoh:\n"
        "//   export RMW_IMPLEMENTATION=rmw_zenoh_cpp ZENOH_SESSION_CONFIG_URI=/path/to/this.json5\n"
        f"//   export ROS_DOMAIN_ID={domain} ZENOH_ROUTER_CHECK_ATTEMPTS=-1  # the guard is a peer, not a router\n"
        f"// Mutual TLS as identity '{keys.cn('ai')}' (the guard accepts no other identity for ROS 2 traffic), access\n"
        "// control default deny; every value not set here is zenoh's default.\n"
    )
    return head + _json5(cfg) + "\n"
