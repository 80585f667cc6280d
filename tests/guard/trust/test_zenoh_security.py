"""zenoh's trust boundary on real TLS sessions on 127.0.0.1: who may connect, and who gets what.

The guard side is the real :class:`AiLink` opened with ``keys``; every other party is a real
zenoh session opened the way the project opens them (``open_session(keys=..., role=...)``) or,
for attackers, a session configured by hand. A negative ("never reaches") is always read after
a positive barrier on the same link, so it is not a matter of waiting long enough.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from certificates.errors import ConfigError, LinkError
from guard.ai.session import matched, open_session, zenoh_config
from guard.ai.zenoh_link import AiLink
from guard.trust.e2e import AiEnd
from guard.trust.keys import KeyDir, init_keys
from guard.trust.zenoh_tls import CHANNELS, access_control, merge_config
from tests.support.wait import wait_for

NS = "safesec/uav1"
TLS = "transport/link/tls"


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])



class Inbox:
    """Samples received by a subscriber callback, with an event per arrival."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append(sample.payload.to_bytes())
            self._cond.notify_all()

    def wait(self, pred: Callable[[list[bytes]], bool], timeout: float = 10.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: pred(self.items), timeout)


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> KeyDir:
    d = tmp_path_factory.mktemp("keys")
    init_keys(d)
    return KeyDir.load(d)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> KeyDir:
    """A complete, valid key set from another CA."""
    d = tmp_path_factory.mktemp("foreign")
    init_keys(d)
    return KeyDir.load(d)


@pytest.fixture
def guard(keys: KeyDir) -> Iterator[tuple[AiLink, str]]:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    link = AiLink.open("uav1", [ep], [], keys=keys)
    yield link, ep
    link.close()


@pytest.fixture
def sessions() -> Iterator[list[zenoh.Session]]:
    opened: list[zenoh.Session] = []
    yield opened
    for s in opened:
        s.close()


def peer(sessions: list[zenoh.Session], keys: KeyDir, role: str, ep: str) -> zenoh.Session:
    s = open_session([], [ep], keys=keys, role=role, namespace=NS)
    sessions.append(s)
    return s


def linked(link: AiLink, cn: str) -> bool:
    return any(ln.auth_identifier == cn for ln in link._session.info.links())


def hand_made(ep: str, **values: Any) -> dict[str, Any]:
    """An attacker's own config: no ACL, gives up connecting after 2 s."""
    base: dict[str, Any] = {
        "mode": "peer",
        "scouting/multicast/enabled": False,
        "listen/endpoints": [],
        "connect/endpoints": [ep],
        "connect/timeout_ms": 2000,
        "connect/exit_on_failure": True,
    }
    base.update({k.replace("__", "/"): v for k, v in values.items()})
    return base


# --------------------------------------------------------------------------- configuration


def test_acl_is_default_deny_and_names_only_the_table(keys: KeyDir) -> None:
    for role in ("guard", "ai", "observer"):
        acl = access_control(role, NS)
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        keys_used = {k for r in acl["rules"] for k in r["key_exprs"]}
        assert keys_used <= {f"{NS}/{c[0]}" for c in CHANNELS} | {"safesec/*/guard/status"}  # + fleet query
        assert all(r["permission"] == "allow" for r in acl["rules"])
        cns = {cn for s in acl["subjects"] for cn in s["cert_common_names"]}
        assert role not in cns
    obs = access_control("observer", NS)
    assert {s["id"] for s in obs["subjects"]} == {"guard", "router"}  # a router stands in for the guard
    assert not any(f"{NS}/state" in r["key_exprs"] for r in obs["rules"])
    ai = access_control("ai", NS)
    assert not any(f"{NS}/guard/decision" in r["key_exprs"] for r in ai["rules"])
    with pytest.raises(ConfigError):
        access_control("root", NS)


def test_secure_config_is_tls_only_with_mtls(keys: KeyDir) -> None:
    cfg = zenoh_config(["tls/127.0.0.1:1"], [], keys=keys, role="ai", namespace=NS)
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(cfg.get_json(f"{TLS}/enable_mtls")) is True
    assert json.loads(cfg.get_json(f"{TLS}/connect_certificate")) == str(keys.cert("ai"))
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("access_control/enabled")) is True


def test_tcp_endpoint_with_keys_is_refused(keys: KeyDir) -> None:
    with pytest.raises(ConfigError, match="tls/") as err:
        open_session(["tcp/127.0.0.1:1"], [], keys=keys)
    assert "\n" not in str(err.value)


def test_user_config_is_merged_and_its_values_win(keys: KeyDir, tmp_path: Path) -> None:
    zid = "5afe5ec0000000000000000000000001"
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    f = tmp_path / "mine.json5"
    f.write_text(
        "// a user's own deployment file\n"
        f'{{ id: "{zid}", metadata: {{ name: "field-guard" }}, listen: {{ endpoints: ["{ep}"] }}, '
        "transport: { link: { tx: { lease: 12000 } } } }\n"
    )
    cfg = zenoh_config(["tls/127.0.0.1:1"], [], keys=keys, role="guard", namespace=NS, user_config=str(f))
    assert json.loads(cfg.get_json("listen/endpoints")) == [ep]  # the file's endpoint wins
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 12000
    assert json.loads(cfg.get_json("access_control/enabled")) is True  # ours, the file is silent
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    link = AiLink(zenoh.open(cfg), "uav1")
    try:
        assert str(link._session.zid()) == zid
        ai = open_session([], [ep], keys=keys, role="ai", namespace=NS)
        try:
            pub = ai.declare_publisher(f"{NS}/ai/setpoint")
            assert wait_for(lambda: matched(pub))
            link.open_step(1)
            pub.put(b'{"k": 1, "accel": [0.5, 0.5]}')
            assert link.wait_setpoint(1, time.monotonic() + 10).accel == (0.5, 0.5)
        finally:
            ai.close()
    finally:
        link.close()


def test_bad_user_config_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', ")
    with pytest.raises(ConfigError) as err:
        merge_config({"mode": "peer"}, bad)
    assert "--zenoh-config" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError):
        merge_config({"mode": "peer"}, tmp_path / "missing.json5")


def test_tcp_without_keys_still_works() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    link = AiLink.open("uav1", [ep], [])
    ai = open_session([], [ep])
    try:
        pub = ai.declare_publisher(f"{NS}/ai/setpoint")
        assert wait_for(lambda: matched(pub))
        link.open_step(4)
        pub.put(b'{"k": 4, "accel": [0.0, 1.0]}')
        p = link.wait_setpoint(4, time.monotonic() + 10)
        assert p.accel == (0.0, 1.0) and p.source == str(ai.zid())  # the only peer, no certificate
    finally:
        ai.close()
        link.close()


# --------------------------------------------------------------------------- who gets in


def test_ai_receives_state_and_its_setpoints_reach_the_guard(
    guard: tuple[AiLink, str], keys: KeyDir, sessions: list[zenoh.Session]
) -> None:
    link, ep = guard
    ai = peer(sessions, keys, "ai", ep)
    states = Inbox()
    ai.declare_subscriber(f"{NS}/state", states)
    pub = ai.declare_publisher(f"{NS}/ai/setpoint")
    token = ai.liveliness().declare_token(f"{NS}/ai/alive")
    assert wait_for(lambda: link.ready and matched(pub))
    assert linked(link, "ai")
    end = AiEnd(keys, NS)
    link.open_step(7)
    link.publish_state(7, 0.7, [1.0, 2.0, 3.0, 4.0])
    assert states.wait(lambda items: len(items) == 1)
    assert "x" not in json.loads(states.items[0])  # sealed: the wire carries no state
    assert end.open_state(states.items[0])["x"] == [1.0, 2.0, 3.0, 4.0]
    pub.put(b'{"k": 7, "accel": [0.5, 0.5]}')  # unsigned: a counted rejection
    pub.put(end.seal_setpoint(7, b'{"k": 7, "accel": [0.25, -0.5]}'), source_info=zenoh.SourceInfo(pub.id, 1))
    p = link.wait_setpoint(7, time.monotonic() + 10)
    assert p.accel == (0.25, -0.5) and p.reason == "ok"
    assert p.source == "ai"  # the signing identity
    assert link.fault_counts() == {"unsigned": 1}
    token.undeclare()
    assert wait_for(lambda: not link.has_token)


def test_observer_gets_no_state_and_its_setpoints_never_reach_the_guard(
    guard: tuple[AiLink, str], keys: KeyDir, sessions: list[zenoh.Session]
) -> None:
    link, ep = guard
    obs = peer(sessions, keys, "observer", ep)
    states, decisions = Inbox(), Inbox()
    obs.declare_subscriber(f"{NS}/state", states)
    obs.declare_subscriber(f"{NS}/guard/decision", decisions)
    obs_pub = obs.declare_publisher(f"{NS}/ai/setpoint")
    token = obs.liveliness().declare_token(f"{NS}/ai/alive")  # pretend to be the AI
    assert wait_for(lambda: matched(link._pub_decision))
    # declarations arrive in order on one link: the state subscription was seen and refused
    assert not matched(link._pub_state)
    assert not matched(obs_pub)
    link.open_step(3)
    link.publish_state(3, 0.3, [0.1, 0.2, 0.3, 0.4])
    link.publish_decision({"k": 3, "verdict": "fallback"})
    assert decisions.wait(lambda items: len(items) == 1)  # published after the state
    assert states.items == []
    obs.put(f"{NS}/ai/setpoint", b'{"k": 3, "accel": [2.0, -2.0]}')
    obs_pub.put(b'{"k": 3, "accel": [2.0, -2.0]}')
    link.set_status({"mode": "engaged", "step": 3})
    replies = list(obs.get(f"{NS}/guard/status", timeout=10.0))  # same link, after the puts
    assert [json.loads(r.ok.payload.to_bytes())["step"] for r in replies if r.ok is not None] == [3]
    assert link.wait_setpoint(3, time.monotonic()).reason == "silent"
    assert link.fault_counts() == {}
    assert not link.has_token and not link.ready
    token.undeclare()


def test_observer_receives_decisions_and_queries_status_ai_cannot(
    guard: tuple[AiLink, str], keys: KeyDir, sessions: list[zenoh.Session]
) -> None:
    link, ep = guard
    obs = peer(sessions, keys, "observer", ep)
    decisions = Inbox()
    obs.declare_subscriber(f"{NS}/guard/decision", decisions)
    assert wait_for(lambda: matched(link._pub_decision))
    for k in range(5):
        link.publish_decision({"k": k})
    assert decisions.wait(lambda items: len(items) == 5)
    assert [json.loads(b)["k"] for b in decisions.items] == list(range(5))
    link.set_status({"mode": "holding"})
    assert [json.loads(r.ok.payload.to_bytes()) for r in obs.get(f"{NS}/guard/status") if r.ok] == [{"mode": "holding"}]
    ai = peer(sessions, keys, "ai", ep)
    assert wait_for(lambda: linked(link, "ai"))
    assert list(ai.get(f"{NS}/guard/status", timeout=1.0)) == []


def test_a_non_guard_peer_cannot_forge_decisions(
    guard: tuple[AiLink, str], keys: KeyDir, sessions: list[zenoh.Session]
) -> None:
    """Through the guard a forgery is stopped twice: peers do not route for each other, and the
    guard's ACL takes nothing on ``guard/decision`` from anyone."""
    link, ep = guard
    obs = peer(sessions, keys, "observer", ep)
    decisions = Inbox()
    obs.declare_subscriber(f"{NS}/guard/decision", decisions)
    assert wait_for(lambda: matched(link._pub_decision))
    # the forger holds the real ai certificate and no ACL of its own
    cfg = hand_made(
        ep,
        transport__link__tls__root_ca_certificate=str(keys.ca),
        transport__link__tls__connect_certificate=str(keys.cert("ai")),
        transport__link__tls__connect_private_key=str(keys.key("ai")),
        transport__link__tls__enable_mtls=True,
    )
    forger = zenoh.open(merge_config(cfg))
    sessions.append(forger)
    fpub = forger.declare_publisher(f"{NS}/ai/setpoint")
    assert wait_for(lambda: matched(fpub))
    link.open_step(9)
    for i in range(20):
        forger.put(f"{NS}/guard/decision", json.dumps({"k": 9, "forged": i}))
    fpub.put(b'{"k": 9, "accel": [0.0, 0.0]}')  # barrier: after the forgeries, on the same link
    # it arrived (and, not sealed end to end, was refused): the forgeries before it were dropped
    assert link.wait_setpoint(9, time.monotonic() + 10).reason == "malformed:unsigned"
    link.publish_decision({"k": 9, "real": True})  # anything forwarded would be ahead of it
    assert decisions.wait(lambda items: len(items) >= 1)
    assert [json.loads(b) for b in decisions.items] == [{"k": 9, "real": True}]
    other = peer(sessions, keys, "observer", ep)  # a second observer (its own puts loop back locally)
    other.put(f"{NS}/guard/decision", b'{"k": 9, "forged": "by observer"}')
    link.set_status({"mode": "engaged"})
    assert len(list(other.get(f"{NS}/guard/status", timeout=10.0))) == 1  # barrier on its link
    link.publish_decision({"k": 10, "real": True})
    assert decisions.wait(lambda items: len(items) >= 2)
    assert [json.loads(b) for b in decisions.items] == [{"k": 9, "real": True}, {"k": 10, "real": True}]


def test_observer_accepts_decisions_only_from_the_guard_even_on_a_direct_link(
    guard: tuple[AiLink, str], keys: KeyDir, sessions: list[zenoh.Session]
) -> None:
    """The observer's own ACL: a forger with a valid ``ai`` certificate that the observer reaches
    directly (no guard in between) is heard on nothing."""
    link, ep = guard
    fep = f"tls/127.0.0.1:{free_tcp_port()}"
    cfg = hand_made(
        "tls/127.0.0.1:1",
        connect__endpoints=[],
        listen__endpoints=[fep],
        transport__link__tls__root_ca_certificate=str(keys.ca),
        transport__link__tls__listen_certificate=str(keys.cert("ai")),
        transport__link__tls__listen_private_key=str(keys.key("ai")),
        transport__link__tls__enable_mtls=True,
    )
    forger = zenoh.open(merge_config(cfg))
    sessions.append(forger)
    obs = open_session([], [ep, fep], keys=keys, role="observer", namespace=NS)
    sessions.append(obs)
    decisions = Inbox()
    obs.declare_subscriber(f"{NS}/guard/decision", decisions)
    assert wait_for(lambda: {ln.auth_identifier for ln in obs.info.links()} == {"guard", "ai"})
    assert wait_for(lambda: matched(link._pub_decision))
    fpub = forger.declare_publisher(f"{NS}/guard/decision")
    for k in range(3):
        for i in range(10):
            fpub.put(json.dumps({"k": k, "forged": i}))
            forger.put(f"{NS}/guard/decision", json.dumps({"k": k, "forged": -i}))
        link.publish_decision({"k": k, "real": True})
        n = k + 1
        assert decisions.wait(lambda items: len(items) >= n)  # noqa: B023 - read at once
    assert [json.loads(b) for b in decisions.items] == [{"k": k, "real": True} for k in range(3)]
    assert not matched(fpub)  # the observer's subscription never reached it


@pytest.mark.parametrize("who", ["no_certificate", "other_ca", "other_ca_trusting_ours", "plain_tcp"])
def test_a_peer_without_our_certificate_cannot_connect(
    guard: tuple[AiLink, str], keys: KeyDir, foreign: KeyDir, who: str
) -> None:
    link, ep = guard
    tls = {"transport__link__tls__enable_mtls": True}
    if who == "no_certificate":
        cfg = hand_made(ep, transport__link__tls__root_ca_certificate=str(keys.ca))
    elif who == "plain_tcp":
        cfg = hand_made(ep.replace("tls/", "tcp/"))
    else:
        ca = foreign.ca if who == "other_ca" else keys.ca
        cfg = hand_made(
            ep,
            transport__link__tls__root_ca_certificate=str(ca),
            transport__link__tls__connect_certificate=str(foreign.cert("ai")),
            transport__link__tls__connect_private_key=str(foreign.key("ai")),
            **tls,
        )
    with pytest.raises(zenoh.ZError):
        zenoh.open(merge_config(cfg)).close()
    assert list(link._session.info.links()) == []
    # and the guard still serves a legitimate AI afterwards
    ai = open_session([], [ep], keys=keys, role="ai", namespace=NS)
    try:
        assert wait_for(lambda: linked(link, "ai"))
    finally:
        ai.close()


def test_project_session_refuses_a_guard_from_another_ca(keys: KeyDir, foreign: KeyDir) -> None:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    evil = open_session([ep], [], keys=foreign, role="guard", namespace=NS)
    try:
        cfg = zenoh_config([], [ep], keys=keys, role="ai", namespace=NS)
        cfg.insert_json5("connect/timeout_ms", "2000")
        cfg.insert_json5("connect/exit_on_failure", "true")
        with pytest.raises(zenoh.ZError):
            zenoh.open(cfg).close()
        assert list(evil.info.links()) == []
    finally:
        evil.close()


def test_port_in_use_with_keys_is_a_one_line_link_error(keys: KeyDir) -> None:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    first = open_session([ep], [], keys=keys)
    try:
        with pytest.raises(LinkError) as err:
            open_session([ep], [], keys=keys)
        assert "\n" not in str(err.value)
    finally:
        first.close()
