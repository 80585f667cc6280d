"""`safesec demo --certificate certificates/data/quadrotor_3d.json --lockstep`: sim, guard and the
tracker agent with the 3-axis certificate (n = 6, m = 3), signed MAVLink and zenoh mTLS with an
ephemeral key directory, then replay and audit of the logs it wrote."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from certificates import load_certificate
from guard.log.reader import read_messages

CERT3 = Path(__file__).resolve().parents[2] / "certificates" / "data" / "quadrotor_3d.json"


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_the_3d_demo_flies_and_the_model_guarantee_holds(tmp_path: Path) -> None:
    log, truth, out = tmp_path / "g.mcap", tmp_path / "t.mcap", tmp_path / "s.json"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--certificate", str(CERT3), "--lockstep", "--quiet",
         "--log", str(log), "--truth", str(truth), "--json", str(out)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert "model guarantee:        held at every step" in r.stdout, r.stdout
    s = json.loads(out.read_text())
    assert s["guarded"] and s["secure"] and s["safe_on_truth"] is True and s["witness_ok"] is True
    assert s["guarantee_claimed"] is True and 0.0 < s["accepted_pct"] < 100.0
    steps = [m for t, _, m in read_messages(log, ["/guard/step"])]
    cert = load_certificate(CERT3)
    assert len(steps) == round(s["flight_seconds"] / cert.dt)
    assert all(len(m["x"]) == 6 and len(m["u"]) == 3 for m in steps)
    config = next(m for t, _, m in read_messages(log, ["/guard/config"]))
    assert config["reference_altitude_m"] == 10.0
    X = np.array([m["x"] for t, _, m in read_messages(truth, ["/sim/truth"])])
    assert X.shape[1] == 6 and np.all(cert.H @ X.T <= 1.0)
    assert np.ptp(X[:, 4]) > 0.0  # the vertical axis moved: it is flown, not held
    for cmd in (["replay", str(log)], ["audit", str(log), str(truth)]):
        res = subprocess.run([sys.executable, "-m", "sim", *cmd], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, (cmd, res.stdout[-1000:], res.stderr[-1000:])


def test_the_unguarded_3d_demo_violates_safety_and_reveals_the_secret(tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--certificate", str(CERT3), "--lockstep", "--quiet", "--no-guard",
         "--seconds", "30", "--log", str(tmp_path / "g.mcap"), "--truth", str(tmp_path / "t.mcap"), "--json", str(out)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(out.read_text())
    assert s["guarded"] is False and s["safe_on_truth"] is False and s["revealed"] is True
    X = np.array([m["x"] for t, _, m in read_messages(tmp_path / "t.mcap", ["/sim/truth"])])
    assert X.shape[1] == 6 and np.max(load_certificate(CERT3).H @ X.T) > 1.0


def test_the_3d_demo_flies_at_a_given_reference_altitude_and_a_planar_one_refuses_it(tmp_path: Path) -> None:
    log, truth = tmp_path / "g.mcap", tmp_path / "t.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--certificate", str(CERT3), "--lockstep", "--quiet",
         "--seconds", "5", "--reference-altitude", "15", "--intruder", "--log", str(log), "--truth", str(truth)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert "secret not revealed" in r.stdout, r.stdout
    config = next(m for t, _, m in read_messages(log, ["/guard/config"]))
    assert config["reference_altitude_m"] == 15.0
    armed = [m for t, _, m in read_messages(truth, ["/sim/truth"]) if m.get("armed")]
    # the flight starts at the reference (a secret start: |p_d(0)| <= 0.3 m) and stays in the band around it
    assert abs(armed[0]["altitude"] - 15.0) <= 0.3 + 0.02
    assert all(7.0 <= m["altitude"] <= 23.0 for m in armed)
    bad = subprocess.run([sys.executable, "-m", "sim", "demo", "--lockstep", "--reference-altitude", "15"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "planar" in bad.stderr and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
