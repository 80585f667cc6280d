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
from typing import Any

import numpy as np
import pytest

from certificates import Certificate, load_certificate
from guard.decide.opacity import RevelationAudit
from guard.decide.robust import make_supervisor
from guard.decide.step import StepOutcome, supervise
from guard.log.mcaplog import read_log
from guard.log.recorder import McapRecorder
from guard.log.records import Timeline, step_record
from guard.log.tools import audit_log, read_flight, replay_log
from guard.view.scene import SCENE_TOPIC, TF_TOPIC, SceneBuilder
from sim.program.cli import main

CERT2 = load_certificate("quadrotor_2d")
CERT3 = load_certificate("quadrotor_3d")
SECRET_START = {2: [0.4, 0.6, -0.2, -0.5], 3: [0.4, 0.6, -0.2, -0.5, 0.25, 0.7]}


def fly_guarded(path: Path, cert: Certificate, steps: int = 200, *, seed: int = 0, ref_alt: float | None = None,
                tamper_k: int | None = None) -> list[dict[str, Any]]:
    """A guarded flight from a secret start with a random AI (some proposals outside U, some
    missing), written as the guard writes it; returns the step records."""
    setup = make_supervisor(cert, "paper", "auto")
    sup = setup.sup
    x = np.array(SECRET_START[cert.m])
    sup.reset(x)
    rec = McapRecorder(str(path), "test", scene=SceneBuilder(cert))
    options: dict[str, Any] = {"witness_policy": "paper", "lockstep": True}
    if ref_alt is not None:
        options["reference_altitude_m"] = ref_alt
    rec.write("/guard/config", {"certificate": dict(cert.raw), "sha256": cert.sha256, "version": "t",
                                "options": options, "supervisor": setup.info})
    rng = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        u_ai = rng.uniform(-2.6, 2.6, cert.m) if k % 9 else None
        xh = sup.xhat.copy()
        d = supervise(sup, x, None if u_ai is None else u_ai.tolist(), None, None)
        so = StepOutcome(k=k, t=k * cert.dt, x=x, x_measured=x, xhat=xh, u_ai=u_ai, decision=d, reason=d.reason,
                         source="measured", ai="ok" if u_ai is not None else "silent", ai_source=None,
                         guarantee=True, apply_offset_ms=0.0, events=(), hold=False)
        r = step_record(so, Timeline(time_boot_ms=round(k * cert.dt * 1000)))
        if tamper_k == k:
            r["u"] = (np.asarray(r["u"]) + 0.01).tolist()
        rec.write("/guard/step", r)
        out.append(r)
        x = cert.A @ x + cert.B @ d.u
    rec.write("/guard/event", {"t": steps * cert.dt, "level": "info", "text": "done"})
    rec.close()
    return out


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


def _truth_log(path: Path, x0: list[float], altitude: float, accel: list[float], steps: int) -> None:
    """A ``/sim/truth`` log (the sim's schema) of the sim's physics (100 Hz exact ZOH) flown with a
    constant 3-axis acceleration in armed OFFBOARD from the first record."""
    from guard.log.mcaplog import McapJsonWriter
    from sim.vehicle.dynamics import DynamicsConfig, Physics, PhysicsState
    from sim.vehicle.truth import TRUTH_SCHEMA, TRUTH_TOPIC

    physics = Physics(DynamicsConfig())
    state = PhysicsState(x=(x0[0], x0[1], x0[2], x0[3]), z=-altitude, vz=0.0, on_ground=False)
    w = McapJsonWriter(path, profile="", library="test")
    w.add_topic(TRUTH_TOPIC, "safesec.SimTruth", TRUTH_SCHEMA)
    for i in range(steps * 10 + 1):
        t = i * 0.01
        w.write(TRUTH_TOPIC, {"t": t, "step": i, "x": list(state.x), "altitude": -state.z,
                              "vertical_speed": -state.vz, "mode": "OFFBOARD", "armed": True,
                              "accel": list(state.a_applied), "accel_z": state.a_z, "failsafe": False},
                round(t * 1e9))
        state = physics.step(state, (accel[0], accel[1]), accel[2])
    w.close()


def test_an_unguarded_3d_truth_log_reveals_where_the_batch_test_says(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    _truth_log(p, [0.3, 0.0, 0.1, 0.0], 10.0 - 0.2, [0.0, 0.0, -3.0], 40)  # secret start, climbing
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
    _truth_log(p, [-0.2, 0.0, 0.0, 0.0], 10.0, [0.8, -0.5, 0.4], 30)  # non-secret, inputs in U
    a = audit_log(read_flight([p]), "quadrotor_3d")
    assert a["secret_start"] is False and a["revealed"] is False and a["truth_safe"] is True
    assert main(["audit", str(p), "--certificate", "quadrotor_3d"]) == 0
    g = tmp_path / "g.mcap"
    fly_guarded(g, CERT3, 20, ref_alt=14.0)
    assert main(["audit", str(g), "--reference-altitude", "9"]) == 2  # differs from the log's 14
    assert main(["audit", str(g), "--reference-altitude", "14"]) == 0
