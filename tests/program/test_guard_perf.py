"""Performance of the guard process on loopback ("Performance").

* e2e latency: from the AI setpoint's arrival in the guard (zenoh callback) to its
  SET_POSITION_TARGET_LOCAL_NED leaving the guard (after ``sendto``), as the guard records it per
  step in ``/guard/step.latency_us``; p50/p99 over >= 2,000 steps. Target p99 <= 2 ms.
* lockstep real-time factor: simulated flight time / wall time between the first and the last
  engaged step (start-up excluded). Target >= 20x.

Run as a script for the figures (``--json`` shape of ``safesec bench``)::

    /work/venv/bin/python tests/test_guard_perf.py [--steps 2500] [--realtime-seconds 30]

The test is @slow: timing on a shared 2-core machine is not a unit-test property.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.stack import Stack

from guard.log.reader import read_messages


def measure(tmp: Path, steps: int, lockstep: bool, agent: str = "tracker") -> dict[str, Any]:
    s = Stack(tmp)
    try:
        sim = s.sim("--initial-set", "secret", "--seed", "11", lockstep=lockstep)
        s.agent(agent, "--seed", "11")
        rc, err = s.run_guard("--max-steps", str(steps), lockstep=lockstep, timeout=steps * 0.2 + 120)
        if rc != 0:
            raise RuntimeError(f"guard exited {rc}: {err}")
        s.stop(sim)
    finally:
        s.close()
    lat, rtt, t_wall, t_sim = [], [], [], []
    for topic, log_ns, m in read_messages(s.log):
        if topic != "/guard/step":
            continue
        t_wall.append(log_ns * 1e-9)
        t_sim.append(m["t"])
        if m.get("latency_us") is not None:
            lat.append(m["latency_us"])
            rtt.append(m["ai_rtt_us"])
    a = np.array(lat)
    out: dict[str, Any] = {
        "steps": len(t_sim),
        "e2e_us": {
            "p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1),
            "n": int(a.size),
        },
        "ai_rtt_us": {
            "p50": round(float(np.percentile(rtt, 50)), 1),
            "p99": round(float(np.percentile(rtt, 99)), 1),
        },
    }
    if lockstep:
        out["lockstep_realtime_factor"] = round((t_sim[-1] - t_sim[0]) / (t_wall[-1] - t_wall[0]), 1)
    return out


@pytest.mark.slow
def test_e2e_latency_and_lockstep_factor(tmp_path: Path) -> None:
    res = measure(tmp_path, 2500, lockstep=True)
    assert res["e2e_us"]["n"] >= 2000
    assert res["e2e_us"]["p99"] <= 2000.0, res
    assert res["lockstep_realtime_factor"] >= 20.0, res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--realtime-seconds", type=float, default=0.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "l").mkdir()
        (Path(d) / "r").mkdir()
        out = {"lockstep": measure(Path(d) / "l", args.steps, lockstep=True)}
        if args.realtime_seconds > 0:
            n = round(args.realtime_seconds / 0.1)
            out["realtime"] = measure(Path(d) / "r", n, lockstep=False)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
