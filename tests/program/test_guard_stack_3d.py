"""A 3-axis certificate (n = 6, m = 3) flown for real: ``safesec sim`` and ``safesec guard`` as
processes over UDP MAVLink 2 and zenoh on loopback (lockstep, --insecure, fresh ports), an AI
answering in the test over real zenoh, a raw pymavlink ground station on the sim's GCS port, the
MCAP logs read back. Also the one-line refusal of a certificate the vehicle link cannot serve.
"""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.simproc import Gcs
from support.stack import ENV, PY, Stack, guard_log, truth_log

from certificates import load_certificate
from guard import Supervisor
from guard.ai.session import open_session
from guard.decide.axes import TYPE_MASK_ACCEL_XYZ

CERT3 = load_certificate("quadrotor_3d")
REF_ALT = 10.0
STEPS = 150



class Responder:
    """The AI, in the test: answers every <ns>/state with three accelerations (a tracker toward the
    origin with hostile bursts), every 7th with two numbers (a wrong length the guard must count)."""

    def __init__(self, endpoint: str, ns: str = "safesec/uav1") -> None:
        self.session = open_session(connect=[endpoint], role="ai", namespace=ns)
        self.token = self.session.liveliness().declare_token(f"{ns}/ai/alive")
        self.pub = self.session.declare_publisher(f"{ns}/ai/setpoint")
        self.states: list[dict[str, Any]] = []
        self.sub = self.session.declare_subscriber(f"{ns}/state", self._on_state)

    def _on_state(self, sample: Any) -> None:
        msg = json.loads(sample.payload.to_bytes())
        self.states.append(msg)
        k, x = int(msg["k"]), np.asarray(msg["x"], dtype=float)
        if k % 7 == 3:
            accel = [0.0, 0.0]
        elif (k // 15) % 2:  # hostile: full input along the velocity, toward the fences
            accel = [float(h * (np.sign(x[2 * i + 1]) or 1.0)) for i, h in enumerate(CERT3.input_box.upper)]
        else:
            accel = np.clip(-0.2 * x[0::2] - 0.8 * x[1::2], CERT3.input_box.lower, CERT3.input_box.upper).tolist()
        self.pub.put(json.dumps({"k": k, "accel": accel}))

    def close(self) -> None:
        self.sub.undeclare()
        self.token.undeclare()
        self.session.close()


class Listener:
    """Every POSITION_TARGET_LOCAL_NED a raw pymavlink ground station gets from the sim."""

    def __init__(self, gcs: Gcs) -> None:
        self.gcs = gcs
        self.targets: list[Any] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            for m in self.gcs.recv_once(0.05):
                if m.get_type() == "POSITION_TARGET_LOCAL_NED":
                    self.targets.append(m)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.gcs.close()


def _connect(endpoint: str, guard: subprocess.Popen[bytes], timeout: float = 30.0) -> Responder:
    """The responder, once the guard's zenoh endpoint accepts (the guard opens it after its checks)."""
    end = time.monotonic() + timeout
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    while True:
        assert guard.poll() is None, guard.communicate()[1].decode(errors="replace")
        with socket.socket() as s:
            if s.connect_ex((host, int(port))) == 0:
                break
        assert time.monotonic() < end, "the guard never listened"
        time.sleep(0.1)
    return Responder(endpoint)


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_a_3d_certificate_flies_in_lockstep_end_to_end(stack: Stack) -> None:
    gcs = Listener(Gcs(stack.gcs, ("127.0.0.1", stack.bind)))
    ai: Responder | None = None
    try:
        sim = stack.sim("--certificate", "quadrotor_3d", "--initial-set", "secret", "--seed", "3",
                        "--reference-altitude", str(REF_ALT))
        guard = stack.guard("--certificate", "quadrotor_3d", "--max-steps", str(STEPS))
        ai = _connect(stack.zenoh, guard)  # the guard listens; it waits for the AI's token
        _, err_b = guard.communicate(timeout=240)
        rc, err = guard.returncode, err_b.decode(errors="replace")
        stack.stop(sim)  # the truth log finished (footer written) before it is read
    finally:
        if ai is not None:
            ai.close()
        gcs.close()
    assert rc == 0, err
    config, steps, events = guard_log(stack.log)
    assert config["reference_altitude_m"] == REF_ALT
    assert len(steps) == STEPS and all(len(r["x"]) == 6 and len(r["u"]) == 3 for r in steps)
    assert all(r["guarantee"] for r in steps), [e["text"] for e in events if e["level"] == "error"]
    verdicts = {r["verdict"] for r in steps}
    assert {"accepted", "rejected_safety"} <= verdicts
    # the wrong-length answers never reached the vehicle: counted, fallen back
    short = [r for r in steps if r["k"] % 7 == 3]
    assert short and all(r["ai"] == "malformed:wrong_length" and r["u_ai"] is None for r in short)
    stop_line = next(e["text"] for e in events if e["text"].startswith("stopping"))
    assert "wrong_length" in stop_line
    # the AI got the certificate's 6 numbers; x0 was in X0 (secret start: p_d, v_d drawn too)
    assert ai.states and all(len(s["x"]) == 6 for s in ai.states)
    assert CERT3.in_initial_set(np.array(steps[0]["x"]), 1e-6)

    truth = truth_log(stack.truth)
    X = np.array([m["x"] for m in truth])
    assert X.shape[1] == 6
    assert np.all(CERT3.H @ X.T <= 1.0), "the truth left the safe box (altitude band included)"
    alt = np.array([m["altitude"] for m in truth])
    assert np.allclose(alt, REF_ALT - X[:, 4], atol=1e-9)  # p_d = z - z_ref, z_ref = -REF_ALT

    # disturbances off: the truth at the step instants follows x(k+1) = A x(k) + B u(k) (II.9),
    # u as the vehicle got it (float32), up to float64 rounding over ten physics steps
    by_step = {int(m["step"]): np.array(m["x"]) for m in truth}
    period = round(CERT3.dt * 100)
    k_steps = [round(r["t"] * 100) for r in steps]
    pairs = 0
    skipped = []
    for r, s0, s1 in zip(steps, k_steps, k_steps[1:], strict=False):
        if s1 - s0 != period or s0 not in by_step or s1 not in by_step:
            skipped.append((r["k"], s0, s1, s0 in by_step, s1 in by_step))
            continue
        u32 = np.array(r["u"], dtype=np.float32).astype(np.float64)  # MAVLink carries float32
        pred = CERT3.A @ by_step[s0] + CERT3.B @ u32
        assert np.allclose(by_step[s1], pred, rtol=0, atol=1e-9), r["k"]
        pairs += 1
    assert pairs == STEPS - 1, skipped
    # and the guard's measurements are the truth up to float32
    for r, s in zip(steps, k_steps, strict=True):
        assert np.allclose(np.array(r["x"]), by_step[s], rtol=1e-6, atol=1e-6)

    # the ground station saw the guard's setpoints as x/y/z accelerations (type_mask 3135, afz)
    ours = [m for m in gcs.targets if m.type_mask == TYPE_MASK_ACCEL_XYZ]
    assert ours and not [m for m in gcs.targets if m.type_mask == 3387]
    sent = {tuple(np.float32(v) for v in r["u"]) for r in steps}
    t0, t1 = steps[0]["t"] * 1000.0, steps[-1]["t"] * 1000.0  # engaged: the fallback streamed before
    engaged = [m for m in ours if t0 <= m.time_boot_ms <= t1]
    assert len(engaged) > STEPS // 2
    assert all((np.float32(m.afx), np.float32(m.afy), np.float32(m.afz)) in sent for m in engaged)
    assert any(m.afz != 0.0 for m in engaged)
    sup = Supervisor(CERT3)
    assert all(sup.barrier(x) <= 0.0 for x in X[::10])


def _one_axis_certificate(path: Path) -> Path:
    """The 2D certificate cut down to its north axis (n = 2, m = 1): parses, not servable."""
    c = load_certificate("quadrotor_2d").raw
    cut = json.loads(json.dumps(dict(c)))
    keep = [0, 1]

    def sub(m: list[list[float]], rows: list[int], cols: list[int]) -> list[list[float]]:
        return [[m[i][j] for j in cols] for i in rows]

    def box(b: dict[str, list[float]], idx: list[int]) -> dict[str, list[float]]:
        return {"lower": [b["lower"][i] for i in idx], "upper": [b["upper"][i] for i in idx]}

    model = cut["model"]
    model.update(A=sub(model["A"], keep, keep), B=sub(model["B"], keep, [0]), C=sub(model["C"], [0], keep))
    cut["input_box"] = box(cut["input_box"], [0])
    rows = [i for i, r in enumerate(cut["safe_set"]["H"]) if any(r[j] for j in keep)]
    cut["safe_set"]["H"] = sub(cut["safe_set"]["H"], rows, keep)
    cut["initial_set"] = [box(b, keep) for b in cut["initial_set"]]
    cut["secret_set"] = box(cut["secret_set"], keep)
    cut["xhat0_set"] = box(cut["xhat0_set"], keep)
    cut["cbf"].update(Q=sub(cut["cbf"]["Q"], keep, keep), K=sub(cut["cbf"]["K"], [0], keep))
    two = [*keep, 4, 5]
    cut["acbf"].update(Qo=sub(cut["acbf"]["Qo"], two, two), Ko=sub(cut["acbf"]["Ko"], [0], two))
    cut["name"] = "one_axis"
    for k in ("verification", "robust", "synthesis"):
        cut.pop(k, None)
    out = path / "one_axis.json"
    out.write_text(json.dumps(cut))
    assert load_certificate(out).n == 2
    return out


@pytest.mark.parametrize("program", ["guard", "sim", "demo"])
def test_a_certificate_the_link_cannot_serve_is_refused_in_one_line(tmp_path: Path, program: str) -> None:
    cert = _one_axis_certificate(tmp_path)
    port = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    args = {
        "guard": ["guard", "--certificate", str(cert), "--insecure", "--vehicle", f"udpin:127.0.0.1:{port}"],
        "sim": ["sim", "--certificate", str(cert), "--bind", f"127.0.0.1:{port}"],
        "demo": ["demo", "--certificate", str(cert), "--insecure", "--seconds", "1", "--log",
                 str(tmp_path / "d.mcap"), "--truth", str(tmp_path / "t.mcap")],
    }[program]
    p = subprocess.run([*PY, *args], env=ENV, capture_output=True, timeout=60)
    lines = p.stderr.decode().strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, lines
    assert "certificate one_axis: n = 2" in lines[0] and "n = 4 (planar, altitude held) or n = 6" in lines[0]
    assert not (tmp_path / "d.mcap").exists()


def test_reference_altitude_is_refused_for_a_planar_certificate(tmp_path: Path) -> None:
    p = subprocess.run([*PY, "guard", "--insecure", "--vehicle", "udpin:127.0.0.1:9", "--reference-altitude", "12"],
                       env=ENV, capture_output=True, timeout=60)
    lines = p.stderr.decode().strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "--reference-altitude" in lines[0], lines


@pytest.mark.slow  # long: run with --run-slow (a shorter sibling covers the path)
def test_takeoff_to_the_reference_altitude_puts_x0_in_x0(stack: Stack) -> None:
    """Real time: --on-ground, the guard takes off to the reference altitude, settles within the
    non-secret band (|p_d| <= 5 cm) and flies 30 guarded 3-axis steps from there."""
    sim = stack.sim("--on-ground", "--certificate", "quadrotor_3d", "--initial-set", "secret", "--seed", "4",
                    lockstep=False)
    ai: Responder | None = None
    try:
        guard = stack.guard("--certificate", "quadrotor_3d", "--takeoff-alt", str(REF_ALT), "--reference-altitude",
                            str(REF_ALT), "--max-steps", "30", lockstep=False)
        ai = _connect(stack.zenoh, guard, timeout=120.0)  # the guard opens zenoh after the take-off
        _, err_b = guard.communicate(timeout=120)
        stack.stop(sim)
    finally:
        if ai is not None:
            ai.close()
    err = err_b.decode(errors="replace")
    assert guard.returncode == 0, err
    assert "take-off: in the air at" in err
    _config, steps, events = guard_log(stack.log)
    assert len(steps) == 30 and all(len(r["x"]) == 6 for r in steps)
    # real time: the vehicle's POSITION_TARGET_LOCAL_NED (3135, afz) reports matched the sent inputs
    assert sum(r.get("apply_error_us") is not None for r in steps) > len(steps) // 2
    stop_line = next(e["text"] for e in events if e["text"].startswith("stopping"))
    assert "application_unmatched" not in stop_line, stop_line
    x0 = np.array(steps[0]["x"])
    assert abs(x0[4]) <= 0.05, x0  # p_d: within the non-secret band of X0
    assert CERT3.in_initial_set(x0, 1e-6)
    print(f"\ntake-off settle: p_d(0) = {x0[4] * 100:+.2f} cm, v_d(0) = {x0[5] * 100:+.2f} cm/s")
    truth = truth_log(stack.truth)
    modes = [m["mode"] for m in truth]
    assert "AUTO.TAKEOFF" in modes and "OFFBOARD" in modes
    X = np.array([m["x"] for m in truth if m["mode"] == "OFFBOARD"])
    assert X.shape[1] == 6 and np.all(CERT3.H @ X.T <= 1.0)
