"""The end-to-end layer between a vehicle's guard and its AI (guard.trust.e2e), in process."""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path

import pytest

from certificates.errors import ConfigError
from guard.trust.e2e import AiEnd, GuardEnd
from guard.trust.keys import KeyDir, init_keys


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("fleet")
    init_keys(d, vehicles=["uav1", "uav2"])
    return d


def _ends(d: Path, vid: str) -> tuple[GuardEnd, AiEnd]:
    ns = f"safesec/{vid}"
    return GuardEnd(KeyDir.load(d, ("guard",), vehicle=vid), ns), AiEnd(KeyDir.load(d, ("ai",), vehicle=vid), ns)


def _answer(ai: AiEnd, k: int, accel: list[float]) -> bytes:
    return ai.seal_setpoint(k, json.dumps({"k": k, "accel": accel}).encode())


def test_round_trip_and_the_wire_carries_no_state(fleet: Path) -> None:
    g, a = _ends(fleet, "uav1")
    x = [1.2345678, -2.5, 0.125, 3.0]
    wire = g.seal_state(0, 0.0, x)
    assert b"1.2345678" not in wire and "x" not in json.loads(wire)
    assert json.loads(wire)["k"] == 0  # k only, in the clear
    assert a.open_state(wire) == {"k": 0, "t": 0.0, "x": x}
    opened = g.open_setpoint(_answer(a, 0, [0.5, -0.25]))
    assert opened.reason == "ok" and opened.k == 0
    assert json.loads(opened.inner or b"") == {"k": 0, "accel": [0.5, -0.25]}
    assert g.ai_cn == "ai-uav1"


def test_another_vehicles_ai_reads_nothing_and_steers_nothing(fleet: Path) -> None:
    g1, a1 = _ends(fleet, "uav1")
    g2, a2 = _ends(fleet, "uav2")
    wire2 = g2.seal_state(0, 0.0, [9.0, 9.0, 9.0, 9.0])
    with pytest.raises(ValueError):
        a1.open_state(wire2)  # uav1's AI: not from its guard, and not its key
    # uav1's AI, even told uav2's namespace, holds no key that opens it
    stray = AiEnd(KeyDir.load(fleet, ("ai",), vehicle="uav1"), "safesec/uav2")
    with pytest.raises(ValueError):
        stray.open_state(wire2)
    a2.open_state(wire2)
    a1.open_state(g1.seal_state(0, 0.0, [0.0, 0.0, 0.0, 0.0]))
    # uav1's AI answers uav2's step with its own signature: refused by uav2's guard
    forged = json.loads(_answer(a1, 0, [1.0, 1.0]))
    forged["e2e"]["sid"] = base64.b64encode(g2.sid).decode()
    assert g2.open_setpoint(json.dumps(forged).encode()).reason == "bad_signature"
    assert g2.open_setpoint(_answer(a1, 0, [1.0, 1.0])).reason == "wrong_session"
    assert g2.open_setpoint(_answer(a2, 0, [1.0, 1.0])).reason == "ok"


def test_tampering_replay_and_plain_json_fail_closed(fleet: Path) -> None:
    g, a = _ends(fleet, "uav1")
    a.open_state(g.seal_state(5, 0.5, [0.0, 0.0, 0.0, 0.0]))
    good = json.loads(_answer(a, 5, [0.1, 0.1]))
    moved = dict(good, k=6)  # replayed into another step: the signature binds k
    assert g.open_setpoint(json.dumps(moved).encode()).reason == "bad_signature"
    ct = bytearray(base64.b64decode(good["e2e"]["c"]))
    ct[0] ^= 1
    flipped = {"k": 5, "e2e": dict(good["e2e"], c=base64.b64encode(bytes(ct)).decode())}
    assert g.open_setpoint(json.dumps(flipped).encode()).reason == "bad_signature"
    assert g.open_setpoint(b'{"k": 5, "accel": [0.1, 0.1]}').reason == "unsigned"
    assert g.open_setpoint(b"\xff").reason == "not_json"
    assert g.open_setpoint(b'{"k": 5, "e2e": {"v": 1, "sid": 3}}').reason == "bad_signature"
    # a new guard run is a new session: yesterday's setpoints are refused
    g_new = GuardEnd(KeyDir.load(fleet, ("guard",), vehicle="uav1"), "safesec/uav1")
    assert g_new.open_setpoint(json.dumps(good).encode()).reason == "wrong_session"
    assert g_new.sid != g.sid


def test_ai_refuses_a_state_sealed_by_anyone_but_its_guard(fleet: Path, tmp_path: Path) -> None:
    """Someone with the AI's public key alone (any router) cannot feed it states."""
    other = tmp_path / "other"
    init_keys(other, vehicles=["uav1"])
    # a guard of another deployment: its hello is signed by a key uav1's AI does not trust
    mixed = tmp_path / "mixed"
    shutil.copytree(other, mixed)
    for name in ("ca.pem", "ai-uav1.pem"):
        shutil.copy(fleet / name, mixed / name)
    evil = GuardEnd(KeyDir.load(mixed, ("guard",), vehicle="uav1"), "safesec/uav1")
    _, a = _ends(fleet, "uav1")
    with pytest.raises(ValueError, match="not from this vehicle's guard"):
        a.open_state(evil.seal_state(0, 0.0, [0.0, 0.0, 0.0, 0.0]))


def test_missing_peer_certificate_is_one_line(fleet: Path, tmp_path: Path) -> None:
    d = tmp_path / "guardhost"
    d.mkdir(mode=0o700)
    for name in ("ca.pem", "fleet.json", "guard-uav1.pem", "guard-uav1.key", "mavlink-uav1.key"):
        shutil.copy(fleet / name, d / name)
    kd = KeyDir.load(d, ("guard",), vehicle="uav1")
    with pytest.raises(ConfigError, match=r"ai-uav1\.pem") as err:
        GuardEnd(kd, "safesec/uav1")
    assert "\n" not in str(err.value)
