"""The real stack as processes for end-to-end tests: sim, guard and agent on fresh loopback ports,
and readers of the logs they write (not a test module; imported by tests as ``support.stack``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from certificates import load_certificate
from guard.log.reader import read_messages

__all__ = ["CERT", "ENV", "PY", "Stack", "free_port", "guard_log", "truth_log", "wait_steps"]

CERT = load_certificate("quadrotor_2d")
PY = [sys.executable, "-m", "sim"]
#: The agents' zenoh config: retry the connection every 0.1 s (see the file); a test's own wins.
AGENT_RETRY = Path(__file__).with_name("agent_retry.json5")
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Stack:
    """sim + guard + agent processes on fresh ports; everything is stopped on exit."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.bind, self.companion, self.gcs = free_port(), free_port(), free_port()
        self.zenoh = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.log = tmp / "guard.mcap"
        self.truth = tmp / "truth.mcap"
        self.procs: list[subprocess.Popen[bytes]] = []

    def _start(self, *args: str) -> subprocess.Popen[bytes]:
        p = subprocess.Popen([*PY, *args], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.procs.append(p)
        return p

    def sim(self, *extra: str, lockstep: bool = True) -> subprocess.Popen[bytes]:
        return self._start(
            "sim", "--bind", f"127.0.0.1:{self.bind}", "--companion", f"127.0.0.1:{self.companion}",
            "--gcs", f"127.0.0.1:{self.gcs}", "--truth", str(self.truth), "-q",
            *(["--lockstep"] if lockstep else []), *extra,
        )  # fmt: skip

    def agent(self, name: str, *extra: str) -> subprocess.Popen[bytes]:
        own = "--zenoh-config" in extra
        return self._start("agent", name, "--zenoh-connect", self.zenoh,
                           *([] if own else ["--zenoh-config", str(AGENT_RETRY)]), *extra)

    def guard_args(self, *extra: str, lockstep: bool = True) -> list[str]:
        return [
            "guard", "--vehicle", f"udpin:127.0.0.1:{self.companion}", "--zenoh-listen", self.zenoh,
            *([] if {"--keys", "--signing-key"} & set(extra) else ["--insecure"]),
            "--log", str(self.log), "--arm", "--wait-ai", "15",
            *(["--lockstep"] if lockstep else []), *extra,
        ]  # fmt: skip

    def guard(self, *extra: str, lockstep: bool = True) -> subprocess.Popen[bytes]:
        return self._start(*self.guard_args(*extra, lockstep=lockstep))

    def run_guard(self, *extra: str, lockstep: bool = True, timeout: float = 120) -> tuple[int, str]:
        p = self.guard(*extra, lockstep=lockstep)
        _, err = p.communicate(timeout=timeout)
        return p.returncode, err.decode(errors="replace")

    def stop(self, p: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> None:
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        for p in reversed(self.procs):
            self.stop(p)
            for stream in (p.stdout, p.stderr):
                if stream is not None:
                    stream.close()


def guard_log(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
    config: dict[str, Any] = {}
    steps: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    for topic, _t, msg in read_messages(path):
        if topic == "/guard/config":
            config = msg
        elif topic == "/guard/step":
            steps.append(msg)
        elif topic == "/guard/event":
            events.append(msg)
    return config, steps, events


def wait_steps(path: Path, n: int, timeout: float = 60.0) -> bool:
    """Wait until the (growing) guard log holds at least n /guard/step records."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists():
            try:
                if sum(1 for t, _, _ in read_messages(path) if t == "/guard/step") >= n:
                    return True
            except Exception:
                pass
        time.sleep(0.2)
    return False


def sigkill_guard_at(log: Path, guard: subprocess.Popen[bytes], step: int, frac: float) -> None:
    """kill -9 the guard ``frac`` of a period after its log holds ``step`` steps (the test fails if the
    guard ended before)."""
    ok = wait_steps(log, step, timeout=step * 0.1 + 60)
    time.sleep(frac * 0.1)
    if not ok or guard.poll() is not None:
        guard.kill()
        _, err = guard.communicate(timeout=30)
        pytest.fail(f"the guard ended before step {step}: {err.decode(errors='replace')[-1500:]}")
    guard.send_signal(signal.SIGKILL)
    guard.wait()


def truth_log(path: Path) -> list[dict[str, Any]]:
    return [m for topic, _t, m in read_messages(path) if topic == "/sim/truth"]
