"""``safesec cert synth`` writes only a verifying certificate and reports what it did."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from certificates import certificate_to_dict, load_certificate, verify, with_changes

pytest.importorskip("cvxpy")

SPEC = Path(__file__).parents[2] / "certificates" / "specs" / "quadrotor_2d.toml"
TEXT = SPEC.read_text(encoding="utf-8")


def _spec(tmp_path: Path, *replace: tuple[str, str]) -> Path:
    text = TEXT
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / "spec.toml"
    p.write_text(text, encoding="utf-8")
    return p


def _synth(spec: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim", "cert", "synth", str(spec), "-o", str(out), *extra],
                          capture_output=True, text=True, timeout=600)


def test_shipped_spec_synthesises_a_certificate_that_verifies(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    r = _synth(SPEC, out)
    assert r.returncode == 0, r.stderr
    cert = load_certificate(str(out))
    assert verify(cert).ok
    assert cert.raw["model"]["kind"] == "double_integrator"
    assert cert.raw["synthesis"]["notes"] == [] and cert.raw["synthesis"]["relax"] is True
    assert "note:" not in r.stderr


def test_infeasible_stage_is_relaxed_and_reported(tmp_path: Path) -> None:
    """|p| <= 50, |v| <= 5: infeasible at coverage 4; the search finds coverage 2."""
    spec = _spec(tmp_path, ("lower = [-100.0, -3.0, -100.0, -3.0]", "lower = [-50.0, -5.0, -50.0, -5.0]"),
                 ("upper = [100.0, 3.0, 100.0, 3.0]", "upper = [50.0, 5.0, 50.0, 5.0]"))
    out = tmp_path / "c.json"
    r = _synth(spec, out)
    assert r.returncode == 0, r.stderr
    assert "note: stage 2 (ACBF) is infeasible at coverage 4, rho_o 0.998; relaxed to coverage 2" in r.stderr
    cert = load_certificate(str(out))
    assert verify(cert).ok and cert.raw["synthesis"]["coverage"] == 2.0
    assert any("relaxed to coverage 2" in n for n in cert.raw["synthesis"]["notes"])


def test_infeasible_without_relax_says_which_stage_and_condition(tmp_path: Path) -> None:
    spec = _spec(tmp_path, ("robust_w = [0.002, 0.01, 0.002, 0.01]", "robust_w = [0.05, 0.3, 0.05, 0.3]"),
                 ("relax = true", "relax = false"))
    out = tmp_path / "c.json"
    r = _synth(spec, out)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert lines[0].startswith("safesec cert: synthesis failed: stage 1 (CBF) SDP is infeasible (tried rho 0.998)")
    assert "it becomes feasible without (III.3) invariance of S" in lines[0]
    assert lines[-1] == "safesec cert: nothing written" and "Traceback" not in r.stderr
    assert not out.exists()


def test_solver_failure_is_reported_never_replaced(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    r = _synth(_spec(tmp_path, ('solver = "CLARABEL"', 'solver = "MOSEK"')), out)
    installed = __import__("cvxpy").installed_solvers()
    if "MOSEK" in installed:
        pytest.skip("MOSEK is installed here")
    assert r.returncode == 1 and "every solver of the spec failed (MOSEK:" in r.stderr
    assert "no answer of another solver is used" in r.stderr and not out.exists()
    # an explicit fallback list is honoured, and its use reported
    r = _synth(_spec(tmp_path, ('solver = "CLARABEL"', 'solver = ["MOSEK", "CLARABEL"]')), out)
    assert r.returncode == 0, r.stderr
    assert "note: stage 1 (CBF): solver MOSEK failed" in r.stderr and "using the spec's fallback CLARABEL" in r.stderr
    cert = load_certificate(str(out))
    assert cert.raw["synthesis"]["solver"] == ["MOSEK", "CLARABEL"] and verify(cert).ok


def test_a_certificate_that_fails_verification_is_not_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """The gate itself: whatever synthesis returns, only a verifying certificate reaches the file."""
    import certificates.synthesis as synthesis
    from sim.program.cli import main

    shipped = load_certificate("quadrotor_2d")
    bad = certificate_to_dict(with_changes(shipped, **{"acbf.Ko": shipped.Ko * 1.3}))
    bad["synthesis"] = {**bad["synthesis"], "notes": []}

    def fake(spec: Any, diagnose: bool = True) -> dict[str, Any]:
        return json.loads(json.dumps(bad))

    monkeypatch.setattr(synthesis, "synthesize", fake)
    out = tmp_path / "c.json"
    out.write_text("previous")
    code = main(["cert", "synth", str(SPEC), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert "not written: the synthesised certificate fails verification (1 checks):" in err
    assert "safesec cert:   Ko_in_U (cd.3): max_i sup_SO |Ko_i z| / ubar_i <= 1: value 1.299" in err
    assert "array(" not in err and out.read_text() == "previous"


@pytest.mark.slow
def test_robust_max_finds_the_largest_certified_scale(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    r = _synth(SPEC, out, "--robust-max", "--rel-tol", "0.1")
    assert r.returncode == 0, r.stderr
    cert = load_certificate(str(out))
    rob = cert.raw["synthesis"]["robust_max"]
    assert verify(cert).ok and 1.0 <= rob["scale"] < rob["first_failing_scale"] <= rob["scale"] * 1.2
    assert np.allclose(cert.raw["robust"]["w_bound"], np.array([0.002, 0.01, 0.002, 0.01]) * rob["scale"])
    assert "largest certified disturbance: robust_w x" in r.stdout
