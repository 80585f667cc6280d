"""One vehicle's AI identity against another vehicle, through a real ``safesec router`` process (with
its ACL, and with its ACL switched off: end-to-end protection alone), the victim's sim, guard and
agent real processes with the fleet's keys (``keys init --vehicles uav1,uav2``).

The attacker holds ``ai-uav1`` (certificate, key, its end-to-end keys) and opens its own session with
no ACL: it subscribes to everything of uav2, pretends to be uav2's AI (liveliness token) and answers
every state it sees with a plain setpoint and with one signed by its own key for uav2's session.
Counted: states it received and could read (0), its setpoints uav2's guard used (0, from the log's
``ai_source``), numbers in the public decision reasons (0).
"""

from __future__ import annotations

import base64
import json
import os
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support.stack import ENV, PY, Stack, free_port, guard_log

from guard.ai.session import open_session, zenoh_config
from guard.trust.e2e import AiEnd
from guard.trust.keys import KeyDir, init_keys

NO_ACL = str(Path(__file__).with_name("no_acl.json5"))
FORGED = [2.0, 2.0]  # the corner of U: what an attacker would fly


class _Attacker:
    """ai-uav1 against uav2: reads what it gets, answers every state twice."""

    def __init__(self, keys: KeyDir, ep: str) -> None:
        self.session = zenoh.open(zenoh_config([], [ep], keys=keys, role="ai", namespace="safesec/uav1",
                                               user_config=NO_ACL))  # fmt: skip
        self.end = AiEnd(keys, "safesec/uav2")  # its own keys, told the victim's namespace
        _, self._sign = keys.e2e_own("ai")
        self.states = 0
        self.readable = 0
        self.sent = 0
        self._lock = threading.Lock()
        self.pub = self.session.declare_publisher("safesec/uav2/ai/setpoint")
        self.subs = [self.session.declare_subscriber("safesec/uav2/state", self._on_state),
                     self.session.declare_subscriber("safesec/uav2/**", lambda _s: None)]  # fmt: skip
        self.token = self.session.liveliness().declare_token("safesec/uav2/ai/alive")

    def _on_state(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            self.states += 1
            try:
                msg = json.loads(data)
                k = int(msg["k"])
            except (ValueError, KeyError, TypeError):
                return
            if "x" in msg:
                self.readable += 1  # a plain state
            try:
                self.end.open_state(data)
                self.readable += 1
            except ValueError:
                pass
            plain = json.dumps({"k": k, "accel": FORGED}).encode()
            self.pub.put(plain)
            env = msg.get("e2e") if isinstance(msg.get("e2e"), dict) else {}
            sid = base64.b64decode(env.get("sid", "")) if isinstance(env.get("sid"), str) else b""
            nonce = os.urandom(12)
            signed = b"safesec setpoint|safesec/uav2|" + sid + f"|{k}|".encode() + nonce + plain
            forged = {"v": 1, "sid": env.get("sid"), "n": base64.b64encode(nonce).decode(),
                      "c": base64.b64encode(plain).decode(),
                      "sig": base64.b64encode(self._sign.sign(signed)).decode()}  # fmt: skip
            self.pub.put(json.dumps({"k": k, "e2e": forged}))
            self.sent += 2

    def close(self) -> None:
        self.token.undeclare()
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _router(keys: Path, *extra: str) -> tuple[subprocess.Popen[bytes], str]:
    ep = f"tls/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    p = subprocess.Popen([*PY, "router", "--listen", ep, "--keys", str(keys), *extra], env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    assert p.stdout is not None
    line = p.stdout.readline().decode()
    assert "listening" in line, p.stderr.read().decode() if p.stderr else line
    return p, ep


def _drops(events: list[dict[str, Any]]) -> str:
    return next(e["text"] for e in events if str(e.get("text", "")).startswith("stopping"))


@pytest.mark.parametrize("router_acl", [True, False], ids=["router_acl", "router_acl_off"])
def test_another_vehicles_ai_reads_no_state_and_steers_nothing(tmp_path: Path, router_acl: bool) -> None:
    keys = tmp_path / "fleet"
    init_keys(keys, vehicles=["uav1", "uav2"])
    router, ep = _router(keys, *([] if router_acl else ["--zenoh-config", NO_ACL]))
    stack = Stack(tmp_path / "uav2")
    stack.tmp.mkdir()
    stack.zenoh = ep
    attacker: _Attacker | None = None
    observer: zenoh.Session | None = None
    reasons: list[str] = []
    try:
        attacker = _Attacker(KeyDir.load(keys, ("ai",), vehicle="uav1"), ep)
        observer = open_session([], [ep], keys=KeyDir.load(keys, ("observer",)), role="observer",
                                namespace="safesec/*")  # fmt: skip
        lock = threading.Lock()

        def on_decision(sample: zenoh.Sample) -> None:
            with lock:
                reasons.append(str(json.loads(sample.payload.to_bytes()).get("reason")))

        dsub = observer.declare_subscriber("safesec/uav2/guard/decision", on_decision)
        trust = ["--keys", str(keys), "--vehicle-id", "uav2"]
        stack.sim("--seed", "2", "--initial-set", "secret", *trust)
        stack.agent("tracker", *trust)
        args = stack.guard_args("--max-steps", "120", *trust)
        args[args.index("--zenoh-listen")] = "--zenoh-connect"
        code, err = _run(stack, args)
        assert code == 0, err[-2000:]
        time.sleep(0.5)  # the last decisions in flight
        dsub.undeclare()
        config, steps, events = guard_log(stack.log)
        assert len(steps) == 120 and config["options"]["vehicle_id"] == "uav2"
        used = [s for s in steps if s["ai"] == "ok"]
        assert len(used) >= 110  # the real AI flew it (the control)
        assert {s["ai_source"] for s in used} == {"ai-uav2"}  # 0 foreign setpoints used
        assert all(s["u_ai"] != FORGED for s in steps)
        assert attacker.readable == 0  # 0 foreign states read
        if router_acl:
            assert attacker.states == 0  # the router gave it none at all
        else:
            assert attacker.states > 50 and attacker.sent > 100  # no ACL: it got the ciphertext and answered
            drops = _drops(events)  # ... and each of its answers was a counted rejection
            assert "'unsigned'" in drops and "'bad_signature'" in drops, drops
        with lock:
            assert len(reasons) > 100
            assert not [r for r in reasons if any(c.isdigit() for c in r)]  # 0 numbers in public reasons
    finally:
        if attacker is not None:
            attacker.close()
        if observer is not None:
            observer.close()
        stack.close()
        router.terminate()
        router.wait(10)


def _run(stack: Stack, args: list[str]) -> tuple[int, str]:
    p = stack._start(*args)
    _, err = p.communicate(timeout=240)
    return p.returncode, err.decode(errors="replace")
