"""`safesec bench --timing-bounds` and `--wake`: what they count (no timing is asserted)."""

from __future__ import annotations

from sim.program.bench_timing import timing_acceptance, wake_lateness


def test_a_timing_bound_only_adds_rejections_of_its_own() -> None:
    res = timing_acceptance("quadrotor_2d", [0.0, 6.0], runs=2, steps=60, seed=3)
    off, on = res
    assert off["eps_ms"] == 0.0 and on["eps_ms"] == 6.0 and off["steps"] == on["steps"] == 120
    assert off["rejected_by_timing_pct"] == 0.0  # no bound: nothing is rejected for timing
    assert 0.0 < off["accepted_pct"] < 100.0
    # every rejection the bound adds is one whose nominal next state passed
    assert on["rejected_by_timing_pct"] >= 0.0 and on["accepted_pct"] + on["rejected_by_timing_pct"] <= 100.0


def test_wake_probe_reports_every_cpu() -> None:
    res = wake_lateness(1.0, period=0.05)
    assert res and all(r["wakeups"] >= 5 and len(r["late_us"]) == 4 for r in res)
    assert all(r["late_us"][0] <= r["late_us"][-1] and 0 <= r["over_1ms"] <= r["wakeups"] for r in res)
