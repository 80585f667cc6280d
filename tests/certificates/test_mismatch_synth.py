"""Synthesis for a mismatch budget (certificates.synthesis, the robust stages): a small budget gives a
certificate the numpy verifier passes with every budget check; a budget beyond what the sets allow
is reported infeasible with the condition that binds, and nothing claims it."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest

from certificates.errors import ConfigError
from certificates.format import parse_certificate
from certificates.spec import build_spec, check_spec, load_spec
from certificates.synthesis import StageInfeasible, synthesize
from certificates.verify import verify

SPEC = Path(__file__).resolve().parents[2] / "certificates" / "specs" / "px4_lag_2d.toml"


def _spec(**mismatch: object) -> dict:
    obj = tomllib.loads(SPEC.read_text())
    obj = copy.deepcopy(obj)
    obj["mismatch"].update(mismatch)
    obj["synthesis"]["relax"] = False
    return obj


def test_a_small_budget_synthesises_and_verifies_with_every_budget_check() -> None:
    obj = _spec(process_w=[0.0002, 0.004, 0.01] * 2, estimate_e=[0.005, 0.01, 0.02] * 2, delay=0.002,
                tau_range=[0.145, 0.155])
    obj["synthesis"].update(rho=0.99, rho_o=0.99, coverage=2.0)
    assert check_spec(obj) == []
    cert_obj = synthesize(build_spec(obj), diagnose=False)
    assert cert_obj["mismatch"]["delay"] == 0.002 and cert_obj["model"]["tau"] == 0.15
    assert cert_obj["synthesis"]["stage1"]["eta_rounds"] >= 2  # the estimate-error gain fixed point ran
    rep = verify(parse_certificate(cert_obj))
    assert rep.ok, rep.failure_lines()
    for name in ("S_mismatch_invariant", "SO_mismatch_invariant", "K_in_U_mismatch", "Ko_in_U_mismatch"):
        assert rep.check(name).passed


def test_a_budget_the_sets_cannot_hold_is_infeasible_and_says_why() -> None:
    obj = _spec(delay=0.02)
    with pytest.raises(StageInfeasible, match=r"stage 1 \(CBF\).*without \(III.3\)"):
        synthesize(build_spec(obj), diagnose=True)


def test_robust_w_and_a_budget_are_not_both_taken(tmp_path: Path) -> None:
    text = SPEC.read_text().replace("[synthesis]\n", "[synthesis]\nrobust_w = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n")
    path = tmp_path / "both.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"synthesis\.robust_w: give the disturbance as mismatch\.process_w"):
        load_spec(path)
