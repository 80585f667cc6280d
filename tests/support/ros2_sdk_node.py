"""A ROS 2 offboard node written with zenoh-ros2-sdk (PyPI), an rmw_zenoh implementation independent of safesec.

Run with a Python that has ``zenoh_ros2_sdk`` (not the project's venv)::

    python ros2_sdk_node.py PORT DOMAIN MSG_DIR [N_STATES]

It connects to tcp/127.0.0.1:PORT, subscribes /fmu/out/vehicle_local_position and
/fmu/out/vehicle_status, answers each local position with a TrajectorySetpoint (NaN position and
velocity, a PD acceleration towards (1.0, 0.5)), publishes /fmu/in/offboard_control_mode like PX4's
offboard example, and prints one JSON line per received state and a summary line at the end.

Over TLS the way a ROS 2 user configures rmw_zenoh: ``ZENOH_SESSION_CONFIG_URI`` names the session
config (``safesec keys ros2-config``), and ``ZENOH_CONFIG_OVERRIDE='connect/endpoints=["tls/..."]'``
replaces the SDK's own ``tcp/`` connect endpoint (rmw_zenoh itself needs only the file).
``NODE_ACCEL=A_N,A_E`` makes it a hostile node: it also streams that constant setpoint at 50 Hz,
whether or not it hears a state, and answers every state it hears with it.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("ZENOH_CONFIG_OVERRIDE", "listen/endpoints=[];scouting/multicast/enabled=false")

import numpy as np
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber

OFFBOARD_CONTROL_MODE = """uint64 timestamp
bool position
bool velocity
bool acceleration
bool attitude
bool body_rate
bool thrust_and_torque
bool direct_actuator
"""


def main() -> int:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: os._exit(0))
    port, domain, msg_dir = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
    n_states = int(sys.argv[4]) if len(sys.argv) > 4 else 0
    defs = {
        n: (msg_dir / f"{n}.msg").read_text() for n in ("TrajectorySetpoint", "VehicleLocalPosition", "VehicleStatus")
    }
    common = {"router_ip": "127.0.0.1", "router_port": port, "domain_id": domain}
    got: list[tuple[float, float, float, float]] = []
    status: list[tuple[int, int]] = []
    done = threading.Event()
    setpoint = ROS2Publisher(
        "/fmu/in/trajectory_setpoint", "px4_msgs/msg/TrajectorySetpoint",
        msg_definition=defs["TrajectorySetpoint"], node_name="offboard_control", **common,
    )  # fmt: skip
    mode = ROS2Publisher(
        "/fmu/in/offboard_control_mode", "px4_msgs/msg/OffboardControlMode",
        msg_definition=OFFBOARD_CONTROL_MODE, node_name="offboard_control", **common,
    )  # fmt: skip
    nan3 = [math.nan] * 3
    hostile = [float(v) for v in os.environ["NODE_ACCEL"].split(",")] if os.environ.get("NODE_ACCEL") else None

    def on_position(msg: object) -> None:
        x, y, vx, vy = (float(getattr(msg, f)) for f in ("x", "y", "vx", "vy"))
        got.append((x, y, vx, vy))
        a_n, a_e = hostile if hostile is not None else (-0.4 * (x - 1.0) - 1.0 * vx, -0.4 * (y - 0.5) - 1.0 * vy)
        setpoint.publish(
            timestamp=int(msg.timestamp), position=np.array(nan3, np.float32), velocity=np.array(nan3, np.float32),
            acceleration=np.array([a_n, a_e, math.nan], np.float32), jerk=np.array(nan3, np.float32),
            yaw=math.nan, yawspeed=math.nan,
        )  # fmt: skip
        print(json.dumps({"state": [x, y, vx, vy], "accel": [a_n, a_e]}), flush=True)
        if n_states and len(got) >= n_states:
            done.set()

    def on_status(msg: object) -> None:
        status.append((int(msg.arming_state), int(msg.nav_state)))

    ROS2Subscriber(
        "/fmu/out/vehicle_local_position", "px4_msgs/msg/VehicleLocalPosition", on_position,
        msg_definition=defs["VehicleLocalPosition"], node_name="offboard_control", **common,
    )  # fmt: skip
    ROS2Subscriber(
        "/fmu/out/vehicle_status", "px4_msgs/msg/VehicleStatus", on_status,
        msg_definition=defs["VehicleStatus"], node_name="offboard_control", **common,
    )  # fmt: skip
    print(json.dumps({"ready": True, "trajectory_hash": setpoint.type_hash}), flush=True)
    t_end = time.monotonic() + float(os.environ.get("NODE_SECONDS", "60"))
    tick = 0
    while not done.is_set() and time.monotonic() < t_end:
        if tick % 5 == 0:
            mode.publish(timestamp=0, position=False, velocity=False, acceleration=True, attitude=False,
                         body_rate=False, thrust_and_torque=False, direct_actuator=False)  # fmt: skip
        if hostile is not None:
            setpoint.publish(
                timestamp=0, position=np.array(nan3, np.float32), velocity=np.array(nan3, np.float32),
                acceleration=np.array([*hostile, math.nan], np.float32), jerk=np.array(nan3, np.float32),
                yaw=math.nan, yawspeed=math.nan,
            )  # fmt: skip
        tick += 1
        done.wait(0.02)
    if done.is_set():
        # the last answer is queued in zenoh's own threads: give it time to leave before os._exit ends
        # the session (else the peer may see the node's liveliness end before its last setpoint)
        time.sleep(1.0)
    print(json.dumps({"states": len(got), "status": status[-1] if status else None}), flush=True)
    os._exit(0)  # the SDK's zenoh threads would keep the interpreter alive


if __name__ == "__main__":
    sys.exit(main())
