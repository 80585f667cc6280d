"""The one ZOH model, and verify's model checks: dt and C tampering is caught."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from certificates import (
    CertificateError,
    CertificateNotVerified,
    certificate_to_dict,
    load_certificate,
    require_verified,
    save_certificate,
    verify,
    with_changes,
)
from certificates.model import (
    detect_double_integrator,
    double_integrator,
    is_double_integrator,
    position_output,
    zoh_mismatch,
)

CERT = load_certificate("quadrotor_2d")


def test_model_is_the_paper_zoh_with_pairs_per_axis() -> None:
    A, B = double_integrator(0.1)
    assert np.array_equal(A, np.kron(np.eye(2), [[1.0, 0.1], [0.0, 1.0]]))
    assert np.array_equal(B, np.kron(np.eye(2), [[0.1 * 0.1 / 2], [0.1]]))
    assert np.array_equal(A, CERT.A) and np.array_equal(B, CERT.B)
    assert np.array_equal(position_output(2), CERT.C)
    A3, B3 = double_integrator(0.1, axes=3)
    assert A3.shape == (6, 6) and B3.shape == (6, 3) and position_output(3).shape == (3, 6)
    # exact ZOH: composing two half steps with the same input is one full step
    Ah, Bh = double_integrator(0.05, 3)
    assert np.allclose(Ah @ Ah, A3) and np.allclose(Ah @ Bh + Bh, B3)
    A0, B0 = double_integrator(0.0)
    assert np.array_equal(A0, np.eye(4)) and not B0.any()


def test_consistency_helpers() -> None:
    assert is_double_integrator(CERT.A, CERT.B, 0.1)
    assert not is_double_integrator(CERT.A, CERT.B, 0.2)
    assert "(they are the ZOH of dt = 0.1)" in str(zoh_mismatch(CERT.A, CERT.B, 0.2))
    assert "dt must be" in str(zoh_mismatch(CERT.A, CERT.B, 0.0))
    assert detect_double_integrator(CERT.A, CERT.B) == pytest.approx(0.1)
    assert detect_double_integrator(CERT.A * 0.99, CERT.B) is None
    with pytest.raises(ValueError, match="dt must be"):
        double_integrator(float("nan"))


def test_shipped_certificate_passes_the_model_checks() -> None:
    report = require_verified(CERT)
    assert report.check("C_full_row_rank").passed and report.check("model_zoh").passed


@pytest.mark.parametrize(
    "change, name, text",
    [
        ({"model.dt": 0.2}, "model_zoh", "ZOH double integrator of dt = 0.1; model.dt = 0.2"),
        ({"model.C": np.zeros((2, 4))}, "C_full_row_rank", "must have full row rank"),
        ({"model.C": np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])}, "C_full_row_rank", "full row rank"),
        ({"model.kind": "double_integrator", "model.dt": 0.05}, "model_zoh", "model.dt = 0.05 (they are the ZOH"),
        ({"model.kind": "hovercraft"}, "model_zoh", "model.kind 'hovercraft' is unknown"),
    ],
)
def test_tampered_model_fails_with_one_line_per_check(change: dict, name: str, text: str) -> None:
    cert = with_changes(CERT, **change)
    assert name in [c.name for c in verify(cert).failed]
    with pytest.raises(CertificateNotVerified) as info:
        require_verified(cert)
    err = info.value
    assert isinstance(err, CertificateError)
    lines = str(err).splitlines()
    assert "fails verification" in lines[0] and len(lines) == 1 + len(err.report.failed)
    assert any(line.strip().startswith(name) and text in line for line in lines[1:]), lines
    assert "array(" not in str(err) and "Check(" not in str(err)


def test_declared_double_integrator_with_the_right_dt_verifies() -> None:
    assert verify(with_changes(CERT, **{"model.kind": "double_integrator"})).ok


@pytest.mark.parametrize("change, name", [({"model.dt": 0.2}, "model_zoh"), ({"model.C": [[0.0] * 4] * 2},
                                                                            "C_full_row_rank")])
def test_cert_verify_cli_refuses_tampered_models(tmp_path: Path, change: dict, name: str) -> None:
    obj = json.loads(json.dumps(certificate_to_dict(CERT)))
    for dotted, value in change.items():
        a, b = dotted.split(".")
        obj[a][b] = value
    p = tmp_path / "t.json"
    save_certificate(obj, p)
    r = subprocess.run([sys.executable, "-m", "sim", "cert", "verify", str(p)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout
    assert f"FAILED: {name}" in r.stdout
