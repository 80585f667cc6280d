"""Helper for tests/sim (no tests here): ``python -m guard.run.cli sim`` on free loopback ports."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Sim:
    """A sim subprocess; ``bind``, ``companion`` and ``gcs`` are its UDP ports."""

    def __init__(self, *extra: str) -> None:
        self.bind, self.companion, self.gcs = free_port(), free_port(), free_port()
        self.args = [
            sys.executable, "-m", "sim", "sim", "--bind", f"127.0.0.1:{self.bind}",
            "--companion", f"127.0.0.1:{self.companion}", "--gcs", f"127.0.0.1:{self.gcs}",
            *extra,
        ]
        self.lines: list[str] = []
        self._ready = threading.Event()
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Sim:
        self.proc = subprocess.Popen(self.args, cwd=ROOT, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(20) or self.proc.poll() is not None:
            self.__exit__()
            raise RuntimeError("sim did not start: " + "\n".join(self.lines))
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for raw in self.proc.stderr:
            line = raw.decode(errors="replace").rstrip()
            self.lines.append(line)
            if " ready on " in line:
                self._ready.set()
        self._ready.set()

    def __exit__(self, *exc: object) -> None:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
