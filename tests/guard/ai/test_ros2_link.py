"""guard.ai.ros2_link: px4_msgs over rmw_zenoh as the AI link (``safesec guard --ai ros2``).

Three kinds of evidence: the pure codec against golden bytes and hashes made independently
(rosbags' CDR serializer and RIHS01 hash, zenoh-ros2-sdk's own RIHS01 implementation), the real
link on real zenoh against a raw-zenoh node, and the real link against zenoh-ros2-sdk (PyPI) as the
node in its own process. The independent tools run under ``SAFESEC_ROS2_PYTHON`` (default
/tmp/ros2venv/bin/python: a venv with ``pip install zenoh-ros2-sdk``, which brings rosbags); the
project's venv has neither, so those tests skip when that interpreter is missing.
"""

from __future__ import annotations

import json
import math
import os
import random
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from guard.ai.ros2_link import (
    ADMIN_SPACE,
    LOCAL_POSITION,
    MSG_DIR,
    PINNED_TYPE_HASHES,
    STATUS,
    TOPIC_LOCAL_POSITION,
    TOPIC_SETPOINT,
    TOPIC_STATUS,
    TRAJECTORY,
    CdrLayout,
    Ros2Link,
    attachment,
    dds_type,
    mangle,
    parse_attachment,
    parse_trajectory_setpoint,
    topic_key,
    type_hash,
)
from guard.ai.session import open_session

ROS2_PY = os.environ.get("SAFESEC_ROS2_PYTHON", sys.executable)  # the test extra installs zenoh-ros2-sdk
SDK_NODE = Path(__file__).resolve().parents[2] / "support" / "ros2_sdk_node.py"


def have_sdk() -> bool:
    if not Path(ROS2_PY).exists():
        return False
    probe = subprocess.run([ROS2_PY, "-c", "import zenoh_ros2_sdk, rosbags"], capture_output=True, cwd="/")
    return probe.returncode == 0


needs_sdk = pytest.mark.skipif(not have_sdk(), reason=f"no zenoh-ros2-sdk + rosbags at {ROS2_PY}")
NAN3 = [math.nan] * 3


def setpoint(acc: tuple[float, float, float], **over: list[float]) -> bytes:
    vals = {"timestamp": 7, "position": NAN3, "velocity": NAN3, "acceleration": list(acc), "jerk": NAN3}
    vals.update(over)
    return CdrLayout.of(TRAJECTORY).encode(vals)


# --------------------------------------------------------------------------- pure codec


def test_layouts_and_keys() -> None:
    assert CdrLayout.of(TRAJECTORY).size == 8 + 14 * 4
    assert [f[0] for f in CdrLayout.of(TRAJECTORY).fields] == [
        "timestamp", "position", "velocity", "acceleration", "jerk", "yaw", "yawspeed",
    ]  # fmt: skip
    assert dds_type(TRAJECTORY) == "px4_msgs::msg::dds_::TrajectorySetpoint_"
    assert topic_key(3, TOPIC_SETPOINT, TRAJECTORY, "RIHS01_ab") == (
        "3/fmu/in/trajectory_setpoint/px4_msgs::msg::dds_::TrajectorySetpoint_/RIHS01_ab"
    )
    assert mangle("/fmu/in/trajectory_setpoint") == "%fmu%in%trajectory_setpoint"
    for name in (TRAJECTORY, LOCAL_POSITION, STATUS):
        assert type_hash(name) == PINNED_TYPE_HASHES[name]
    gid = bytes(range(16))
    raw = attachment(5, 123, gid)
    assert len(raw) == 33 and raw[16] == 16 and parse_attachment(raw) == (5, 123, gid)
    assert parse_attachment(raw[:-1]) is None and parse_attachment(None) is None


def test_parse_trajectory_setpoint_reasons() -> None:
    ok = parse_trajectory_setpoint(setpoint((0.25, -0.5, math.nan)))
    assert ok.reason == "ok" and ok.accel == (0.25, -0.5)
    assert parse_trajectory_setpoint(setpoint((0.25, -0.5, 3.0))).reason == "ok"  # acc z ignored
    assert parse_trajectory_setpoint(setpoint((0.1, 0.1, 0), position=[0, 0, -5])).reason == "position_set"
    assert parse_trajectory_setpoint(setpoint((0.1, 0.1, 0), position=[math.nan, math.nan, -5])).reason == (
        "position_set"
    )
    assert parse_trajectory_setpoint(setpoint((0.1, 0.1, 0), velocity=[1, math.nan, math.nan])).reason == (
        "velocity_set"
    )
    assert parse_trajectory_setpoint(setpoint((math.nan, 0.1, 0))).reason == "non_finite"
    assert parse_trajectory_setpoint(setpoint((math.inf, 0.1, 0))).reason == "non_finite"
    good = setpoint((0.1, 0.1, 0))
    assert parse_trajectory_setpoint(good[:-1]).reason == "bad_length"
    assert parse_trajectory_setpoint(good + b"\0" * 4).reason == "bad_length"
    assert parse_trajectory_setpoint(b"\x00\x00" + good[2:]).reason == "bad_encapsulation"  # big-endian CDR
    assert parse_trajectory_setpoint(b"").reason == "bad_encapsulation"
    assert parse_trajectory_setpoint(b"\x00\x01\x00\x00" + b"\0" * 5000).reason == "oversized"


def test_parse_never_raises_on_random_bytes() -> None:
    rng = random.Random(12)
    good = setpoint((0.1, 0.2, 0))
    for _ in range(3000):
        n = rng.choice([0, 3, 4, 60, len(good), len(good) + 2, 200])
        blob = bytes(rng.getrandbits(8) for _ in range(n))
        if rng.random() < 0.5:
            blob = good[:4] + blob[4:]
        st = parse_trajectory_setpoint(blob)
        assert (st.accel is None) == (st.reason != "ok")
        if st.accel is not None:
            assert all(math.isfinite(v) for v in st.accel)


GOLDEN = r"""
import dataclasses, json, sys
import numpy as np
from pathlib import Path
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from zenoh_ros2_sdk.utils import compute_type_hash_from_msg
req = json.load(sys.stdin)
store = get_typestore(Stores.EMPTY)
out = {"rosbags": {}, "sdk": {}}
for name in req["types"]:
    text = Path(req["msg_dir"], name.rsplit("/", 1)[1] + ".msg").read_text()
    store.register(get_types_from_msg(text, name))
    out["rosbags"][name] = store.hash_rihs01(name)
    out["sdk"][name] = compute_type_hash_from_msg(name, text)
def build(name, vals):
    cls = store.types[name]
    kw = {}
    for fld in dataclasses.fields(cls):
        f = fld.name
        if f not in vals:  # a constant (rosbags keeps them as defaulted fields)
            continue
        v = vals[f]
        kw[f] = np.array(v, dtype=np.float32) if isinstance(v, list) else v
    return cls(**kw)
out["lp_bytes"] = bytes(store.serialize_cdr(build(req["lp_type"], req["lp"]), req["lp_type"])).hex()
out["sp_bytes"] = bytes(store.serialize_cdr(build(req["sp_type"], req["sp"]), req["sp_type"])).hex()
m = store.deserialize_cdr(bytes.fromhex(req["vs_bytes"]), req["vs_type"])
out["vs"] = {k: (v.item() if hasattr(v, "item") else v) for k, v in vars(m).items() if not k.startswith("_")}
print(json.dumps(out))
"""


@needs_sdk
def test_golden_bytes_and_hashes_from_rosbags_and_sdk(tmp_path: Path) -> None:
    lp_layout, vs_layout = CdrLayout.of(LOCAL_POSITION), CdrLayout.of(STATUS)
    # Distinct values per field, exactly representable in float32, so any misplaced byte shows.
    lp: dict[str, object] = {}
    for i, (name, typ, n) in enumerate(lp_layout.fields):
        val: object
        if typ == "bool":
            val = i % 2 == 0
        elif typ.startswith("float"):
            val = [0.5 * i + j * 0.25 for j in range(n)] if n else 0.5 * i - 3.0
        else:
            val = i + 1
        lp[name] = val
    sp = {"timestamp": 99, "position": NAN3, "velocity": NAN3, "acceleration": [0.5, -0.25, math.nan],
          "jerk": NAN3, "yaw": 1.5, "yawspeed": math.nan}  # fmt: skip
    vs = {name: (i % 2 == 1 if typ == "bool" else i + 2) for i, (name, typ, _) in enumerate(vs_layout.fields)}
    req = {
        "msg_dir": str(MSG_DIR), "types": [TRAJECTORY, LOCAL_POSITION, STATUS],
        "lp_type": LOCAL_POSITION, "lp": lp, "sp_type": TRAJECTORY, "sp": sp,
        "vs_type": STATUS, "vs_bytes": vs_layout.encode(vs).hex(),
    }  # fmt: skip
    run = subprocess.run([ROS2_PY, "-c", GOLDEN], input=json.dumps(req), capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout)
    for name in (TRAJECTORY, LOCAL_POSITION, STATUS):
        assert out["rosbags"][name] == PINNED_TYPE_HASHES[name] == out["sdk"][name], name
    assert out["lp_bytes"] == lp_layout.encode(lp).hex()
    assert out["sp_bytes"] == CdrLayout.of(TRAJECTORY).encode(sp).hex()
    assert parse_trajectory_setpoint(bytes.fromhex(out["sp_bytes"])).accel == (0.5, -0.25)
    assert {k: out["vs"][k] for k in vs} == vs


# --------------------------------------------------------------------------- the real link on zenoh


def free_tcp() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture
def link_and_node() -> Iterator[tuple[Ros2Link, zenoh.Session]]:
    ep = free_tcp()
    link = Ros2Link.open(5, "uav1", [ep], [])
    node = open_session([], [ep], role="ai")
    try:
        yield link, node
    finally:
        node.close()
        link.close()


def wait_for(cond: object, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if callable(cond) and cond():
            return True
        time.sleep(0.02)
    return False


def node_token(node: zenoh.Session, thash: str) -> zenoh.LivelinessToken:
    zid = str(node.info.zid())
    key = (
        f"{ADMIN_SPACE}/5/{zid}/0/1/MP/%/%/offboard/{mangle(TOPIC_SETPOINT)}/{dds_type(TRAJECTORY)}/{thash}/::,7:,:,:,,"
    )
    return node.liveliness().declare_token(key)


def test_link_steps_faults_and_liveliness(link_and_node: tuple[Ros2Link, zenoh.Session]) -> None:
    link, node = link_and_node
    th = type_hash(TRAJECTORY)
    received: list[bytes] = []
    status: list[bytes] = []
    node.declare_subscriber(topic_key(5, TOPIC_LOCAL_POSITION, LOCAL_POSITION, type_hash(LOCAL_POSITION)),
                            lambda s: received.append(s.payload.to_bytes()))  # fmt: skip
    node.declare_subscriber(topic_key(5, TOPIC_STATUS, STATUS, type_hash(STATUS)),
                            lambda s: status.append(s.payload.to_bytes()))  # fmt: skip
    pub = node.declare_publisher(topic_key(5, TOPIC_SETPOINT, TRAJECTORY, th))
    wrong = node.declare_publisher(topic_key(5, TOPIC_SETPOINT, TRAJECTORY, "RIHS01_" + "1" * 64))
    cmd = node.declare_publisher("5/fmu/in/vehicle_command/px4_msgs::msg::dds_::VehicleCommand_/RIHS01_x")

    foreign = node_token(node, "RIHS01_" + "2" * 64)
    assert wait_for(lambda: any("not RIHS01" in m for _, m in link.pop_events()))
    assert not link.has_token  # a publisher of another type hash is not "AI alive"
    token = node_token(node, th)
    assert wait_for(lambda: link.ready)
    foreign.undeclare()

    # a step answered: the state goes out as VehicleLocalPosition, the acceleration comes back
    link.set_status({"mode": "engaged", "vehicle_armed": True})
    link.open_step(0)
    link.publish_state(0, 1.5, [1.0, 0.5, -2.0, 0.25])
    assert wait_for(lambda: received and status)
    lp = CdrLayout.of(LOCAL_POSITION).decode(received[-1][4:])
    assert (lp["x"], lp["vx"], lp["y"], lp["vy"], lp["timestamp"]) == (1.0, 0.5, -2.0, 0.25, 1_500_000)
    assert lp["xy_valid"] and not lp["z_valid"] and math.isnan(lp["z"])
    vs = CdrLayout.of(STATUS).decode(status[-1][4:])
    assert (vs["arming_state"], vs["nav_state"]) == (2, 14)
    pub.put(setpoint((0.1, 0.2, math.nan)), attachment=attachment(1, 1, b"g" * 16))
    pub.put(setpoint((0.3, -0.4, math.nan)), attachment=attachment(2, 2, b"g" * 16))
    time.sleep(0.2)
    p = link.wait_setpoint(0, time.monotonic() + 2.0)
    assert p.reason == "ok" and p.accel == pytest.approx((0.3, -0.4)) and p.source == f"ros2:gid={(b'g' * 16).hex()}"
    pub.put(setpoint((0.1, 0.2, math.nan)))  # after the step closed
    assert wait_for(lambda: link.fault_counts().get("flood") == 1)
    # a malformed step: position set (a position-mode node), then another type hash
    link.open_step(1)
    pub.put(setpoint((0.1, 0.2, 0.0), position=[0.0, 0.0, -5.0]))
    wrong.put(setpoint((0.1, 0.2, math.nan)))
    cmd.put(b"\x00\x01\x00\x00" + b"\x00" * 40)
    assert wait_for(lambda: link.fault_counts().get("type_hash", 0) >= 1)
    p = link.wait_setpoint(1, time.monotonic() + 0.3)
    assert p.accel is None and p.reason in ("malformed:position_set", "malformed:type_hash")
    counts = link.fault_counts()
    assert counts["superseded"] == 1 and counts["flood"] == 1 and counts["position_set"] == 1
    assert wait_for(lambda: link.fault_counts().get("ignored:vehicle_command") == 1)
    events = link.pop_events()
    assert any("vehicle_command" in m and "not forwarded" in m for _, m in events)
    # silent, then the node's publisher goes away
    link.open_step(2)
    assert link.wait_setpoint(2, time.monotonic() + 0.2).reason == "silent"
    token.undeclare()
    assert wait_for(lambda: not link.has_token)
    link.open_step(3)
    assert link.wait_setpoint(3, time.monotonic() + 0.2).reason == "ai_gone"
    assert any("liveliness lost" in m for _, m in link.pop_events())


@needs_sdk
def test_link_against_zenoh_ros2_sdk_node(tmp_path: Path) -> None:
    ep = free_tcp()
    link = Ros2Link.open(11, "uav1", [ep], [])
    port = ep.rsplit(":", 1)[1]
    n = 25
    node = subprocess.Popen([ROS2_PY, str(SDK_NODE), port, "11", str(MSG_DIR), str(n)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert wait_for(lambda: link.ready, 30), "the SDK node never declared its publisher / subscriber"
        link.set_status({"mode": "engaged", "vehicle_armed": True})
        x = [0.0, 0.0, 0.0, 0.0]
        answers = []
        for k in range(n):
            link.open_step(k)
            link.publish_state(k, 0.1 * k, x)
            p = link.wait_setpoint(k, time.monotonic() + 2.0)
            assert p.reason == "ok", (k, p, link.fault_counts())
            a_n, a_e = p.accel  # type: ignore[misc]
            # the node's law on the state it decoded from our CDR, rounded through float32 on its way back
            exp_n, exp_e = -0.4 * (x[0] - 1.0) - 1.0 * x[1], -0.4 * (x[2] - 0.5) - 1.0 * x[3]
            assert (a_n, a_e) == pytest.approx((exp_n, exp_e), rel=1e-5, abs=1e-6)
            answers.append(p)
            x = [x[0] + 0.1 * x[1], x[1] + 0.1 * a_n, x[2] + 0.1 * x[3], x[3] + 0.1 * a_e]
        out, err = node.communicate(timeout=30)
        lines = [json.loads(line) for line in out.splitlines()]
        assert lines[-1]["states"] == n and lines[-1]["status"] == [2, 14], err[-2000:]
        # the node's "ready" line may follow its first answers (its subscriber is live before it prints)
        ready = [line for line in lines if line.get("ready")]
        assert len(ready) == 1 and ready[0]["trajectory_hash"] == type_hash(TRAJECTORY)
        assert all(p.source is not None and p.source.startswith("ros2:gid=") for p in answers)
        assert wait_for(lambda: link.fault_counts().get("ignored:offboard_control_mode", 0) >= 1)
    finally:
        if node.poll() is None:
            node.kill()
            node.communicate()
        link.close()


def test_cdr_layout_refuses_unsupported_fields() -> None:
    with pytest.raises(ValueError, match="unsupported"):
        CdrLayout("string name\n")
    with pytest.raises(struct.error):
        CdrLayout.of(TRAJECTORY).decode(b"\0" * 10)


def test_package_ships_the_msg_files() -> None:
    names = sorted(p.name for p in MSG_DIR.glob("*.msg"))
    assert names == ["TrajectorySetpoint.msg", "VehicleLocalPosition.msg", "VehicleStatus.msg"]
    pyproject = (Path(__file__).resolve().parents[3] / "pyproject.toml").read_text()
    assert '"guard.ai" = ["msg/*.msg"]' in pyproject  # package data
    assert sys.modules["guard.ai.ros2_link"].PX4_RELEASE == "v1.15"


def test_config_ai_and_ros_domain(tmp_path: Path) -> None:
    from certificates.errors import ConfigError
    from guard.run.config import load_config
    from guard.trust.keys import init_keys

    cfg = load_config({"ai": "ros2", "ros_domain": 42, "insecure": True})
    assert (cfg.ai, cfg.ros_domain) == ("ros2", 42)
    assert load_config({"insecure": True}).ai == "json"
    with pytest.raises(ConfigError, match="ai must be 'json' or 'ros2'"):
        load_config({"ai": "dds", "insecure": True})
    with pytest.raises(ConfigError, match="ros-domain must be a ROS domain id"):
        load_config({"ros_domain": 233, "insecure": True})
    init_keys(tmp_path / "keys")
    secure = load_config({"ai": "ros2", "keys": str(tmp_path / "keys")})  # secure by default: keys, no --insecure
    assert (secure.ai, secure.keys) == ("ros2", str(tmp_path / "keys"))


def test_a_3_axis_node_proposes_acceleration_z_and_sees_true_ned() -> None:
    from guard.decide.axes import Axes

    ok = parse_trajectory_setpoint(setpoint((0.25, -0.5, 0.75)), 3)
    assert ok.reason == "ok" and ok.accel == (0.25, -0.5, 0.75)
    assert parse_trajectory_setpoint(setpoint((0.25, -0.5, math.nan)), 3).reason == "non_finite"
    ep = free_tcp()
    link = Ros2Link.open(5, "uav1", [ep], [], axes=Axes(3, -10.0))
    node = open_session([], [ep], role="ai")
    received: list[bytes] = []
    try:
        node.declare_subscriber(topic_key(5, TOPIC_LOCAL_POSITION, LOCAL_POSITION, type_hash(LOCAL_POSITION)),
                                lambda s: received.append(s.payload.to_bytes()))  # fmt: skip
        pub = node.declare_publisher(topic_key(5, TOPIC_SETPOINT, TRAJECTORY, type_hash(TRAJECTORY)))
        token = node_token(node, type_hash(TRAJECTORY))
        assert wait_for(lambda: link.has_token)

        def published() -> bool:  # the subscription may take a moment to reach the link: re-publish
            link.publish_state(0, 1.5, [1.0, 0.5, -2.0, 0.25, 0.5, -0.25])
            time.sleep(0.05)
            return bool(received)

        link.open_step(0)
        assert wait_for(published)
        lp = CdrLayout.of(LOCAL_POSITION).decode(received[-1][4:])
        # VehicleLocalPosition is true NED: z = p_d + z_ref, not the certificate's p_d
        assert (lp["z"], lp["vz"]) == (-9.5, -0.25) and lp["z_valid"] and lp["v_z_valid"]
        assert (lp["x"], lp["vx"], lp["y"], lp["vy"]) == (1.0, 0.5, -2.0, 0.25)
        pub.put(setpoint((0.3, -0.4, 0.5)), attachment=attachment(1, 1, b"g" * 16))
        time.sleep(0.2)
        p = link.wait_setpoint(0, time.monotonic() + 2.0)
        assert p.reason == "ok" and p.accel == pytest.approx((0.3, -0.4, 0.5))
        token.undeclare()
    finally:
        node.close()
        link.close()
