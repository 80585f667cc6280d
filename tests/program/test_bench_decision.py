"""`safesec bench --decision`: what it counts and compares (no timing is asserted)."""

from __future__ import annotations

from sim.program.bench_decision import bench_decision


def test_the_decision_step_per_certificate_side_by_side() -> None:
    res = bench_decision(("quadrotor_2d", "px4_lag_2d"), steps_total=60, seed=2, rounds=1)
    assert res["reference"] == "quadrotor_2d ungated step p99"
    q, lag = res["certificates"]["quadrotor_2d"], res["certificates"]["px4_lag_2d"]
    assert q["deadman"] == "DeadmanCheck" and lag["deadman"] == "LagDeadmanCheck"
    for r in (q, lag):
        v = r["verdicts"]
        # every step has one verdict; the dead-man rejections are among the safety rejections
        assert r["steps"] == 600 == sum(n for k, n in v.items() if k not in ("deadman_rejected",
                                                                              "fallback_not_deadman_safe"))
        assert v["deadman_rejected"] <= v.get("rejected_safety", 0)
        assert set(r["step_us"]) == set(r["ungated_step_us"]) == set(r["deadman_margin_us"]) == {"p50", "p99", "max"}
        assert r["p99_ratio_to_reference"] > 0.0 and r["p50_ratio_to_reference"] > 0.0
    assert q["p99_ratio_to_reference"] == round(q["step_us"]["p99"] / q["ungated_step_us"]["p99"], 2)
    # the guard core's whole step decides the recorded steps as supervise did (the states are the
    # model's own, so every step is covered on these planar certificates)
    for r in (q, lag):
        assert set(r["core_step_us"]) == {"p50", "p99", "max"} and r["core_p99_ratio_to_reference"] > 0.0
        assert r["core_verdicts"] == {k: n for k, n in r["verdicts"].items()
                                      if k not in ("deadman_rejected", "fallback_not_deadman_safe") and n}
