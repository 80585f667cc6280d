"""On the wire, against the real sim over UDP: POSITION_TARGET_LOCAL_NED as PX4 builds it
(--setpoint-report px4; streams/POSITION_TARGET_LOCAL_NED.hpp) and SETUP_SIGNING as PX4 takes it
(mavlink_sign_control.cpp)."""

from __future__ import annotations

import os
import time
from typing import Any

from pymavlink import mavutil
from support.simproc import SimProcess

MASK_GUARD = 3387  # x y vx vy vz az yaw yaw_rate ignored: a_n, a_e and z used
OFFBOARD = 6 << 16
#: what PX4's stream reports for that setpoint: x, y, vx, vy, yaw, yaw_rate NaN (z, vz from the z loop, and the
#: controller's acceleration on every axis finite)
MASK_PX4 = 1 | 2 | 8 | 16 | 1024 | 2048


def connect(port: int) -> Any:
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    assert m.wait_heartbeat(timeout=10) is not None
    return m


def fly_offboard(m: Any, seconds: float) -> list[Any]:
    """Arm, stream acceleration setpoints at 20 Hz, enter OFFBOARD; the POSITION_TARGET_LOCAL_NED seen."""
    got: list[Any] = []
    boot = time.monotonic()

    def send() -> None:
        t_ms = int((time.monotonic() - boot) * 1000)
        m.mav.set_position_target_local_ned_send(t_ms, 1, 1, 1, MASK_GUARD, 0, 0, -10.0, 0, 0, 0, 0.4, -0.2, 0, 0, 0)

    m.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    for _ in range(5):
        send()
        time.sleep(0.05)
    m.mav.set_mode_send(1, 1, OFFBOARD)
    end = time.monotonic() + seconds
    next_send = time.monotonic()
    in_offboard = False
    while time.monotonic() < end:
        if time.monotonic() >= next_send:
            send()
            next_send += 0.05
        msg = m.recv_match(type=["POSITION_TARGET_LOCAL_NED", "HEARTBEAT"], blocking=True, timeout=0.01)
        if msg is None:
            continue
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
            in_offboard = msg.custom_mode == OFFBOARD
        elif msg.get_type() == "POSITION_TARGET_LOCAL_NED" and in_offboard:
            got.append(msg)
    return got


def test_px4_setpoint_report_carries_the_controllers_setpoint() -> None:
    with SimProcess("--setpoint-report", "px4") as sim:
        m = connect(sim.gcs)
        try:
            got = fly_offboard(m, 3.0)
        finally:
            m.close()
    assert len(got) >= 15
    assert {p.type_mask for p in got} == {MASK_PX4}  # 3387 does not come back
    for p in got:
        assert abs(p.afx - 0.4) < 1e-6 and abs(p.afy + 0.2) < 1e-6  # the controller output: u passed through
        assert p.z == -10.0 and p.time_boot_ms % 10 == 0  # stamped at a controller (physics) tick
    # only the stream (10 Hz), no message at each application (20 setpoints a second are applied)
    span = (got[-1].time_boot_ms - got[0].time_boot_ms) / 1000.0
    assert len(got) <= 10 * span + 3


def test_apply_report_is_unchanged_by_default() -> None:
    with SimProcess() as sim:
        m = connect(sim.gcs)
        try:
            got = fly_offboard(m, 2.0)
        finally:
            m.close()
    assert {p.type_mask for p in got} == {MASK_GUARD}
    span = (got[-1].time_boot_ms - got[0].time_boot_ms) / 1000.0
    assert len(got) > 10 * span + 10  # a message per application besides the 10 Hz stream


def test_timesync_is_answered_as_px4_does() -> None:
    """TIMESYNC (mavlink_timesync.cpp): a request (tc1 = 0) is answered with tc1 = the vehicle's ns
    since boot, ts1 echoed, on the vehicle clock of its LOCAL_POSITION_NED; an answer is not answered."""
    with SimProcess("--setpoint-report", "px4") as sim:
        m = connect(sim.gcs)
        try:
            pos = _recv_from_sim(m, "LOCAL_POSITION_NED")
            assert pos is not None
            m.mav.timesync_send(0, 4242)
            ans = _recv_from_sim(m, "TIMESYNC")
            later = _recv_from_sim(m, "LOCAL_POSITION_NED")
            m.mav.timesync_send(1, 4343)  # an answer: no reply
            again = _recv_from_sim(m, "TIMESYNC", timeout=0.5)
        finally:
            m.close()
    assert ans is not None and ans.ts1 == 4242 and ans.tc1 > 0
    assert later is not None and pos.time_boot_ms - 20 <= ans.tc1 / 1e6 <= later.time_boot_ms + 20
    assert again is None


def _recv_from_sim(m: Any, kind: str, timeout: float = 3.0) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = m.recv_match(type=kind, blocking=True, timeout=0.1)
        if msg is not None and msg.get_srcSystem() == 1:
            return msg
    return None


def _signed(msg: Any) -> bool:
    """The MAVLink 2 signature flag in the header (pymavlink's ``_signed`` needs the key)."""
    return bool(msg.get_header().incompat_flags & 1)


def _arm_ack(m: Any) -> Any:
    m.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)  # disarm (already disarmed: accepted)
    return _recv_from_sim(m, "COMMAND_ACK", 2.0)


def test_setup_signing_as_px4_takes_it() -> None:
    key = os.urandom(32)
    with SimProcess() as sim:
        m = connect(sim.gcs)
        try:
            assert _arm_ack(m) is not None  # no key: anything is accepted unsigned
            m.mav.setup_signing_send(1, 1, key, 1)  # unsigned: accepted while no key is set
            hb = _recv_from_sim(m, "HEARTBEAT")
            deadline = time.monotonic() + 3
            while hb is not None and not _signed(hb) and time.monotonic() < deadline:
                hb = _recv_from_sim(m, "HEARTBEAT")
            assert hb is not None and _signed(hb)  # the sim signs from now on
            assert _arm_ack(m) is None  # an unsigned command is dropped now
            m.mav.setup_signing_send(1, 1, bytes(32), 0)  # unsigned blank key: refused (signing stays)
            m.setup_signing(key, sign_outgoing=True)
            ack = _arm_ack(m)
            assert ack is not None and _signed(ack) and ack._signed  # a signed command is accepted and answered signed
            m.mav.setup_signing_send(1, 1, bytes(32), 0)  # signed blank key: signing off
            m.disable_signing()
            time.sleep(0.5)
            while m.recv_match(blocking=False) is not None:
                pass
            ack = _arm_ack(m)
            assert ack is not None and not _signed(ack)
        finally:
            m.close()


def test_ekf_origin_above_home_shifts_local_z_only() -> None:
    # the vehicle starts 10 m above home; the EKF origin lies 2 m above home: local z = -10 + 2
    with SimProcess("--origin-above-home", "2.0") as sim:
        m = connect(sim.gcs)
        try:
            m.mav.command_long_send(1, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE HOME_POSITION
            home = _recv_from_sim(m, "HOME_POSITION")
            local = _recv_from_sim(m, "LOCAL_POSITION_NED")
            glob = _recv_from_sim(m, "GLOBAL_POSITION_INT")
            assert home is not None and local is not None and glob is not None
            assert home.z == 2.0 and local.z == -8.0
            assert glob.relative_alt == 10_000  # height above home, unchanged
            # a local z setpoint is a height above the origin: -3 local = 5 m above home
            boot = time.monotonic()
            m.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)

            def send() -> None:
                t_ms = int((time.monotonic() - boot) * 1000)
                m.mav.set_position_target_local_ned_send(t_ms, 1, 1, 1, MASK_GUARD, 0, 0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0)

            for _ in range(5):
                send()
                time.sleep(0.05)
            m.mav.set_mode_send(1, 1, OFFBOARD)
            end = time.monotonic() + 8.0
            last = None
            while time.monotonic() < end:
                send()
                msg = _recv_from_sim(m, "GLOBAL_POSITION_INT", 0.05)
                last = msg or last
            assert last is not None and abs(last.relative_alt - 5000) < 100, last
        finally:
            m.close()
