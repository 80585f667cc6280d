"""`safesec intruder`: the passive eavesdropper.

Pure view (synthetic runs of the certificate's model, float32-rounded as MAVLink carries them) against
the batch Theorem 3.6 audit; a real intruder process fed real MAVLink datagrams over UDP that never
answers; and real demo stacks whose intruder verdict is compared with `safesec audit` of the truth log.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from certificates import load_certificate
from guard.decide.opacity import ReachableOutputs, RevelationAudit, nonsecret_start_box
from guard.log.audit import audit_log
from guard.log.flight import read_flight
from sim.program.intruder import IntruderView, parse_listen

CERT = load_certificate("quadrotor_2d")
DT_MS = CERT.dt * 1000.0
OFFBOARD = 6 << 16
ARMED = 128 | 1


def _run(x0: np.ndarray, us: np.ndarray) -> np.ndarray:
    xs = [x0]
    for u in us:
        xs.append(CERT.A @ xs[-1] + CERT.B @ u)
    return np.array(xs)


def _f32(v: float) -> float:
    return float(np.float32(v))


def _feed(view: IntruderView, xs: np.ndarray, t0: float = 700.0) -> list:
    """Engage at t0 (sample first, then the HEARTBEAT, as the sim sends them), then the rest."""
    out = []
    view.position(t0, _f32(xs[0, 0]), _f32(xs[0, 2]))
    out += view.heartbeat(True, True)
    for k in range(1, xs.shape[0]):
        out += view.position(t0 + k * DT_MS, _f32(xs[k, 0]), _f32(xs[k, 2]))
    return out


def test_reachable_outputs_is_the_batch_audit_step_by_step() -> None:
    audit = RevelationAudit(CERT, 150)
    reach = ReachableOutputs(CERT)
    pts = np.random.default_rng(3).uniform(-60, 60, size=(40, 2))
    for k in range(151):
        assert np.array_equal(reach.distance(pts), audit.distances(k, pts))
        reach.advance()


@settings(max_examples=30, deadline=None)
@given(fr=st.lists(st.floats(0, 1), min_size=4, max_size=4),
       us=st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=1, max_size=120))
def test_a_nonsecret_run_is_never_revealed(fr: list[float], us: list[tuple[float, float]]) -> None:
    box = nonsecret_start_box(CERT)
    x0 = box.lower + np.array(fr) * (box.upper - box.lower)
    view = IntruderView(CERT)
    reps = _feed(view, _run(x0, np.array(us)))
    assert view.revealed_k is None and view.complete and len(reps) == len(us) + 1
    assert all(r.status == "consistent" for r in reps)


@settings(max_examples=30, deadline=None)
@given(v=st.tuples(st.floats(-6, 6), st.floats(-6, 6)), steps=st.integers(5, 150))
def test_the_live_verdict_is_the_batch_audit_of_the_same_outputs(v: tuple[float, float], steps: int) -> None:
    x0 = np.array([0.3, v[0], 0.1, v[1]])
    xs = _run(x0, np.zeros((steps, 2)))
    view = IntruderView(CERT)
    _feed(view, xs)
    seen = xs.copy()
    seen[:, [0, 2]] = xs[:, [0, 2]].astype(np.float32)
    revealed, first, _ = RevelationAudit(CERT, steps).audit(seen)
    assert (view.revealed_k is not None) == bool(revealed[0])
    assert view.revealed_k == (int(first[0]) if revealed[0] else None)
    assert view.tested == steps + 1


def _fast_run(steps: int = 60) -> np.ndarray:
    return _run(np.array([0.3, 5.0, 0.0, 0.0]), np.zeros((steps, 2)))


def test_gap_is_missing_and_inconclusive_duplicates_are_counted() -> None:
    xs = _fast_run()
    kr = RevelationAudit(CERT, 60).audit(xs)[1][0]
    assert kr > 3
    view = IntruderView(CERT)
    view.position(700.0, xs[0, 0], xs[0, 2])
    view.position(700.0, xs[0, 0], xs[0, 2])  # the lockstep beacon: same stamp, same position
    view.heartbeat(True, True)
    view.position(700.0 + DT_MS, xs[1, 0], xs[1, 2])
    reps = view.position(700.0 + 3 * DT_MS, xs[3, 0], xs[3, 2])  # k = 2 never came
    assert [r.status for r in reps] == ["missing", "consistent"] and view.missing == [2]
    assert view.duplicates == 1 and not view.complete
    assert "INCONCLUSIVE" in view.verdict_line()
    view.position(700.0 + 3 * DT_MS, xs[3, 0] + 1.0, xs[3, 2])  # conflicting duplicate
    assert view.conflicts == 1
    for k in range(4, 61):
        view.position(700.0 + k * DT_MS, xs[k, 0], xs[k, 2])
    assert view.revealed_k == kr and view.revealed_k_exact is False  # a step before it is missing


def test_off_grid_samples_and_nan_are_not_tested() -> None:
    xs = _fast_run(10)
    view = IntruderView(CERT)
    _feed(view, xs[:2])
    assert view.position(700.0 + 1.5 * DT_MS, 1.0, 1.0) == [] and view.off_grid == 1
    assert view.position(700.0 + 2 * DT_MS, float("nan"), 0.0) == [] and view.invalid == 1
    assert view.tested == 2


def test_engagement_needs_its_own_announcement() -> None:
    xs = _fast_run(5)
    view = IntruderView(CERT)
    view.position(600.0, xs[0, 0], xs[0, 2])
    view.heartbeat(False, True)  # OFFBOARD while disarmed: arming is not announced at once
    view.heartbeat(True, True)
    assert view.t0_ms == 600.0 and view.engagement_exact is False and not view.complete
    announced = IntruderView(CERT)  # OFFBOARD first, then armed: the STATUSTEXT announces it
    announced.position(600.0, xs[0, 0], xs[0, 2])
    assert announced.armed() == []  # not in OFFBOARD yet: nothing
    announced.heartbeat(False, True)
    assert [r.k for r in announced.armed()] == [0]
    assert announced.t0_ms == 600.0 and announced.engagement_exact
    lost = IntruderView(CERT)
    lost.position(600.0, xs[0, 0], xs[0, 2])
    lost.heartbeat(True, True, lost_before=True)
    assert lost.engagement_exact is False
    never = IntruderView(CERT)
    never.position(600.0, 0.0, 0.0)
    never.heartbeat(True, False)
    assert not never.engaged and not never.complete


def test_certificate_with_velocity_outputs_and_bad_urls_are_refused() -> None:
    from certificates.errors import ConfigError
    from certificates.format import with_changes

    with pytest.raises(ConfigError, match="positions only"):
        IntruderView(with_changes(CERT, **{"model.C": np.eye(4)[:2] + np.eye(4)[1:3]}))
    assert parse_listen("udpin:127.0.0.1:14550") == ("127.0.0.1", 14550)
    for bad in ("udpin:127.0.0.1", "udpin::12", "udpin:h:x", "udpin:h:70000"):
        with pytest.raises(ConfigError):
            parse_listen(bad)
    r = subprocess.run([sys.executable, "-m", "sim", "intruder", "--listen", "nowhere"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def _free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_the_intruder_process_reads_real_mavlink_and_never_sends_a_byte(tmp_path: Path) -> None:
    """A fake vehicle sends HEARTBEAT and LOCAL_POSITION_NED datagrams to the intruder's port from its
    own socket; the intruder's verdict matches the batch audit and nothing ever comes back (the
    vehicle's address is in every datagram it receives); it stops on SIGTERM and writes its JSON."""
    port = _free_udp()
    out = tmp_path / "intruder.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim", "intruder", "--listen", f"udpin:127.0.0.1:{port}", "--json", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    assert "listening" in proc.stderr.readline()
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(0.01)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    received: list[bytes] = []

    def send(msg: object) -> None:
        vehicle.sendto(bytes(msg.pack(mav)), ("127.0.0.1", port))  # type: ignore[attr-defined]
        mav.seq = (mav.seq + 1) % 256
        with contextlib.suppress(TimeoutError, BlockingIOError):
            received.append(vehicle.recv(65535))

    def hb(base: int, custom: int) -> object:
        return mav.heartbeat_encode(2, 12, base, custom, 4, 3)  # quadrotor, PX4

    xs = _fast_run(40)
    send(hb(1, 4 << 16 | 3 << 24))
    for t in range(3):  # before engagement
        send(mav.local_position_ned_encode(600 + 10 * t, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0))
    send(mav.local_position_ned_encode(700, xs[0, 0], xs[0, 2], -10.0, xs[0, 1], xs[0, 3], 0.0))
    send(hb(ARMED, OFFBOARD))
    for k in range(1, xs.shape[0]):
        send(mav.local_position_ned_encode(round(700 + k * DT_MS), xs[k, 0], xs[k, 2], -10.0,
                                           xs[k, 1], xs[k, 3], 0.0))
        send(mav.attitude_encode(round(700 + k * DT_MS), 0, 0, 0, 0, 0, 0))
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        send(mav.system_time_encode(0, 0))  # keep listening for a reply
    proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=30)
    vehicle.close()
    assert received == []
    res = json.loads(out.read_text())
    seen = xs.copy()
    seen[:, [0, 2]] = xs[:, [0, 2]].astype(np.float32)
    revealed, first, _ = RevelationAudit(CERT, xs.shape[0]).audit(seen)
    assert revealed[0] and res["revealed"] is True and res["revealed_k"] == int(first[0])
    assert res["complete"] and res["tested"] == xs.shape[0] and res["t0_ms"] == 700.0
    assert proc.returncode == 1  # revealed
    assert f"secret revealed at k = {res['revealed_k']}" in stdout
    assert stdout.count("consistent with a non-secret start") == res["revealed_k"]


def _demo(tmp: Path, seconds: int, *extra: str) -> tuple[dict, dict, str]:
    out = tmp / "summary.json"
    truth = tmp / "t.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--lockstep", "--seconds", str(seconds),
         "--log", str(tmp / "g.mcap"), "--truth", str(truth), "--json", str(out), "--intruder", *extra],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "intruder (GCS link)" in r.stdout
    audit = audit_log(read_flight([truth]), "quadrotor_2d")  # the truth log alone: Theorem 3.6
    return json.loads(out.read_text()), audit, r.stderr


@pytest.mark.parametrize("agent,seed,seconds", [("tracker", 1, 10), ("adversarial", 4, 10)])  # reveals at k = 30
def test_unguarded_flight_from_a_secret_start_is_revealed_as_audit_says(
        tmp_path: Path, agent: str, seed: int, seconds: int) -> None:
    """Unguarded flights from a secret start (the tracker's is the reference flight of tests/data):
    audit of the truth log reveals, and the intruder on the GCS link reveals at the same k (in
    lockstep both take k = 0 at the switch instant and sample the same instants)."""
    s, audit, live = _demo(tmp_path, seconds, "--no-guard", "--seed", str(seed), "--agent", agent)
    assert audit["revealed"] is True and s["revealed"] is True
    intr = s["intruder"]
    assert intr["revealed"] is True and intr["complete"] is True
    assert intr["revealed_k"] == audit["first_reveal_k"]
    assert f"secret revealed at k = {intr['revealed_k']}" in live  # shown live, on the demo's stderr


def test_guarded_flight_from_a_secret_start_is_never_revealed(guarded_demo_30s: tuple[Path, dict, str]) -> None:
    tmp_path, s, stdout = guarded_demo_30s  # the flight test_demo.py also judges (tests/conftest.py)
    assert "intruder (GCS link)" in stdout
    audit = audit_log(read_flight([tmp_path / "t.mcap"]), "quadrotor_2d")  # the truth log alone: Theorem 3.6
    assert s["witness_ok"] is True and audit["secret_start"] is True
    assert audit["revealed"] is False
    assert s["intruder"] == {"revealed": False, "revealed_k": None, "complete": True}
    details = json.loads((tmp_path / "t.mcap.intruder.json").read_text())
    assert details["tested"] >= 300 - 1 and details["missing_count"] == 0


def test_seconds_ends_a_silent_watch_as_inconclusive(tmp_path: Path) -> None:
    out = tmp_path / "i.json"
    r = subprocess.run([sys.executable, "-m", "sim", "intruder", "--listen", f"udpin:127.0.0.1:{_free_udp()}",
                        "--seconds", "0.5", "--json", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r.stderr
    res = json.loads(out.read_text())
    assert res["engaged"] is False and res["revealed"] is False and res["complete"] is False
    assert "never engaged" in r.stdout
