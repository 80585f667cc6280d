"""`safesec demo` end to end: three real processes over UDP MAVLink and zenoh on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def _demo(tmp: Path, *extra: str) -> dict:
    out = tmp / "summary.json"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--lockstep", "--seconds", "30", "--quiet",
         "--log", str(tmp / "g.mcap"), "--truth", str(tmp / "t.mcap"), "--json", str(out), *extra],
        capture_output=True, text=True, timeout=240,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "safe on the truth" in r.stdout
    return json.loads(out.read_text())


def test_guarded_demo_is_safe_and_opaque_and_replays(tmp_path: Path) -> None:
    s = _demo(tmp_path)
    assert s["guarded"] and s["safe_on_truth"] is True and s["witness_ok"] is True
    assert 0.0 < s["accepted_pct"] < 100.0
    # lockstep on the certified model: every step covered by the proof
    assert s["steps"] == s["covered_steps"] == 300 and s["uncovered"] == [] and s["guarantee_claimed"] is True
    r = subprocess.run([sys.executable, "-m", "sim", "replay", str(tmp_path / "g.mcap")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "identical" in r.stdout


def test_unguarded_demo_violates_safety(tmp_path: Path) -> None:
    s = _demo(tmp_path, "--no-guard")
    assert s["guarded"] is False
    assert s["safe_on_truth"] is False and s["max_speed"] > 3.0
