"""The guard's MAVLink vehicle link against a small pymavlink fake vehicle over real UDP."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from certificates.errors import ConfigError, LinkError
from guard.decide.axes import TYPE_MASK_ACCEL_XY_POS_Z
from guard.vehicle.link import VehicleLink
from guard.vehicle.px4 import custom_mode, decode_px4_mode
from guard.vehicle.sender import ProcessSender, SendJob
from guard.vehicle.signing import REPLAYED, SignatureCheck, load_signing_key


def job_for(pack: Callable[[int, tuple[float, ...]], tuple[bytes, tuple[str, int] | None]], at: float,
            tbm: int, u: tuple[float, ...]) -> SendJob:
    """A job for the send workers: the setpoint packed as the guard packs it when it decides."""
    packet, peer = pack(tbm, u)
    return SendJob(at, tbm, u, packet, peer)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeVehicle:
    """System 1 / component 1: heartbeats, positions and ACKs on demand; records what it got."""

    def __init__(self, guard_port: int, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.guard = ("127.0.0.1", guard_port)
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mav.MAVLink(None)
        if key is not None:
            for m in (self.mav, self.rx):
                m.signing.secret_key = key
                m.signing.link_id = 1
                m.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.mav.signing.sign_outgoing = True
        self.got: list[Any] = []
        self.ack_plan: list[int | None] = []  # per COMMAND_LONG: result, or None = no answer
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def send(self, msg: Any, mav_obj: Any = None) -> None:
        self.sock.sendto(msg.pack(mav_obj or self.mav), self.guard)

    def heartbeat(self, armed: bool = False, main: int = 4, sub: int = 3) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.send(self.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                            custom_mode(main, sub), mav.MAV_STATE_STANDBY))  # fmt: skip

    def position(self, t_ms: int, x: list[float]) -> None:
        self.send(self.mav.local_position_ned_encode(t_ms, x[0], x[2], -10.0, x[1], x[3], 0.0))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            try:
                msgs = self.rx.parse_buffer(data) or []
            except mav.MAVError:
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    continue
                self.got.append(m)
                if m.get_type() == "COMMAND_LONG":
                    result = self.ack_plan.pop(0) if self.ack_plan else mav.MAV_RESULT_ACCEPTED
                    if result is not None:
                        self.send(self.mav.command_ack_encode(m.command, result))

    def of_type(self, kind: str) -> list[Any]:
        return [m for m in self.got if m.get_type() == kind]

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.sock.close()


def wait_for(cond: Any, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return bool(cond())


@pytest.fixture
def link_and_vehicle() -> Iterator[tuple[VehicleLink, FakeVehicle]]:
    port = free_udp_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}")
    veh = FakeVehicle(port)
    yield link, veh
    link.close()
    veh.close()


# --------------------------------------------------------------------------- pure helpers


@pytest.mark.parametrize(("main", "sub", "name"), [(6, 0, "OFFBOARD"), (4, 3, "AUTO.LOITER"),
                                                   (3, 0, "POSCTL"), (4, 5, "AUTO.RTL")])  # fmt: skip
def test_px4_custom_mode_round_trip(main: int, sub: int, name: str) -> None:
    assert decode_px4_mode(custom_mode(main, sub)) == (main, sub, name)


def test_signing_key_formats(tmp_path: Path) -> None:
    raw = os.urandom(32)
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    (tmp_path / "pass").write_text("correct horse battery staple\n")
    (tmp_path / "empty").write_text("  \n")
    assert load_signing_key(str(tmp_path / "raw")) == raw
    assert load_signing_key(str(tmp_path / "hex")) == raw
    with pytest.raises(ConfigError, match="passphrase is not accepted"):  # one rule with the sim
        load_signing_key(str(tmp_path / "pass"))
    with pytest.raises(ConfigError):
        load_signing_key(str(tmp_path / "empty"))
    with pytest.raises(ConfigError):
        load_signing_key(str(tmp_path / "missing"))


def test_no_heartbeat_is_a_link_error() -> None:
    link = VehicleLink(f"udpin:127.0.0.1:{free_udp_port()}")
    try:
        t0 = time.monotonic()
        with pytest.raises(LinkError, match=r"no heartbeat within 0\.3 s"):
            link.wait_heartbeat(0.3)
        assert time.monotonic() - t0 < 5
    finally:
        link.close()


# --------------------------------------------------------------------------- over UDP


def test_heartbeat_state_and_setpoint(link_and_vehicle: tuple[VehicleLink, FakeVehicle]) -> None:
    link, veh = link_and_vehicle
    veh.heartbeat(armed=True, main=6)
    st = link.wait_heartbeat(5.0)
    assert st.armed and st.offboard and st.mode == "OFFBOARD" and not st.holding
    x = [0.1, -0.2, 0.3, 0.4]
    veh.position(1200, x)
    s = link.wait_state(0, 5.0)
    assert s is not None and s.time_boot_ms == 1200 and s.z == -10.0
    assert s.x.tolist() == [float(np.float32(v)) for v in x]  # float32 values as received
    # A re-sent state with the same time_boot_ms is not a new one.
    veh.position(1200, x)
    assert link.wait_state(s.seq, 0.3, after_time_boot_ms=1200) is None
    link.send_setpoint(1200, 1.5, -0.5, -10.0)
    assert wait_for(lambda: veh.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    sp = veh.of_type("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert sp.type_mask == TYPE_MASK_ACCEL_XY_POS_Z == 3387
    assert sp.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
    assert (sp.time_boot_ms, sp.afx, sp.afy, sp.z) == (1200, 1.5, -0.5, -10.0)
    assert (sp.target_system, sp.target_component) == (1, 1)
    assert sp.get_srcComponent() == 191 and sp.get_header().mlen > 0


def test_other_systems_are_ignored(link_and_vehicle: tuple[VehicleLink, FakeVehicle]) -> None:
    link, veh = link_and_vehicle
    veh.heartbeat()
    link.wait_heartbeat(5.0)
    other = mav.MAVLink(None, srcSystem=42, srcComponent=1)
    veh.send(other.local_position_ned_encode(5, 50.0, 50.0, 0, 0, 0, 0), other)
    veh.position(7, [1.0, 0.0, 1.0, 0.0])
    s = link.wait_state(0, 5.0)
    assert s is not None and s.time_boot_ms == 7 and s.x[0] == 1.0


def test_commands_are_retried_until_acknowledged(
    link_and_vehicle: tuple[VehicleLink, FakeVehicle],
) -> None:
    link, veh = link_and_vehicle
    veh.heartbeat()
    link.wait_heartbeat(5.0)
    kept_alive: list[float] = []
    veh.ack_plan = [None, mav.MAV_RESULT_TEMPORARILY_REJECTED, mav.MAV_RESULT_ACCEPTED]
    res = link.set_offboard(retries=5, timeout=0.2, between=lambda: kept_alive.append(1.0))
    assert res == mav.MAV_RESULT_ACCEPTED and len(kept_alive) == 3
    cmds = veh.of_type("COMMAND_LONG")
    assert [c.confirmation for c in cmds] == [0, 1, 2]
    assert all(c.command == mav.MAV_CMD_DO_SET_MODE and c.param2 == 6 for c in cmds)
    veh.ack_plan = [mav.MAV_RESULT_DENIED]
    assert link.arm(retries=3, timeout=0.2) == mav.MAV_RESULT_DENIED  # refused: not retried
    veh.ack_plan = [None, None]
    with pytest.raises(LinkError, match="not acknowledged"):
        link.set_hold(retries=2, timeout=0.1)
    hold = veh.of_type("COMMAND_LONG")[-1]
    assert (hold.param2, hold.param3) == (4, 3)  # AUTO.LOITER, never RTL


def test_signing_accepts_signed_and_drops_unsigned_and_forged() -> None:
    key = os.urandom(32)
    port = free_udp_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", signing_key=key)
    veh = FakeVehicle(port, key=key)
    try:
        veh.heartbeat()
        link.wait_heartbeat(5.0)
        # Unsigned, and signed with the wrong key and a timestamp far in the future: dropped,
        # and (unlike stock pymavlink) the forgery does not lock the real vehicle out.
        unsigned = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        veh.send(unsigned.local_position_ned_encode(100, 66.0, 0, 0, 0, 0, 0), unsigned)
        forged = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        forged.signing.secret_key = os.urandom(32)
        forged.signing.sign_outgoing = True
        forged.signing.link_id = 1
        forged.signing.timestamp = 2**47
        veh.send(forged.local_position_ned_encode(200, 77.0, 0, 0, 0, 0, 0), forged)
        assert wait_for(lambda: link.rejected >= 2)
        assert link.newest_state() is None
        veh.position(300, [1.0, 0.0, 0.0, 0.0])
        s = link.wait_state(0, 5.0)
        assert s is not None and s.time_boot_ms == 300 and s.x[0] == 1.0
        link.send_setpoint(300, 0.0, 0.0, -10.0)
        assert wait_for(lambda: veh.of_type("SET_POSITION_TARGET_LOCAL_NED"))
        assert veh.of_type("SET_POSITION_TARGET_LOCAL_NED")[0].get_signed()
    finally:
        link.close()
        veh.close()


def test_position_target_reports_each_application_once(link_and_vehicle: tuple[VehicleLink, FakeVehicle]) -> None:
    """POSITION_TARGET_LOCAL_NED: time_boot_ms is the instant the target took effect; a periodic
    repeat carries the same stamp and is not a new application; other type masks are not ours."""
    link, veh = link_and_vehicle
    veh.heartbeat(armed=True, main=6)
    link.wait_heartbeat(5.0)

    def target(t_ms: int, a_n: float, a_e: float, mask: int = TYPE_MASK_ACCEL_XY_POS_Z) -> None:
        veh.send(veh.mav.position_target_local_ned_encode(
            t_ms, mav.MAV_FRAME_LOCAL_NED, mask, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0, a_n, a_e, 0.0, 0.0, 0.0))  # fmt: skip

    target(1081, 1.5, -0.5)
    a = link.wait_applied(1000, 5.0)
    assert a is not None and (a.time_boot_ms, a.a_n, a.a_e) == (1081, 1.5, -0.5)
    target(1081, 1.5, -0.5)  # the 10 Hz repeat
    target(1100, 0.0, 0.0, mask=2552)  # Hold's target: not one of our setpoints
    assert link.wait_applied(1081, 0.3) is None
    target(1180, -2.0, 2.0)
    b = link.wait_applied(1081, 5.0)
    assert b is not None and (b.time_boot_ms, b.a_n, b.a_e) == (1180, -2.0, 2.0)
    assert link.wait_applied(1000, 0.0) == a  # the first one after the given stamp


def test_px4s_controller_report_is_counted_not_taken_for_an_application(
    link_and_vehicle: tuple[VehicleLink, FakeVehicle],
) -> None:
    """PX4 reports the controller's setpoint (type_mask from its NaN fields: 3099 for a 3387 setpoint,
    stamped at the controller's cycle): no application comes of it, the link counts it by kind."""
    link, veh = link_and_vehicle
    veh.heartbeat(armed=True, main=6)
    link.wait_heartbeat(5.0)
    nan = float("nan")
    veh.send(veh.mav.position_target_local_ned_encode(
        2040, mav.MAV_FRAME_LOCAL_NED, 3099, nan, nan, -10.0, nan, nan, 0.0, 1.5, -0.5, 0.0, nan, nan))  # fmt: skip
    assert wait_for(lambda: link.report_counts().get("controller") == 1)
    assert link.last_controller_report_ms() == 2040
    assert link.wait_applied(0, 0.2) is None
    assert link.report_counts().get("application", 0) == 0


def test_timesync_requests_answers_and_the_vehicles_requests(link_and_vehicle: tuple[VehicleLink, FakeVehicle]) -> None:
    """TIMESYNC as PX4 speaks it (mavlink_timesync.cpp): our request carries tc1 = 0 and ts1 = our
    clock in ns; the answer (tc1 = the vehicle's ns since boot, ts1 echoed) bounds the vehicle's
    clock against ours; an answer to nothing we sent is ignored; the vehicle's own request (tc1 = 0)
    is answered with our clock and its ts1."""
    link, veh = link_and_vehicle
    veh.heartbeat(armed=True, main=6)
    link.wait_heartbeat(5.0)
    assert link.link_timing() is None
    veh.send(veh.mav.timesync_encode(5_000_000_000, 123))  # an answer to no request of ours
    boot = time.monotonic() - 42.0  # the vehicle booted 42 s ago: vehicle = local - boot
    for sent in range(1, 6):
        link.timesync()
        assert wait_for(lambda sent=sent: len(veh.of_type("TIMESYNC")) == sent)
        req = veh.of_type("TIMESYNC")[sent - 1]
        assert req.tc1 == 0 and abs(req.ts1 / 1e9 - time.monotonic()) < 1.0
        veh.send(veh.mav.timesync_encode(round((time.monotonic() - boot) * 1e9), req.ts1))
        if wait_for(lambda: link.link_timing() is not None, 1.0):
            break
        # not kept only because this process was descheduled in its own write (TIMESYNC_WRITE_S)
        assert link._counts_timesync["slow write"] == sent
    lt = link.link_timing()
    assert lt is not None and lt.samples == 1
    assert lt.theta_lo <= -boot + 1e-6 and lt.theta_hi >= -boot - 1e-6 and lt.theta_hi - lt.theta_lo < 0.5
    assert lt.lead_max >= lt.theta_hi - 1e-9
    veh.send(veh.mav.timesync_encode(0, 777))  # the vehicle syncs its clock to ours
    assert wait_for(lambda: len(veh.of_type("TIMESYNC")) == sent + 1)
    ans = veh.of_type("TIMESYNC")[sent]
    assert ans.ts1 == 777 and abs(ans.tc1 / 1e9 - time.monotonic()) < 1.0


# --------------------------------------------------------------------------- three axes (n = 6, m = 3)


@pytest.fixture
def link3_and_vehicle() -> Iterator[tuple[VehicleLink, FakeVehicle]]:
    from guard.decide.axes import Axes

    port = free_udp_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", axes=Axes(3, -10.0))
    veh = FakeVehicle(port)
    yield link, veh
    link.close()
    veh.close()


def test_a_3_axis_link_reads_p_d_from_the_reference_and_sends_xyz_acceleration(
    link3_and_vehicle: tuple[VehicleLink, FakeVehicle],
) -> None:
    from guard.decide.axes import TYPE_MASK_ACCEL_XYZ

    link, veh = link3_and_vehicle
    veh.heartbeat(armed=True, main=6)
    link.wait_heartbeat(5.0)
    veh.send(veh.mav.local_position_ned_encode(1300, 0.1, 0.3, -9.75, -0.2, 0.4, 0.125))
    s = link.wait_state(0, 5.0)
    assert s is not None and (s.z, s.vz) == (-9.75, 0.125)  # the raw NED values stay
    want = [0.1, -0.2, 0.3, 0.4, 0.25, 0.125]  # p_d = z - z_ref = -9.75 + 10
    assert s.x.tolist() == [float(np.float32(v)) for v in want[:4]] + [0.25, 0.125]
    link.send_setpoint(1300, 1.5, -0.5, -10.0, a_d=-0.75)
    assert wait_for(lambda: veh.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    sp = veh.of_type("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert sp.type_mask == TYPE_MASK_ACCEL_XYZ == 3135
    assert (sp.time_boot_ms, sp.afx, sp.afy, sp.afz, sp.z) == (1300, 1.5, -0.5, -0.75, 0.0)
    # the planar call on the same link still sends the planar mask (the process never mixes them)
    link.send_setpoint(1400, 0.0, 0.0, -10.0)
    assert wait_for(lambda: len(veh.of_type("SET_POSITION_TARGET_LOCAL_NED")) == 2)
    assert veh.of_type("SET_POSITION_TARGET_LOCAL_NED")[1].type_mask == TYPE_MASK_ACCEL_XY_POS_Z


def test_a_3_axis_link_recognises_its_own_applications_with_afz(
    link3_and_vehicle: tuple[VehicleLink, FakeVehicle],
    link_and_vehicle: tuple[VehicleLink, FakeVehicle],
) -> None:
    def target(veh: FakeVehicle, t_ms: int, mask: int, afz: float) -> None:
        veh.send(veh.mav.position_target_local_ned_encode(
            t_ms, mav.MAV_FRAME_LOCAL_NED, mask, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0, 1.0, -1.0, afz, 0.0, 0.0))  # fmt: skip

    link3, veh3 = link3_and_vehicle
    link2, veh2 = link_and_vehicle
    for link, veh in ((link3, veh3), (link2, veh2)):
        veh.heartbeat(armed=True, main=6)
        link.wait_heartbeat(5.0)
    target(veh3, 1081, 3387, 0.0)  # a planar setpoint is not ours on a 3-axis link
    target(veh3, 1181, 3135, 0.5)
    a = link3.wait_applied(1000, 5.0)
    assert a is not None and (a.time_boot_ms, a.a_n, a.a_e, a.a_d) == (1181, 1.0, -1.0, 0.5)
    assert a.u == (1.0, -1.0, 0.5)
    target(veh2, 1081, 3135, 0.5)  # and a 3-axis one is not ours on a planar link
    target(veh2, 1181, 3387, 0.0)
    b = link2.wait_applied(1000, 5.0)
    assert b is not None and b.time_boot_ms == 1181 and b.a_d is None and b.u == (1.0, -1.0)


def test_pre_built_setpoints_are_signed_on_a_stream_of_their_own() -> None:
    """A setpoint packed for the send worker goes out after packets packed later: on its own
    signing stream (link id + 1) the vehicle still accepts every one of them, in arrival order."""
    key = os.urandom(32)
    port = free_udp_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", signing_key=key)
    veh = FakeVehicle(port, key=key)
    sender = None
    try:
        veh.heartbeat()
        link.wait_heartbeat(5.0)
        chan = link.timed_channel()
        assert chan is not None and chan.kind == "udp"
        early, peer = link.pack_setpoint(10, 1.0, 2.0, -10.0)
        assert peer is not None and peer[1] == veh.sock.getsockname()[1]
        link.send_setpoint(11, 0.5, 0.5, -10.0)  # packed and sent after `early` was packed
        pack = lambda tbm, u: (early, peer)  # noqa: E731
        sender = ProcessSender(chan, realtime=False)
        sender.submit(job_for(pack, time.monotonic(), 10, (1.0, 2.0)))
        job = sender.wait(2.0)
        assert job is not None and job.error is None
        assert wait_for(lambda: len(veh.of_type("SET_POSITION_TARGET_LOCAL_NED")) == 2)
        got = veh.of_type("SET_POSITION_TARGET_LOCAL_NED")
        assert [m.time_boot_ms for m in got] == [11, 10]  # arrival order: the pre-built one last
        check = SignatureCheck(key)
        assert [check.verify(m.get_msgbuf(), 1, 1, 191) for m in got] == ["", ""]
        assert [m.get_msgbuf()[-13] for m in got] == [191, 192]  # two streams, one component
        assert len({m.get_seq() for m in got}) == 2
        # On one stream the same order would be a replay: the check can fail.
        a, _ = link.pack_setpoint(12, 0.0, 0.0, -10.0)
        b, _ = link.pack_setpoint(13, 0.0, 0.0, -10.0)
        assert check.verify(b, 1, 1, 191) == "" and check.verify(a, 1, 1, 191) == REPLAYED
    finally:
        if sender is not None:
            sender.close()
        link.close()
        veh.close()


def test_only_datagram_and_serial_links_hand_out_a_timed_channel(tmp_path: Path) -> None:
    port = free_udp_port()
    udp = VehicleLink(f"udpin:127.0.0.1:{port}")
    try:
        chan = udp.timed_channel()
        assert chan is not None and chan.kind == "udp" and chan.fd == udp._io.fileno()
    finally:
        udp.close()
    master, slave = os.openpty()
    try:
        serial = VehicleLink(os.ttyname(slave))
        try:
            chan = serial.timed_channel()
            assert chan is not None and chan.kind == "serial"
        finally:
            serial.close()
    finally:
        os.close(master)
        os.close(slave)
