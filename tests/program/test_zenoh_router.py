"""Connect-only guards, AIs and observers through a ``safesec router`` process."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support.stack import ENV, PY, Stack, free_port, guard_log

from guard.ai.session import matched, open_session, zenoh_config
from guard.ai.zenoh_link import AiLink
from guard.trust.e2e import AiEnd
from guard.trust.keys import KeyDir, init_keys
from guard.trust.zenoh_tls import access_control

#: A zenoh config file that switches a session's access control off (ours is merged under it).
_NO_ACL = str(Path(__file__).with_name("no_acl.json5"))


class _Box:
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


def _router(*extra: str) -> tuple[subprocess.Popen[bytes], str]:
    scheme = "tls" if "--keys" in extra else "tcp"
    ep = f"{scheme}/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    trust = [] if "--keys" in extra else ["--insecure"]
    p = subprocess.Popen([*PY, "router", "--listen", ep, *trust, *extra], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)  # fmt: skip
    assert p.stdout is not None
    line = p.stdout.readline().decode()
    assert "listening" in line, p.stderr.read().decode() if p.stderr else line
    return p, ep


def _stop(p: subprocess.Popen[bytes]) -> None:
    p.terminate()
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


@pytest.fixture(scope="module")
def keydir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("keys")
    init_keys(d, vehicles=["uav1", "uav2", "uav7"])
    return d


def test_connect_only_sessions_are_clients() -> None:
    assert json.loads(zenoh_config([], ["tcp/127.0.0.1:1"]).get_json("mode")) == "client"
    assert json.loads(zenoh_config(["tcp/127.0.0.1:1"], []).get_json("mode")) == "peer"
    assert json.loads(zenoh_config([], ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]).get_json("mode")) == "peer"


def test_router_acl_is_the_table_flipped() -> None:
    acl = access_control("router", "safesec/*")
    by_id = {r["id"]: r for r in acl["rules"]}
    pol = {p["subjects"][0]: set(p["rules"]) for p in acl["policies"]}
    assert set(pol) == {"guard", "ai", "observer"}
    # the router takes in a state only from the guard and gives it out only to the AI
    takes = {s for s, ids in pol.items() for i in ids
             if "put" in by_id[i]["messages"] and by_id[i]["key_exprs"] == ["safesec/*/state"]
             and by_id[i]["flows"] == ["ingress"]}  # fmt: skip
    gives = {s for s, ids in pol.items() for i in ids
             if "put" in by_id[i]["messages"] and by_id[i]["key_exprs"] == ["safesec/*/state"]
             and by_id[i]["flows"] == ["egress"]}  # fmt: skip
    assert takes == {"guard"} and gives == {"ai"}
    # endpoints grant the router what they grant the parties it stands for
    g = access_control("guard", "safesec/uav1")
    router_rules = next(p["rules"] for p in g["policies"] if p["subjects"] == ["router"])
    others = [r for p in g["policies"] if p["subjects"] != ["router"] for r in p["rules"]]
    assert sorted(router_rules) == sorted(others)


def test_secure_traffic_through_router_follows_the_acl(keydir: Path) -> None:
    """Guard, AI and observer each only connect to a TLS router; the ACL holds end to end, per vehicle."""
    router, ep = _router("--keys", str(keydir))
    sessions: list[zenoh.Session] = []
    link: AiLink | None = None
    try:
        link = AiLink.open("uav7", [], [ep], keys=KeyDir.load(keydir, ("guard",), vehicle="uav7"))
        ai_keys = KeyDir.load(keydir, ("ai",), vehicle="uav7")
        ai = open_session([], [ep], keys=ai_keys, role="ai", namespace="safesec/uav7")
        obs = open_session([], [ep], keys=KeyDir.load(keydir, ("observer",)), role="observer", namespace="safesec/*")
        # uav1's AI, on the same router, asks for uav7's state and answers it (its own session's ACL
        # is uav1's: open it by hand so that only the router's ACL stands in the way)
        other = zenoh.open(zenoh_config([], [ep], keys=KeyDir.load(keydir, ("ai",), vehicle="uav1"), role="ai",
                                        namespace="safesec/uav1", user_config=_NO_ACL))  # fmt: skip
        sessions += [ai, obs, other]
        end = AiEnd(ai_keys, "safesec/uav7")
        ai_states, obs_states, other_states, decisions = _Box(), _Box(), _Box(), _Box()
        subs = [ai.declare_subscriber("safesec/uav7/state", ai_states),
                obs.declare_subscriber("safesec/uav7/state", obs_states),
                other.declare_subscriber("safesec/uav7/state", other_states),
                obs.declare_subscriber("safesec/uav7/guard/decision", decisions)]  # fmt: skip
        token = ai.liveliness().declare_token("safesec/uav7/ai/alive")
        ai_pub = ai.declare_publisher("safesec/uav7/ai/setpoint")
        obs_pub = obs.declare_publisher("safesec/uav7/ai/setpoint")
        other_pub = other.declare_publisher("safesec/uav7/ai/setpoint")
        deadline = time.monotonic() + 10
        while not link.ready and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.ready, "the guard never saw the AI through the router"
        link.set_status({"mode": "engaged", "step": 3, "vehicle_id": "uav7"})
        got: list[Any] = []
        for k in range(5):
            link.open_step(k)
            link.publish_state(k, 0.1 * k, [1.0, 0.0, 2.0, 0.0])
            assert ai_states.wait(lambda items, n=k: len(items) > n)
            assert end.open_state(ai_states.items[k])["x"] == [1.0, 0.0, 2.0, 0.0]
            obs_pub.put(json.dumps({"k": k, "accel": [9.0, 9.0]}))  # observer may not propose
            other_pub.put(json.dumps({"k": k, "accel": [9.0, 9.0]}))  # nor another vehicle's AI
            ai_pub.put(end.seal_setpoint(k, json.dumps({"k": k, "accel": [0.1, -0.1]}).encode()))
            got.append(link.wait_setpoint(k, time.monotonic() + 5.0))
            link.publish_decision({"k": k, "verdict": "accepted"})
        assert [p.accel for p in got] == [(0.1, -0.1)] * 5
        assert {p.source for p in got} == {"ai-uav7"}  # the signing identity
        assert link.fault_counts() == {}  # nothing else even arrived
        assert decisions.wait(lambda items: len(items) == 5)
        replies = [r.ok for r in obs.get("safesec/*/guard/status", timeout=3.0) if r.ok is not None]
        assert [json.loads(r.payload.to_bytes())["step"] for r in replies] == [3]
        ai_replies = [r.ok for r in ai.get("safesec/*/guard/status", timeout=1.0) if r.ok is not None]
        assert ai_replies == []  # the AI may not query the guard's status
        assert obs_states.items == []  # the state (secret start) never reaches the observer
        assert other_states.items == []  # nor another vehicle's AI
        token.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        if link is not None:
            link.close()
        for s in sessions:
            s.close()
        _stop(router)


def test_router_refuses_to_start_without_keys_unless_insecure(keydir: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    out = subprocess.run([*PY, "router", "--listen", ep, "--seconds", "1"], env=ENV, capture_output=True, timeout=60)
    lines = out.stderr.decode().strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "--insecure" in lines[0] and "--keys" in lines[0], lines
    out = subprocess.run([*PY, "router", "--listen", ep, "--seconds", "0.5", "--insecure"], env=ENV,
                         capture_output=True, timeout=60)  # fmt: skip
    assert out.returncode == 0 and b"warn: --insecure" in out.stderr
    (keydir / "router.key").chmod(0o644)
    try:
        out = subprocess.run([*PY, "router", "--listen", ep.replace("tcp", "tls"), "--keys", str(keydir)],
                             env=ENV, capture_output=True, timeout=60)  # fmt: skip
        assert out.returncode == 2 and b"router.key is readable by others" in out.stderr
    finally:
        (keydir / "router.key").chmod(0o600)


def test_the_router_identity_at_a_guard_reads_no_state_and_steers_nothing(keydir: Path) -> None:
    """router.key is what relaying needs: at a guard it gets ciphertext and public decisions, and
    nothing it puts is a setpoint."""
    ep = f"tls/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    link = AiLink.open("uav1", [ep], [], keys=KeyDir.load(keydir, ("guard",), vehicle="uav1"))
    rk = KeyDir.load(keydir, ("router",))
    spy = zenoh.open(zenoh_config([], [ep], keys=rk, role="router", namespace="safesec/*", mode="client",
                                  user_config=_NO_ACL))  # fmt: skip
    try:
        states = _Box()
        sub = spy.declare_subscriber("safesec/uav1/state", states)
        pub = spy.declare_publisher("safesec/uav1/ai/setpoint")
        deadline = time.monotonic() + 10
        while not (matched(link._pub_state) and matched(pub)) and time.monotonic() < deadline:
            time.sleep(0.05)
        x = [1.23456, -0.5, 0.25, 0.0]
        for k in range(3):
            link.open_step(k)
            link.publish_state(k, 0.1 * k, x)
            assert states.wait(lambda items, n=k: len(items) > n)
            pub.put(json.dumps({"k": k, "accel": [0.1, 0.1]}))
            forged = json.loads(states.items[k])  # the envelope, replayed as a setpoint
            pub.put(json.dumps({"k": k, "e2e": dict(forged["e2e"], sig="A" * 86 + "==")}))
            assert link.wait_setpoint(k, time.monotonic() + 5.0).accel is None
        assert all(b"1.23456" not in item and "x" not in json.loads(item) for item in states.items)
        assert link.fault_counts() == {"unsigned": 3, "bad_signature": 3}
        sub.undeclare()
    finally:
        spy.close()
        link.close()


@pytest.fixture
def stacks(tmp_path: Path) -> Iterator[list[Stack]]:
    made = [Stack(tmp_path / f"v{i}") for i in (1, 2)]
    for s in made:
        s.tmp.mkdir()
    yield made
    for s in made:
        s.close()


@pytest.mark.parametrize("secure", [False, True], ids=["tcp", "keys"])
def test_guards_and_agents_only_connect_to_a_router_process(stacks: list[Stack], keydir: Path, secure: bool) -> None:
    """Two vehicles, each sim + guard + agent as processes, all zenoh sessions connect-only;
    ``safesec status`` (as ``observer`` with keys) lists both guards through the router."""
    trust = ["--keys", str(keydir)] if secure else []
    router, ep = _router(*trust)
    try:
        guards = []
        for i, st in enumerate(stacks, 1):
            st.zenoh = ep
            st.sim("--seed", str(i), "--vehicle-id", f"uav{i}", *trust)
            st.agent("tracker", "--vehicle-id", f"uav{i}", *trust)
            args = st.guard_args("--vehicle-id", f"uav{i}", "--max-steps", "100000", *trust)
            args[args.index("--zenoh-listen")] = "--zenoh-connect"
            guards.append(st._start(*args))
        end = time.monotonic() + 60
        found: dict[str, Any] = {}
        status = [*PY, "status", "--connect", ep, "--timeout", "1", *trust]
        while time.monotonic() < end and len(found) < 2:
            out = subprocess.run([*status, "--json"], env=ENV, capture_output=True, timeout=30)
            found = {v: s for v, s in json.loads(out.stdout or b"{}").items() if s.get("step", 0) > 20}
        assert set(found) == {"uav1", "uav2"}, found
        assert all(s["vehicle_id"] in ("uav1", "uav2") and s["certificate_sha256"] for s in found.values())
        text = subprocess.run(status, env=ENV, capture_output=True, timeout=30)
        assert text.returncode == 0 and text.stdout.decode().count("cert ") == 2
        for st, g in zip(stacks, guards, strict=True):
            st.stop(g)
            config, steps, _ = guard_log(st.log)
            assert len(steps) > 20
            assert config["vehicle"]["signed"] is secure
            silent = [r for r in steps if r.get("ai") != "ok"]
            assert len(silent) <= 1, f"AI silent on {len(silent)} of {len(steps)} steps"
    finally:
        _stop(router)


def test_status_with_no_guard_exits_1() -> None:
    router, ep = _router()
    try:
        out = subprocess.run([*PY, "status", "--connect", ep, "--timeout", "0.5"], env=ENV, capture_output=True,
                             timeout=30)  # fmt: skip
        assert out.returncode == 1 and b"0 guard(s)" in out.stderr
    finally:
        _stop(router)


@pytest.mark.parametrize("far_end", ["dead", "foreign_ca", "plain_tcp"])
def test_status_timeout_is_honoured_whatever_the_far_end(keydir: Path, tmp_path: Path, far_end: str) -> None:
    """``status --timeout 1`` against nothing, a TLS router of another CA, and a plain TCP listener
    behind a tls/ endpoint: one line and a non-zero exit, within 2 x 1 s + 1 s of its own start
    (the bound here, 20 s, leaves room for the interpreter's start on a loaded machine; before, the
    first took 30 s and the second was still running at 20 s)."""
    router = None
    port = free_port(socket.SOCK_STREAM)
    if far_end == "foreign_ca":
        other = tmp_path / "other"
        init_keys(other)
        router, ep = _router("--keys", str(other))
    elif far_end == "plain_tcp":
        router, ep = _router()
    else:
        ep = f"tls/127.0.0.1:{port}"
    ep = ep.replace("tcp/", "tls/")
    try:
        out = subprocess.run([*PY, "status", "--connect", ep, "--timeout", "1", "--keys", str(keydir)], env=ENV,
                             capture_output=True, timeout=20)  # fmt: skip
        lines = out.stderr.decode().strip().splitlines()
        assert out.returncode in (1, 2) and len(lines) == 1 and "Traceback" not in lines[0], lines
    finally:
        if router is not None:
            _stop(router)
