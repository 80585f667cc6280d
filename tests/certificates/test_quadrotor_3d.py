"""The shipped 3D certificate ("Three dimensions"): n = 6, m = 3, an altitude band."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from certificates import load_certificate, require_verified
from certificates.model import double_integrator, position_output

SPEC = Path(__file__).parents[2] / "certificates" / "specs" / "quadrotor_3d.toml"
CERT = load_certificate("quadrotor_3d")


def test_shipped_3d_certificate_verifies_with_margin() -> None:
    report = require_verified(CERT)
    for check in report.checks:
        assert check.margin > 1e-4, check
    assert report.figures["coverage_of_S"] >= 1.0
    assert CERT.raw["model"]["kind"] == "double_integrator"


def test_3d_conventions_follow_design_md() -> None:
    """x = [p_n, v_n, p_e, v_e, p_d, v_d], u = [a_n, a_e, a_d], y = the three positions."""
    assert (CERT.n, CERT.m, CERT.q) == (6, 3, 3)
    A, B = double_integrator(0.1, 3)
    assert np.array_equal(CERT.A, A) and np.array_equal(CERT.B, B)
    assert np.array_equal(CERT.C, position_output(3))
    # the safe box: |p_d| <= 8 m about the reference altitude, |v_d| <= 1.5 m/s, as stated
    half = 1.0 / np.max(np.abs(CERT.H), axis=0)
    assert np.allclose(half, [100, 3, 100, 3, 8, 1.5])
    assert np.allclose(CERT.input_box.upper, [2, 2, 1.5])
    assert "altitude band" in CERT.description and "vertical speed" in CERT.description


def test_3d_sets_extend_the_paper_sets_in_altitude() -> None:
    cert2 = load_certificate("quadrotor_2d")
    keep = [0, 1, 2, 3]
    assert np.array_equal(CERT.secret_set.lower[keep], cert2.secret_set.lower)
    assert np.array_equal(CERT.secret_set.upper[keep], cert2.secret_set.upper)
    assert CERT.secret_set.upper[4] > 0 > CERT.secret_set.lower[4]
    assert CERT.delta == cert2.delta


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_3d_synthesis_reproduces_a_verifying_certificate(tmp_path: Path) -> None:
    pytest.importorskip("cvxpy")
    out = tmp_path / "q3.json"
    r = subprocess.run([sys.executable, "-m", "sim", "cert", "synth", str(SPEC), "-o", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    require_verified(load_certificate(str(out)))
