"""``safesec campaign --sweep``: a grid of settings, one table, every rate with its 95 % interval."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from certificates import load_certificate
from certificates.errors import ConfigError
from sim.program.campaign import run_campaign
from sim.program.chunks import mean_ci, wilson
from sim.program.sweep import parse_sweeps, sweep_table

CERT = load_certificate("quadrotor_2d")
BASE = {"agent": ["tracker"], "witness-policy": ["paper"], "disturbance": [None], "loss-timeout": [None]}


def test_sweeps_make_a_grid_in_order_and_refuse_bad_values() -> None:
    combos = parse_sweeps(["agent=random,adversarial", "loss-timeout=none,0.5,1"], CERT, BASE)
    assert [(c["agent"], c["loss-timeout"]) for c in combos] == [
        (a, t) for a in ("random", "adversarial") for t in (None, 0.5, 1.0)]
    assert all(c["witness-policy"] == "paper" and c["disturbance"] is None for c in combos)
    combos = parse_sweeps(["disturbance=0,0.002:0.01:0.002:0.01", "witness-policy=central,paper"], CERT, BASE)
    assert [c["disturbance"] for c in combos] == [None, None, (0.002, 0.01, 0.002, 0.01), (0.002, 0.01, 0.002, 0.01)]
    for bad in (["speed=1,2"], ["agent=nobody"], ["loss-timeout=-1"], ["disturbance=5"],
                ["agent=random", "agent=tracker"],
                ["witness-policy=both"], ["agent"]):
        with pytest.raises(ConfigError):
            parse_sweeps(bad, CERT, BASE)


def test_the_budget_key_runs_the_budget_arm_of_a_single_campaign() -> None:
    from sim.program.campaign import run_sweep

    lag = load_certificate("px4_lag_2d")
    combos = parse_sweeps(["budget=off,on"], lag, BASE)
    assert [c["budget"] for c in combos] == [False, True]
    res = run_sweep("px4_lag_2d", combos, 5, 60, 3, chunk_size=2, quiet=True)
    single = run_campaign("px4_lag_2d", "tracker", 5, 60, 3, quiet=True, budget=True, chunk_size=3)
    off, on = res["sweep"]["rows"]
    assert (off["budget"], on["budget"]) == (False, True)
    skip = ("witness_policy", "mismatch")
    assert on["guarded"] == {k: v for k, v in single["guarded_budget"].items() if k not in skip}
    assert off["guarded"] == {k: v for k, v in single["guarded"].items() if k != "witness_policy"}
    assert on["guarded"] != off["guarded"]
    for bad in (["budget=maybe"], ["budget=on", "disturbance=0.001"]):
        with pytest.raises(ConfigError):
            parse_sweeps(bad, lag, BASE)
    with pytest.raises(ConfigError):
        parse_sweeps(["budget=on"], CERT, BASE)  # no budget stated


def test_intervals() -> None:
    assert wilson(0, 10) == (0.0, 27.75)
    assert wilson(5, 10) == (23.66, 76.34)
    assert wilson(10, 10) == (72.25, 100.0)
    # per-run rates 10/20, 12/20, 14/20: mean 60 %, sample sd 10 points, 95 % half-width 1.96 * 10 / sqrt(3)
    lo, hi = mean_ci(10 + 12 + 14, 100 + 144 + 196, 3, 20)
    assert (lo, hi) == (round(60 - 1.959963984540054 * 10 / 3**0.5, 2), round(60 + 1.959963984540054 * 10 / 3**0.5, 2))


def test_cli_sweep_table_json_and_plot_agree_with_single_campaigns(tmp_path: Path) -> None:
    out, png = tmp_path / "s.json", tmp_path / "s.png"
    r = subprocess.run([sys.executable, "-m", "sim", "campaign", "--runs", "4", "--steps", "40", "--seed", "2",
                        "--witness-policy", "paper", "--sweep", "agent=tracker,adversarial",
                        "--sweep", "loss-timeout=none,0.5", "--executor", "processes", "--workers", "2",
                        "--chunk-size", "2", "--quiet", "--json", str(out), "--plot", str(png)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    rows = res["sweep"]["rows"]
    assert [(x["agent"], x["loss_timeout"]) for x in rows] == [
        ("tracker", None), ("tracker", 0.5), ("adversarial", None), ("adversarial", 0.5)]
    assert "Sweep" in r.stdout and "adversarial" in r.stdout and png.stat().st_size > 10_000
    for x in rows:
        for block in (x["guarded"], x["unguarded"]):
            assert block["ci95"]["runs"] == 4
            for key, ci in block["ci95"].items():
                if key != "runs":
                    assert ci[0] <= block[key] <= ci[1], (key, block)
    single = run_campaign("quadrotor_2d", "adversarial", 4, 40, 2, ("paper",), quiet=True, loss_timeout=0.5)
    def arm(block: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in block.items() if k != "witness_policy"}

    assert rows[3]["guarded"] == arm(single["guarded_deadman"])
    assert rows[2]["guarded"] == arm(single["guarded"]) and rows[2]["unguarded"] == single["unguarded"]
    r = subprocess.run([sys.executable, "-m", "sim", "campaign", "--runs", "2", "--steps", "3", "--sweep", "gain=1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--sweep" in r.stderr


def test_guarded_only_gives_the_same_guarded_figures_without_the_unguarded_arm(tmp_path: Path) -> None:
    """--guarded-only: the guarded arm of the same runs, identical; no unguarded arm run, its JSON
    null, its per-run lines absent, its column '-' (one campaign and a sweep)."""
    full = run_campaign("quadrotor_2d", "tracker", 6, 60, 3, ("paper",), quiet=True,
                        runs_out=str(tmp_path / "full.jsonl"))
    only = run_campaign("quadrotor_2d", "tracker", 6, 60, 3, ("paper",), quiet=True, unguarded=False,
                        runs_out=str(tmp_path / "only.jsonl"))
    assert only["unguarded"] is None and full["unguarded"] is not None
    assert only["guarded"] == full["guarded"] and "_unguarded" not in only
    lines = [json.loads(s) for s in (tmp_path / "full.jsonl").read_text().splitlines()]
    kept = [json.loads(s) for s in (tmp_path / "only.jsonl").read_text().splitlines()]
    assert kept == [x for x in lines if x.get("arm") != "unguarded"] and len(kept) < len(lines)
    out = tmp_path / "s.json"
    r = subprocess.run([sys.executable, "-m", "sim", "campaign", "--runs", "3", "--steps", "30", "--guarded-only",
                        "--witness-policy", "paper", "--sweep", "agent=tracker,random", "--quiet",
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["sweep"]["rows"]
    assert [x["unguarded"] for x in rows] == [None, None] and all(x["guarded"]["ci95"]["runs"] == 3 for x in rows)
    assert r.stdout.rstrip().endswith("-")


def test_sweep_table_columns_stay_apart_with_wide_cells() -> None:
    """A per-state disturbance bound (a list once the result is JSON) and 100 % intervals: every
    column keeps two spaces from the next and starts where its header does."""
    def block(pct: float) -> dict[str, Any]:
        keys = ("safe_pct", "opaque_pct", "accepted_pct", "rejected_security_pct", "revealed_pct")
        return {**{k: pct for k in keys}, "ci95": {"runs": 400, **{k: [max(pct - 1, 0.0), pct] for k in keys}}}

    rows = [{"agent": "tracker", "witness_policy": "paper", "disturbance": [0.001, 0.001, 0.001, 0.001],
             "loss_timeout": 0.5, "budget": False, "guarded": block(100.0), "unguarded": block(13.5)},
            {"agent": "adversarial", "witness_policy": "central", "disturbance": [0.001, 0.002, 0.001, 0.002],
             "loss_timeout": None, "budget": True, "guarded": block(44.58), "unguarded": None}]
    res = {"runs": 400, "steps": 200, "seed": 0, "certificate": "quadrotor_2d", "seconds": 1.0,
           "sweep": {"rows": json.loads(json.dumps(rows))}}
    head, cols, *lines = sweep_table(res).splitlines()
    assert "n = 400 runs" in head
    assert lines[0].startswith("tracker      paper    0.001 ")
    assert " 0.001:0.002:0.001:0.002 " in lines[1] and lines[1].rstrip().endswith("-")
    assert "100.00 [99.00, 100.00]  100.00 [99.00, 100.00]" in lines[0]
    starts = [cols.index(name) for name in ("witness", "disturbance", "loss", "budget")]
    for line in lines:
        assert all(line[s - 2 : s] == "  " and line[s] != " " for s in starts), line
    assert len({len(x) for x in (cols, lines[0])}) == 1
