"""The Foxglove scene of a three-axis certificate (n = 6): true positions z_NED = z_ref + p_d, the
safe box as a 3-D wireframe (the altitude band), S's shadow as an ellipsoid, the secret region as
a box, the delta ball around the witness; in the guard's log, the truth log and live. Every message
validates against Foxglove's own jsonschemas (derived from foxglove-sdk's descriptors).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.foxglove_ws import FoxgloveClient
from support.jsonschema_lite import violations

from certificates import load_certificate
from guard.log.reader import read_log
from guard.log.recorder import NullRecorder
from guard.view.live import LiveRecorder, LiveServer
from guard.view.scene import SCENE_TOPIC, SCENE_TOPICS, TF_TOPIC, SceneBuilder, box_edges, projected_ellipsoid
from guard.view.schema import foxglove_jsonschema

CERT3 = load_certificate("quadrotor_3d")
CERT2 = load_certificate("quadrotor_2d")


def _valid(msgs: list[tuple[str, dict[str, Any]]]) -> None:
    for topic, msg in msgs:
        assert violations(foxglove_jsonschema(SCENE_TOPICS[topic]), msg) == [], topic


def _rot(q: dict[str, float]) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def _rec(k: int, x: list[float], xhat: list[float]) -> dict[str, Any]:
    return {"k": k, "t": 0.1 * k, "x": x, "xhat": xhat, "verdict": "accepted", "u": [0.0] * 3, "uhat": [0.0] * 3}


@pytest.mark.parametrize("ref", [10.0, 3.5])
def test_static_3d_scene_fence_box_ellipsoid_and_secret_box(ref: float) -> None:
    msgs = SceneBuilder(CERT3, reference_alt=ref).static(0.0)
    _valid(msgs)
    ents = {e["id"]: e for e in dict(msgs)[SCENE_TOPIC]["entities"]}
    fence = ents["fence"]["lines"][0]
    assert fence["type"] == 2 and len(fence["points"]) == 24  # LINE_LIST, the 12 edges of a box
    pts = np.array([[p["x"], p["y"], p["z"]] for p in fence["points"]])
    limits = 1.0 / np.abs(CERT3.H).max(axis=0)  # |p_n|, |p_e| <= 100, |p_d| <= 8 from H
    assert np.allclose(pts.max(axis=0), [limits[0], limits[2], -ref + limits[4]])
    assert np.allclose(pts.min(axis=0), [-limits[0], -limits[2], -ref - limits[4]])
    ell = ents["safe_set"]["spheres"][0]
    R = _rot(ell["pose"]["orientation"])
    d = np.array([ell["size"][a] for a in "xyz"]) / 2.0
    J = [0, 2, 4]
    M = np.linalg.inv(np.linalg.inv(CERT3.Q)[np.ix_(J, J)])
    for i in range(3):  # each semi-axis endpoint lies on the boundary of S's shadow
        p = R[:, i] * d[i]
        assert p @ M @ p == pytest.approx(CERT3.c1, rel=1e-9)
    assert ell["pose"]["position"]["z"] == pytest.approx(-ref)
    cube = ents["secret"]["cubes"][0]
    s = CERT3.secret_set
    assert cube["pose"]["position"]["z"] == pytest.approx(-ref + (s.lower[4] + s.upper[4]) / 2)
    assert cube["size"]["z"] == pytest.approx(s.upper[4] - s.lower[4])
    assert cube["size"]["y"] == pytest.approx(s.upper[2] - s.lower[2])


def test_box_edges_and_ellipsoid_geometry() -> None:
    e = np.array(box_edges([0, 0, 0], [1, 2, 3])).reshape(12, 2, 3)
    assert sorted(np.round(np.linalg.norm(e[:, 0] - e[:, 1], axis=1), 9).tolist()) == [1] * 4 + [2] * 4 + [3] * 4
    diam, R = projected_ellipsoid(np.diag([4.0, 1.0, 1.0, 1.0, 0.25, 1.0]), 1.0, [0, 2, 4])
    assert sorted(diam) == pytest.approx([1.0, 2.0, 4.0]) and np.linalg.det(R) == pytest.approx(1.0)


def test_step_3d_vehicle_at_true_altitude_and_the_delta_ball() -> None:
    sb = SceneBuilder(CERT3, path_every=1)
    x = [1.0, 0.5, -2.0, 0.1, 0.7, -0.2]
    xh = [0.5, 0.0, -1.5, 0.0, -0.4, 0.0]
    msgs = sb.step(_rec(3, x, xh))
    _valid(msgs)
    by = dict(msgs)
    assert [by[TF_TOPIC]["translation"][a] for a in "xyz"] == pytest.approx([1.0, -2.0, -10.0 + 0.7])
    wit = next(e for e in by[SCENE_TOPIC]["entities"] if e["id"] == "witness")
    ball = wit["spheres"][1]
    assert [ball["size"][a] for a in "xyz"] == pytest.approx([2 * CERT3.delta] * 3)
    assert [ball["pose"]["position"][a] for a in "xyz"] == pytest.approx([0.5, -1.5, -10.4])
    assert wit["cylinders"] == []  # the planar disc is for 2-D only


def test_the_config_records_reference_altitude_moves_the_scene() -> None:
    sb = SceneBuilder(CERT3)
    msgs = sb.messages_for("/guard/config", {"certificate": {}, "options": {"reference_altitude_m": 25.0}})
    ents = {e["id"]: e for e in dict(msgs)[SCENE_TOPIC]["entities"]}
    assert ents["safe_set"]["spheres"][0]["pose"]["position"]["z"] == pytest.approx(-25.0)
    by = dict(sb.step(_rec(0, [0.0] * 6, [0.0] * 6)))
    assert by[TF_TOPIC]["translation"]["z"] == pytest.approx(-25.0)
    # a malformed value is ignored (the scene keeps drawing; audit reports the log's error)
    assert sb.messages_for("/guard/config", {"reference_altitude_m": "high"}) != []
    assert sb.reference_alt == 25.0


@pytest.mark.parametrize("rec", [{"t": 0.0, "x": [0.0] * 4}, {"t": 0.0, "x": [0.0] * 5},
                                 {"t": 0.0, "x": [math.nan] * 6}, {"t": None, "x": [0.0] * 6}])
def test_a_3d_record_it_cannot_draw_yields_nothing(rec: dict[str, Any]) -> None:
    assert SceneBuilder(CERT3).step(rec) == []


def test_the_2d_scene_is_unchanged_by_the_3d_one() -> None:
    """The planar certificate keeps its ring fence at z = 0, disc and no ellipsoid."""
    sb = SceneBuilder(CERT2)
    ents = {e["id"]: e for e in dict(sb.static(0.0))[SCENE_TOPIC]["entities"]}
    assert ents["fence"]["lines"][0]["type"] == 0 and len(ents["fence"]["lines"][0]["points"]) == 5
    assert ents["safe_set"]["spheres"] == [] and all(p["z"] == 0.0 for p in ents["fence"]["lines"][0]["points"])
    by = dict(sb.step({"t": 0.0, "x": [1.0, 0, 2.0, 0], "xhat": [0.5, 0, 0.5, 0]}))
    wit = next(e for e in by[SCENE_TOPIC]["entities"] if e["id"] == "witness")
    assert len(wit["cylinders"]) == 1 and len(wit["spheres"]) == 1 and by[TF_TOPIC]["translation"]["z"] == 0.0


def test_the_3d_truth_log_scene_uses_the_true_altitude(tmp_path: Path) -> None:
    from sim.vehicle.core import CoreConfig, VehicleCore
    from sim.vehicle.dynamics import PhysicsState
    from sim.vehicle.truth import TruthRecorder

    path = tmp_path / "t.mcap"
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(-0.2, 0.0, 0.0, 0.0), z=-7.0, on_ground=False)))
    truth = TruthRecorder(path, CERT3, scene_every=10)
    for _ in range(50):
        truth.record(core)
        core.step()
    truth.close()
    got = read_log(path)
    assert got.complete
    for r in got.records:
        if r.topic in SCENE_TOPICS:
            assert violations(foxglove_jsonschema(SCENE_TOPICS[r.topic]), r.message) == [], r.topic
    tfs = [r.message for r in got.records if r.topic == TF_TOPIC and r.message["child_frame_id"] == "vehicle"]
    assert len(tfs) == 5 and all(tf["translation"]["z"] == pytest.approx(-7.0, abs=0.5) for tf in tfs)


def test_live_3d_scene_streams_and_validates() -> None:
    server = LiveServer("127.0.0.1", 0, name="safesec-test-3d")
    live = LiveRecorder(NullRecorder(), server, CERT3)
    client = FoxgloveClient("127.0.0.1", server.port)
    try:
        assert client.next()["op"] == "serverInfo"  # type: ignore[index]
        adv = client.next()
        assert isinstance(adv, dict) and adv["op"] == "advertise"
        client.send_json({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                for c in adv["channels"]]})  # fmt: skip
        time.sleep(0.5)
        live.write("/guard/config", {"certificate": {}, "sha256": "", "version": "t",
                                     "options": {"reference_altitude_m": 12.0}})
        for k in range(10):
            live.write("/guard/step", _rec(k, [0.1 * k, 0, 0, 0, 0.2, 0], [0.0] * 6))
        by_id = {c["id"]: c["topic"] for c in adv["channels"]}
        got: dict[str, list[Any]] = {}
        end = time.monotonic() + 20
        while time.monotonic() < end and len(got.get("/guard/step", [])) < 10:
            m = client.next()
            if isinstance(m, tuple):
                got.setdefault(by_id[m[0]], []).append(json.loads(m[2]))
        for topic in SCENE_TOPICS:
            for msg in got.get(topic, []):
                assert violations(foxglove_jsonschema(SCENE_TOPICS[topic]), msg) == [], topic
        tfs = [m for m in got[TF_TOPIC] if m["child_frame_id"] == "vehicle"]
        assert tfs and all(tf["translation"]["z"] == pytest.approx(-12.0 + 0.2) for tf in tfs)
        ids = {e["id"] for msg in got[SCENE_TOPIC] for e in msg["entities"]}
        assert ids >= {"fence", "safe_set", "secret", "vehicle", "witness"}
    finally:
        client.close()
        live.close()
    assert live.dropped == 0 and live.errors == 0


def test_the_shipped_layout_plots_the_altitude_about_the_reference() -> None:
    from guard.view.layout import layout_json, shipped_layout

    assert shipped_layout() == layout_json()
    text = shipped_layout()
    for path in ("/guard/step.x[0]", "/guard/step.x[2]", "/guard/step.x[4]", SCENE_TOPIC):
        assert path in text


def test_a_single_output_certificate_is_drawn_without_crashing() -> None:
    from certificates.format import with_changes

    cert = with_changes(CERT2, **{"model.C": [[1.0, 0.0, 0.0, 0.0]]})
    sb = SceneBuilder(cert)
    msgs = [*sb.static(0.0), *sb.step({"t": 0.1, "x": [1.0, 0.0, 2.0, 0.0], "xhat": [0.5, 0.0, 0.0, 0.0]})]
    _valid(msgs)
    assert dict(sb.step({"t": 0.2, "x": [1.0, 0.0, 2.0, 0.0]}))[TF_TOPIC]["translation"]["x"] == 1.0
