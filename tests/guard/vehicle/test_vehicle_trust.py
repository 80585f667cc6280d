"""The guard's vehicle link as a trust boundary ("MAVLink"), over real UDP on 127.0.0.1.

A fake vehicle and attackers are plain sockets with pymavlink packers; the guard side is the
real :class:`guard.vehicle.link.VehicleLink`. Every wait is on an observable event (a counter, a
received message); the absence of a datagram is checked only after a later datagram on the same
path has arrived.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from certificates.errors import LinkError
from guard.ports import StateSample
from guard.vehicle.link import VehicleLink
from guard.vehicle.px4 import custom_mode
from guard.vehicle.signing import enable_signing

ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def wait_for(cond: Callable[[], Any], timeout: float = 10.0) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.002)
    raise AssertionError("timed out")


class Peer:
    """A UDP socket speaking MAVLink 2 as (sysid, compid); optionally signing with ``key``."""

    def __init__(self, to: tuple[str, int], sysid: int = 1, compid: int = 1, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.to = to
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            enable_signing(self.mav, key, link_id=7)
        self.rx = mav.MAVLink(None)
        self.rx.robust_parsing = True
        self.got: list[Any] = []

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()
        return str(host), int(port)

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.to)

    def heartbeat(self, base: int = ARMED, main: int = 6, sub: int = 0) -> None:
        self.send(self.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                            custom_mode(main, sub), mav.MAV_STATE_ACTIVE))  # fmt: skip

    def gcs_heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def position(self, t_ms: int, p_n: float, v_n: float = 0.0) -> None:
        self.send(self.mav.local_position_ned_encode(t_ms, p_n, 0.0, -10.0, v_n, 0.0, 0.0))

    def drain(self) -> list[Any]:
        """Everything received so far (non-blocking), parsed per datagram."""
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return self.got
            self.rx.buf, self.rx.buf_index = bytearray(), 0
            self.rx.expected_length = mav.HEADER_LEN_V1 + 2
            self.got.extend(m for m in self.rx.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")

    def of_type(self, kind: str) -> list[Any]:
        return [m for m in self.drain() if m.get_type() == kind]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def udp_port(free_udp_port: Callable[[], int]) -> int:
    return free_udp_port()


@pytest.fixture
def peers() -> Iterator[list[Peer]]:
    made: list[Peer] = []
    yield made
    for p in made:
        p.close()


def open_link(port: int, **kw: Any) -> VehicleLink:
    link = VehicleLink(f"udpin:127.0.0.1:{port}", **kw)
    link.start()
    return link


def pinned(link: VehicleLink, vehicle: Peer) -> None:
    vehicle.heartbeat()
    link.wait_heartbeat(10.0)
    assert link.pinned == (vehicle.mav.srcSystem, vehicle.mav.srcComponent, vehicle.address)


def test_spoofed_position_from_another_socket_is_ignored(udp_port: int, peers: list[Peer]) -> None:
    link = open_link(udp_port)
    try:
        vehicle, spoofer = Peer(("127.0.0.1", udp_port)), Peer(("127.0.0.1", udp_port))  # same ids 1/1
        peers += [vehicle, spoofer]
        pinned(link, vehicle)
        vehicle.position(1000, 1.0, 0.5)
        s = link.wait_state(0, 10.0)
        assert s is not None and s.x[0] == 1.0
        # A model-consistent offset from another address, then the real next sample.
        spoofer.position(1100, 1.05 + 3.0, 0.5 + 1.0)
        wait_for(lambda: link.rejected_counts().get("other source", 0) >= 1)
        vehicle.position(1100, 1.05, 0.5)
        s2 = link.wait_state(s.seq, 10.0)
        assert s2 is not None and s2.x[0] == pytest.approx(1.05) and s2.x[1] == 0.5
        assert [m.time_boot_ms for m in link._recent] == [1000, 1100]
    finally:
        link.close()


def test_a_datagram_sender_never_receives_the_setpoint_stream(udp_port: int, peers: list[Peer]) -> None:
    link = open_link(udp_port)
    try:
        vehicle, stranger = Peer(("127.0.0.1", udp_port)), Peer(("127.0.0.1", udp_port), sysid=200)
        peers += [vehicle, stranger]
        stranger.sock.sendto(b"\x00hello", ("127.0.0.1", udp_port))  # garbage first
        stranger.gcs_heartbeat()  # then a valid (non-autopilot) heartbeat, before the vehicle
        wait_for(lambda: link.rejected_counts().get("bad data", 0) >= 1)
        wait_for(lambda: link.rejected_counts().get("before pin", 0) == 1)
        link.send_setpoint(0, 0.0, 0.0, -10.0)  # before the pin: sent to nobody
        assert link.unsent == 1
        pinned(link, vehicle)
        stranger.heartbeat()  # and again after the pin
        wait_for(lambda: link.rejected_counts().get("other source", 0) == 1)
        for k in range(20):
            link.send_setpoint(100 * k, 0.5, 0.0, -10.0)
        with pytest.raises(LinkError, match="not acknowledged"):  # the fake vehicle does not ACK
            link.arm(retries=1, timeout=0.05)
        wait_for(lambda: len(vehicle.of_type("SET_POSITION_TARGET_LOCAL_NED")) == 20)
        wait_for(lambda: len(vehicle.of_type("COMMAND_LONG")) == 1)
        assert stranger.drain() == []  # loopback: had anything been sent to it, it would be here by now
    finally:
        link.close()


def test_time_boot_ms_jump_is_rejected_with_an_event_and_no_clock_takeover(udp_port: int, peers: list[Peer]) -> None:
    link = open_link(udp_port)
    try:
        vehicle = Peer(("127.0.0.1", udp_port))
        spoofer = Peer(("127.0.0.1", udp_port))
        peers += [vehicle, spoofer]
        pinned(link, vehicle)
        assert link.pop_events() == [("info", f"vehicle link: pinned the vehicle: system 1 component 1 at "
                                               f"{vehicle.address[0]}:{vehicle.address[1]} (UNSIGNED)")]  # fmt: skip
        vehicle.position(5000, 0.0)
        s: StateSample = wait_for(link.newest_state)
        offset = link.clock_offset()
        assert offset is not None
        # From another socket: not even looked at. From the vehicle's own address (an attacker who
        # can spoof it, unsigned link): rejected on the clock, with an error event.
        spoofer.position(2**31, 9.0)
        vehicle.position(2**31, 9.0)
        wait_for(lambda: link.rejected_counts().get("time_boot_ms jump", 0) == 1)
        assert link.rejected_counts()["other source"] == 1
        assert link.newest_state() is s and link.clock_offset() == offset
        assert link.wait_state_at(5001, 0.05) is None  # the step waiting for it goes stale
        vehicle.position(4000, 9.0)  # backwards
        wait_for(lambda: link.rejected_counts().get("time_boot_ms backwards", 0) == 1)
        events = [e for e in link.pop_events() if e[0] == "error"]
        assert len(events) == 2
        assert "2147483648" in events[0][1] and "ahead" in events[0][1] and "went back" in events[1][1]
        vehicle.position(5100, 0.1)  # the real vehicle goes on
        s2 = link.wait_state(s.seq, 10.0)
        assert s2 is not None and s2.time_boot_ms == 5100 and s2.x[0] == pytest.approx(0.1)
        assert abs(link.clock_offset() - offset) < 1.0  # type: ignore[operator]
    finally:
        link.close()


def test_spoofed_disarmed_heartbeat_never_changes_the_status(udp_port: int, peers: list[Peer]) -> None:
    link = open_link(udp_port)
    try:
        vehicle = Peer(("127.0.0.1", udp_port))
        same_ids = Peer(("127.0.0.1", udp_port))  # sysid 1 compid 1, another address
        other_ids = Peer(("127.0.0.1", udp_port), sysid=2)
        peers += [vehicle, same_ids, other_ids]
        pinned(link, vehicle)
        st = link.status()
        assert st is not None and st.armed and st.offboard
        for p in (same_ids, other_ids):
            p.heartbeat(base=mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main=4, sub=3)  # disarmed, AUTO.LOITER
        wait_for(lambda: link.rejected_counts().get("other source", 0) >= 2)
        assert link.status() is st
        vehicle.heartbeat(base=mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main=4, sub=3)  # the real one counts
        wait_for(lambda: link.status() is not st)
        st2 = link.status()
        assert st2 is not None and not st2.armed and st2.holding
    finally:
        link.close()


def test_vehicle_sysid_pins_that_vehicle_and_commands_only_reach_it(udp_port: int, peers: list[Peer]) -> None:
    link = open_link(udp_port, vehicle_sysid=3)
    try:
        vehicle_b = Peer(("127.0.0.1", udp_port), sysid=1)  # another stack's vehicle, heard first
        vehicle_a = Peer(("127.0.0.1", udp_port), sysid=3)
        peers += [vehicle_a, vehicle_b]
        vehicle_b.heartbeat()
        wait_for(lambda: link.rejected_counts().get("other source", 0) == 1)
        assert link.status() is None and link.pinned is None
        assert "pinned to system 3" in link.pop_events()[0][1]
        vehicle_a.heartbeat()
        link.wait_heartbeat(10.0)
        assert link.pinned == (3, 1, vehicle_a.address) and link.target == (3, 1)
        link.send_setpoint(0, 0.0, 0.0, -10.0)
        sp = wait_for(lambda: vehicle_a.of_type("SET_POSITION_TARGET_LOCAL_NED"))[0]
        assert (sp.target_system, sp.target_component) == (3, 1)
        vehicle_b.heartbeat()
        vehicle_b.position(10, 1.0)
        wait_for(lambda: link.rejected_counts()["other source"] == 3)
        assert link.newest_state() is None and vehicle_b.drain() == []
    finally:
        link.close()


def test_signed_link_drops_unsigned_and_forged_spoofs_from_the_vehicles_address(
    udp_port: int, peers: list[Peer]
) -> None:
    key = os.urandom(32)
    link = open_link(udp_port, signing_key=key)
    try:
        vehicle = Peer(("127.0.0.1", udp_port), key=key)
        peers.append(vehicle)
        unsigned = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        unsigned_hb = unsigned.heartbeat_encode(2, 12, ARMED, custom_mode(6), 4).pack(unsigned)
        vehicle.sock.sendto(unsigned_hb, vehicle.to)  # cannot pin
        wait_for(lambda: link.rejected_counts().get("unsigned", 0) == 1)
        assert link.pinned is None
        pinned(link, vehicle)
        st = link.status()
        forged = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        enable_signing(forged, os.urandom(32), link_id=7)
        forged.signing.timestamp = 2**47  # a huge timestamp must not lock the vehicle out
        for m in (unsigned, forged):
            buf = m.heartbeat_encode(2, 12, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode(4, 3), 3).pack(m)
            vehicle.sock.sendto(buf, vehicle.to)  # from the vehicle's own address
        wait_for(lambda: link.rejected_counts().get("bad signature", 0) == 1)
        assert link.rejected_counts()["unsigned"] == 2 and link.status() is st
        vehicle.position(100, 2.0)
        s = link.wait_state(0, 10.0)
        assert s is not None and s.x[0] == 2.0
        link.send_setpoint(100, 0.0, 0.0, -10.0)
        sp = wait_for(lambda: vehicle.of_type("SET_POSITION_TARGET_LOCAL_NED"))[0]
        assert sp.get_msgbuf()[2] & 0x01  # MAVLINK_IFLAG_SIGNED
        events = [text for _, text in link.pop_events()]
        assert any("(signed)" in t for t in events) and any("bad signature" in t for t in events)
    finally:
        link.close()


def test_udpout_accepts_only_its_destination(free_udp_port: Callable[[], int], peers: list[Peer]) -> None:
    vehicle = Peer(("127.0.0.1", 9))  # destination of the link; answers to the link's port later
    other = Peer(("127.0.0.1", 9))
    peers += [vehicle, other]
    link = VehicleLink(f"udpout:{vehicle.address[0]}:{vehicle.address[1]}")
    link.start()
    try:
        link.send_setpoint(0, 0.0, 0.0, -10.0)  # gives the link's socket its port
        sp = wait_for(lambda: vehicle.of_type("SET_POSITION_TARGET_LOCAL_NED"))
        assert sp
        port = link._io.sock.getsockname()[1]  # type: ignore[union-attr]
        vehicle.to = other.to = ("127.0.0.1", port)
        other.heartbeat()
        wait_for(lambda: link.rejected_counts().get("other source", 0) == 1)
        vehicle.heartbeat()
        link.wait_heartbeat(10.0)
        assert link.pinned == (1, 1, vehicle.address)
    finally:
        link.close()


def test_serial_link_pins_and_talks_over_a_pty() -> None:
    """A serial device (here a pseudo-terminal) goes through pymavlink's transport; signing and
    pinning by ids still apply, with no address to pin."""
    master, slave = os.openpty()
    key = os.urandom(32)
    link = VehicleLink(f"{os.ttyname(slave)},57600", signing_key=key)
    link.start()
    try:
        vehicle = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        enable_signing(vehicle, key, link_id=1)
        other = mav.MAVLink(None, srcSystem=9, srcComponent=1)
        os.write(master, other.heartbeat_encode(2, 12, ARMED, custom_mode(6), 4).pack(other))  # unsigned
        wait_for(lambda: link.rejected_counts().get("unsigned", 0) == 1)
        os.write(master, vehicle.heartbeat_encode(2, 12, ARMED, custom_mode(6), 4).pack(vehicle))
        link.wait_heartbeat(10.0)
        assert link.pinned == (1, 1, None)
        link.send_setpoint(0, 0.25, 0.0, -10.0)
        rx = mav.MAVLink(None)
        rx.robust_parsing = True

        def setpoints() -> list[Any]:
            return [m for m in rx.parse_buffer(os.read(master, 4096)) or [] if m.get_type() != "BAD_DATA"]

        got = wait_for(setpoints)
        assert got[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED" and got[0].afx == 0.25
        assert got[0].get_msgbuf()[2] & 0x01
    finally:
        link.close()
        os.close(master)
        os.close(slave)


def test_tcp_link_pins_and_talks() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    link = VehicleLink(f"tcpin:127.0.0.1:{port}")
    link.start()
    client = socket.create_connection(("127.0.0.1", port), timeout=10)
    try:
        vehicle = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        client.sendall(vehicle.heartbeat_encode(2, 12, ARMED, custom_mode(6), 4).pack(vehicle))
        link.wait_heartbeat(10.0)
        assert link.pinned == (1, 1, None)
        link.send_setpoint(0, 0.5, 0.0, -10.0)
        rx = mav.MAVLink(None)
        got = [m for m in rx.parse_buffer(client.recv(4096)) or [] if m.get_type() != "BAD_DATA"]
        assert got and got[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED" and got[0].afx == 0.5
    finally:
        client.close()
        link.close()
