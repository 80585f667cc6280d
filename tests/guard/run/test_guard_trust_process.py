"""``safesec guard`` at its MAVLink trust boundary, as real processes on 127.0.0.1:
refusal without keys, a signed flight and an insecure one under a spoofing flood from another
socket, and two vehicles on one machine (the guard pinned with --vehicle-sysid flies only its own).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from guard.log.reader import read_messages
from guard.run.config import load_config
from guard.trust.keys import init_keys

ROOT = Path(__file__).resolve().parents[3]
PY = [sys.executable, "-m", "sim"]
KEY = bytes(range(100, 132))


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Procs:
    """Processes started by this test, stopped (by their own pid) at the end."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, *argv: str) -> subprocess.Popen[bytes]:
        p = subprocess.Popen([*PY, *argv], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self.procs.append(p)
        return p

    def sim(self, bind: int, companion: int, truth: Path, *extra: str) -> subprocess.Popen[bytes]:
        """A lockstep sim; returns once it is serving (its 'ready on' line)."""
        p = self.start("sim", "--bind", f"127.0.0.1:{bind}", "--companion", f"127.0.0.1:{companion}",
                       "--gcs", f"127.0.0.1:{free_port()}", "--lockstep", "--truth", str(truth), *extra)  # fmt: skip
        assert p.stderr is not None
        line = p.stderr.readline().decode()  # the first line: 'ready on ...' or the error
        assert " ready on " in line, line
        return p

    def stop(self, p: subprocess.Popen[bytes]) -> str:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.stderr.read().decode(errors="replace") if p.stderr and not p.stderr.closed else ""

    def close(self) -> None:
        for p in reversed(self.procs):
            self.stop(p)
            if p.stderr is not None:
                p.stderr.close()


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    yield ps
    ps.close()


def guard_argv(companion: int, log: Path, *extra: str) -> list[str]:
    scheme = "tls" if "--keys" in extra else "tcp"  # with keys the AI link is mutual TLS
    listen = f"{scheme}/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    return ["guard", "--vehicle", f"udpin:127.0.0.1:{companion}", "--lockstep", "--arm", "--max-steps", "6",
            "--zenoh-listen", listen, "--log", str(log), *extra]  # fmt: skip


def truth(path: Path) -> list[dict[str, Any]]:
    return [m for topic, _, m in read_messages(path) if topic == "/sim/truth"]


def steps(path: Path) -> list[dict[str, Any]]:
    return [m for topic, _, m in read_messages(path) if topic == "/guard/step"]


def test_the_guard_refuses_an_unsigned_network_link(tmp_path: Path) -> None:
    for extra, needle in (([], "--insecure"), (["--keys", str(tmp_path / "none")], "--keys")):
        p = subprocess.run([*PY, "guard", "--vehicle", f"udpin:127.0.0.1:{free_port()}", *extra],
                           cwd=ROOT, capture_output=True, timeout=60)  # fmt: skip
        lines = p.stderr.decode().strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], lines
        assert "--keys" in lines[0]
    # Serial links are physically private: no --insecure needed. --insecure is exposed for the warning.
    assert not load_config({"vehicle": "/dev/ttyUSB0,921600"}).insecure
    assert load_config({"insecure": True}).insecure
    keys = tmp_path / "keys"
    keys.mkdir()
    (keys / "mavlink.key").write_text(KEY.hex() + "\n")
    (keys / "mavlink.key").chmod(0o600)
    cfg = load_config({"keys": str(keys)})
    assert cfg.signed and cfg.mavlink_key() == KEY and cfg.to_json()["signing"] is True


def test_the_guard_checks_every_key_and_its_vehicle_before_waiting_for_the_vehicle(tmp_path: Path) -> None:
    """No vehicle answers on the port and the heartbeat wait is long: the refusals come first, in one
    line (exit 2), so an operator is told at once and not after the vehicle is up."""
    keys = tmp_path / "fleet"
    init_keys(keys, vehicles=["uav1", "uav2"])
    base = [*PY, "guard", "--vehicle", f"udpin:127.0.0.1:{free_port()}", "--heartbeat-timeout", "600",
            "--keys", str(keys)]  # fmt: skip

    def refusal(*extra: str) -> str:
        p = subprocess.run([*base, *extra], cwd=ROOT, capture_output=True, timeout=60)
        lines = p.stderr.decode().strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, lines
        return lines[0]

    assert "no identities for vehicle 'uav3'" in refusal("--vehicle-id", "uav3")
    (keys / "guard-uav1.key").chmod(0o644)
    assert "guard-uav1.key is readable by others" in refusal("--vehicle-id", "uav1")
    (keys / "guard-uav1.key").chmod(0o600)
    (keys / "ai-uav2.key").chmod(0o640)  # another vehicle's AI key, on this host by mistake
    assert "ai-uav2.key is readable by others" in refusal("--vehicle-id", "uav1")
    (keys / "ai-uav2.key").chmod(0o600)
    (keys / "ai-uav1.pem").unlink()  # end to end needs this vehicle's AI certificate
    assert "ai-uav1.pem" in refusal("--vehicle-id", "uav1")


class Spoofer:
    """Floods the guard's port from its own socket with the vehicle's ids: a far-away, model-shaped
    LOCAL_POSITION_NED and a disarmed AUTO.LOITER HEARTBEAT; records whatever it receives back."""

    def __init__(self, guard_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.to = ("127.0.0.1", guard_port)
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.received = 0
        self.sent = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        t = 0
        while not self.stop.is_set():
            t += 100
            for msg in (self.mav.local_position_ned_encode(t, 50.0, 50.0, -10.0, 2.0, 2.0, 0.0),
                        self.mav.heartbeat_encode(2, 12, 1, 4 << 16 | 3 << 24, 3)):  # fmt: skip
                self.sock.sendto(msg.pack(self.mav), self.to)
                self.mav.seq = (self.mav.seq + 1) % 256
                self.sent += 1
            try:
                self.sock.recv(65535)
                self.received += 1
            except TimeoutError:
                pass

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.sock.close()


@pytest.mark.parametrize("mode", ["keys", "insecure"])
def test_a_spoofing_flood_from_another_socket_changes_nothing(procs: Procs, tmp_path: Path, mode: str) -> None:
    keys = tmp_path / "keys"
    init_keys(keys)  # a whole deployment's keys: the guard's zenoh identity and mavlink.key
    trust = ["--keys", str(keys)] if mode == "keys" else ["--insecure"]
    bind, companion = free_port(), free_port()
    log, truth_path = tmp_path / "guard.mcap", tmp_path / "truth.mcap"
    # Signed: the flood runs from before the guard starts. Unsigned (--insecure) the first autopilot
    # heartbeat wins the pin, so there the flood starts once the guard has pinned the vehicle and
    # opened its log: from then on pinning alone must hold.
    spoofer = Spoofer(companion) if mode == "keys" else None
    try:
        sim = procs.sim(bind, companion, truth_path, *(trust if mode == "keys" else []))
        guard = procs.start(*guard_argv(companion, log, *trust))
        if spoofer is None:
            while not log.exists() and guard.poll() is None:
                time.sleep(0.01)
            spoofer = Spoofer(companion)
        _, err = guard.communicate(timeout=120)
        assert guard.returncode == 0, err.decode(errors="replace")[-2000:]
        procs.stop(sim)
    finally:
        if spoofer is not None:
            spoofer.close()
    assert spoofer.sent > 0
    assert spoofer.received == 0  # the guard sent nothing to the spoofer's address
    recs = steps(log)
    assert [r["k"] for r in recs] == list(range(6))
    assert all(abs(r["x"][0]) < 10.0 and abs(r["x"][2]) < 10.0 for r in recs)  # never the spoofed 50 m
    rows = truth(truth_path)
    assert any(m["armed"] and m["mode"] == "OFFBOARD" for m in rows)  # not stuck in HOLDING by the heartbeat


def test_two_vehicles_on_one_machine_the_pinned_guard_flies_only_its_own(procs: Procs, tmp_path: Path) -> None:
    companion = free_port()
    truth_a, truth_b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    # Vehicle B (system 2, another user's) streams to the same port and is heard first.
    sim_b = procs.sim(free_port(), companion, truth_b, "--sysid", "2")
    sim_a = procs.sim(free_port(), companion, truth_a, "--sysid", "1")
    guard = procs.start(*guard_argv(companion, tmp_path / "guard.mcap", "--insecure", "--vehicle-sysid", "1"))
    _, err = guard.communicate(timeout=120)
    assert guard.returncode == 0, err.decode(errors="replace")[-2000:]
    text_b = procs.stop(sim_b)
    procs.stop(sim_a)
    assert any(m["armed"] for m in truth(truth_a))
    rows_b = truth(truth_b)
    assert rows_b and not any(m["armed"] for m in rows_b) and all(m["mode"] == "AUTO.LOITER" for m in rows_b)
    assert "setpoints accepted 0," in text_b
