"""Certificate format, verification and synthesis."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from certificates import (
    CertificateError,
    certificate_to_dict,
    load_certificate,
    parse_certificate,
    save_certificate,
    verify,
    with_changes,
)

CERT = load_certificate("quadrotor_2d")


def _dict() -> dict:
    return json.loads(json.dumps(certificate_to_dict(CERT)))


def test_shipped_certificate_verifies_with_margin() -> None:
    report = verify(CERT)
    assert report.ok, report.table()
    for check in report.checks:
        assert check.margin > 1e-4, check  # room to spare, not a hair
    assert report.figures["rho_S"] < 1.0
    assert report.figures["coverage_of_S"] >= 1.0  # Proj_x(S_O) covers the whole of S


def test_shipped_certificate_records_how_it_was_made() -> None:
    syn = CERT.raw["synthesis"]
    assert syn["solver"] and "command" in syn and "spec" in syn
    assert CERT.raw["verification"]["ok"] is True


def test_shipped_certificate_matches_paper_model() -> None:
    dt = 0.1
    a = np.array([[1, dt], [0, 1]])
    b = np.array([[dt * dt / 2], [dt]])
    assert np.allclose(CERT.A, np.kron(np.eye(2), a))
    assert np.allclose(CERT.B, np.kron(np.eye(2), b))
    assert CERT.delta == 2.0
    assert np.allclose(CERT.input_box.upper, [2, 2])


@pytest.mark.parametrize(
    "change, name",
    [
        ({"acbf.Ko": (CERT.Ko * 1.3)}, "Ko_in_U"),
        ({"cbf.Q": (CERT.Q * 1.02)}, "S_in_safe_set"),
        ({"cbf.K": (CERT.K * 0.0)}, "S_invariant"),
        ({"acbf.Qo": (CERT.Qo * 1.05)}, "output_within_delta"),
        ({"xhat0_set": {"lower": [0.0, 0, -0.01, 0], "upper": [0.01, 0, 0.01, 0]}}, "xhat0_in_X0_minus_Xs"),
    ],
)
def test_broken_certificate_fails_naming_the_condition(change: dict, name: str) -> None:
    report = verify(with_changes(CERT, **change))
    assert not report.ok
    assert name in [c.name for c in report.failed], report.table()


def test_q_stretched_past_the_fence_fails() -> None:
    Q = CERT.Q.copy()
    Q[0, 0] *= 1.01  # position extent beyond |p_n| <= 100
    report = verify(with_changes(CERT, **{"cbf.Q": Q}))
    assert [c.name for c in report.failed] == ["S_in_safe_set"] or "S_in_safe_set" in [
        c.name for c in report.failed
    ]


def test_paper_printed_matrices_do_not_verify() -> None:
    """DESIGN.md: the paper's rounded Qo is not even positive definite."""
    Qo = 1e5 * np.array(
        [
            [4.737, -0.062, 0, 0, 4.737, -0.062, 0, 0],
            [-0.062, 0.002, 0, 0, -0.062, 0.002, 0, 0],
            [0, 0, 4.760, -0.062, 0, 0, 4.760, -0.063],
            [0, 0, -0.062, 0.002, 0, 0, -0.062, 0.002],
            [4.737, -0.062, 0, 0, 4.737, -0.062, 0, 0],
            [-0.062, 0.002, 0, 0, -0.062, 0.002, 0, 0],
            [0, 0, 4.760, -0.062, 0, 0, 4.760, -0.062],
            [0, 0, -0.063, 0.002, 0, 0, -0.062, 0.002],
        ]
    )
    Qo = (Qo + Qo.T) / 2
    report = verify(with_changes(CERT, **{"acbf.Qo": Qo}))
    assert not report.ok
    assert "Qo_pd" in [c.name for c in report.failed]


def test_non_symmetric_q_is_rejected_naming_the_key() -> None:
    d = _dict()
    d["cbf"]["Q"][0][1] += 1.0
    with pytest.raises(CertificateError, match=r"cbf\.Q is not symmetric"):
        parse_certificate(d)


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (lambda d: d.pop("delta"), r"missing key 'delta'"),
        (lambda d: d["acbf"].pop("Ko"), r"missing key 'acbf\.Ko'"),
        (lambda d: d["cbf"].__setitem__("Q", [[1.0, 0.0], [0.0, 1.0]]), r"cbf\.Q has shape 2x2"),
        (lambda d: d["model"].__setitem__("dt", "0.1"), r"model\.dt must be a number"),
        (lambda d: d["input_box"].__setitem__("lower", [-2.0]), r"input_box\.lower has length 1"),
        (lambda d: d.__setitem__("format", "other/9"), r"format is 'other/9'"),
        (lambda d: d["cbf"].__setitem__("c1", -1.0), r"cbf\.c1 must be > 0"),
        (lambda d: d.__setitem__("initial_set", []), r"initial_set must be a non-empty list"),
        (lambda d: d["secret_set"].__setitem__("upper", [-1.0, 0, 0, 0]), r"secret_set has lower > upper"),
    ],
)
def test_malformed_certificates_give_one_line_errors(mutate, pattern: str) -> None:  # type: ignore[no-untyped-def]
    d = _dict()
    mutate(d)
    with pytest.raises(CertificateError, match=pattern) as info:
        parse_certificate(d)
    assert "\n" not in str(info.value)


def test_non_finite_numbers_in_file_are_rejected(tmp_path: Path) -> None:
    text = json.dumps(_dict()).replace('"delta": 2.0', '"delta": NaN')
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(CertificateError, match="non-finite"):
        load_certificate(p)


def test_invalid_json_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.json"
    p.write_text("{ not json")
    with pytest.raises(CertificateError, match="invalid JSON at line 1"):
        load_certificate(p)
    with pytest.raises(CertificateError, match="no such shipped name or file"):
        load_certificate("no_such_certificate")


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "c.json"
    save_certificate(CERT, p)
    back = load_certificate(p)
    assert back.sha256 == CERT.sha256
    assert np.array_equal(back.Qo, CERT.Qo)


def test_synthesis_reproduces_a_verifying_certificate() -> None:
    pytest.importorskip("cvxpy")
    from certificates.synthesis import load_spec, synthesize

    spec = load_spec(Path(__file__).parents[2] / "certificates" / "specs" / "quadrotor_2d.toml")
    cert = parse_certificate(synthesize(spec))
    report = verify(cert)
    assert report.ok, report.table()
    # Same problem, same optimum (up to solver accuracy) as the shipped file.
    assert np.allclose(cert.Q, CERT.Q, rtol=1e-3, atol=1e-3)
