"""replay / audit over real MCAP files (synthetic flights written with the real writer)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from certificates import load_certificate
from guard import Supervisor
from guard.log.audit import audit_log
from guard.log.flight import read_flight
from guard.log.replay import replay_log
from guard.log.writer import McapJsonWriter
from sim.program.cli import main

CERT = load_certificate("quadrotor_2d")
ANY = {"type": "object"}


def _write_guarded(path: Path, steps: int = 200, tamper_k: int | None = None, kill_at: int | None = None) -> None:
    sup = Supervisor(CERT)
    x = np.array([0.5, 0.85, 0.3, 0.85])
    sup.reset(x)
    w = McapJsonWriter(path)
    for topic in ("/guard/config", "/guard/step", "/guard/event"):
        w.add_topic(topic, topic, ANY)
    w.write("/guard/config", {"certificate": dict(CERT.raw), "sha256": CERT.sha256, "version": "t",
                              "options": {"witness_policy": "paper"}, "supervisor": {}}, 0)
    rng = np.random.default_rng(0)
    for k in range(steps):
        u_ai = rng.uniform(-2, 2, 2).tolist() if k % 7 else None
        xh = sup.xhat
        d = sup.step(x, u_ai)
        verdict = d.verdict
        if tamper_k == k:
            verdict = "rejected_safety" if d.verdict == "accepted" else "accepted"
        w.write("/guard/step", {"k": k, "t": k * 0.1, "x": x.tolist(), "xhat": xh.tolist(), "u_ai": u_ai,
                                "u": d.u.tolist(), "uhat": d.uhat.tolist(), "verdict": verdict,
                                "reason": d.reason, "barrier": d.barrier, "barrier_o": d.barrier_o,
                                "solve_us": d.solve_us}, int(k * 1e8))
        x = CERT.A @ x + CERT.B @ d.u
        if kill_at is not None and k == kill_at:
            w.flush()
            return  # no close(): a killed guard
    w.close()


def test_replay_identical_and_audit_ok(tmp_path: Path) -> None:
    p = tmp_path / "g.mcap"
    _write_guarded(p)
    res = replay_log(read_flight([p]))
    assert res["replayed"] == 200 and res["differences"] == []
    a = audit_log(read_flight([p]))
    assert a["safe"] and a["witness_ok"] and a["opaque"] and a["secret_start"]
    assert main(["replay", str(p)]) == 0
    assert main(["audit", str(p), "--json", str(tmp_path / "a.json")]) == 0
    assert json.loads((tmp_path / "a.json").read_text())["witness_ok"] is True


def test_replay_reports_a_tampered_verdict(tmp_path: Path) -> None:
    p = tmp_path / "g.mcap"
    _write_guarded(p, tamper_k=13)
    res = replay_log(read_flight([p]))
    assert [d["k"] for d in res["differences"]] == [13]
    assert main(["replay", str(p)]) == 1


def test_truncated_log_replays_what_is_intact(tmp_path: Path) -> None:
    p = tmp_path / "g.mcap"
    _write_guarded(p, kill_at=120)
    res = replay_log(read_flight([p]))
    assert 100 <= res["replayed"] <= 121 and res["differences"] == []


def test_unguarded_truth_audit_reveals(tmp_path: Path) -> None:
    p = tmp_path / "truth.mcap"
    w = McapJsonWriter(p)
    w.add_topic("/sim/truth", "truth", ANY)
    x = np.array([0.5, 0.85, 0.0, 0.0])
    t = 0.0
    for _k in range(80):
        for _ in range(10):  # 100 Hz physics, exact ZOH of a = 2 north
            w.write("/sim/truth", {"t": t, "x": x.tolist()}, int(t * 1e9))
            dt = 0.01
            x = np.array([x[0] + dt * x[1] + dt * dt, x[1] + 2 * dt, x[2], x[3]])
            t += dt
    w.close()
    a = audit_log(read_flight([p]), "quadrotor_2d")
    assert a["guarded"] is False and a["revealed"] and a["safe"] is False  # |v| > 3 by the end
    assert main(["audit", str(p), "--certificate", "quadrotor_2d"]) == 1


def test_audit_and_replay_reject_non_mcap(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "x.mcap"
    p.write_text("hello")
    assert main(["replay", str(p)]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and err.count("\n") == 1
