"""The vehicle's links: the UDP socket or serial line, and one MAVLink channel per destination and peer. IO.

One UDP socket bound to ``bind`` (default 127.0.0.1:14580, PX4 SITL's local port for the
companion link) carries everything. Streams go to the configured destinations (companion
127.0.0.1:14540, GCS 127.0.0.1:14550, as PX4 SITL) and to every peer that sent a valid (and, with
signing, validly signed) MAVLink message; replies (COMMAND_ACK, requested messages) go to the
sender. System 1, component 1 (autopilot), MAVLink 2 always.

Serial (``serial=(path, baud)``, ``safesec sim --serial PATH[,BAUD]``): no UDP at all; the one
peer on the line is the only destination and channel (address :data:`SERIAL_ADDR`), MAVLink 2
frames are parsed from the byte stream (a frame may span reads) and written whole
(:mod:`sim.vehicle.serialio`); signing, streams and commands are as on UDP. No kernel receive
timestamps: a setpoint's arrival instant is when the sim read it.

Each destination and each peer is its own channel, as each PX4 MAVLink instance is: its own
sequence numbers (so a GCS counts no loss because the companion link is busy), its own signing
stream (link_id = channel number) and its own stream rates. Every stream is stamped from the one
vehicle signing clock (:class:`guard.vehicle.signing.SigningClock`, PX4's counter: +1 per packet,
raised by every accepted signed packet; PX4 keeps one such value per MAVLink instance, the sim one
for all, a simplification). SET_MESSAGE_INTERVAL and
GET_MESSAGE_INTERVAL act on the sender's channel only (a sender is the channel of its address:
a client bound to the companion port is the companion channel).

Outbound latency (:class:`sim.vehicle.link.Impairment`) and inbound latency share one delivery
queue ordered by instant (:meth:`Channels.push_delayed`, :meth:`Channels.pop_due`).
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import select
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from struct import error as struct_error
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from certificates.errors import LinkError
from guard.vehicle.signing import SigningClock, enable_signing, refresh_timestamp
from sim.vehicle.link import Impairment
from sim.vehicle.serialio import SerialPort
from sim.vehicle.streams import StreamSchedule

__all__ = ["SERIAL_ADDR", "SO_TIMESTAMPNS", "Address", "Channel", "Channels", "Counters", "open_udp"]

log = logging.getLogger("safesec.sim")

#: Linux SO_TIMESTAMPNS (asm-generic/socket.h): receive timestamps as struct timespec, CLOCK_REALTIME.
SO_TIMESTAMPNS = 35

Address = tuple[str, int]
#: The one peer of a serial line (``--serial``), as a channel address.
SERIAL_ADDR: Address = ("serial", 0)


@dataclass
class Channel:
    """One destination's link, as a PX4 MAVLink instance: its own sequence numbers (and signing
    timestamps, link_id = channel number) and its own stream rates."""

    addr: Address
    mav: Any  #: mavlink2.MAVLink used to pack what goes to ``addr``
    schedule: StreamSchedule


@dataclass
class Counters:
    datagrams: int = 0
    messages: int = 0
    malformed: int = 0
    unknown: int = 0
    unsigned_dropped: Counter[str] = field(default_factory=Counter)
    encode_errors: int = 0
    send_errors: int = 0
    sent: Counter[str] = field(default_factory=Counter)  #: per message type, per destination
    overruns: int = 0


def open_udp(bind: Address) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(bind)
    except OSError as err:
        sock.close()
        host, port = bind
        raise LinkError(
            f"cannot bind UDP {host}:{port}: {err.strerror or err}"
            + (" (is another sim running?)" if err.errno == 98 else "")
        ) from err
    sock.setblocking(False)
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    return sock


class Channels:
    """The transport (UDP or serial) and the per-address channels of one vehicle."""

    def __init__(
        self,
        *,
        bind: Address,
        destinations: tuple[Address, ...],
        serial: tuple[str, int] | None,
        sysid: int,
        compid: int,
        signing_key: bytes | None,
        rates_hz: dict[str, float] | None,
        max_peers: int,
        link_out: Impairment,
        counters: Counters,
        now: Callable[[], float],
        signing_clock: SigningClock | None = None,
    ) -> None:
        self._sysid, self._compid = sysid, compid
        self._signing_key = signing_key
        #: the vehicle's signing timestamp, shared by every channel (:mod:`sim.vehicle.vehicle`)
        self.signing_clock = SigningClock(follow_wall=False) if signing_clock is None else signing_clock
        self._rates = rates_hz
        self._max_peers = max_peers
        self._out = link_out
        self.counters = counters
        self._now = now  #: simulated time (s), where a new channel's streams start
        self.kernel_ts = False
        self.serial: SerialPort | None = None
        if serial is not None:
            self.serial = SerialPort(*serial)
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # unbound, never used
            self.bound: Address = SERIAL_ADDR
        else:
            self.sock = open_udp(bind)
            # Kernel receive timestamps: a setpoint applies from the physics tick it *arrived* in,
            # even when this process was scheduled late (a real vehicle does not stall).
            with contextlib.suppress(OSError, AttributeError):
                self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_ts = True
            self.bound = self.sock.getsockname()
        self.dests: list[Address] = [SERIAL_ADDR] if serial else list(destinations)
        self.peers: list[Address] = []
        self.channels: dict[Address, Channel] = {}
        self._spare = self.encoder(255)  #: replies to senders beyond max_peers
        self._delayed: list[tuple[float, int, bool, bytes, Address]] = []  # (t, seq, inbound..)
        self._seq = 0
        for addr in self.dests:
            self.add(addr)

    def close(self) -> None:
        self.sock.close()
        if self.serial is not None:
            self.serial.close()

    # ------------------------------------------------------------------ channels
    def encoder(self, link_id: int) -> Any:
        mav = mavlink2.MAVLink(None, srcSystem=self._sysid, srcComponent=self._compid)
        if self._signing_key is not None:
            enable_signing(mav, self._signing_key, link_id=link_id, clock=self.signing_clock)
        return mav

    def add(self, addr: Address) -> None:
        if addr not in self.channels:
            self.channels[addr] = Channel(
                addr, self.encoder(len(self.channels) % 255),
                StreamSchedule(self._rates, start=self._now()),
            )

    def learn(self, addr: Address) -> None:
        """A valid message from ``addr``: it becomes a peer (and a channel), up to max_peers."""
        if addr in self.dests or addr in self.peers:
            return
        if len(self.peers) < self._max_peers:
            self.peers.append(addr)
            self.add(addr)
            log.info("new peer %s:%d", *addr)

    def set_signing_key(self, key: bytes | None) -> None:
        """Sign (or, with None, stop signing) everything sent from now on, on every channel."""
        self._signing_key = key
        for i, ch in enumerate(self.channels.values()):
            if key is not None:
                enable_signing(ch.mav, key, link_id=i % 255, clock=self.signing_clock)
            else:
                ch.mav.signing.sign_outgoing = False
        if key is not None:
            enable_signing(self._spare, key, link_id=255, clock=self.signing_clock)
        else:
            self._spare.signing.sign_outgoing = False

    # ------------------------------------------------------------------ sending
    def pack(self, msg: Any, mav: Any) -> bytes | None:
        if self._signing_key is not None:
            refresh_timestamp(mav, self.signing_clock)
        try:
            buf = bytes(msg.pack(mav))
        except (struct_error, OverflowError, ValueError, TypeError) as err:
            self.counters.encode_errors += 1
            log.error("cannot encode %s: %s", msg.get_type(), err)
            return None
        mav.seq = (mav.seq + 1) % 256
        self.counters.sent[msg.get_type()] += 1
        return buf

    def send_to(self, msg: Any, ch: Channel) -> None:
        buf = self.pack(msg, ch.mav)
        if buf is not None:
            self.send_raw(buf, ch.addr)

    def broadcast(self, msg: Any) -> None:
        """To every destination and peer, each packed with its own channel's sequence number."""
        for ch in self.channels.values():
            self.send_to(msg, ch)

    def reply(self, msg: Any, addr: Address) -> None:
        ch = self.channels.get(addr)
        if ch is not None:
            self.send_to(msg, ch)
            return
        buf = self.pack(msg, self._spare)
        if buf is not None:
            self.send_raw(buf, addr)

    def send_raw(self, buf: bytes, addr: Address) -> None:
        now = time.monotonic()
        at = self._out.deliver_at(now)
        if at is None:
            return
        if at > now:
            self.push_delayed(at, False, buf, addr)
            return
        self.transmit(buf, addr)

    def transmit(self, buf: bytes, addr: Address) -> None:
        if self.serial is not None:
            if not self.serial.write(buf):
                self.counters.send_errors += 1
            return
        try:
            self.sock.sendto(buf, addr)
        except OSError:
            self.counters.send_errors += 1

    def send_due(self, t: float, build: Callable[[str], Any], skip: set[str] | frozenset[str] = frozenset()) -> None:
        """Each channel's streams due at simulated time ``t`` (built once per call, packed per channel)."""
        built: dict[str, Any] = {}
        for ch in self.channels.values():
            for name in ch.schedule.due(t):
                if name in skip:
                    continue
                if name not in built:
                    built[name] = build(name)
                self.send_to(built[name], ch)

    # ------------------------------------------------------------------ the delivery queue
    def push_delayed(self, at: float, inbound: bool, data: bytes, addr: Address) -> None:
        self._seq += 1
        heapq.heappush(self._delayed, (at, self._seq, inbound, data, addr))

    def next_delayed(self) -> float | None:
        """The instant of the earliest queued delivery (monotonic clock), None if none."""
        return self._delayed[0][0] if self._delayed else None

    def pop_due(self, now: float) -> Iterator[tuple[float, bool, bytes, Address]]:
        """(instant, inbound, data, address) of every delivery due by ``now``, in order."""
        while self._delayed and self._delayed[0][0] <= now:
            at, _, inbound, data, addr = heapq.heappop(self._delayed)
            yield at, inbound, data, addr

    # ------------------------------------------------------------------ receiving
    def wait_readable(self, timeout: float) -> bool:
        """Wait up to ``timeout`` (at most 0.1 s) for input; flush a serial line's pending output."""
        port = self.serial
        try:
            if port is not None:
                writers = [port.fileno()] if port.pending else []
                readable, writable, _ = select.select([port.fileno()], writers, [], min(timeout, 0.1))
                if writable:
                    port.flush()
            else:
                readable, _, _ = select.select([self.sock.fileno()], [], [], min(timeout, 0.1))
        except (OSError, ValueError):
            return False
        return bool(readable)

    def recv(self) -> tuple[bytes, Address, float] | None:
        """One datagram (or what a serial line delivered) with its arrival time (monotonic clock;
        the kernel's stamp when available). Raises BlockingIOError when nothing is pending."""
        if self.serial is not None:
            data = self.serial.read()
            if not data:
                raise BlockingIOError
            return data, SERIAL_ADDR, time.monotonic()
        if self.kernel_ts:
            data, anc, _flags, addr = self.sock.recvmsg(65535, socket.CMSG_SPACE(16))
            now = time.monotonic()
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= 16:
                    sec, nsec = struct.unpack("qq", cdata[:16])
                    arrival = (sec * 1_000_000_000 + nsec - (time.time_ns() - time.monotonic_ns())) / 1e9
                    return data, addr, min(arrival, now)
            return data, addr, now
        data, addr = self.sock.recvfrom(65535)
        return data, addr, time.monotonic()

