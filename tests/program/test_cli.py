"""The command line: one-line errors with exit 2, cert subcommands, a small campaign."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from certificates import certificate_to_dict, load_certificate
from sim.program.cli import main

CERT = load_certificate("quadrotor_2d")


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "argv",
    [
        ["nosuch"],
        ["campaign", "--runs", "0"],
        ["campaign", "--runs", "x"],
        ["campaign", "--agent", "nobody", "--runs", "2", "--steps", "3"],
        ["campaign", "--certificate", "/nonexistent.json"],
        ["cert"],
        ["cert", "verify"],
        ["cert", "verify", "/nonexistent.json"],
        ["cert", "frobnicate", "x"],
        ["bench", "--steps", "-5"],
        ["replay", "/nonexistent.mcap"],
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        code = main(argv)
        raise SystemExit(code)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and "Traceback" not in err


@pytest.mark.parametrize("argv", [["bench", "--steps", "5", "--json"], ["campaign", "--runs", "2", "--steps", "3",
                                                                       "--json"]])
def test_an_unwritable_output_is_refused_before_the_work(argv: list[str], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*argv, str(tmp_path / "missing" / "out.json")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and "does not exist" in err.strip() and "\n" not in err.strip()


def test_a_file_that_cannot_be_written_after_the_work_is_one_line(tmp_path: Path) -> None:
    """A command whose output file fails to open (here the verifier's report) ends in one line, exit 1."""
    r = _run("cert", "verify", "quadrotor_2d", "--json", str(tmp_path / "missing" / "report.json"))
    assert r.returncode == 1 and "ALL CONDITIONS HOLD" in r.stdout
    err = r.stderr.strip()
    assert err.startswith("safesec cert: error: ") and "report.json" in err and "\n" not in err, err


def test_every_subcommand_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    """In-process (the same main as ``python -m sim``, which every process test starts): each command's
    module loads, configures its parser and prints its usage with exit 0."""
    from sim.program.cli import SUBCOMMANDS

    for name in SUBCOMMANDS:
        with pytest.raises(SystemExit) as info:
            main([name, "--help"])
        out, err = capsys.readouterr()
        assert info.value.code == 0, (name, err)
        assert out.startswith("usage: safesec " + name), (name, out[:200])


def test_cert_verify_show_and_broken_file(tmp_path: Path) -> None:
    r = _run("cert", "verify", "quadrotor_2d")
    assert r.returncode == 0 and "ALL CONDITIONS HOLD" in r.stdout
    assert "quadrotor_2d" in _run("cert", "show", "quadrotor_2d").stdout
    d = certificate_to_dict(CERT)
    d["acbf"]["Ko"] = (np.array(d["acbf"]["Ko"]) * 1.3).tolist()
    p = tmp_path / "broken.json"
    p.write_text(json.dumps(d))
    r = _run("cert", "verify", str(p))
    assert r.returncode == 1 and "Ko_in_U" in r.stdout and "FAIL" in r.stdout
    d["cbf"]["Q"][0][1] = 5.0
    p.write_text(json.dumps(d))
    r = _run("cert", "verify", str(p))
    assert r.returncode == 2 and "cbf.Q is not symmetric" in r.stderr


def test_cert_synth_writes_a_verifying_file(tmp_path: Path) -> None:
    pytest.importorskip("cvxpy")
    spec = Path(__file__).parents[2] / "certificates" / "specs" / "quadrotor_2d.toml"
    out = tmp_path / "c.json"
    r = _run("cert", "synth", str(spec), "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert _run("cert", "verify", str(out)).returncode == 0


def test_small_campaign_json(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    r = _run("campaign", "--runs", "12", "--steps", "150", "--seed", "3", "--json", str(out),
             "--plot", str(tmp_path / "c.png"), "--quiet")
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert {"runs", "steps", "seed", "seconds", "guarded", "unguarded", "guarded_central"} <= set(res)
    g = res["guarded"]
    assert g["safe_pct"] == 100.0 and g["opaque_pct"] == 100.0
    assert {"accepted_pct", "rejected_safety_pct", "rejected_security_pct"} <= set(g)
    assert res["unguarded"]["safe_pct"] < 100.0
    assert (tmp_path / "c.png").stat().st_size > 10_000
    assert "Table I" in r.stdout


def test_campaign_with_the_certified_disturbance(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    r = _run("campaign", "--runs", "8", "--steps", "300", "--witness-policy", "paper", "--quiet",
             "--disturbance", "0.002,0.01,0.002,0.01", "--json", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())["guarded_disturbed"]
    assert d["safe_pct"] == 100.0 and d["opaque_pct"] == 100.0 and d["accepted_pct"] > 0
    r = _run("campaign", "--runs", "2", "--steps", "5", "--disturbance", "0.05")
    assert r.returncode == 2 and "not covered by the certificate" in r.stderr


def test_every_program_refuses_a_certificate_that_fails_verification(tmp_path: Path) -> None:
    """campaign, sim, guard and demo refuse an unverified certificate, naming each failing check."""
    import json

    from certificates import certificate_to_dict, load_certificate

    raw = certificate_to_dict(load_certificate("quadrotor_2d"))
    raw["model"]["dt"] = 0.2  # the 0.1 s matrices with a 0.2 s period: the model no longer matches
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(raw), encoding="utf-8")
    for argv in (
        ["campaign", "--certificate", str(bad), "--runs", "2", "--steps", "5"],
        ["sim", "--certificate", str(bad), "--bind", "127.0.0.1:0"],
        ["guard", "--certificate", str(bad), "--insecure", "--vehicle", "udpin:127.0.0.1:9"],
        ["demo", "--certificate", str(bad), "--lockstep", "--seconds", "1", "--quiet"],
    ):
        r = _run(*argv)
        assert r.returncode == 2, (argv[0], r.returncode, r.stderr)
        assert "fails verification" in r.stderr and "model_zoh" in r.stderr, (argv[0], r.stderr)
        assert "Traceback" not in r.stderr
