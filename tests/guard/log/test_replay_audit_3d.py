"""`safesec replay` and `safesec audit` for the certificate the log carries, 2-D and 3-D.

Guarded flights are flown in-process by the real Supervisor (guard.decide.robust.make_supervisor, the
certificate's disturbance bound, decisions through guard.decide.step.supervise as the guard makes them),
recorded with the guard's own McapRecorder (hash chain, Foxglove scene) from records.step_record,
and read back by the real CLI. Unguarded 3-D flights are truth logs written by the sim's own
TruthRecorder from VehicleCore states (x horizontal, altitude, vertical speed).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support.flights import fly_guarded, truth_log

from certificates import Certificate, load_certificate
from guard.decide.opacity import RevelationAudit
from guard.log.audit import audit_log
from guard.log.flight import read_flight
from guard.log.reader import read_log
from guard.log.recorder import McapRecorder
from guard.log.replay import replay_log
from guard.view.scene import SCENE_TOPIC, TF_TOPIC
from sim.program.cli import main

CERT2 = load_certificate("quadrotor_2d")
CERT3 = load_certificate("quadrotor_3d")


@pytest.mark.parametrize("cert", [CERT2, CERT3], ids=lambda c: c.name)
def test_a_guarded_flight_replays_identically_and_audits_safe_and_opaque(tmp_path: Path, cert: Certificate) -> None:
    p = tmp_path / "g.mcap"
    steps = fly_guarded(p, cert)
    assert {len(s["x"]) for s in steps} == {cert.n} and {len(s["u"]) for s in steps} == {cert.m}
    assert {s["verdict"] for s in steps} >= {"accepted", "no_proposal", "rejected_invalid"}
    res = replay_log(read_flight([p]))
    assert res["replayed"] == len(steps) and res["differences"] == []
    assert main(["replay", str(p)]) == 0
    assert main(["audit", str(p), "--json", str(tmp_path / "a.json")]) == 0
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["safe"] and a["witness_ok"] and a["opaque"] and a["secret_start"]
    assert a["chain"]["status"] == "ok"
    assert ("dimensions" in a) == (cert.n == 6)


def test_a_3d_replay_finds_a_changed_input_and_audit_a_broken_witness(tmp_path: Path) -> None:
    p = tmp_path / "g.mcap"
    fly_guarded(p, CERT3, 80, tamper_k=33)
    res = replay_log(read_flight([p]))
    assert [d["k"] for d in res["differences"]] == [33] and "u differs" in res["differences"][0]["what"]
    assert main(["replay", str(p)]) == 1


def test_a_3d_witness_that_leaves_delta_in_altitude_only_fails_the_audit(tmp_path: Path) -> None:
    """The log's x moved by 2.5 m in p_d from k = 50 on (a recorded state the witness cannot
    explain within delta): the audit names the step."""
    p = tmp_path / "g.mcap"
    steps = fly_guarded(tmp_path / "ok.mcap", CERT3, 100)
    rec = McapRecorder(str(p), "test")
    cfg = read_flight([tmp_path / "ok.mcap"]).config
    assert cfg is not None
    rec.write("/guard/config", cfg)
    for s in steps:
        if s["k"] >= 50:
            s["x"][4] += 2.5
        rec.write("/guard/step", s)
    rec.close()
    a = audit_log(read_flight([p]))
    assert a["witness_ok"] is False and "k = 50" in a["witness_reason"]
    assert main(["audit", str(p)]) == 1


def test_the_3d_guard_log_scene_draws_true_positions_and_validates(tmp_path: Path) -> None:
    from support.jsonschema_lite import violations

    from guard.view.scene import SCENE_TOPICS
    from guard.view.schema import foxglove_jsonschema

    p = tmp_path / "g.mcap"
    steps = fly_guarded(p, CERT3, 60, ref_alt=14.0)
    got = read_log(p)
    assert got.complete
    for r in got.records:
        if r.topic in SCENE_TOPICS:
            assert violations(foxglove_jsonschema(SCENE_TOPICS[r.topic]), r.message) == [], r.topic
    tfs = [r.message for r in got.records if r.topic == TF_TOPIC and r.message["child_frame_id"] == "vehicle"]
    assert len(tfs) == len(steps)
    for tf, s in zip(tfs, steps, strict=True):
        assert tf["translation"]["z"] == pytest.approx(-14.0 + s["x"][4])  # z_NED = z_ref + p_d
    scenes = [r.message for r in got.records if r.topic == SCENE_TOPIC]
    ball = next(e for e in scenes[1]["entities"] if e["id"] == "witness")["spheres"][1]
    assert ball["size"]["z"] == pytest.approx(2 * CERT3.delta)


def test_an_unguarded_3d_truth_log_reveals_where_the_batch_test_says(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    truth_log(p, [0.3, 0.0, 0.1, 0.0], 10.0 - 0.2, [0.0, 0.0, -3.0], 40)  # secret start, climbing
    a = audit_log(read_flight([p]), "quadrotor_3d")
    xs = [np.array([*m["x"], 10.0 - m["altitude"], -m["vertical_speed"]])
          for m in (r.message for r in read_log(p).records if r.topic == "/sim/truth")][::10]
    revealed, first, _ = RevelationAudit(CERT3, len(xs) - 1).audit(np.array(xs))
    assert a["secret_start"] is True and a["revealed"] is True and a["first_reveal_k"] == int(first[0])
    assert revealed[0]
    assert audit_log(read_flight([p]), "quadrotor_2d")["revealed"] is False  # the plane sees nothing
    assert main(["audit", str(p), "--certificate", "quadrotor_3d"]) == 1
    # read against another reference altitude, the start is not even in X0's altitude band
    assert audit_log(read_flight([p]), "quadrotor_3d", reference_alt=12.0)["first_reveal_k"] == 0


def test_a_3d_truth_log_inside_u_is_not_revealed_and_flag_conflicts_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    truth_log(p, [-0.2, 0.0, 0.0, 0.0], 10.0, [0.8, -0.5, 0.4], 30)  # non-secret, inputs in U
    a = audit_log(read_flight([p]), "quadrotor_3d")
    assert a["secret_start"] is False and a["revealed"] is False and a["truth_safe"] is True
    assert main(["audit", str(p), "--certificate", "quadrotor_3d"]) == 0
    g = tmp_path / "g.mcap"
    fly_guarded(g, CERT3, 20, ref_alt=14.0)
    assert main(["audit", str(g), "--reference-altitude", "9"]) == 2  # differs from the log's 14
    assert main(["audit", str(g), "--reference-altitude", "14"]) == 0
