"""The sim as a process: clean shutdown on SIGINT/SIGTERM, port in use, bad flags, signing."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from support.simproc import SAFESEC, Gcs, SimProcess, free_port, set_mode_cmd

from guard.log.reader import read_messages

KEY = bytes(range(32))
OFFBOARD = 6 << 16


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_clean_shutdown_on_signal(tmp_path: Path, sig: int) -> None:
    truth = tmp_path / "t.mcap"
    sim = SimProcess("--truth", str(truth)).start()
    time.sleep(0.5)
    t0 = time.monotonic()
    assert sim.stop(sig) == 0
    assert time.monotonic() - t0 < 3.0
    assert any("stopped at" in line for line in sim.lines)
    assert not any("Traceback" in line for line in sim.lines)
    with open(truth, "rb") as fh:  # closed properly: summary and footer present
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count >= 20
    assert next(iter(read_messages(truth)))[0] == "/sim/truth"


def test_second_instance_on_a_port_in_use_fails_with_one_line() -> None:
    sim = SimProcess().start()
    try:
        proc = subprocess.run(
            [*SAFESEC, "sim", "--bind", f"127.0.0.1:{sim.bind}", "--companion",
             f"127.0.0.1:{free_port()}", "--gcs", f"127.0.0.1:{free_port()}"],
            capture_output=True, timeout=20, cwd=str(Path(__file__).resolve().parents[3]),
        )
    finally:
        sim.stop()
    err = proc.stderr.decode().strip().splitlines()
    assert proc.returncode == 2
    assert len(err) == 1 and "cannot bind" in err[0] and str(sim.bind) in err[0], err


@pytest.mark.parametrize(
    "flags",
    [["--companion", "nohost"], ["--initial-state", "1,2,3"], ["--initial-set", "maybe"],
     ["--rate", "33"], ["--loss-in", "2"], ["--certificate", "no_such_cert"],
     ["--lockstep", "--latency-in", "0.1"], ["--initial-state", "nan,0,0,0"]],
)
def test_bad_flags_are_one_line_exit_2(flags: list[str], tmp_path: Path) -> None:
    proc = subprocess.run([*SAFESEC, "sim", "--bind", "127.0.0.1:0", *flags],
                          capture_output=True, timeout=20,
                          cwd=str(Path(__file__).resolve().parents[3]))
    lines = proc.stderr.decode().strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, lines


def test_signing_key_file_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.key"
    bad.write_text("not a key")
    proc = subprocess.run([*SAFESEC, "sim", "--bind", "127.0.0.1:0", "--signing-key", str(bad)],
                          capture_output=True, timeout=20,
                          cwd=str(Path(__file__).resolve().parents[3]))
    assert proc.returncode == 2 and "signing-key" in proc.stderr.decode()


def test_signing_signed_flight_works_unsigned_injector_cannot_command(tmp_path: Path) -> None:
    keyfile = tmp_path / "k.hex"
    keyfile.write_text(KEY.hex() + "\n")
    truth = tmp_path / "t.mcap"
    sim = SimProcess("--signing-key", str(keyfile), "--truth", str(truth)).start()
    gcs = Gcs(sim.gcs, sim.address, key=KEY)
    injector = Gcs(free_port(), sim.address, sysid=254, compid=190)
    forger = Gcs(free_port(), sim.address, sysid=253, compid=190, key=os.urandom(32))
    try:
        # Everything the sim sends is signed with the key.
        hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        buf = bytes(hb.get_msgbuf())
        assert buf[2] & 0x01
        assert hashlib.sha256(KEY + buf[:-6]).digest()[:6] == buf[-6:]
        # Unsigned and wrongly signed commands are dropped: no ACK, no effect.
        for intruder in (injector, forger):
            with pytest.raises(AssertionError):
                intruder.command(400, 1, timeout=1.0)
            with pytest.raises(AssertionError):
                set_mode_cmd_short(intruder)
        hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT", timeout=3)
        assert not hb.base_mode & 128
        # The signed GCS flies: setpoints, arm, OFFBOARD, motion.
        for k in range(10):
            gcs.send(gcs.guard_setpoint(k * 100, 1.0, 0.0))
            time.sleep(0.02)
        assert gcs.command(400, 1) == 0
        assert set_mode_cmd(gcs, 6) == 0
        for _ in range(20):
            gcs.send(gcs.guard_setpoint(0, 1.0, 0.0))
            injector.send(injector.guard_setpoint(0, -2.0, 2.0))  # never applied
            forger.send(forger.guard_setpoint(0, -2.0, 2.0))
            gcs.poll(0.05)
        gcs.mark()
        lp = gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")
        assert lp.vx > 0.5
    finally:
        for g in (gcs, injector, forger):
            g.close()
        assert sim.stop() == 0
    truth_accel = [m["accel"] for topic, _, m in read_messages(truth) if topic == "/sim/truth"]
    assert all(a[1] == 0.0 and a[0] >= 0.0 for a in truth_accel)  # intruders never applied
    summary = next(line for line in sim.lines if "stopped at" in line)
    assert int(summary.split("badly signed dropped ")[1].split(";")[0]) >= 40
    assert "dropped COMMAND_LONG: unsigned" in sim.text()
    assert "bad signature" in sim.text()


def set_mode_cmd_short(gcs: Gcs) -> int:
    return gcs.command(176, 1.0, 6.0, 0.0, timeout=1.0)


def test_help_runs() -> None:
    proc = subprocess.run([sys.executable, "-m", "sim", "sim", "--help"],
                          capture_output=True, timeout=20,
                          cwd=str(Path(__file__).resolve().parents[3]))
    assert proc.returncode == 0 and b"--lockstep" in proc.stdout
    assert OFFBOARD == 393216
