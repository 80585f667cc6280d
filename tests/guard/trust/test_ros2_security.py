"""The ROS 2 AI link behind the trust boundary: mutual TLS and the rmw_zenoh ACL on real sessions.

The guard side is the real :class:`Ros2Link` opened with keys. The AI is a zenoh session opened
from the json5 file ``safesec keys ros2-config`` writes, the way rmw_zenoh opens it from
``ZENOH_SESSION_CONFIG_URI``. The attackers are sessions configured by hand, with no ACL of
their own: one with the deployment's ``observer`` certificate, one with an ``ai`` certificate of
another CA. Every negative ("gets nothing", "never heard") is read after a positive barrier on
the same link: the AI received the same state, or the guard took the AI's answer of that step.
A hand-made session with the real ``ai`` certificate does receive the state, so the negatives
measure the identity, not a broken setup.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from certificates.errors import ConfigError
from guard.ai.ros2_link import (
    ADMIN_SPACE,
    IGNORED_TOPICS,
    LOCAL_POSITION,
    TOPIC_LOCAL_POSITION,
    TOPIC_SETPOINT,
    TOPIC_STATUS,
    TRAJECTORY,
    CdrLayout,
    Ros2Link,
    attachment,
    dds_type,
    mangle,
    topic_key,
    type_hash,
)
from guard.trust.keys import KeyDir, init_keys
from guard.trust.zenoh_tls import (
    CHANNELS,
    ROS2_TOPICS,
    access_control,
    ros2_channels,
    ros2_config_text,
    ros2_node_config,
)
from tests.support.wait import wait_for

DOMAIN = 23
NS = "safesec/uav1"


def free_tls() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tls/127.0.0.1:{s.getsockname()[1]}"



class Inbox:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def wait(self, n: int, timeout: float = 10.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.items) >= n, timeout)


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> KeyDir:
    d = tmp_path_factory.mktemp("keys")
    init_keys(d)
    return KeyDir.load(d)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> KeyDir:
    d = tmp_path_factory.mktemp("foreign")
    init_keys(d)
    return KeyDir.load(d)


@pytest.fixture
def sessions() -> Iterator[list[zenoh.Session]]:
    opened: list[zenoh.Session] = []
    yield opened
    for s in opened:
        s.close()


def hand_made(keys: KeyDir, identity: str, ep: str) -> zenoh.Config:
    """An attacker's own config: TLS with ``identity``'s certificate of ``keys``, no ACL at all."""
    cfg = ros2_node_config(keys, [ep], DOMAIN, identity=identity)
    del cfg["access_control"]
    cfg["connect"].update(timeout_ms=2000, exit_on_failure=True)
    return zenoh.Config.from_json5(json.dumps(cfg))


def node_token(s: zenoh.Session, node: str) -> zenoh.LivelinessToken:
    """A TrajectorySetpoint publisher token of the right type hash ("AI alive" if it is heard)."""
    zid = str(s.info.zid())
    key = (f"{ADMIN_SPACE}/{DOMAIN}/{zid}/0/1/MP/%/%/{node}/{mangle(TOPIC_SETPOINT)}/"
           f"{dds_type(TRAJECTORY)}/{type_hash(TRAJECTORY)}/::,7:,:,:,,")  # fmt: skip
    return s.liveliness().declare_token(key)


def setpoint(a_n: float, a_e: float) -> bytes:
    nan3 = [math.nan] * 3
    return CdrLayout.of(TRAJECTORY).encode(
        {"position": nan3, "velocity": nan3, "acceleration": [a_n, a_e, math.nan], "jerk": nan3}
    )


# --------------------------------------------------------------------------- the table


def test_ros2_rules_replace_the_json_ai_rows_and_keep_the_observer_rows() -> None:
    ros_keys = {key for key, *_ in ros2_channels(DOMAIN)}
    assert ros_keys == {f"{DOMAIN}/{t.lstrip('/')}/**" for t, _, _ in ROS2_TOPICS} | {f"@ros2_lv/{DOMAIN}/**"}
    for role in ("guard", "ai", "observer", "router"):
        acl = access_control(role, NS, ros_domain=DOMAIN)
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert all(r["permission"] == "allow" for r in acl["rules"])
        used = {k for r in acl["rules"] for k in r["key_exprs"]}
        assert not used & {f"{NS}/state", f"{NS}/ai/setpoint", f"{NS}/ai/alive"}  # the JSON AI is gone
        ids = [r["id"] for r in acl["rules"]]
        assert len(ids) == len(set(ids))
    guard = access_control("guard", NS, ros_domain=DOMAIN)
    by_key: dict[str, set[tuple[str, str]]] = {}
    for r in guard["rules"]:
        for k in r["key_exprs"]:
            by_key.setdefault(k, set()).update((r["flows"][0], m) for m in r["messages"])
    state = f"{DOMAIN}/fmu/out/vehicle_local_position/**"
    assert by_key[state] == {("egress", "put"), ("ingress", "declare_subscriber")}
    sp = f"{DOMAIN}/fmu/in/trajectory_setpoint/**"
    assert by_key[sp] == {("ingress", "put"), ("egress", "declare_subscriber")}
    assert {f"{NS}/guard/decision", f"{NS}/guard/status"} <= set(by_key)  # the observer keeps its decisions
    # who is the subject of the ROS 2 rules: ai (and a router standing in for it), never observer
    ros_rules = {r["id"] for r in guard["rules"] if set(r["key_exprs"]) <= ros_keys}
    for pol in guard["policies"]:
        if pol["subjects"] == ["observer"]:
            assert not ros_rules & set(pol["rules"])
    assert any(pol["subjects"] == ["ai"] and ros_rules <= set(pol["rules"]) for pol in guard["policies"])
    observer = access_control("observer", NS, ros_domain=DOMAIN)
    assert not {k for r in observer["rules"] for k in r["key_exprs"]} & ros_keys
    # without a domain nothing changes: the JSON table
    assert {k for r in access_control("guard", NS)["rules"] for k in r["key_exprs"]} <= {
        f"{NS}/{c[0]}" for c in CHANNELS
    } | {"safesec/*/guard/status"}
    with pytest.raises(ConfigError):
        ros2_channels(-1)


def test_ros2_rows_name_the_links_topics() -> None:
    """The table and guard.ai.ros2_link speak of the same five topics, in the same directions."""
    assert {t for t, p, _ in ROS2_TOPICS if p == "guard"} == {TOPIC_LOCAL_POSITION, TOPIC_STATUS}
    assert {t for t, p, _ in ROS2_TOPICS if p == "ai"} == {TOPIC_SETPOINT, *IGNORED_TOPICS}
    assert ADMIN_SPACE == "@ros2_lv"


def test_ros2_config_is_a_zenoh_file_with_absolute_paths(keys: KeyDir, tmp_path: Path) -> None:
    text = ros2_config_text(keys.path, ["tls/127.0.0.1:27447"], DOMAIN)
    assert text.startswith("//") and "ZENOH_SESSION_CONFIG_URI" in text and f"ROS_DOMAIN_ID={DOMAIN}" in text
    f = tmp_path / "node.json5"
    f.write_text(text)
    cfg = zenoh.Config.from_file(str(f))
    assert json.loads(cfg.get_json("transport/link/tls/connect_private_key")) == str(keys.key("ai").resolve())
    assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"
    with pytest.raises(ConfigError, match="tls/"):
        ros2_config_text(keys.path, ["tcp/127.0.0.1:27447"], DOMAIN)
    with pytest.raises(ConfigError, match="ros-domain"):
        ros2_config_text(keys.path, ["tls/127.0.0.1:27447"], 233)
    ai_only = tmp_path / "ai_host"
    ai_only.mkdir(mode=0o700)
    (ai_only / "ca.pem").write_bytes(keys.ca.read_bytes())
    with pytest.raises(ConfigError, match=r"ai\.pem"):
        ros2_config_text(ai_only, ["tls/127.0.0.1:27447"], DOMAIN)


def test_keys_ros2_config_command(keys: KeyDir, tmp_path: Path) -> None:
    """``safesec keys ros2-config`` prints the file; a bad request is one line and exit 2."""
    cmd = [sys.executable, "-m", "sim", "keys", "ros2-config", str(keys.path), "--connect", "tls/127.0.0.1:27447"]
    ok = subprocess.run([*cmd, "--ros-domain", "7"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    f = tmp_path / "printed.json5"
    f.write_text(ok.stdout)
    acl = json.loads(zenoh.Config.from_file(str(f)).get_json("access_control"))
    assert {k for r in acl["rules"] for k in r["key_exprs"]} == {key for key, *_ in ros2_channels(7)}
    bad = subprocess.run([*cmd, "--ros-domain", "-1"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


# --------------------------------------------------------------------------- real sessions


def test_only_the_ai_identity_gets_the_state_and_is_heard(
    keys: KeyDir, foreign: KeyDir, sessions: list[zenoh.Session], tmp_path: Path
) -> None:
    ep = free_tls()
    link = Ros2Link.open(DOMAIN, "uav1", [ep], [], keys=keys)
    try:
        cfg_file = tmp_path / "ai.json5"
        cfg_file.write_text(ros2_config_text(keys.path, [ep], DOMAIN))
        ai = zenoh.open(zenoh.Config.from_file(str(cfg_file)))  # the node, as rmw_zenoh opens it
        sessions.append(ai)
        obs = zenoh.open(hand_made(keys, "observer", ep))  # authenticated, but not the AI
        sessions.append(obs)
        with pytest.raises(zenoh.ZError):  # another CA's "ai": no session at all
            sessions.append(zenoh.open(hand_made(foreign, "ai", ep)))

        lp_key = topic_key(DOMAIN, TOPIC_LOCAL_POSITION, LOCAL_POSITION, type_hash(LOCAL_POSITION))
        sp_key = topic_key(DOMAIN, TOPIC_SETPOINT, TRAJECTORY, type_hash(TRAJECTORY))
        spy, spy_graph = Inbox(), Inbox()
        obs.declare_subscriber(f"{DOMAIN}/fmu/out/**", spy)
        obs.declare_subscriber(lp_key, spy)
        obs.liveliness().declare_subscriber(f"{ADMIN_SPACE}/{DOMAIN}/**", spy_graph, history=True)
        forged = obs.declare_publisher(sp_key)
        obs_token = node_token(obs, "intruder")  # declared first: it must never make the AI alive
        assert wait_for(lambda: any(ln.auth_identifier == "observer" for ln in link._session.info.links()))

        got = Inbox()
        ai.declare_subscriber(lp_key, got)
        pub = ai.declare_publisher(sp_key)
        ai_token = node_token(ai, "offboard_control")
        assert wait_for(lambda: link.ready), "the ai node never became ready"
        graph = list(ai.liveliness().get(f"{ADMIN_SPACE}/{DOMAIN}/**", timeout=5))  # rmw_zenoh's start-up query
        assert any(f"/{mangle(TOPIC_LOCAL_POSITION)}/" in str(r.ok.key_expr) for r in graph if r.ok is not None)

        link.set_status({"mode": "engaged", "vehicle_armed": True})
        for k in range(5):
            link.open_step(k)
            forged.put(setpoint(2.0, -2.0), attachment=attachment(k, 0, b"o" * 16))
            link.publish_state(k, 0.1 * k, [0.1 * k, 0.0, 0.0, 0.0])
            assert got.wait(k + 1), f"the ai node missed state {k}"
            forged.put(setpoint(2.0, -2.0), attachment=attachment(k, 0, b"o" * 16))
            pub.put(setpoint(0.25, -0.5), attachment=attachment(k, 0, b"a" * 16))
            p = link.wait_setpoint(k, time.monotonic() + 3.0)
            assert p.reason == "ok" and p.accel == pytest.approx((0.25, -0.5)), (k, p, link.fault_counts())
            assert p.source == f"ros2:gid={(b'a' * 16).hex()}"
        own = str(obs.info.zid())
        assert spy.items == []  # the observer got no state
        assert [k for k, _ in spy_graph.items if own not in k] == []  # nor anyone's token (its own is local)
        assert [
            r for r in obs.liveliness().get(f"{ADMIN_SPACE}/{DOMAIN}/**", timeout=5) if own not in str(r.ok.key_expr)
        ] == []
        assert "superseded" not in link.fault_counts()  # not one forged setpoint reached the guard
        # the AI's token goes: nobody is alive any more (the observer's token was never heard)
        ai_token.undeclare()
        assert wait_for(lambda: not link.has_token)
        obs_token.undeclare()

        # the control: the same hand-made config with the real ai certificate does get the state
        impostor = zenoh.open(hand_made(keys, "ai", ep))
        sessions.append(impostor)
        seen = Inbox()
        impostor.declare_subscriber(lp_key, seen)
        for k in range(5, 50):
            link.open_step(k)
            link.publish_state(k, 0.1 * k, [0.1 * k, 0.0, 0.0, 0.0])
            if seen.wait(1, timeout=0.2):
                break
        assert seen.items, "a session with the ai certificate never got a state: the negatives above prove nothing"
        assert spy.items == []
    finally:
        link.close()


# --------------------------------------------------------------------------- a fleet: per vehicle and domain

D1, D2 = 31, 33


def _raw_tls(keys: KeyDir, identity: str, ep: str) -> zenoh.Config:
    """A session with ``identity``'s certificate of ``keys`` and no ACL at all (an attacker's)."""
    tls = {"root_ca_certificate": str(keys.ca), "connect_certificate": str(keys.cert(identity)),
           "connect_private_key": str(keys.key(identity)), "enable_mtls": True}  # fmt: skip
    cfg = {"mode": "peer", "connect": {"endpoints": [ep], "timeout_ms": 5000, "exit_on_failure": True},
           "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}},
           "transport": {"link": {"protocols": ["tls"], "tls": tls}}}  # fmt: skip
    return zenoh.Config.from_json5(json.dumps(cfg))


def test_fleet_keys_bind_each_ai_to_its_vehicle_and_domain_through_a_router(
    tmp_path: Path, sessions: list[zenoh.Session]
) -> None:
    """uav1 (domain 31) and uav2 (domain 33) through one router of the fleet's keys: uav1's AI
    identity, without any ACL of its own, gets none of domain 33's states and is never heard by
    uav2's guard; uav2's own node (its config from ``keys ros2-config --vehicle-id uav2``) is."""
    d = tmp_path / "fleet"
    init_keys(d, vehicles=["uav1", "uav2"], ros_domains={"uav1": D1, "uav2": D2})
    k1 = KeyDir.load(d, ("guard", "ai"), vehicle="uav1")
    k2 = KeyDir.load(d, ("guard", "ai"), vehicle="uav2")
    with pytest.raises(ConfigError, match="bound to ROS domain 33, not 31"):
        Ros2Link.open(D1, "uav2", [free_tls()], [], keys=k2)
    with pytest.raises(ConfigError, match="bound to ROS domain 31"):
        ros2_config_text(d, [free_tls()], D2, "uav1")
    ep = free_tls()
    from guard.ai.session import open_session

    router = open_session([ep], [], keys=KeyDir.load(d, ("router",)), role="router", namespace="safesec/*",
                          mode="router")  # fmt: skip
    sessions.append(router)
    links = [Ros2Link.open(D1, "uav1", [], [ep], keys=k1), Ros2Link.open(D2, "uav2", [], [ep], keys=k2)]
    try:
        cfg_file = tmp_path / "ai2.json5"
        cfg_file.write_text(ros2_config_text(d, [ep], D2, "uav2"))
        ai2 = zenoh.open(zenoh.Config.from_file(str(cfg_file)))
        sessions.append(ai2)
        evil = zenoh.open(_raw_tls(k1, "ai", ep))  # ai-uav1, no ACL, everything asked for
        sessions.append(evil)
        lp2 = topic_key(D2, TOPIC_LOCAL_POSITION, LOCAL_POSITION, type_hash(LOCAL_POSITION))
        sp2 = topic_key(D2, TOPIC_SETPOINT, TRAJECTORY, type_hash(TRAJECTORY))
        spy = Inbox()
        evil.declare_subscriber(f"{D2}/**", spy)
        evil.declare_subscriber("safesec/uav2/**", spy)
        forged = evil.declare_publisher(sp2)
        zid = str(evil.info.zid())
        evil_token = evil.liveliness().declare_token(  # it must never make uav2's AI alive
            f"{ADMIN_SPACE}/{D2}/{zid}/0/1/MP/%/%/intruder/{mangle(TOPIC_SETPOINT)}/"
            f"{dds_type(TRAJECTORY)}/{type_hash(TRAJECTORY)}/::,7:,:,:,,"
        )
        got = Inbox()
        ai2.declare_subscriber(lp2, got)
        pub = ai2.declare_publisher(sp2)
        zid2 = str(ai2.info.zid())
        token = ai2.liveliness().declare_token(
            f"{ADMIN_SPACE}/{D2}/{zid2}/0/1/MP/%/%/offboard_control/{mangle(TOPIC_SETPOINT)}/"
            f"{dds_type(TRAJECTORY)}/{type_hash(TRAJECTORY)}/::,7:,:,:,,"
        )
        link = links[1]
        assert wait_for(lambda: link.ready, 20), "uav2's node never became ready through the router"
        for k in range(5):
            link.open_step(k)
            forged.put(setpoint(2.0, -2.0), attachment=attachment(k, 0, b"e" * 16))
            link.publish_state(k, 0.1 * k, [0.1 * k, 0.0, 0.0, 0.0])
            assert got.wait(k + 1), f"uav2's node missed state {k}"
            forged.put(setpoint(2.0, -2.0), attachment=attachment(k, 0, b"e" * 16))
            pub.put(setpoint(0.25, -0.5), attachment=attachment(k, 0, b"a" * 16))
            p = link.wait_setpoint(k, time.monotonic() + 5.0)
            assert p.reason == "ok" and p.source == f"ros2:gid={(b'a' * 16).hex()}", (k, p, link.fault_counts())
        own = setpoint(2.0, -2.0)  # zenoh hands a session its own puts too
        assert [key for key, payload in spy.items if payload != own] == []  # 0 foreign states (nor uav2's setpoints)
        assert "superseded" not in link.fault_counts()  # 0 foreign setpoints reached the guard
        token.undeclare()
        assert wait_for(lambda: not link.has_token)  # and the intruder's token never counted
        evil_token.undeclare()
    finally:
        for ln in links:
            ln.close()
