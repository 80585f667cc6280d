"""The Foxglove scene (guard/foxglove_scene.py), its log channels (guard/recorder.py, the truth log),
the layout (guard/foxglove_layout.py) and the live server (guard/foxglove_live.py) driven in-process
with a raw foxglove.websocket.v1 client."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from support.foxglove_ws import SUBPROTOCOLS, FoxgloveClient
from support.jsonschema_lite import violations

from certificates import load_certificate
from certificates.errors import ConfigError
from guard.log.reader import read_log
from guard.log.recorder import McapRecorder, NullRecorder
from guard.view.layout import layout_json, shipped_layout
from guard.view.live import GUARD_CHANNELS, LiveRecorder, LiveServer, parse_endpoint
from guard.view.scene import (
    LOG_TOPIC,
    PATH_TOPIC,
    SCENE_TOPIC,
    SCENE_TOPICS,
    TF_TOPIC,
    WITNESS_PATH_TOPIC,
    SceneBuilder,
    projected_ellipse,
)
from guard.view.schema import foxglove_jsonschema

CERT = load_certificate("quadrotor_2d")
CERT3 = load_certificate("quadrotor_3d")


def _records(cert: Any, n: int) -> list[dict[str, Any]]:
    """Step-like records walking from the centre of X0's first box (no dynamics needed here)."""
    x0 = np.asarray(cert.initial_set[0].center(), dtype=float)
    out = []
    for k in range(n):
        x = x0 + 0.1 * k * np.eye(cert.n)[0]
        out.append(
            {"k": k, "t": 0.1 * k, "x": x.tolist(), "xhat": (x * 0.5).tolist(), "verdict": "accepted",
             "barrier": -0.5, "barrier_o": -0.4, "u_ai": None, "u": [0.0, 0.0], "uhat": [0.0, 0.0], "reason": "",
             "solve_us": 1.0}
        )  # fmt: skip
    return out


def _file_schemas(path: Path) -> dict[str, tuple[str, dict[str, Any]]]:
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    out = {}
    for ch in summary.channels.values():
        s = summary.schemas[ch.schema_id]
        assert (s.encoding, ch.message_encoding) == ("jsonschema", "json")
        out[ch.topic] = (s.name, json.loads(s.data))
    return out


def _validate_all(path: Path) -> dict[str, int]:
    """Every message of the file validates against its channel's schema; counts per topic."""
    got = read_log(path)
    assert got.complete, got.damage
    schemas = _file_schemas(path)
    counts: dict[str, int] = {}
    for rec in got.records:
        bad = violations(schemas[rec.topic][1], rec.message)
        assert not bad, (rec.topic, bad[:3])
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
    return counts


# --------------------------------------------------------------------------- the validator and schemas


def test_the_validator_rejects_what_foxglove_would() -> None:
    log = foxglove_jsonschema("foxglove.Log")
    ok = {"timestamp": {"sec": 1, "nsec": 2}, "level": 2, "message": "m", "name": "n", "file": "", "line": 0}
    assert violations(log, ok) == []
    assert violations(log, {**ok, "level": 9})  # not one of the enum's constants
    assert violations(log, {**ok, "timestamp": {"sec": 1, "nsec": 10**9}})
    assert violations(log, {k: v for k, v in ok.items() if k != "message"})
    assert violations(log, {**ok, "line": "3"})


@pytest.mark.parametrize("name", sorted(set(SCENE_TOPICS.values())))
def test_schemas_are_the_sdks_well_known_ones(name: str) -> None:
    import foxglove.messages as fm

    s = foxglove_jsonschema(name)
    assert s["title"] == name and s["type"] == "object"
    # every field the SDK's Python class takes as a keyword is a property of the jsonschema
    cls = getattr(fm, name.removeprefix("foxglove."))
    sig = (cls.__doc__ or "") + (cls.__text_signature__ or "")
    for prop in s["properties"]:
        assert f":param {prop}:" in sig, (name, prop)


def test_scene_types_nest_as_foxglove_defines_them() -> None:
    ent = foxglove_jsonschema("foxglove.SceneUpdate")["properties"]["entities"]["items"]
    assert ent["title"] == "foxglove.SceneEntity"
    assert ent["properties"]["timestamp"]["title"] == "time"
    assert ent["properties"]["lifetime"]["title"] == "duration"
    line = ent["properties"]["lines"]["items"]
    assert [c["title"] for c in line["properties"]["type"]["oneOf"]] == ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]
    tf = foxglove_jsonschema("foxglove.FrameTransform")
    assert set(tf["required"]) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}


# --------------------------------------------------------------------------- geometry and builders


@pytest.mark.parametrize("cert", [CERT, CERT3], ids=lambda c: c.name)
def test_the_safe_set_shadow_is_the_projection_of_S(cert: Any) -> None:
    sb = SceneBuilder(cert)
    ring = np.array(projected_ellipse(cert.Q, cert.c1, sb.idx))
    J = sb.idx[:2]
    M = np.linalg.inv(np.linalg.inv(cert.Q)[np.ix_(J, J)])
    assert np.allclose(np.einsum("ij,jk,ik->i", ring, M, ring), cert.c1)
    # the boundary points are attained: the maximiser of x'Qx = c1 projecting on each one is in S
    rng = np.random.default_rng(0)
    L = np.linalg.cholesky(np.linalg.inv(cert.Q))
    for _ in range(200):
        d = rng.normal(size=cert.n)
        x = L @ d / np.linalg.norm(d) * math.sqrt(cert.c1) * rng.uniform()
        p = x[J]
        assert p @ M @ p <= cert.c1 * (1 + 1e-9)


def test_static_scene_has_fence_safe_set_and_secret_region() -> None:
    msgs = SceneBuilder(CERT).static(0.0)
    (tf_topic, tf), (scene_topic, scene) = msgs
    assert (tf_topic, tf["parent_frame_id"], tf["child_frame_id"]) == (TF_TOPIC, "world", "ned")
    q = tf["rotation"]
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    assert np.allclose(R, [[0, 1, 0], [1, 0, 0], [0, 0, -1]])  # ned -> ENU: n -> y, e -> x, d -> -z
    ents = {e["id"]: e for e in scene["entities"]}
    assert scene_topic == SCENE_TOPIC and set(ents) == {"fence", "safe_set", "secret"}
    fence = [(p["x"], p["y"]) for p in ents["fence"]["lines"][0]["points"]]
    limits = 1.0 / np.abs(CERT.H).max(axis=0)  # |p_n|, |p_e| <= 100 from H
    assert max(abs(a) for a, _ in fence) == pytest.approx(limits[0])
    assert max(abs(b) for _, b in fence) == pytest.approx(limits[2])
    cube = ents["secret"]["cubes"][0]
    s = CERT.secret_set
    assert cube["pose"]["position"]["x"] == pytest.approx((s.lower[0] + s.upper[0]) / 2)
    assert cube["size"]["y"] == pytest.approx(s.upper[2] - s.lower[2])
    for topic, msg in msgs:
        assert violations(foxglove_jsonschema(SCENE_TOPICS[topic]), msg) == []


def test_step_scene_vehicle_witness_and_delta_disc() -> None:
    sb = SceneBuilder(CERT, path_every=1)
    recs = _records(CERT, 5)
    for rec in recs:
        msgs = sb.step(rec)
        for topic, msg in msgs:
            assert violations(foxglove_jsonschema(SCENE_TOPICS[topic]), msg) == []
    by = dict(msgs)
    ents = {e["id"]: e for e in by[SCENE_TOPIC]["entities"]}
    disc = ents["witness"]["cylinders"][0]
    assert disc["size"]["x"] == pytest.approx(2 * CERT.delta)
    assert disc["pose"]["position"]["x"] == pytest.approx(recs[-1]["xhat"][0])
    assert disc["pose"]["position"]["y"] == pytest.approx(recs[-1]["xhat"][2])
    assert by[TF_TOPIC]["translation"]["x"] == pytest.approx(recs[-1]["x"][0])
    assert len(by[PATH_TOPIC]["poses"]) == len(by[WITNESS_PATH_TOPIC]["poses"]) == len(recs)


@pytest.mark.parametrize(
    "rec",
    [{}, {"t": 0.0}, {"t": 0.0, "x": [float("nan")] * 4}, {"t": "x", "x": [0.0] * 4}, {"t": 0.0, "x": [0.0] * 3},
     {"t": 0.0, "x": "abc"}],
)  # fmt: skip
def test_a_record_it_cannot_draw_yields_nothing(rec: dict[str, Any]) -> None:
    assert SceneBuilder(CERT).step(rec) == []


def test_events_become_foxglove_logs() -> None:
    sb = SceneBuilder(CERT)
    [(topic, msg)] = sb.event({"t": 1.25, "level": "warn", "text": "stale"})
    assert topic == LOG_TOPIC and msg["level"] == 3 and msg["message"] == "stale"
    assert msg["timestamp"] == {"sec": 1, "nsec": 250_000_000}
    assert sb.event({"level": "info"}) == []


# --------------------------------------------------------------------------- logs


def test_guard_log_carries_the_scene_and_every_message_validates(tmp_path: Path) -> None:
    path = tmp_path / "g.mcap"
    rec = McapRecorder(str(path), "test", scene=SceneBuilder(CERT, path_every=2))
    rec.write("/guard/config", {"certificate": {}, "sha256": "", "version": "t", "options": {}})
    steps = _records(CERT, 10)
    for s in steps:
        rec.write("/guard/step", s)
    rec.write("/guard/event", {"t": 1.0, "level": "info", "text": "done"})
    rec.close()
    counts = _validate_all(path)
    assert counts[SCENE_TOPIC] == 1 + len(steps) and counts[LOG_TOPIC] == 1
    assert counts[PATH_TOPIC] == len(steps) // 2 and counts["/guard/step"] == len(steps)
    assert {n for n, _ in _file_schemas(path).values()} >= set(SCENE_TOPICS.values())


def test_truth_log_carries_the_scene_at_the_certificates_period(tmp_path: Path) -> None:
    from sim.vehicle.core import CoreConfig, VehicleCore
    from sim.vehicle.dynamics import PhysicsState
    from sim.vehicle.truth import TruthRecorder

    path = tmp_path / "t.mcap"
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(-0.2, 0.0, 0.0, 0.0), z=-5.0, on_ground=False)))
    truth = TruthRecorder(path, CERT, scene_every=10)
    for _ in range(50):
        truth.record(core)
        core.step()
    truth.close()
    counts = _validate_all(path)
    assert counts["/sim/truth"] == 50 and counts[SCENE_TOPIC] == 1 + 5 and counts[TF_TOPIC] == 1 + 5
    tfs = [r.message for r in read_log(path).records if r.topic == TF_TOPIC]
    tfs = [tf for tf in tfs if tf["child_frame_id"] == "vehicle"]
    assert all(tf["translation"]["z"] == pytest.approx(-5.0, abs=0.5) for tf in tfs)  # true altitude, NED


# --------------------------------------------------------------------------- layout


def test_shipped_layout_is_the_built_one_and_names_our_channels() -> None:
    assert shipped_layout() == layout_json()
    text = shipped_layout()
    layout = json.loads(text)
    assert layout["version"] == 1
    for topic in (SCENE_TOPIC, PATH_TOPIC, "/guard/step.barrier", "/guard/step.barrier_o", "/guard/step.verdict",
                  LOG_TOPIC):  # fmt: skip
        assert topic in text
    panels = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            if node.get("type") == "panel":
                panels.append(node["panelType"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(layout["content"])
    assert {"ThreeDee", "Plot", "Indicator", "StateTransitions", "RosOut"} & set(panels) >= {"ThreeDee", "Plot"}


# --------------------------------------------------------------------------- live


@pytest.mark.parametrize("text", ["0.0.0.0:9", "192.168.1.2:9", "localhost:9", "[::]:9"])
def test_binding_beyond_loopback_needs_the_flag(text: str) -> None:
    with pytest.raises(ConfigError, match="--foxglove-allow-remote"):
        parse_endpoint(text)
    assert parse_endpoint(text, allow_remote=True)[1] == 9


@pytest.mark.parametrize("text", ["9", ":9", "127.0.0.1:", "127.0.0.1:x", "127.0.0.1:70000", "127.0.0.1:0"])
def test_malformed_endpoints_are_one_line_errors(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_endpoint(text)


def test_guard_cli_refuses_a_remote_bind_before_opening_anything(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "sim", "guard", "--insecure", "--vehicle", "udpin:127.0.0.1:9", "--foxglove",
         "0.0.0.0:9", "--heartbeat-timeout", "30"],
        capture_output=True, text=True, timeout=60, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert "--foxglove-allow-remote" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_live_server_advertises_the_channels_and_streams_the_scene(tmp_path: Path) -> None:
    server = LiveServer("127.0.0.1", 0, name="safesec-test")
    live = LiveRecorder(NullRecorder(), server, CERT)
    client = FoxgloveClient("127.0.0.1", server.port)
    try:
        assert client.protocol in SUBPROTOCOLS
        # the client subscribes first, then the guard records (a live flight starting)
        first = client.next()
        assert isinstance(first, dict) and first["op"] == "serverInfo"
        adv = client.next()
        assert isinstance(adv, dict) and adv["op"] == "advertise"
        topics = {c["topic"]: c for c in adv["channels"]}
        assert set(topics) == set(GUARD_CHANNELS) | set(SCENE_TOPICS)
        for topic, name in SCENE_TOPICS.items():
            c = topics[topic]
            assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("json", name, "jsonschema")
            assert json.loads(c["schema"]) == foxglove_jsonschema(name)
        client.send_json({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                for c in adv["channels"]]})  # fmt: skip
        time.sleep(0.5)  # the subscription reaches the server before anything is logged
        live.write("/guard/config", {"certificate": {}, "sha256": "", "version": "t", "options": {}})
        for s in _records(CERT, 25):
            live.write("/guard/step", s)
        live.write("/guard/event", {"t": 3.0, "level": "error", "text": "boom"})
        by_id = {c["id"]: c["topic"] for c in adv["channels"]}
        got: dict[str, list[Any]] = {}
        end = time.monotonic() + 20
        while time.monotonic() < end and (len(got.get("/guard/step", [])) < 25 or LOG_TOPIC not in got):
            m = client.next()
            if isinstance(m, tuple):
                got.setdefault(by_id[m[0]], []).append(json.loads(m[2]))
        assert [s["k"] for s in got["/guard/step"]] == list(range(25))
        assert got[LOG_TOPIC][0]["message"] == "boom" and got["/guard/event"][0]["text"] == "boom"
        for topic, msgs in got.items():
            schema = GUARD_CHANNELS[topic][1] if topic in GUARD_CHANNELS else foxglove_jsonschema(SCENE_TOPICS[topic])
            for msg in msgs:
                assert violations(schema, msg) == [], topic
        ids = {e["id"] for msg in got[SCENE_TOPIC] for e in msg["entities"]}
        assert ids >= {"fence", "safe_set", "secret", "vehicle", "witness"}
    finally:
        client.close()
        live.close()
    assert live.dropped == 0 and live.errors == 0


def test_a_port_in_use_is_a_one_line_config_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(ConfigError, match="cannot serve"):
            LiveServer("127.0.0.1", s.getsockname()[1])


def test_an_unpublishable_record_is_counted_and_publishing_goes_on() -> None:
    server = LiveServer("127.0.0.1", 0)
    live = LiveRecorder(NullRecorder(), server, CERT)
    try:
        live.write("/guard/step", {"k": 0, "t": 0.0, "x": [0.0] * 4, "bad": object()})  # not JSON
        live.write("/guard/step", {**_records(CERT, 1)[0], "barrier": float("nan")})  # NaN: null, published
    finally:
        live.close()
    assert (live.errors, live.published) == (1, 1)
