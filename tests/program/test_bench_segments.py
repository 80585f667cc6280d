"""safesec bench --e2e: per-segment percentiles from /guard/step timelines (made-up records)."""

from __future__ import annotations

from typing import Any

from sim.program.bench_e2e import SEGMENTS, segment_percentiles


def _step(k: int, base: float, missing: str | None = None) -> dict[str, Any]:
    tl: dict[str, float | None] = {
        "stamped": base, "received": base + 0.001, "published": base + 0.0012, "proposal": base + 0.003,
        "decided": base + 0.0031, "sent": base + 0.0795, "applied": base + 0.0801,
    }
    if missing:
        tl[missing] = None
    return {"k": k, "timeline": tl, "send_lag_us": 100.0 + k, "apply_error_us": None if k % 2 else -1000.0}


def test_segments_are_differences_of_the_timeline_in_us() -> None:
    steps = [_step(k, 10.0 + 0.1 * k) for k in range(10)] + [_step(10, 11.0, missing="proposal")]
    out = segment_percentiles(steps)
    assert set(out) == {n for n, _, _ in SEGMENTS} | {"send_error_us", "apply_error_us"}
    assert out["stamped_to_received"]["n"] == 11 and abs(out["stamped_to_received"]["p50"] - 1000.0) < 1.0
    assert out["published_to_proposal"]["n"] == 10  # the step without a proposal is left out
    assert out["proposal_to_decided"]["n"] == 10
    assert abs(out["decided_to_sent"]["p50"] - 76400.0) < 1.0
    assert out["send_error_us"]["max"] == 110.0 and out["send_error_us"]["n"] == 11
    assert out["apply_error_us"]["n"] == 6 and out["apply_error_us"]["p50"] == -1000.0


def test_no_timelines_give_no_figures() -> None:
    out = segment_percentiles([{"k": 0}, {"k": 1, "timeline": {"stamped": "bad"}}])
    assert all(v is None for v in out.values())
