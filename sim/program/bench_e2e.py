"""End-to-end figures for ``safesec bench --e2e``: the real stack, three processes on loopback.

A lockstep demo flight (sim + guard + tracker over UDP MAVLink and zenoh) of ``steps`` control
periods; the guard records per step ``latency_us``, the time from the AI setpoint's arrival (zenoh
callback) to its SET_POSITION_TARGET_LOCAL_NED leaving the guard. The real-time factor is the
simulated flight time over the wall time of the engaged flight.

Then a real-time flight (``realtime_seconds``, default 30 s) whose ``/guard/step`` timelines give
each segment of the chain its percentiles (:func:`segment_percentiles`): state stamped -> received
-> published to the AI -> proposal in -> decided -> sent -> applied (the vehicle's report), plus
the send-instant error (sent - scheduled) and the application error (applied - intended).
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
from guard.log.reader import read_messages

__all__ = ["SEGMENTS", "bench_e2e", "segment_percentiles"]

#: The chain's segments, (name, from, to) over the ``timeline`` of a /guard/step record.
SEGMENTS = (
    ("stamped_to_received", "stamped", "received"),
    ("received_to_published", "received", "published"),
    ("published_to_proposal", "published", "proposal"),
    ("proposal_to_decided", "proposal", "decided"),
    ("decided_to_sent", "decided", "sent"),
    ("sent_to_applied", "sent", "applied"),
)
PERCENTILES = (50, 99, 99.9)


def _pct(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    out = {f"p{p:g}": round(float(np.percentile(a, p)), 1) for p in PERCENTILES}
    out["max"] = round(float(a.max()), 1)
    out["n"] = int(a.size)
    return out


def segment_percentiles(steps: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-segment percentiles (us) of /guard/step records' timelines, plus ``send_error_us``
    and ``apply_error_us``; a segment with an endpoint missing in a step is left out for it."""
    seg: dict[str, list[float]] = {name: [] for name, _, _ in SEGMENTS}
    send, app = [], []
    for m in steps:
        tl = m.get("timeline") or {}
        for name, a, b in SEGMENTS:
            if isinstance(tl.get(a), int | float) and isinstance(tl.get(b), int | float):
                seg[name].append((float(tl[b]) - float(tl[a])) * 1e6)
        if isinstance(m.get("send_lag_us"), int | float):
            send.append(float(m["send_lag_us"]))
        if isinstance(m.get("apply_error_us"), int | float):
            app.append(float(m["apply_error_us"]))
    out: dict[str, Any] = {name: _pct(v) for name, v in seg.items()}
    out["send_error_us"] = _pct(send)
    out["apply_error_us"] = _pct(app)
    return out


def bench_e2e(certificate: str = "quadrotor_2d", steps: int = 2500, realtime_seconds: float = 30.0) -> dict[str, Any]:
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
        segments: dict[str, Any] | None = None
        if realtime_seconds > 0:
            r = subprocess.run(
                [sys.executable, "-m", "sim", "demo", "--quiet", "--seconds", f"{realtime_seconds:g}",
                 "--certificate", certificate, "--log", log + ".rt", "--truth", truth + ".rt"],
                capture_output=True, text=True, timeout=realtime_seconds + 120.0,
            )
            if r.returncode != 0:
                raise SafesecError(f"e2e bench: real-time demo failed: {r.stderr.strip().splitlines()[-1:]}")
            segments = segment_percentiles([m for _, _, m in read_messages(log + ".rt", ["/guard/step"])])
            segments["held"] = "model guarantee:        held" in r.stdout
    if not lat:
        raise SafesecError("e2e bench: the guard log has no latency_us records")
    a = np.array(lat)
    return {
        "e2e_us": {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1)},
        "e2e_steps": int(a.size),
        "lockstep_realtime_factor": summary.get("realtime_factor"),
        "lockstep_realtime_factor_with_startup": summary.get("realtime_factor_with_startup"),
        "e2e_safe_on_truth": summary.get("safe_on_truth"),
        "realtime_seconds": realtime_seconds,
        "realtime_segments_us": segments,
    }
