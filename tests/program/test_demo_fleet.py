"""``safesec demo`` secure by default (ephemeral keys) and ``--vehicles N`` through a router."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from support.stack import guard_log

SINGLE_KEYS = {"guarded", "seconds_wall", "flight_seconds", "lockstep", "realtime_factor_with_startup",
               "realtime_factor", "safe_on_truth", "truth_max_Hx", "witness_ok", "accepted_pct",
               "guarantee_claimed", "guarantee_void_reason", "hold_commanded", "secure", "steps", "covered_steps",
               "uncovered"}  # fmt: skip


def _demo(tmp: Path, *extra: str) -> tuple[dict[str, Any], subprocess.CompletedProcess[str]]:
    out = tmp / "summary.json"
    scratch = tmp / "scratch"
    scratch.mkdir()
    env = dict(os.environ, TMPDIR=str(scratch))  # where the ephemeral key directory goes
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--lockstep", "--seconds", "8",
         "--log", str(tmp / "g.mcap"), "--truth", str(tmp / "t.mcap"), "--json", str(out), *extra],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert list(scratch.iterdir()) == [], "the ephemeral key directory was left behind"
    return json.loads(out.read_text()), r


def test_demo_is_secure_by_default_with_ephemeral_keys(tmp_path: Path) -> None:
    s, r = _demo(tmp_path)
    assert set(s) >= SINGLE_KEYS
    assert s["secure"] is True and s["safe_on_truth"] is True and s["witness_ok"] is True
    assert 0.0 < s["accepted_pct"] < 100.0  # the AI was heard over mutual TLS
    config, steps, _ = guard_log(tmp_path / "g.mcap")
    assert config["vehicle"]["signed"] is True and config["options"]["keys"]
    assert all(r_["ai"] == "ok" for r_ in steps)
    assert "ephemeral keys" in r.stderr and "step   80/80" in r.stderr  # the observer followed it


def test_demo_insecure_keeps_the_plain_links(tmp_path: Path) -> None:
    s, _ = _demo(tmp_path, "--insecure", "-q")
    assert s["secure"] is False and s["safe_on_truth"] is True
    config, _, _ = guard_log(tmp_path / "g.mcap")
    assert config["vehicle"]["signed"] is False


def test_demo_fleet_of_four_through_a_router_with_keys_per_vehicle(tmp_path: Path) -> None:
    s, r = _demo(tmp_path, "--vehicles", "4")
    assert set(s) == {"vehicles", "fleet", "machine"}
    vids = [f"uav{i}" for i in range(1, 5)]
    vehicles = s["vehicles"]
    assert [v["vehicle_id"] for v in vehicles] == vids
    for v in vehicles:
        assert set(v) >= SINGLE_KEYS
        assert v["safe_on_truth"] is True and v["witness_ok"] is True and v["secure"] is True
    assert s["fleet"]["vehicles"] == 4 and s["fleet"]["all_safe_on_truth"] and s["fleet"]["all_witness_ok"]
    starts = []
    for vid in vids:
        config, steps, _ = guard_log(tmp_path / f"g_{vid}.mcap")
        assert config["options"]["vehicle_id"] == vid and len(steps) == 80
        assert sum(st["ai"] == "ok" for st in steps) == 80
        # every input the guard took was signed by this vehicle's own AI identity
        assert {st["ai_source"] for st in steps} == {f"ai-{vid}"}
        assert config["vehicle"]["signed"] is True
        starts.append(tuple(steps[0]["x"]))
    assert len(set(starts)) == 4  # four vehicles, four secret starts
    lines = [ln for ln in r.stderr.splitlines() if "step   80/80" in ln]
    assert {ln.split()[0] for ln in lines} == set(vids)  # the fleet observer followed every vehicle
    assert "fleet: 4 vehicles, all safe: yes, all opaque: yes" in r.stdout
