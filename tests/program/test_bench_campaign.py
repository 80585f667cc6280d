"""`safesec bench --campaign`: what it runs, compares and reports (no timing is asserted)."""

from __future__ import annotations

import pytest

from sim.program.bench import bench_campaign
from sim.program.campaign import run_campaign


def test_bench_campaign_reports_table_i_on_every_executor_and_the_ratios_it_measured() -> None:
    res = bench_campaign("quadrotor_2d", scalar_runs=2, repeats=1)
    # the contract of `bench --campaign --json`
    for key in ("batched_us_per_run_step", "scalar_us_per_run_step", "speedup"):
        assert res[key] > 0.0, key
    # the ratios of the unrounded times, rounded to 0.1: within 0.06 of the rounded times' ratio
    assert res["speedup"] == pytest.approx(res["scalar_us_per_run_step"] / res["batched_us_per_run_step"], abs=0.06)
    assert res["speedup_chunk1000"] == pytest.approx(res["scalar_us_per_run_step"]
                                                     / res["batched_us_per_run_step_chunk1000"], abs=0.06)
    assert (res["runs"], res["steps"], res["chunk_runs"], res["scalar_runs_timed"]) == (300, 600, 1000, 2)
    # Table I itself: the bench ran the campaign the CLI runs (it raises if the two workers' guarded
    # block differs from the local one's)
    table = run_campaign("quadrotor_2d", "tracker", 300, 600, 0, quiet=True)
    assert res["accepted_pct"] == table["guarded"]["accepted_pct"]
    p2 = res["processes_2_workers"]
    assert set(p2) == {"seconds", "cpu_seconds", "seconds_both_policies", "cpu_seconds_both_policies"}
    # the workers' CPU time is counted (the driver alone does next to nothing)
    assert all(v > 0.0 for v in p2.values()) and p2["cpu_seconds"] >= 0.5 * res["cpu_seconds"]
    assert 0.0 < res["chunk_peak_mb"] < 1024.0
    # the breakdown: every part of the guarded arm's loop, for both chunk sizes
    for R in ("300", "1000"):
        pt = res["parts_us_per_run_step"][R]
        assert set(pt) == {"setup", "agent", "supervisor", "model", "loop", "statistics"}
        assert pt["agent"] > 0.0 and pt["supervisor"] > 0.0 and pt["model"] > 0.0 and pt["loop"] >= 0.0
