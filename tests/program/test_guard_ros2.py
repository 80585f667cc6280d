"""``safesec guard --ai ros2``: a real guard process flies the lockstep sim with a ROS 2 node as the AI.

The node is a separate process speaking rmw_zenoh's wire format: tests/support/ros2_node.py (raw
zenoh with safesec's wire helpers) always, and tests/support/ros2_sdk_node.py (zenoh-ros2-sdk from
PyPI, an independent implementation) when ``SAFESEC_ROS2_PYTHON`` has it (see
tests/guard/test_ros2_link.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from support.stack import CERT, ENV, Stack, guard_log, truth_log

from guard.ros2_link import MSG_DIR

SUPPORT = Path(__file__).resolve().parents[1] / "support"
ROS2_PY = os.environ.get("SAFESEC_ROS2_PYTHON", sys.executable)  # the test extra installs zenoh-ros2-sdk


def have_sdk() -> bool:
    if not Path(ROS2_PY).exists():
        return False
    return subprocess.run([ROS2_PY, "-c", "import zenoh_ros2_sdk"], capture_output=True, cwd="/").returncode == 0


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Stack]:
    s = Stack(tmp_path)
    try:
        yield s
    finally:
        s.close()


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
