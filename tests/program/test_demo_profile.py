"""`safesec demo --profile px4` end to end (lockstep, real processes): under the profile every step is
covered and the audit passes; other shapes within the profile's bounds stay covered; beyond the budget
coverage is lost with its reason named and resumes; a flight beyond the profile says so; a certificate
that does not cover the profile is refused in one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from sim.vehicle.profile import PROFILES

PX4 = PROFILES["px4"]
REASONS = {"beyond_bound", "attitude_mismatch", "outside_S", "outside_SO", "measured_unsafe", "beyond_timing_bound",
           "hold"}


def _demo(tmp: Path, seconds: float, *extra: str) -> tuple[dict[str, Any], str]:
    out = tmp / "summary.json"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--profile", "px4", "--lockstep", "--seconds", str(seconds), "--quiet",
         "--log", str(tmp / "g.mcap"), "--truth", str(tmp / "t.mcap"), "--json", str(out), *extra],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(out.read_text()), r.stdout


def _audit(tmp: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim", "audit", str(tmp / "g.mcap"), str(tmp / "t.mcap")],
                          capture_output=True, text=True, timeout=120)


def test_under_the_profile_every_step_is_covered_and_the_audit_passes(tmp_path: Path) -> None:
    s, stdout = _demo(tmp_path, 15)
    assert s["steps"] == s["covered_steps"] == 150 and s["uncovered"] == [] and s["guarantee_claimed"] is True
    assert s["coverage_on_truth"]["checked"] == 150 and s["coverage_on_truth"]["beyond"] == 0
    assert s["safe_on_truth"] is True and s["witness_ok"] is True and 0.0 < s["accepted_pct"] < 100.0
    rec = s["profile"]
    lo, hi = PX4.tau_range
    assert rec["profile"] == "px4" and rec["within_profile"] is True and lo <= rec["tau"] <= hi
    assert "vehicle profile:        profile px4: tau" in stdout and "certificate px4_lag_2d" in stdout
    r = _audit(tmp_path)
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    assert "coverage on the truth: 150 covered steps within the budget's estimate error" in r.stdout
    # the log replays as flown (the vertex check), and as a what-if with the level of the triangle inequality
    rep = subprocess.run([sys.executable, "-m", "sim", "replay", str(tmp_path / "g.mcap")], capture_output=True,
                         text=True, timeout=120)
    assert rep.returncode == 0 and "all verdicts and inputs identical" in rep.stdout, rep.stdout + rep.stderr
    what = tmp_path / "whatif.json"
    rep = subprocess.run([sys.executable, "-m", "sim", "replay", str(tmp_path / "g.mcap"), "--per-step-check", "box",
                          "--json", str(what)], capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0 and "what-if, the box per-step check" in rep.stdout, rep.stdout + rep.stderr
    w = json.loads(what.read_text())
    assert w["replayed"] == 150 and w["per_step_check"] == "box"
    assert w["accepted"]["log"] == round(s["accepted_pct"] * 150 / 100)


@pytest.mark.parametrize("shape", [
    ("--wind", "0.1,0"),  # the whole bound as a constant wind, no gusts
    ("--wind=-0.05,0.05", "--gust-tau", "0.3"),  # wind plus fast gusts
    ("--tau-scale", "0.95"),  # both ends of the stated range
    # the guard's default (auto) measures a from ATTITUDE here: the budget does not cover the model-only
    # a_hat's drift at tau 1.05 x nominal (0.05 m/s^2 stated; the model mode's steps are rightly uncovered,
    # attitude_mismatch: test_guard_stack_lag)
    ("--tau-scale", "1.05"),
    ("--noise-shape", "uniform", "--delay-shape", "fixed"),  # white estimate error, always the whole delay
])
def test_other_shapes_within_the_profile_stay_covered(tmp_path: Path, shape: tuple[str, ...]) -> None:
    s, _ = _demo(tmp_path, 8, *shape)
    assert s["profile"]["within_profile"] is True, s["profile"]["beyond"]
    assert s["steps"] == s["covered_steps"] == 80 and s["uncovered"] == [], s["uncovered"][:5]
    assert s["safe_on_truth"] is True and s["witness_ok"] is True
    assert _audit(tmp_path).returncode == 0


def test_beyond_the_budget_coverage_is_lost_with_its_reason_and_resumes(tmp_path: Path) -> None:
    """Gusts of up to 1 m/s^2 (ten times the bound): the residuals leave the budget's bound while a gust
    is strong; coverage resumes when it eases. The flight's record says it was beyond the profile."""
    s, stdout = _demo(tmp_path, 20, "--gust-scale", "10")
    assert s["profile"]["within_profile"] is False
    assert s["profile"]["beyond"] == ["wind + gusts up to 1 m/s^2, beyond the stated 0.1"]
    assert "BEYOND the profile's bounds: wind + gusts up to 1 m/s^2" in stdout
    unc = s["uncovered"]
    assert unc and s["guarantee_claimed"] is False and s["covered_steps"] == s["steps"] - len(unc)
    assert {u["reason"] for u in unc} <= REASONS and "beyond_bound" in {u["reason"] for u in unc}
    first = min(u["k"] for u in unc)
    gone = {u["k"] for u in unc}
    assert any(k not in gone for k in range(first + 1, s["steps"])), "coverage never resumed"
    assert "not covered: k " in stdout and "(beyond_bound)" in stdout
    assert isinstance(s["safe_on_truth"], bool)  # the truth is judged on its own, covered or not


def test_a_tau_outside_the_stated_range_is_named(tmp_path: Path) -> None:
    s, stdout = _demo(tmp_path, 8, "--tau-scale", "1.2")
    assert s["profile"]["within_profile"] is False and s["profile"]["tau"] == pytest.approx(0.18)
    (why,) = s["profile"]["beyond"]
    assert why.startswith("tau 0.18 s outside the stated range [0.1425, 0.1575]")
    assert "BEYOND the profile's bounds: tau 0.18 s" in stdout


def test_a_certificate_that_does_not_cover_the_profile_is_refused_in_one_line(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "sim", "demo", "--profile", "px4", "--certificate", "quadrotor_2d",
                        "--lockstep", "--seconds", "2", "--quiet"], capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("safesec demo: error: profile px4 does not match certificate quadrotor_2d")
    r = subprocess.run([sys.executable, "-m", "sim", "sim", "--profile", "px4", "--certificate", "quadrotor_2d"],
                       capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "does not match certificate quadrotor_2d" in lines[0], r.stderr


def test_three_axes_under_the_profile_only_the_watched_vertical_a_costs_coverage(tmp_path: Path) -> None:
    """px4_lag_3d: the lag, the wind and the gusts on the vertical axis too (the profile's bounds per
    axis). Every step is covered but those where the model-only vertical a's running error bound
    leaves the budget's (accel_bound), and those are named."""
    s, stdout = _demo(tmp_path, 10, "--certificate", "px4_lag_3d")
    assert s["profile"]["axes"] == 3 and len(s["profile"]["wind"]) == 3 and s["profile"]["within_profile"] is True
    assert s["steps"] == 100 and 0 < s["covered_steps"] < 100
    assert s["covered_steps"] + len(s["uncovered"]) == 100 and {u["reason"] for u in s["uncovered"]} == {"accel_bound"}
    assert "the model-only vertical a could not be shown within the budget there" in stdout
    assert s["safe_on_truth"] is True and s["witness_ok"] is True and "certificate px4_lag_3d" in stdout
    assert _audit(tmp_path).returncode == 0
