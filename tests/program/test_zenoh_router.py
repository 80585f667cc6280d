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

from guard.ai.session import open_session, zenoh_config
from guard.ai.zenoh_link import AiLink
from guard.trust.keys import KeyDir, init_keys
from guard.trust.zenoh_tls import access_control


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
    p = subprocess.Popen([*PY, "router", "--listen", ep, *extra], env=ENV, stdout=subprocess.PIPE,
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
    init_keys(d)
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
    """Guard, AI and observer each only connect to a TLS router; the ACL holds end to end."""
    keys = KeyDir.load(keydir)
    router, ep = _router("--keys", str(keydir))
    sessions: list[zenoh.Session] = []
    link: AiLink | None = None
    try:
        link = AiLink.open("uav7", [], [ep], keys=keys)
        ai = open_session([], [ep], keys=keys, role="ai", namespace="safesec/uav7")
        obs = open_session([], [ep], keys=keys, role="observer", namespace="safesec/*")
        sessions += [ai, obs]
        ai_states, obs_states, decisions = _Box(), _Box(), _Box()
        subs = [ai.declare_subscriber("safesec/uav7/state", ai_states),
                obs.declare_subscriber("safesec/uav7/state", obs_states),
                obs.declare_subscriber("safesec/uav7/guard/decision", decisions)]  # fmt: skip
        token = ai.liveliness().declare_token("safesec/uav7/ai/alive")
        ai_pub = ai.declare_publisher("safesec/uav7/ai/setpoint")
        obs_pub = obs.declare_publisher("safesec/uav7/ai/setpoint")
        end = time.monotonic() + 10
        while not link.ready and time.monotonic() < end:
            time.sleep(0.05)
        assert link.ready, "the guard never saw the AI through the router"
        link.set_status({"mode": "engaged", "step": 3, "vehicle_id": "uav7"})
        got: list[Any] = []
        for k in range(5):
            link.open_step(k)
            link.publish_state(k, 0.1 * k, [1.0, 0.0, 2.0, 0.0])
            assert ai_states.wait(lambda items, n=k: len(items) > n)
            obs_pub.put(json.dumps({"k": k, "accel": [9.0, 9.0]}))  # observer may not propose
            ai_pub.put(json.dumps({"k": k, "accel": [0.1, -0.1]}), source_info=zenoh.SourceInfo(ai_pub.id, k + 1))
            got.append(link.wait_setpoint(k, time.monotonic() + 5.0))
            link.publish_decision({"k": k, "verdict": "accepted"})
        assert [p.accel for p in got] == [(0.1, -0.1)] * 5
        assert all(p.source is not None and p.source.startswith("ai@") for p in got)
        assert decisions.wait(lambda items: len(items) == 5)
        replies = [r.ok for r in obs.get("safesec/*/guard/status", timeout=3.0) if r.ok is not None]
        assert [json.loads(r.payload.to_bytes())["step"] for r in replies] == [3]
        ai_replies = [r.ok for r in ai.get("safesec/*/guard/status", timeout=1.0) if r.ok is not None]
        assert ai_replies == []  # the AI may not query the guard's status
        assert obs_states.items == []  # the state (secret start) never reaches the observer
        token.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        if link is not None:
            link.close()
        for s in sessions:
            s.close()
        _stop(router)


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
            st.sim("--seed", str(i), *trust)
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
