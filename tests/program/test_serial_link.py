"""Guard <-> sim over a serial line: ``safesec sim --serial PATH,BAUD`` and
``safesec guard --vehicle PATH,BAUD``, each opening one end of a pseudo-terminal by its path,
the two ptys' master sides joined by a byte relay in the test (what a null-modem cable does).
Signed MAVLink 2 both ways, a real guarded flight (heartbeat, state, arm, OFFBOARD, setpoints)."""

from __future__ import annotations

import os
import re
import select
import subprocess
import threading
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest
from support.stack import ENV, PY, free_port, guard_log, truth_log

KEY = bytes(range(32))


class PtyCable:
    """Two pseudo-terminals whose masters are joined: bytes written to one slave come out of the other."""

    def __init__(self) -> None:
        self.a_master, self.a_slave = os.openpty()
        self.b_master, self.b_slave = os.openpty()
        for fd in (self.a_slave, self.b_slave):
            tty.setraw(fd)  # no echo, no line discipline before the processes open them
        self.a_path, self.b_path = os.ttyname(self.a_slave), os.ttyname(self.b_slave)
        self.bytes = {"a->b": 0, "b->a": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        pairs = {self.a_master: (self.b_master, "a->b"), self.b_master: (self.a_master, "b->a")}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(pairs), [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 65536)
                except OSError:
                    continue
                out, name = pairs[fd]
                view = memoryview(data)
                while view:
                    try:
                        n = os.write(out, view)
                    except BlockingIOError:
                        continue
                    except OSError:
                        break
                    view = view[n:]
                self.bytes[name] += len(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for fd in (self.a_master, self.a_slave, self.b_master, self.b_slave):
            os.close(fd)


@pytest.fixture
def cable() -> Iterator[PtyCable]:
    c = PtyCable()
    try:
        yield c
    finally:
        c.close()


def _keys(tmp: Path, key: bytes) -> Path:
    from guard.trust.keys import init_keys

    d = tmp / f"keys-{key[:2].hex()}"
    init_keys(d)  # a whole deployment (the guard's zenoh identity too), with this MAVLink key
    (d / "mavlink.key").write_text(key.hex() + "\n")
    return d


def _sim(cable: PtyCable, keys: Path, truth: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*PY, "sim", "--serial", f"{cable.a_path},921600", "--keys", str(keys), "--truth", str(truth)],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _guard(cable: PtyCable, keys: Path, log: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*PY, "guard", "--vehicle", f"{cable.b_path},921600", "--keys", str(keys), "--arm", "--log", str(log),
         "--zenoh-listen", f"tls/127.0.0.1:{free_port()}", *extra],
        env=ENV, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def _stop(p: subprocess.Popen[str]) -> str:
    p.send_signal(2)
    _, err = p.communicate(timeout=20)
    return err


def test_signed_guarded_flight_over_a_serial_line(cable: PtyCable, tmp_path: Path) -> None:
    keys = _keys(tmp_path, KEY)
    log, truth = tmp_path / "guard.mcap", tmp_path / "truth.mcap"
    sim = _sim(cable, keys, truth)
    try:
        out = _guard(cable, keys, log, "--max-steps", "25")
    finally:
        sim_err = _stop(sim)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"ready on serial {cable.a_path} at 921600 baud" in sim_err
    config, steps, events = guard_log(log)
    assert config["vehicle"]["signed"] is True
    assert [s["k"] for s in steps] == list(range(25))
    texts = [e["text"] for e in events]
    assert any("pinned the vehicle" in t and "(signed)" in t for t in texts), texts
    rows = truth_log(truth)
    assert any(m["armed"] and m["mode"] == "OFFBOARD" for m in rows)
    accepted = re.search(r"setpoints accepted (\d+), rejected (\d+);.*unsigned/badly signed dropped (\d+)", sim_err)
    assert accepted is not None, sim_err
    assert int(accepted.group(1)) >= 25 and int(accepted.group(2)) == 0 and int(accepted.group(3)) == 0
    assert cable.bytes["a->b"] > 0 and cable.bytes["b->a"] > 0


def test_a_guard_with_the_wrong_key_never_pins_the_serial_vehicle(cable: PtyCable, tmp_path: Path) -> None:
    sim = _sim(cable, _keys(tmp_path, KEY), tmp_path / "truth.mcap")
    try:
        out = _guard(cable, _keys(tmp_path, bytes(32)), tmp_path / "guard.mcap", "--heartbeat-timeout", "3")
    finally:
        sim_err = _stop(sim)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1].startswith("safesec guard: ") and "no heartbeat" in out.stderr
    assert not any(m["armed"] for m in truth_log(tmp_path / "truth.mcap"))
    assert "setpoints accepted 0," in sim_err
