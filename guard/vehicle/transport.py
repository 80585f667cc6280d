"""The byte transports under the vehicle link: UDP (done here, so that only the pinned peer is
answered), TCP (pymavlink's transport) and serial devices (raw termios). Each reads whole datagrams
or chunks with the address they came from and sends to its one peer; :func:`open_transport` picks one
from a vehicle URL.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import termios
import tty
from typing import Any

from certificates.errors import ConfigError, LinkError

__all__ = ["Address", "Serial", "Stream", "Transport", "Udp", "is_serial", "open_raw_serial", "open_transport"]

Address = tuple[str, int]

#: A serial device (an absolute path, or COMn), optionally with its baud rate (DESIGN.md: PATH,BAUD):
#: /dev/ttyACM0, /dev/ttyUSB0,921600, /tmp/vehicle-pty,57600.
SERIAL_URL = re.compile(r"^(/[^\s,:]+|COM\d+)(,\d{3,7})?$")


def is_serial(url: str) -> bool:
    """A serial device URL: a physically private link, which may run unsigned without --insecure."""
    return bool(SERIAL_URL.match(url))


class Udp:
    """A UDP socket: ``udpin:``/``udp:`` binds HOST:PORT and answers only the pinned peer;
    ``udpout:`` sends to HOST:PORT and accepts only datagrams from there."""

    stream = False

    def __init__(self, url: str) -> None:
        scheme, _, rest = url.partition(":")
        host, _, port_text = rest.rpartition(":")
        port = int(port_text)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.fixed: Address | None = None
        try:
            if scheme == "udpout":
                self.fixed = (socket.gethostbyname(host), port)
            else:
                self.sock.bind((host, port))
        except OSError as err:
            self.sock.close()
            raise LinkError(f"vehicle link {url}: cannot open ({err.strerror or err})") from err
        self.sock.setblocking(False)
        with contextlib.suppress(OSError):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.peer: Address | None = self.fixed

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> list[tuple[bytes, Address | None]]:
        out: list[tuple[bytes, Address | None]] = []
        for _ in range(256):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED from an earlier send: nothing to read
                break
            out.append((data, (str(addr[0]), int(addr[1]))))
        return out

    def send(self, buf: bytes) -> bool:
        if self.peer is None:
            return False
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:
            return False
        return True

    def send_to(self, buf: bytes, addr: Address) -> bool:
        """One datagram to ``addr`` (not the pinned peer): only the vehicle link's signed HEARTBEAT
        to a vehicle whose signing clock is behind (guard.vehicle.link)."""
        try:
            self.sock.sendto(buf, addr)
        except OSError:
            return False
        return True

    def close(self) -> None:
        self.sock.close()


class Stream:
    """TCP (``tcp:``, ``tcpin:``) through pymavlink's transport: one peer by construction, so no
    address to pin."""

    stream = True

    def __init__(self, url: str) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil  # only for a TCP link: the rest of this module is pymavlink-free

        try:
            self.conn: Any = mavutil.mavlink_connection(url, dialect="common", autoreconnect=False)
        except (OSError, ValueError) as err:
            raise LinkError(f"vehicle link {url}: cannot open ({err})") from err
        self.peer: Address | None = None

    def fileno(self) -> int:
        return int(self.conn.fd)

    def read(self) -> list[tuple[bytes, Address | None]]:
        data = self.conn.recv(4096)
        return [(bytes(data), None)] if data else []

    def send(self, buf: bytes) -> bool:
        try:
            self.conn.write(buf)
        except OSError:
            return False
        return True

    def close(self) -> None:
        self.conn.close()


def open_raw_serial(path: str, baud: int, what: str) -> int:
    """Open a serial device raw (8N1, non-blocking) at ``baud`` with the standard library's termios;
    the file descriptor. ``what`` begins each one-line error (ConfigError / LinkError). The guard's
    vehicle link and ``safesec sim --serial`` both open their line here."""
    speed = getattr(termios, f"B{baud}", None)
    if speed is None:
        raise ConfigError(f"{what}: unsupported baud rate {baud}")
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as err:
        raise LinkError(f"{what}: cannot open ({err.strerror or err})") from err
    try:
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        attrs[4] = attrs[5] = speed  # ispeed, ospeed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except termios.error as err:
        os.close(fd)
        raise LinkError(f"{what}: not a serial device ({err})") from err
    return fd


class Serial:
    """A serial device ``PATH[,BAUD]`` (raw mode, 8N1; default 57600 baud), with the standard
    library's termios: physically one peer, so no address to pin."""

    stream = True

    def __init__(self, url: str) -> None:
        path, _, baud_text = url.partition(",")
        baud = int(baud_text) if baud_text else 57600
        self.fd = open_raw_serial(path, baud, f"vehicle link {url}")
        self.peer: Address | None = None

    def fileno(self) -> int:
        return self.fd

    def read(self) -> list[tuple[bytes, Address | None]]:
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return []
        return [(data, None)] if data else []

    def send(self, buf: bytes) -> bool:
        try:
            return os.write(self.fd, buf) == len(buf)
        except OSError:
            return False

    def close(self) -> None:
        os.close(self.fd)


Transport = Udp | Stream | Serial


def open_transport(url: str) -> Transport:
    """The transport of a vehicle URL: ``udpin:``/``udp:``/``udpout:``, a serial device, else TCP."""
    scheme = url.partition(":")[0]
    if scheme in ("udpin", "udp", "udpout"):
        return Udp(url)
    if is_serial(url):
        return Serial(url)
    return Stream(url)
