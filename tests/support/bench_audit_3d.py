"""Cost of reading a flight, 2-D against 3-D (not a test). Writes, in a temporary directory, a
600-step guarded log (the real Supervisor and McapRecorder, tests/support/flights.py's
``fly_guarded``) and a 600-step unguarded truth log (6001 physics records at 100 Hz) for each
certificate, then times the real CLI in-process (``safesec replay``, ``safesec audit``), the batch
Theorem 3.6 audit (RevelationAudit build + audit of one run) and the live intruder's per-step
work (IntruderView.position: ReachableOutputs.distance + advance). Prints medians.

    PYTHONPATH=$PWD:$PWD/tests python tests/support/bench_audit_3d.py
"""

from __future__ import annotations

import contextlib
import io
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "guard"))

from certificates import load_certificate
from guard.decide.opacity import RevelationAudit
from sim.program.cli import main
from sim.program.intruder import IntruderView
from support.flights import fly_guarded, truth_log

STEPS = 600


def _time(fn, repeat: int = 3) -> float:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def main_bench() -> None:
    tmp = Path(tempfile.mkdtemp())
    for name in ("quadrotor_2d", "quadrotor_3d"):
        cert = load_certificate(name)
        g = tmp / f"{name}.guard.mcap"
        t = tmp / f"{name}.truth.mcap"
        fly_guarded(g, cert, STEPS)
        x0 = [0.3, 0.5, 0.1, 0.5]
        truth_log(t, x0, 10.0 - 0.2, [2.5, 0.0, -2.0], STEPS)
        rep = _time(lambda g=g: main(["replay", str(g)]))
        aud = _time(lambda g=g: main(["audit", str(g)]))
        aut = _time(lambda t=t, name=name: main(["audit", str(t), "--certificate", name]))
        batch = _time(lambda cert=cert: RevelationAudit(cert, STEPS).audit(np.zeros((STEPS + 1, cert.n))), 5)
        view = IntruderView(cert)
        view.position(0.0, 0.0, 0.0, -10.0)
        view.heartbeat(True, True)
        per = []
        for k in range(1, STEPS + 1):
            s = time.perf_counter()
            view.position(k * 100.0, 0.01 * k, 0.0, -10.0)
            per.append(time.perf_counter() - s)
        print(f"{name}: replay {STEPS} steps {rep:.3f} s | audit guarded {aud:.3f} s | audit truth "
              f"(Theorem 3.6, {STEPS * 10 + 1} records) {aut:.3f} s | RevelationAudit {STEPS} steps "
              f"{batch * 1e3:.1f} ms"
              f" | intruder per step median {statistics.median(per) * 1e6:.0f} us, max {max(per) * 1e6:.0f} us")


if __name__ == "__main__":
    main_bench()
