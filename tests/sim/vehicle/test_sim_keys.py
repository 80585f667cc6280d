"""``safesec sim --keys DIR``: an unsigned injector on the same machine can neither fly
nor disarm the vehicle. Real process, real UDP on 127.0.0.1, truth read back from its MCAP log."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mav
from support.simproc import SimProcess, free_port

from guard.log.reader import read_messages
from guard.vehicle.signing import enable_signing

ROOT = Path(__file__).resolve().parents[3]
KEY = bytes(range(7, 39))
ARM, SET_MODE_CMD, FORCE = 400, 176, 21196
OFFBOARD = 6 << 16


class Endpoint:
    """A MAVLink 2 UDP endpoint on ``port`` talking to the sim; signing with ``key`` if given."""

    def __init__(self, port: int, sim: int, sysid: int, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.sim = ("127.0.0.1", sim)
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=190)
        if key is not None:
            enable_signing(self.mav, key, link_id=2)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.datagrams = 0

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.sim)

    def setpoint(self, a_n: float, a_e: float) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, 3387, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0, a_n, a_e, 0.0, 0.0, 0.0))  # fmt: skip

    def command(self, cmd: int, *p: float) -> None:
        params = [*p, *[0.0] * (7 - len(p))]
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *params))

    def wait_for(self, pred: Callable[[Any], bool], timeout: float = 10.0) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            self.datagrams += 1
            self.rx.buf, self.rx.buf_index = bytearray(), 0
            self.rx.expected_length = mav.HEADER_LEN_V1 + 2
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA" and pred(m):
                    return m
        raise AssertionError("timed out waiting for a message")

    def drain(self) -> int:
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recv(65535)
                self.datagrams += 1
        except BlockingIOError:
            return self.datagrams
        finally:
            self.sock.settimeout(0.05)

    def close(self) -> None:
        self.sock.close()


def test_unsigned_setpoints_disarm_and_mode_changes_are_dropped_counted_and_harmless(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    keys.mkdir()
    (keys / "mavlink.key").write_text(KEY.hex() + "\n")
    (keys / "mavlink.key").chmod(0o600)
    truth = tmp_path / "truth.mcap"
    sim = SimProcess("--keys", str(keys), "--truth", str(truth)).start(30)
    gcs = Endpoint(sim.gcs, sim.bind, sysid=255, key=KEY)
    injector = Endpoint(free_port(), sim.bind, sysid=255)  # even the GCS's own ids, unsigned
    sent_unsigned = 0
    try:
        hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        assert hb.get_msgbuf()[2] & 0x01  # the sim signs
        for _ in range(10):
            gcs.setpoint(1.0, 0.0)
        gcs.command(ARM, 1.0)
        assert gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM).result == 0
        gcs.command(SET_MODE_CMD, 1.0, 6.0)
        assert gcs.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == SET_MODE_CMD).result == 0
        # In flight: the injector streams (2, 2) at 50 Hz and tries a forced disarm and mode changes.
        for k in range(60):
            gcs.setpoint(1.0, 0.0)
            injector.setpoint(2.0, 2.0)
            sent_unsigned += 1
            if k % 15 == 0:
                injector.command(ARM, 0.0, FORCE)
                injector.command(SET_MODE_CMD, 1.0, 3.0)  # POSCTL
                injector.send(injector.mav.set_mode_encode(1, 1, 4 << 16 | 3 << 24))  # SET_MODE Hold
                sent_unsigned += 3
            gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", timeout=2.0)  # paces ~30-100 Hz
        while True:  # keep the signed stream alive until the next heartbeat
            gcs.setpoint(1.0, 0.0)
            hb = gcs.wait_for(lambda m: m.get_type() in ("HEARTBEAT", "LOCAL_POSITION_NED"), timeout=2.0)
            if hb.get_type() == "HEARTBEAT":
                break
        assert hb.base_mode & 128 and hb.custom_mode == OFFBOARD
        assert injector.drain() == 0  # never a peer: not even an ACK came back
    finally:
        gcs.close()
        injector.close()
        assert sim.stop() == 0
    rows = [m for topic, _, m in read_messages(truth) if topic == "/sim/truth"]
    armed_at = next(i for i, m in enumerate(rows) if m["armed"])
    assert all(m["armed"] for m in rows[armed_at:])
    assert {m["mode"] for m in rows[armed_at:]} <= {"AUTO.LOITER", "OFFBOARD"}
    assert all(m["accel"][1] == 0.0 and m["accel"][0] <= 1.0 for m in rows)  # (2, 2) never applied
    summary = next(line for line in sim.lines if "stopped at" in line)
    assert int(summary.split("badly signed dropped ")[1].split(";")[0]) == sent_unsigned


def test_keys_dir_without_a_key_is_one_line_exit_2(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "sim", "sim", "--bind", "127.0.0.1:0", "--keys",
                           str(tmp_path / "nothing")], cwd=ROOT, capture_output=True, timeout=60)  # fmt: skip
    lines = proc.stderr.decode().strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "--keys" in lines[0], lines


def test_a_key_readable_by_others_is_refused_before_anything_starts(tmp_path: Path) -> None:
    """The sim checks every key file of --keys (a fleet's other vehicles' too) and picks its own by
    --vehicle-id; a mismatch or a group-readable key is one line, exit 2, nothing bound."""
    from guard.trust.keys import init_keys

    keys = tmp_path / "fleet"
    init_keys(keys, vehicles=["uav1", "uav2"])
    port = free_port()
    base = [sys.executable, "-m", "sim", "sim", "--bind", f"127.0.0.1:{port}", "--keys", str(keys)]

    def run(*extra: str) -> list[str]:
        proc = subprocess.run([*base, *extra], cwd=ROOT, capture_output=True, timeout=60)
        lines = proc.stderr.decode().strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, lines
        return lines

    assert "no identities for vehicle 'uav3'" in run("--vehicle-id", "uav3")[0]
    (keys / "mavlink-uav2.key").chmod(0o644)
    assert "mavlink-uav2.key is readable by others" in run("--vehicle-id", "uav1")[0]
    (keys / "mavlink-uav2.key").chmod(0o600)
    (keys / "mavlink-uav1.key").chmod(0o640)
    assert "mavlink-uav1.key is readable by others" in run("--vehicle-id", "uav1")[0]
