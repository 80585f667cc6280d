"""Helpers for the sim's process-level tests (not a test module): a sim subprocess and a raw GCS.

The GCS speaks MAVLink 2 over a real UDP socket on 127.0.0.1 with pymavlink's ``common``
dialect; each datagram is parsed on its own, as the sim does.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

SAFESEC = [sys.executable, "-m", "sim"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SimProcess:
    """``safesec sim`` as a subprocess; stderr collected on a thread."""

    def __init__(self, *extra: str, companion: int | None = None, gcs: int | None = None,
                 bind: int | None = None) -> None:
        self.bind = bind or free_port()
        self.companion = companion or free_port()
        self.gcs = gcs or free_port()
        self.args = [
            *SAFESEC, "sim", "--bind", f"127.0.0.1:{self.bind}",
            "--companion", f"127.0.0.1:{self.companion}", "--gcs", f"127.0.0.1:{self.gcs}", *extra,
        ]
        self.proc: subprocess.Popen[bytes] | None = None
        self.lines: list[str] = []
        self._ready = threading.Event()

    def start(self, timeout: float = 20.0) -> SimProcess:
        self.proc = subprocess.Popen(
            self.args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=_root(),
        )
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(timeout) or self.proc.poll() is not None:
            self.stop()
            raise RuntimeError("sim did not start: " + "\n".join(self.lines))
        return self

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for raw in self.proc.stderr:
            line = raw.decode(errors="replace").rstrip()
            self.lines.append(line)
            if " ready on " in line:
                self._ready.set()
        self._ready.set()

    @property
    def address(self) -> tuple[str, int]:
        return ("127.0.0.1", self.bind)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        time.sleep(0.05)
        return int(self.proc.returncode)

    def text(self) -> str:
        return "\n".join(self.lines)


def _root() -> str:
    return str(Path(__file__).resolve().parents[2])


@contextmanager
def running_sim(*extra: str, **kw: Any) -> Iterator[SimProcess]:
    sim = SimProcess(*extra, **kw).start()
    try:
        yield sim
    finally:
        sim.stop()


class Gcs:
    """A raw MAVLink 2 endpoint (default sysid 255 compid 190) listening on ``port``."""

    def __init__(self, port: int, sim: tuple[str, int], *, sysid: int = 255, compid: int = 190,
                 key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.sim = sim
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.received: list[tuple[float, Any]] = []
        self.cursor = 0  #: wait_for examines received[cursor:], each message once

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.sim)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.sim)

    def poll(self, duration: float) -> list[Any]:
        """Receive for ``duration`` s; returns (and records) the messages."""
        end = time.monotonic() + duration
        out: list[Any] = []
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return out
            out.extend(self.recv_once(min(0.05, left)))

    def recv_once(self, timeout: float) -> list[Any]:
        """One datagram (or none within ``timeout``), parsed and recorded."""
        self.sock.settimeout(max(timeout, 1e-4))
        try:
            data, _ = self.sock.recvfrom(65535)
        except (TimeoutError, BlockingIOError):
            return []
        self.rx.buf = bytearray()
        self.rx.buf_index = 0
        self.rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        out = []
        now = time.monotonic()
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                self.received.append((now, m))
                out.append(m)
        return out

    def mark(self) -> None:
        """From now on, wait_for only looks at messages received after this call."""
        self.cursor = len(self.received)

    def wait_for(self, pred: Callable[[Any], bool], timeout: float = 5.0) -> Any:
        end = time.monotonic() + timeout
        while True:
            while self.cursor < len(self.received):
                m = self.received[self.cursor][1]
                self.cursor += 1
                if pred(m):
                    return m
            if time.monotonic() >= end:
                raise AssertionError("timed out waiting for a message")
            self.recv_once(min(0.05, max(0.0, end - time.monotonic())))

    def command(self, cmd: int, *params: float, timeout: float = 3.0) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        self.mark()
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p))
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout)
        return int(ack.result)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))

    def guard_setpoint(self, t_ms: int, a_n: float, a_e: float, z: float = -10.0, *,
                       frame: int = 1, mask: int = 3387, target: tuple[int, int] = (1, 1),
                       afx: float | None = None) -> Any:
        return self.mav.set_position_target_local_ned_encode(
            t_ms, target[0], target[1], frame, mask, 0.0, 0.0, z, 0.0, 0.0, 0.0,
            a_n if afx is None else afx, a_e, 0.0, 0.0, 0.0,
        )


def set_mode_cmd(gcs: Gcs, main: int, sub: int = 0) -> int:
    return gcs.command(176, 1.0, float(main), float(sub))


def env_with_root() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = _root() + os.pathsep + env.get("PYTHONPATH", "")
    return env
