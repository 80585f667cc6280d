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


def test_guarded_demo_is_safe_and_opaque_and_replays(guarded_demo_30s: tuple[Path, dict, str]) -> None:
    tmp_path, s, stdout = guarded_demo_30s  # the flight test_intruder.py also judges (tests/conftest.py)
    assert "safe on the truth" in stdout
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


def _load_processes() -> set[int]:
    """The pids of running ``--load`` processes (marked in their command line)."""
    from sim.program.demo import LOAD_MARK

    found = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if LOAD_MARK.encode() in (d / "cmdline").read_bytes().split(b"\0"):
                    found.add(int(d.name))
            except OSError:
                continue
    return found


def test_load_processes_run_beside_the_flight_and_stop_with_it(tmp_path: Path) -> None:
    """--load N starts N CPU-bound processes for a measurement under load, states them and the load
    average in the summary, and stops them with the flight."""
    before = _load_processes()
    out = tmp_path / "summary.json"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--lockstep", "--seconds", "3", "--quiet", "--load", "2",
         "--log", str(tmp_path / "g.mcap"), "--truth", str(tmp_path / "t.mcap"), "--json", str(out)],
        capture_output=True, text=True, timeout=240,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(out.read_text())
    m = s["machine"]
    assert m["load_processes"] == 2 and len(m["load_average_before"]) == 3 and len(m["load_average_after"]) == 3
    assert _load_processes() - before == set()
    bad = subprocess.run([sys.executable, "-m", "sim", "demo", "--load", "-1"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--load" in bad.stderr
