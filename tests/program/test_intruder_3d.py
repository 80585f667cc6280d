"""`safesec intruder` for a three-axis certificate.

The pure view against the batch Theorem 3.6 audit on synthetic 3-D runs (positions float32-rounded
as LOCAL_POSITION_NED carries them, p_d = z + reference altitude); and real unguarded 3-D flights:
a real `safesec sim --lockstep --certificate quadrotor_3d` flown by a raw MAVLink controller
(3-axis acceleration setpoints, no guard), a real intruder process on the sim's GCS port, and
`safesec audit` of the sim's truth log: both say the same (revealed at the same k, or not).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support.jsonschema_lite import violations
from support.simproc import Gcs, SimProcess, free_port, set_mode_cmd

from certificates import load_certificate
from certificates.errors import ConfigError
from certificates.format import with_changes
from guard.decide.axes import DEFAULT_REFERENCE_ALTITUDE_M
from guard.decide.opacity import RevelationAudit, nonsecret_start_box
from guard.log.audit import audit_log
from guard.log.flight import read_flight
from guard.log.reader import read_log
from guard.view.scene import SCENE_TOPICS, TF_TOPIC
from guard.view.schema import foxglove_jsonschema
from sim.program.cli import main
from sim.program.intruder import IntruderView

CERT3 = load_certificate("quadrotor_3d")
DT_MS = CERT3.dt * 1000.0
#: SET_POSITION_TARGET_LOCAL_NED type_mask: x, y, z accelerations only (position, velocity, yaw ignored).
MASK_ACCEL_3D = 1 | 2 | 4 | 8 | 16 | 32 | 1024 | 2048


def _run(x0: np.ndarray, us: np.ndarray) -> np.ndarray:
    xs = [x0]
    for u in us:
        xs.append(CERT3.A @ xs[-1] + CERT3.B @ u)
    return np.array(xs)


def _f32(v: float) -> float:
    return float(np.float32(v))


def _feed(view: IntruderView, xs: np.ndarray, ref: float, t0: float = 700.0) -> None:
    """As LOCAL_POSITION_NED carries the run: x, y and z = p_d - ref, each float32."""
    view.position(t0, _f32(xs[0, 0]), _f32(xs[0, 2]), _f32(xs[0, 4] - ref))
    view.heartbeat(True, True)
    for k in range(1, xs.shape[0]):
        view.position(t0 + k * DT_MS, _f32(xs[k, 0]), _f32(xs[k, 2]), _f32(xs[k, 4] - ref))


def _seen(xs: np.ndarray, ref: float) -> np.ndarray:
    """The states the intruder's outputs are of: positions through float32 as received."""
    out = xs.copy()
    out[:, 0] = xs[:, 0].astype(np.float32)
    out[:, 2] = xs[:, 2].astype(np.float32)
    out[:, 4] = (xs[:, 4] - ref).astype(np.float32).astype(np.float64) + ref
    return out


@settings(max_examples=25, deadline=None)
@given(fr=st.lists(st.floats(0, 1), min_size=6, max_size=6),
       us=st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-1.5, 1.5)), min_size=1, max_size=80))
def test_a_nonsecret_3d_run_is_never_revealed(fr: list[float], us: list[tuple[float, float, float]]) -> None:
    box = nonsecret_start_box(CERT3)
    x0 = box.lower + np.array(fr) * (box.upper - box.lower)
    view = IntruderView(CERT3)
    _feed(view, _run(x0, np.array(us)), DEFAULT_REFERENCE_ALTITUDE_M)
    assert view.revealed_k is None and view.complete and view.tested == len(us) + 1


@settings(max_examples=25, deadline=None)
@given(v=st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-4, 4)), steps=st.integers(5, 120),
       ref=st.sampled_from([10.0, 4.5, 30.0]))
def test_the_live_3d_verdict_is_the_batch_audit(v: tuple[float, float, float], steps: int, ref: float) -> None:
    x0 = np.array([0.3, v[0], 0.1, v[1], -0.2, v[2]])
    xs = _run(x0, np.zeros((steps, 3)))
    view = IntruderView(CERT3, reference_alt=ref)
    _feed(view, xs, ref)
    revealed, first, _ = RevelationAudit(CERT3, steps).audit(_seen(xs, ref))
    assert view.revealed_k == (int(first[0]) if revealed[0] else None)
    assert view.summary()["reference_altitude_m"] == ref and view.summary()["n"] == 6


def test_the_altitude_is_what_reveals_and_the_reference_altitude_matters() -> None:
    """A climb the planar intruder cannot see: revealed in 3-D by the vertical channel alone; read
    with a wrong reference altitude the same stream is (wrongly) revealed at once."""
    x0 = np.array([-0.2, 0.0, 0.0, 0.0, 0.0, -3.0])  # non-secret horizontally, climbing fast
    xs = _run(x0, np.zeros((40, 3)))
    view = IntruderView(CERT3)
    _feed(view, xs, DEFAULT_REFERENCE_ALTITUDE_M)
    assert view.revealed_k is not None and view.revealed_k > 0
    planar = IntruderView(load_certificate("quadrotor_2d"))
    _feed(planar, xs, DEFAULT_REFERENCE_ALTITUDE_M)
    assert planar.revealed_k is None
    wrong = IntruderView(CERT3, reference_alt=DEFAULT_REFERENCE_ALTITUDE_M + 5.0)
    _feed(wrong, xs, DEFAULT_REFERENCE_ALTITUDE_M)
    assert wrong.revealed_k == 0


def test_a_3d_sample_without_z_is_invalid_and_bad_certificates_are_refused() -> None:
    view = IntruderView(CERT3)
    view.position(700.0, 0.0, 0.0)  # no z: cannot be p_d
    assert view.invalid == 1
    with pytest.raises(ConfigError, match="positions only"):
        IntruderView(with_changes(CERT3, **{"model.C": np.eye(6)[[0, 2, 5]]}))  # v_d as an output
    with pytest.raises(ConfigError, match="finite"):
        IntruderView(CERT3, reference_alt=float("nan"))


# --------------------------------------------------------------------------- real flights


def _fly_unguarded(tmp: Path, name: str, *, initial: str, accel: list[list[float]],
                   ref: float) -> tuple[dict, dict, str]:
    """A lockstep sim (3-D certificate) flown with 3-axis accelerations, no guard; the intruder on
    its GCS port. Returns (intruder JSON, audit of the truth log, intruder stdout)."""
    truth = tmp / f"{name}.mcap"
    out = tmp / f"{name}.intruder.json"
    ctl_port = free_port()
    sim = SimProcess("--lockstep", "--certificate", "quadrotor_3d", f"--initial-state={initial}",
                     "--reference-altitude", str(ref), "--truth", str(truth), companion=ctl_port)
    intr = subprocess.Popen(
        [sys.executable, "-m", "sim", "intruder", "--listen", f"udpin:127.0.0.1:{sim.gcs}", "--certificate",
         "quadrotor_3d", "--reference-altitude", str(ref), "--json", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ctl: Gcs | None = None
    try:  # every process ends with the test, whatever fails
        assert intr.stderr is not None
        assert "listening" in intr.stderr.readline()
        sim.start()
        assert sim.proc is not None and sim.proc.poll() is None, sim.text()
        ctl = gcs = Gcs(ctl_port, sim.address)
        state = gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 10.0)

        def setpoint(t_ms: int, a: list[float]) -> None:
            gcs.send(gcs.mav.set_position_target_local_ned_encode(
                t_ms, 1, 1, 1, MASK_ACCEL_3D, 0, 0, 0, 0, 0, 0, a[0], a[1], a[2], 0, 0))

        for _ in range(3):  # a live stream before OFFBOARD (stamped T: each advances lockstep time)
            setpoint(state.time_boot_ms, [0.0, 0.0, 0.0])
            state = gcs.wait_for(lambda m, t=state.time_boot_ms: m.get_type() == "LOCAL_POSITION_NED"
                                 and m.time_boot_ms > t, 5.0)
        assert set_mode_cmd(gcs, 6) == 0  # OFFBOARD (disarmed: the state stays frozen)
        assert gcs.command(400, 1.0) == 0  # arm in OFFBOARD, as `safesec guard --arm`
        for a in accel:
            setpoint(state.time_boot_ms, a)
            state = gcs.wait_for(lambda m, t=state.time_boot_ms: m.get_type() == "LOCAL_POSITION_NED"
                                 and m.time_boot_ms > t, 5.0)
        time.sleep(0.3)  # the last datagrams reach the intruder
    finally:
        if ctl is not None:
            ctl.close()
        sim.stop()
        intr.terminate()
        stdout, _ = intr.communicate(timeout=30)
    assert intr.returncode in (0, 1, 3), stdout[-2000:]
    audit = audit_log(read_flight([truth]), "quadrotor_3d", reference_alt=ref)
    assert main(["audit", str(truth), "--certificate", "quadrotor_3d", "--reference-altitude", str(ref),
                 "--json", str(tmp / f"{name}.audit.json")]) in (0, 1)
    assert json.loads((tmp / f"{name}.audit.json").read_text())["first_reveal_k"] == audit["first_reveal_k"]
    return json.loads(out.read_text()), audit, stdout


def test_an_unguarded_3d_climb_is_revealed_by_intruder_and_audit_at_the_same_k(tmp_path: Path) -> None:
    """Secret start (p_n 0.3, v 0.85 north and east, p_d -0.2), then 2 m/s^2 north (inside U) and a
    climb at 2.5 m/s^2 (outside U: no guard): neither the horizontal nor the vertical gap alone
    exceeds delta when the two together do."""
    ref = 12.0
    accel = [[2.0, 0.0, -2.5]] * 30
    intr, audit, stdout = _fly_unguarded(tmp_path, "climb", initial="0.3,0.85,0.1,0.85,-0.2,0",
                                         accel=accel, ref=ref)
    assert audit["secret_start"] is True and audit["revealed"] is True
    assert audit["dimensions"]["reference_altitude_m"] == ref
    assert intr["complete"] is True and intr["revealed"] is True
    assert intr["revealed_k"] == audit["first_reveal_k"]
    assert f"secret revealed at k = {intr['revealed_k']}" in stdout
    # the planar audit of the same truth log (its horizontal state) does not reveal by then
    planar = audit_log(read_flight([tmp_path / "climb.mcap"]), "quadrotor_2d")
    assert planar["first_reveal_k"] is None or planar["first_reveal_k"] > intr["revealed_k"]
    # the real sim's truth log carries the 3-D scene: every message validates, the vehicle at its true z
    got = read_log(tmp_path / "climb.mcap")
    assert got.complete
    truth_z = {round(r.message["t"], 6): -r.message["altitude"] for r in got.records if r.topic == "/sim/truth"}
    tfs = 0
    for r in got.records:
        if r.topic in SCENE_TOPICS:
            assert violations(foxglove_jsonschema(SCENE_TOPICS[r.topic]), r.message) == [], r.topic
        if r.topic == TF_TOPIC and r.message["child_frame_id"] == "vehicle":
            ts = r.message["timestamp"]
            assert r.message["translation"]["z"] == pytest.approx(truth_z[round(ts["sec"] + ts["nsec"] * 1e-9, 6)])
            tfs += 1
    assert tfs >= len(accel)


def test_an_unguarded_3d_flight_inside_u_from_a_nonsecret_start_is_not_revealed(tmp_path: Path) -> None:
    accel = [[1.5 * np.sin(0.2 * k), -1.0, 1.2 * np.cos(0.3 * k)] for k in range(40)]
    intr, audit, _ = _fly_unguarded(tmp_path, "gentle", initial="-0.2,0,0,0,0,0", accel=accel,
                                    ref=10.0)
    assert audit["secret_start"] is False and audit["revealed"] is False
    assert intr["revealed"] is False and intr["complete"] is True and intr["tested"] == len(accel) + 1
    assert intr["max_distance_to_reachable"] == pytest.approx(audit["max_distance_to_reachable"], abs=1e-3)
