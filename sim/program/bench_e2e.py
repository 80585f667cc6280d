"""End-to-end figures for ``safesec bench --e2e``: the real stack, three processes on loopback.

A lockstep demo flight (sim + guard + tracker over UDP MAVLink and zenoh) of ``steps`` control
periods; the guard records per step ``latency_us``, the time from the AI setpoint's arrival (zenoh
callback) to its SET_POSITION_TARGET_LOCAL_NED leaving the guard. The real-time factor is the
simulated flight time over the wall time of the engaged flight.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from certificates.errors import SafesecError
from guard.mcaplog import read_messages

__all__ = ["bench_e2e"]


def bench_e2e(certificate: str = "quadrotor_2d", steps: int = 2500) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        log, truth, summ = (str(Path(tmp) / n) for n in ("g.mcap", "t.mcap", "s.json"))
        seconds = steps * 0.1
        r = subprocess.run(
            [sys.executable, "-m", "sim", "demo", "--lockstep", "--quiet", "--seconds", f"{seconds:g}",
             "--certificate", certificate, "--log", log, "--truth", truth, "--json", summ],
            capture_output=True, text=True, timeout=max(600.0, seconds),
        )
        if r.returncode != 0:
            raise SafesecError(f"e2e bench: demo failed: {r.stderr.strip().splitlines()[-1:]}")
        summary = json.loads(Path(summ).read_text())
        lat = [float(m["latency_us"]) for _, _, m in read_messages(log, ["/guard/step"])
               if m.get("latency_us") is not None]
    if not lat:
        raise SafesecError("e2e bench: the guard log has no latency_us records")
    a = np.array(lat)
    return {
        "e2e_us": {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1)},
        "e2e_steps": int(a.size),
        "lockstep_realtime_factor": summary.get("realtime_factor"),
        "lockstep_realtime_factor_with_startup": summary.get("realtime_factor_with_startup"),
        "e2e_safe_on_truth": summary.get("safe_on_truth"),
    }
