"""PX4's parameter protocol and an empty mission, against ``safesec sim`` over real UDP with a
pymavlink client (mavutil) and with MAVSDK's param plugin; the offboard-loss failsafe follows
COM_OF_LOSS_T and COM_OBL_RC_ACT set over MAVLink."""

from __future__ import annotations

import asyncio
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from support.simproc import SimProcess

from guard.log.reader import read_messages
from sim.vehicle.params import PARAMS

REAL32, INT32 = 9, 6
LAND = (4 << 16) | (6 << 24)
MASK_GUARD = 3387


def f32(x: float) -> float:
    return float(np.float32(x))


def int_bytes(value: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", value))[0])


def int_of(wire: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", wire))[0])


class Client:
    """pymavlink's mavutil on the sim's GCS port (udpin: replies go to the sim's address)."""

    def __init__(self, port: int) -> None:
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                            source_component=190)
        assert self.m.wait_heartbeat(timeout=10) is not None
        assert self.m.target_system == 1  # target_component 0 (all) from mavutil

    def wait(self, kind: str, pred: Any = None, timeout: float = 5.0) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.m.recv_match(type=kind, blocking=True, timeout=0.1)
            if msg is not None and (pred is None or pred(msg)):
                return msg
        raise AssertionError(f"no {kind} within {timeout} s")

    def param(self, name: str, timeout: float = 5.0) -> Any:
        return self.wait("PARAM_VALUE", lambda p: p.param_id == name, timeout)

    def set(self, name: str, wire: float, kind: int) -> Any:
        self.m.mav.param_set_send(1, 1, name.encode(), wire, kind)
        return self.param(name)


@pytest.fixture
def client() -> Any:
    with SimProcess() as sim:
        c = Client(sim.gcs)
        try:
            yield c
        finally:
            c.m.close()


def test_param_list_has_px4_names_types_and_indices(client: Client) -> None:
    client.m.param_fetch_all()
    got: dict[int, Any] = {}
    end = time.monotonic() + 10
    while len(got) < len(PARAMS) and time.monotonic() < end:
        p = client.wait("PARAM_VALUE")
        got[p.param_index] = p
    assert sorted(got) == list(range(len(PARAMS)))
    assert {p.param_count for p in got.values()} == {len(PARAMS)}
    names = [got[i].param_id for i in range(len(PARAMS))]
    assert names == sorted(names)
    by_name = {p.param_id: p for p in got.values()}
    assert by_name["COM_OF_LOSS_T"].param_type == REAL32
    assert by_name["COM_OF_LOSS_T"].param_value == 1.0
    assert by_name["COM_OBL_RC_ACT"].param_type == INT32
    assert int_of(by_name["COM_OBL_RC_ACT"].param_value) == 5  # byte-wise int32
    assert by_name["MPC_ACC_HOR"].param_value == 2.0
    assert by_name["MPC_TILTMAX_AIR"].param_value == pytest.approx(45.0, abs=1e-4)
    assert by_name["SIM_HOLD_KD"].param_value == f32(1.8)
    assert by_name["SIM_HOLD_KP"].param_value == 1.0


def test_param_read_by_name_and_index(client: Client) -> None:
    client.m.param_fetch_one("MPC_ACC_HOR")
    p = client.param("MPC_ACC_HOR")
    assert p.param_value == 2.0 and p.param_count == len(PARAMS)
    client.m.param_fetch_one(str(p.param_index))  # by index
    q = client.wait("PARAM_VALUE", lambda m: m.param_index == p.param_index)
    assert q.param_id == "MPC_ACC_HOR"
    client.m.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    client.m.mav.param_request_read_send(1, 1, b"", 999)
    client.m.param_fetch_one("COM_OF_LOSS_T")  # the sim still answers after unknown requests
    assert client.param("COM_OF_LOSS_T").param_value == 1.0


def test_param_set_echoes_and_refusals_echo_the_unchanged_value(client: Client) -> None:
    assert client.set("COM_OF_LOSS_T", 0.3, REAL32).param_value == f32(0.3)
    for wire, kind in ((-1.0, REAL32), (61.0, REAL32), (float("nan"), REAL32), (0.5, INT32)):
        echo = client.set("COM_OF_LOSS_T", wire, kind)
        assert echo.param_value == f32(0.3) and echo.param_type == REAL32, (wire, kind)
    text = client.wait("STATUSTEXT", lambda m: "COM_OF_LOSS_T" in m.text)
    assert "[pm]" in text.text
    echo = client.set("COM_OBL_RC_ACT", int_bytes(4), INT32)
    assert echo.param_type == INT32 and int_of(echo.param_value) == 4
    for wire, kind in ((int_bytes(9), INT32), (int_bytes(-1), INT32), (4.0, REAL32)):
        assert int_of(client.set("COM_OBL_RC_ACT", wire, kind).param_value) == 4
    client.m.mav.param_set_send(1, 1, b"NOT_A_PARAM", 1.0, REAL32)
    assert "unknown param" in client.wait("STATUSTEXT", lambda m: "NOT_A_PARAM" in m.text).text
    client.m.param_fetch_one("COM_OF_LOSS_T")
    assert client.param("COM_OF_LOSS_T").param_value == f32(0.3)  # stored


def test_empty_mission_for_every_mission_type(client: Client) -> None:
    for mtype in (0, 1, 2):
        client.m.mav.mission_request_list_send(1, 1, mtype)
        count = client.wait("MISSION_COUNT", lambda m, t=mtype: m.mission_type == t)
        assert (count.count, count.target_system, count.target_component) == (0, 255, 190)
    client.m.mav.mission_clear_all_send(1, 1, 0)
    assert client.wait("MISSION_ACK").type == 0  # MAV_MISSION_ACCEPTED
    client.m.mav.mission_count_send(1, 1, 3, 0)  # an upload: the sim flies no missions
    assert client.wait("MISSION_ACK").type == 3  # MAV_MISSION_UNSUPPORTED


def test_offboard_loss_follows_com_of_loss_t_and_com_obl_rc_act(tmp_path: Path) -> None:
    truth = tmp_path / "truth.mcap"
    with SimProcess("--truth", str(truth)) as sim:
        c = Client(sim.gcs)
        companion = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.companion}")
        try:
            assert c.set("COM_OF_LOSS_T", 0.3, REAL32).param_value == f32(0.3)
            assert int_of(c.set("COM_OBL_RC_ACT", int_bytes(4), INT32).param_value) == 4

            def sp() -> None:
                c.m.mav.set_position_target_local_ned_send(
                    0, 1, 1, 1, MASK_GUARD, 0, 0, -10.0, 0, 0, 0, 0.5, -0.5, 0, 0, 0)

            sp()
            c.m.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            c.m.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
            c.wait("HEARTBEAT", lambda h: h.custom_mode == 6 << 16 and h.base_mode & 128)
            for _ in range(10):
                sp()
                time.sleep(0.05)  # a 20 Hz stream (pacing, not synchronisation)
            applied = []
            hb = None
            end = time.monotonic() + 10
            while hb is None and time.monotonic() < end:
                msg = companion.recv_match(blocking=True, timeout=0.1)
                if msg is None:
                    continue
                if msg.get_type() == "POSITION_TARGET_LOCAL_NED" and msg.type_mask == MASK_GUARD:
                    applied.append(msg.time_boot_ms)
                elif msg.get_type() == "HEARTBEAT" and msg.custom_mode == LAND:
                    hb = msg
            assert hb is not None and hb.system_status == 5  # AUTO.LAND, CRITICAL
            text = c.wait("STATUSTEXT", lambda m: "Failsafe" in m.text)
            assert "Land" in text.text
        finally:
            c.m.close()
            companion.close()
    rows = [r for topic, _, r in read_messages(truth) if topic == "/sim/truth"]
    # The first failsafe row records the step that *started* at the failsafe tick t_j.
    t_j = next(r["t"] for r in rows if r["failsafe"]) - 0.01
    t_last = max(applied) / 1000.0  # the last setpoint's application (= arrival) instant
    # t_j is the first tick more than COM_OF_LOSS_T after the last arrival (t_last is rounded
    # to the ms: +-0.5 ms).
    assert t_j - t_last > f32(0.3) - 0.0005
    assert t_j - 0.01 - t_last <= f32(0.3) + 0.0005
    assert next(r["mode"] for r in rows if r["failsafe"]) == "AUTO.LAND"


mavsdk = pytest.importorskip("mavsdk.asyncio")


async def _mavsdk_params(port: int) -> dict[str, Any]:
    from mavsdk.asyncio.plugins.param import ParamAsync

    config = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    out: dict[str, Any] = {}
    async with mavsdk.Mavsdk(config) as drone:
        await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=15.0)
        assert system is not None
        param = ParamAsync(system)
        out["loss0"] = await param.get_param_float("COM_OF_LOSS_T")
        out["act0"] = await param.get_param_int("COM_OBL_RC_ACT")
        await param.set_param_float("COM_OF_LOSS_T", 0.3)
        await param.set_param_int("COM_OBL_RC_ACT", 4)
        out["loss1"] = await param.get_param_float("COM_OF_LOSS_T")
        out["act1"] = await param.get_param_int("COM_OBL_RC_ACT")
        all_params = await param.get_all_params()
        out["ints"] = {p.name: p.value for p in all_params.int_params}
        out["floats"] = {p.name: p.value for p in all_params.float_params}
    return out


def test_mavsdk_param_get_set() -> None:
    with SimProcess() as sim:
        out = asyncio.run(asyncio.wait_for(_mavsdk_params(sim.companion), 60))
    assert out["loss0"] == 1.0 and out["act0"] == 5
    assert out["loss1"] == pytest.approx(0.3, abs=1e-7) and out["act1"] == 4
    assert out["ints"] == {"COM_OBL_RC_ACT": 4, "NAV_RCL_ACT": 1, "COM_RCL_EXCEPT": 0, "NAV_DLL_ACT": 0,
                           "COM_LOW_BAT_ACT": 0, "GF_ACTION": 2, "COM_POS_LOW_ACT": 2}
    assert set(out["floats"]) | set(out["ints"]) == {p.name for p in PARAMS}
