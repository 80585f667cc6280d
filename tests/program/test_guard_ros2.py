"""``safesec guard --ai ros2``: a real guard process flies the lockstep sim with a ROS 2 node as the AI.

The node is a separate process speaking rmw_zenoh's wire format: tests/support/ros2_node.py (raw
zenoh with safesec's wire helpers) always, and tests/support/ros2_sdk_node.py (zenoh-ros2-sdk from
PyPI, an independent implementation) when ``SAFESEC_ROS2_PYTHON`` has it (see
tests/guard/ai/test_ros2_link.py); with ``--keys``, the SDK node over mutual TLS beside two intruders.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support.stack import CERT, ENV, PY, Stack, free_port, guard_log, truth_log

from certificates import load_certificate
from guard.ai.ros2_link import MSG_DIR
from guard.trust.keys import KeyDir, init_keys
from guard.trust.zenoh_tls import ros2_node_config

SUPPORT = Path(__file__).resolve().parents[1] / "support"
ROS2_PY = os.environ.get("SAFESEC_ROS2_PYTHON", sys.executable)  # the test extra installs zenoh-ros2-sdk


def have_sdk() -> bool:
    if not Path(ROS2_PY).exists():
        return False
    return subprocess.run([ROS2_PY, "-c", "import zenoh_ros2_sdk"], capture_output=True, cwd="/").returncode == 0



def start_node(stack: Stack, kind: str, domain: int) -> subprocess.Popen[bytes]:
    if kind == "own":
        cmd = [sys.executable, str(SUPPORT / "ros2_node.py"), "--connect", stack.zenoh, "--domain", str(domain)]
    else:
        cmd = [ROS2_PY, str(SUPPORT / "ros2_sdk_node.py"), stack.zenoh.rsplit(":", 1)[1], str(domain), str(MSG_DIR)]
    p = subprocess.Popen(cmd, env=ENV, cwd=stack.tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stack.procs.append(p)
    return p


@pytest.mark.parametrize(
    "kind",
    ["own", pytest.param("sdk", marks=pytest.mark.skipif(not have_sdk(), reason=f"no zenoh-ros2-sdk at {ROS2_PY}"))],
)
def test_guard_flies_with_a_ros2_node(stack: Stack, kind: str) -> None:
    domain = 17
    sim = stack.sim("--seed", "3")
    start_node(stack, kind, domain)
    rc, err = stack.run_guard("--ai", "ros2", "--ros-domain", str(domain), "--max-steps", "150")
    assert rc == 0, err
    stack.stop(sim)
    config, steps, events = guard_log(stack.log)
    assert config["options"]["ai"] == "ros2" and config["options"]["ros_domain"] == domain
    assert [s["k"] for s in steps] == list(range(150))
    answered = [s for s in steps if s["ai"] == "ok"]
    assert len(answered) >= 145, sorted({s["ai"] for s in steps})
    # the node's PD law towards (1.0, 0.5) on the state it was sent, as the guard recorded it
    for s in answered[:40]:
        p_n, v_n, p_e, v_e = s["x"]
        want = [-0.4 * (p_n - 1.0) - 1.0 * v_n, -0.4 * (p_e - 0.5) - 1.0 * v_e]
        assert np.allclose(s["u_ai"], want, rtol=1e-5, atol=1e-5), s["k"]
    assert all(s["guarantee"] for s in steps)
    texts = [e["text"] for e in events]
    assert any(t.startswith("AI alive (ROS 2 node") for t in texts), texts
    assert any("/fmu/in/offboard_control_mode" in t and "not forwarded" in t for t in texts), texts
    if kind == "own":
        assert any("/fmu/in/vehicle_command" in t and "not forwarded" in t for t in texts), texts
    truth = truth_log(stack.truth)
    X = np.array([m["x"] for m in truth])
    assert np.all(CERT.H @ X.T <= 1.0)
    # the node steered: the vehicle moved towards its target (1.0, 0.5) from the start
    x0, x_end = np.array(steps[0]["x"]), np.array(steps[-1]["x"])
    assert np.hypot(x_end[0] - 1.0, x_end[2] - 0.5) < np.hypot(x0[0] - 1.0, x0[2] - 0.5)


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_guard_ros2_wrong_type_hash_is_not_the_ai(stack: Stack) -> None:
    """A node publishing setpoints under another type hash is reported, never heard: every step falls back."""
    sim = stack.sim("--seed", "3")
    p = subprocess.Popen(
        [sys.executable, str(SUPPORT / "ros2_node.py"), "--connect", stack.zenoh, "--domain", "4", "--bad-hash"],
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    stack.procs.append(p)
    rc, err = stack.run_guard("--ai", "ros2", "--ros-domain", "4", "--max-steps", "20", "--wait-ai", "3")
    assert rc == 0, err
    stack.stop(sim)
    _, steps, events = guard_log(stack.log)
    assert len(steps) == 20 and all(s["ai"] != "ok" and s["u_ai"] is None for s in steps)
    assert any("with type" in e["text"] and "ignored" in e["text"] for e in events)


@pytest.mark.skipif(not have_sdk(), reason=f"no zenoh-ros2-sdk at {ROS2_PY}")
def test_guard_ros2_with_keys_flies_only_the_ai_node(stack: Stack, tmp_path: Path) -> None:
    """Secure by default for ROS 2: ``--keys`` gives mutual TLS and the rmw_zenoh ACL.

    Three zenoh-ros2-sdk nodes connect: the AI, with the session config ``safesec keys ros2-config``
    writes (as a ROS 2 user points rmw_zenoh at it); an ``observer`` and an ``ai`` of another CA,
    both with hand-made configs and no ACL, streaming the constants (2, -2) and (-2, 2) and
    answering any state they hear with them. Only the AI's law is flown; the two never hear a state.
    """
    keys, other = tmp_path / "keys", tmp_path / "other"
    init_keys(keys)
    init_keys(other)
    domain = 19
    stack.zenoh = f"tls/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    sim = stack.sim("--seed", "3", "--keys", str(keys))
    ai_cfg = tmp_path / "ai.json5"
    made = subprocess.run(
        [*PY, "keys", "ros2-config", str(keys), "--connect", stack.zenoh, "--ros-domain", str(domain),
         "-o", str(ai_cfg)], env=ENV, capture_output=True, text=True,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    nodes: dict[str, subprocess.Popen[bytes]] = {}
    for name, kd, ident, accel in (("ai", keys, "ai", None), ("observer", keys, "observer", "2,-2"),
                                   ("foreign", other, "ai", "-2,2")):  # fmt: skip
        cfg = ai_cfg
        if name != "ai":
            hand = ros2_node_config(KeyDir.load(kd), [stack.zenoh], domain, identity=ident)
            del hand["access_control"]
            cfg = tmp_path / f"{name}.json5"
            cfg.write_text(json.dumps(hand))
        # the SDK replaces the file's connect endpoints with tcp/<router_ip>:<port>; rmw_zenoh does not
        env = dict(ENV, ZENOH_SESSION_CONFIG_URI=str(cfg), NODE_SECONDS="300",
                   ZENOH_CONFIG_OVERRIDE=f'connect/endpoints=["{stack.zenoh}"]')  # fmt: skip
        if accel is not None:
            env["NODE_ACCEL"] = accel
        nodes[name] = subprocess.Popen(
            [ROS2_PY, str(SUPPORT / "ros2_sdk_node.py"), "0", str(domain), str(MSG_DIR)],
            env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        stack.procs.append(nodes[name])
    rc, err = stack.run_guard("--ai", "ros2", "--ros-domain", str(domain), "--keys", str(keys), "--max-steps", "150")
    assert rc == 0, err
    stack.stop(sim)
    heard: dict[str, int] = {}
    for name, p in nodes.items():
        stack.stop(p)
        out = p.stdout.read().decode() if p.stdout is not None else ""
        heard[name] = sum(1 for line in out.splitlines() if line.startswith('{"state"'))
    assert heard["observer"] == 0 and heard["foreign"] == 0, heard  # the state reached only the AI
    assert heard["ai"] >= 145, heard
    config, steps, events = guard_log(stack.log)
    assert config["options"]["keys"] == str(keys) and config["vehicle"]["signed"] is True
    assert [s["k"] for s in steps] == list(range(150))
    answered = [s for s in steps if s["ai"] == "ok"]
    assert len(answered) >= 145, sorted({s["ai"] for s in steps})
    for s in answered:  # every proposal is the AI's law on the state it was sent: never (2, -2) or (-2, 2)
        p_n, v_n, p_e, v_e = s["x"]
        want = [-0.4 * (p_n - 1.0) - 1.0 * v_n, -0.4 * (p_e - 0.5) - 1.0 * v_e]
        assert np.allclose(s["u_ai"], want, rtol=1e-5, atol=1e-5), (s["k"], s["u_ai"])
    assert len({s["ai_source"] for s in answered}) == 1  # one publisher: the AI node's
    assert sum(e["text"].startswith("AI alive (ROS 2 node") for e in events) == 1
    X = np.array([m["x"] for m in truth_log(stack.truth)])
    assert np.all(CERT.H @ X.T <= 1.0)


def test_guard_flies_a_3_axis_certificate_with_a_ros2_node(stack: Stack) -> None:
    """m = 3: the node's acceleration[2] is the proposal's a_d, and the node sees true NED z
    (z = p_d + z_ref): its PD law towards z = -9.8 (p_d = +0.2) is recomputed from the recorded p_d."""
    domain, z_target, z_ref = 19, -9.8, -10.0
    sim = stack.sim("--certificate", "quadrotor_3d", "--seed", "3")
    cmd = [sys.executable, str(SUPPORT / "ros2_node.py"), "--connect", stack.zenoh, "--domain", str(domain),
           "--vertical", str(z_target)]
    stack.procs.append(subprocess.Popen(cmd, env=ENV, cwd=stack.tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    rc, err = stack.run_guard("--certificate", "quadrotor_3d", "--ai", "ros2", "--ros-domain", str(domain),
                              "--max-steps", "100")
    assert rc == 0, err
    stack.stop(sim)
    _config, steps, _events = guard_log(stack.log)
    answered = [s for s in steps if s["ai"] == "ok"]
    assert len(answered) >= 95, sorted({s["ai"] for s in steps})
    for s in answered[:40]:
        p_n, v_n, p_e, v_e, p_d, v_d = s["x"]
        want = [-0.4 * (p_n - 1.0) - 1.0 * v_n, -0.4 * (p_e - 0.5) - 1.0 * v_e,
                -0.4 * (p_d + z_ref - z_target) - 1.0 * v_d]
        assert np.allclose(s["u_ai"], want, rtol=1e-5, atol=1e-5), s["k"]
    assert all(s["guarantee"] for s in steps)
    truth = truth_log(stack.truth)
    X = np.array([m["x"] for m in truth])
    assert X.shape[1] == 6 and np.all(load_certificate("quadrotor_3d").H @ X.T <= 1.0)
    assert abs(steps[-1]["x"][4] - 0.2) < abs(steps[0]["x"][4] - 0.2)  # it moved down towards p_d = +0.2
