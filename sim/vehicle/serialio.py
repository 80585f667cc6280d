"""A serial line for the sim (``safesec sim --serial PATH[,BAUD]``), standard library only. IO edge.

The device is opened raw (8N1, no echo, no line discipline: MAVLink is binary), non-blocking, at
the given baud rate. Writes never block the physics loop: what the line cannot take at once waits
in a bounded output buffer, flushed whenever the device is writable; a message that does not fit
is dropped whole (counted by the caller), so the byte stream never carries a torn frame.

On a pseudo-terminal the baud rate is accepted but not enforced (a pty moves bytes at memory
speed); on a real UART 57600 baud carries about 5.7 kB/s, less than the sim's default streams on
one channel: use 921600 (PX4's TELEM2 companion setting) or lower the rates.
"""

from __future__ import annotations

import os
import termios
import time

from certificates.errors import ConfigError
from guard.vehicle.transport import open_raw_serial

__all__ = ["DEFAULT_BAUD", "SerialPort", "parse_serial"]

DEFAULT_BAUD = 57600
#: bytes waiting for the line at most; beyond, new messages are dropped
MAX_PENDING = 1 << 16
#: s to wait after a read error (hang-up) before reading again
HANGUP_BACKOFF = 0.005


def parse_serial(text: str) -> tuple[str, int]:
    """``PATH[,BAUD]`` -> (path, baud); ConfigError for a bad or unsupported baud rate."""
    path, sep, baud_text = text.partition(",")
    if not path:
        raise ConfigError(f"--serial: expected PATH[,BAUD], got {text!r}")
    baud = DEFAULT_BAUD
    if sep:
        try:
            baud = int(baud_text)
        except ValueError:
            raise ConfigError(f"--serial: bad baud rate in {text!r}") from None
    if getattr(termios, f"B{baud}", None) is None:
        raise ConfigError(f"--serial: unsupported baud rate {baud}")
    return path, baud


class SerialPort:
    """One open serial device: ``read()`` what arrived, ``write(frame)`` a whole frame or nothing."""

    def __init__(self, path: str, baud: int = DEFAULT_BAUD) -> None:
        self.fd = open_raw_serial(path, baud, f"--serial {path}")
        self.path = path
        self._out = bytearray()

    def fileno(self) -> int:
        return self.fd

    @property
    def pending(self) -> bool:
        """Bytes wait for the line (select for writability)."""
        return bool(self._out)

    def read(self) -> bytes:
        """What has arrived (b"" if nothing; b"" too on a hang-up, which the caller survives)."""
        try:
            return os.read(self.fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:  # EIO: the line hung up (pty closed, USB unplugged); wait for it to come back
            time.sleep(HANGUP_BACKOFF)  # select keeps reporting a hung-up fd readable: do not spin
            return b""

    def write(self, frame: bytes) -> bool:
        """Queue one whole frame and push what the line takes; False: dropped (buffer full)."""
        if len(self._out) + len(frame) > MAX_PENDING:
            self.flush()
            if len(self._out) + len(frame) > MAX_PENDING:
                return False
        self._out += frame
        self.flush()
        return True

    def flush(self) -> None:
        while self._out:
            try:
                n = os.write(self.fd, self._out)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # the other end is gone: drop what waited, keep serving
                self._out.clear()
                return
            if n <= 0:
                return
            del self._out[:n]

    def close(self) -> None:
        os.close(self.fd)
