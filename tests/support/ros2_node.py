"""A ROS 2-style offboard node on raw zenoh, for the guard's ``--ai ros2`` (not a test module).

    python tests/support/ros2_node.py --connect tcp/127.0.0.1:PORT --domain N [--seconds S] [--bad-hash]
                                      [--vertical Z]

Like PX4's offboard examples on rmw_zenoh: declares its node and publisher liveliness tokens,
subscribes /fmu/out/vehicle_local_position, answers each with a TrajectorySetpoint (NaN position
and velocity, a PD acceleration towards (1.0, 0.5); with ``--vertical Z`` also acceleration z
towards the NED z = Z, else NaN), streams /fmu/in/offboard_control_mode at
10 Hz and sends one /fmu/in/vehicle_command (arm) after its first setpoints. It uses safesec's wire helpers
(key expressions, CDR layout, attachment); tests/support/ros2_sdk_node.py is the independent one.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import struct
import sys
import threading
import time

import zenoh

from guard.ai.ros2_link import (
    ADMIN_SPACE,
    LOCAL_POSITION,
    TOPIC_LOCAL_POSITION,
    TOPIC_SETPOINT,
    TRAJECTORY,
    CdrLayout,
    attachment,
    dds_type,
    mangle,
    topic_key,
    type_hash,
)

NODE = "offboard_control"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--bad-hash", action="store_true", help="publish under a wrong type hash")
    ap.add_argument("--vertical", type=float, default=None, metavar="Z",
                    help="also command acceleration z, a PD law towards NED z = Z (a 3-axis guard)")
    a = ap.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", f'["{a.connect}"]')
    cfg.insert_json5("listen/endpoints", "[]")
    session = zenoh.open(cfg)
    zid, d = str(session.info.zid()), a.domain
    h_sp = "RIHS01_" + "0" * 64 if a.bad_hash else type_hash(TRAJECTORY)
    lv = session.liveliness()
    tokens = [
        lv.declare_token(f"{ADMIN_SPACE}/{d}/{zid}/0/0/NN/%/%/{NODE}"),
        lv.declare_token(
            f"{ADMIN_SPACE}/{d}/{zid}/0/1/MP/%/%/{NODE}/{mangle(TOPIC_SETPOINT)}/{dds_type(TRAJECTORY)}/{h_sp}/::,7:,:,:,,"
        ),
    ]
    pub = session.declare_publisher(f"{d}/{TOPIC_SETPOINT.lstrip('/')}/{dds_type(TRAJECTORY)}/{h_sp}")
    ocm = session.declare_publisher(f"{d}/fmu/in/offboard_control_mode/px4_msgs::msg::dds_::OffboardControlMode_/x")
    cmd = session.declare_publisher(f"{d}/fmu/in/vehicle_command/px4_msgs::msg::dds_::VehicleCommand_/x")
    lp, sp = CdrLayout.of(LOCAL_POSITION), CdrLayout.of(TRAJECTORY)
    gid, seq, sent = os.urandom(16), [0], [0]

    def put(p: zenoh.Publisher, payload: bytes) -> None:
        seq[0] += 1
        p.put(payload, attachment=attachment(seq[0], time.time_ns(), gid))

    def on_position(sample: zenoh.Sample) -> None:
        m = lp.decode(sample.payload.to_bytes()[4 : 4 + lp.size])
        a_n = -0.4 * (m["x"] - 1.0) - 1.0 * m["vx"]
        a_e = -0.4 * (m["y"] - 0.5) - 1.0 * m["vy"]
        a_d = math.nan if a.vertical is None else -0.4 * (m["z"] - a.vertical) - 1.0 * m["vz"]
        nan3 = [math.nan] * 3
        put(pub, sp.encode({"timestamp": m["timestamp"], "position": nan3, "velocity": nan3,
                            "acceleration": [a_n, a_e, a_d], "jerk": nan3}))  # fmt: skip
        sent[0] += 1
        if sent[0] == 10:  # like PX4's offboard example: arm after the 10th setpoint
            put(cmd, b"\x00\x01\x00\x00" + struct.pack("<Q7f", 0, 1, 0, 0, 0, 0, 0, 0) + b"\x00" * 40)

    sub = session.declare_subscriber(topic_key(d, TOPIC_LOCAL_POSITION, LOCAL_POSITION, type_hash(LOCAL_POSITION)),
                                     on_position)  # fmt: skip
    end = time.monotonic() + a.seconds
    while not stop.is_set() and time.monotonic() < end:
        put(ocm, b"\x00\x01\x00\x00" + struct.pack("<Q7?", 0, False, False, True, False, False, False, False))
        stop.wait(0.1)
    sub.undeclare()
    for t in tokens:
        t.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
