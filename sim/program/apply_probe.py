"""Measure when the sim applied each guarded input (a benchmark, not a test).

``python -m sim.program.apply_probe SEND_LEAD_MS [SIM_FLAG ...]`` runs ``safesec sim`` (real
time, secret initial set, seed 11), ``safesec agent tracker`` and ``safesec guard --seconds 15
--apply-offset-ms 30 --send-lead-ms SEND_LEAD_MS`` on free loopback ports, listens on the sim's
GCS port for the POSITION_TARGET_LOCAL_NED application messages, and prints

- the guard's model residual |x~(k+1) - A x~(k) - B u(k)| (median, p90), as
  tests/test_guard_stack.py's apply-offset test computes it, and
- the application error: the instant the sim reports for each input (time_boot_ms, 1 ms
  resolution) minus the intended instant t_k + apply_offset (p1 / p50 / p99 / max).
"""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil

from certificates import load_certificate
from guard.log.reader import read_messages

__all__ = ["main"]

MASK_GUARD = 3387


def _port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    lead, simflags = argv[0], argv[1:]
    cert = load_certificate("quadrotor_2d")
    tmp = Path(tempfile.mkdtemp(prefix="apply_probe"))
    b, c, g, z = _port(), _port(), _port(), _port(socket.SOCK_STREAM)
    py = [sys.executable, "-m", "sim"]
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{g}")
    applied: list[tuple[int, float, float]] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            m = gcs.recv_match(type="POSITION_TARGET_LOCAL_NED", blocking=True, timeout=0.1)
            if m is not None and m.type_mask == MASK_GUARD and (
                not applied or applied[-1][0] != m.time_boot_ms
            ):
                applied.append((int(m.time_boot_ms), float(m.afx), float(m.afy)))

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    procs = [
        subprocess.Popen([*py, "sim", "--bind", f"127.0.0.1:{b}", "--companion",
                          f"127.0.0.1:{c}", "--gcs", f"127.0.0.1:{g}", "-q", "--initial-set",
                          "secret", "--seed", "11", *simflags], env=env),
        subprocess.Popen([*py, "agent", "tracker", "--zenoh-connect", f"tcp/127.0.0.1:{z}",
                          "--seed", "11"], env=env),
    ]
    log = tmp / "guard.mcap"
    try:
        r = subprocess.run(
            [*py, "guard", "--vehicle", f"udpin:127.0.0.1:{c}", "--zenoh-listen",
             f"tcp/127.0.0.1:{z}", "--log", str(log), "--arm", "--wait-ai", "15", "--seconds",
             "15", "--apply-offset-ms", "30", "--send-lead-ms", lead],
            env=env, capture_output=True, timeout=120, check=False,
        )
    finally:
        for p in procs:
            p.terminate()
            p.wait()
        done.set()
        th.join()
        gcs.close()
    steps: list[dict[str, Any]] = [
        m for topic, _, m in read_messages(log) if topic.endswith("/guard/step")
    ]
    X = np.array([s["x"] for s in steps])
    U = np.array([s["u"] for s in steps])
    ok = np.array([a["source"] == b["source"] == "measured" for a, b in itertools.pairwise(steps)])
    R = np.abs(X[1:] - (X[:-1] @ cert.A.T + U[:-1] @ cert.B.T))[ok]
    print(f"send-lead {lead} ms, sim {' '.join(simflags) or '(exact arrival)'}: guard rc "
          f"{r.returncode}, {len(steps)} steps; model residual median pos "
          f"{np.median(R[:, [0, 2]]):.2e} m, vel {np.median(R[:, [1, 3]]):.2e} m/s, "
          f"p90 vel {np.percentile(R[:, [1, 3]], 90):.2e} m/s")
    err: list[float] = []
    j = 0
    for st in steps:
        u = st.get("u")
        if u is None:
            continue
        while j < len(applied) and not (abs(applied[j][1] - u[0]) < 1e-5
                                        and abs(applied[j][2] - u[1]) < 1e-5):
            j += 1
        if j < len(applied):
            err.append(applied[j][0] - (st["t"] * 1000.0 + float(st.get("apply_offset_ms", 0.0))))
            j += 1
    if err:
        e = np.array(err)
        print(f"application error (reported - intended), {e.size} inputs: p1 "
              f"{np.percentile(e, 1):+.2f} ms, p50 {np.percentile(e, 50):+.2f}, p99 "
              f"{np.percentile(e, 99):+.2f}, max {e.max():+.2f} ms (1 ms resolution)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
