"""guard/takeoff.py against a scripted vehicle link (made-up time): the sequence PX4 needs and every
way it fails closed (one line; Hold when the vehicle may be in the air; disarm when still on the ground)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from certificates.errors import LinkError, SafesecError
from guard.ports import StateSample, VehicleStatus
from guard.vehicle.takeoff import ALT_TOL, IN_AIR, ON_GROUND, land, take_off

HOME = 488.0
TAKEOFF, ARM, LAND = 22, 400, 21


@dataclass
class FakeVehicle:
    """Climbs at ``climb`` m/s once NAV_TAKEOFF is accepted; answers commands from ``results``."""

    results: dict[int, int] = field(default_factory=dict)
    climb: float = 1.0
    landed: int = ON_GROUND
    home: bool = True
    home_z: float = 0.0  #: HOME_POSITION z: local z of home (the EKF origin lies home_z m above it)
    now: float = 0.0
    alt: float = 0.0  #: height above home
    armed: bool = False
    climbing_to: float | None = None
    commands: list[tuple[int, tuple[float, ...]]] = field(default_factory=list)
    holds: int = 0
    mis_takeoff_alt: float | None = 2.5  #: PX4's default; None: the vehicle does not answer

    def clock(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.now += dt
        if self.climbing_to is not None and self.alt < self.climbing_to:
            self.alt = min(self.climbing_to, self.alt + self.climb * dt)
            self.landed = 3 if self.alt < self.climbing_to else IN_AIR

    def status(self) -> VehicleStatus | None:
        return VehicleStatus(self.armed, 4, 3, "AUTO.LOITER", 4, self.now)

    def newest_state(self) -> StateSample | None:
        z = self.home_z - self.alt  # LOCAL_POSITION_NED z, from the EKF origin
        return StateSample(np.zeros(4), z, -self.climb if self.landed == 3 else 0.0, 0, self.now, 1)

    def latest(self, kind: str) -> Any | None:
        if kind == "EXTENDED_SYS_STATE":
            return SimpleNamespace(landed_state=self.landed)
        if kind == "HOME_POSITION" and self.home:
            return SimpleNamespace(altitude=round(HOME * 1000), z=self.home_z)
        return None

    def get_param(self, name: str, timeout: float = 0.5, retries: int = 3) -> float | int:
        assert name == "MIS_TAKEOFF_ALT"
        if self.mis_takeoff_alt is None:
            raise LinkError("no PARAM_VALUE")
        return self.mis_takeoff_alt

    def arm(self, **kw: Any) -> int:
        result = self.results.get(ARM, 0)
        self.armed = self.armed or result == 0
        return result

    def set_hold(self, **kw: Any) -> int:
        self.holds += 1
        return 0

    def command(self, command: int, params: tuple[float, ...], *, retries: int = 5, timeout: float = 0.3) -> int:
        self.commands.append((command, params))
        result = self.results.get(command, 0)
        if isinstance(result, LinkError):
            raise result
        if command == TAKEOFF and result == 0:
            self.climbing_to = params[6] - HOME
        if command == ARM and params[0] == 0.0:
            self.armed = False
        return result


def fly(v: FakeVehicle, alt: float = 5.0, timeout: float = 30.0, **kw: Any) -> Any:
    return take_off(v, alt, timeout, clock=v.clock, sleep=v.sleep, say=lambda _t: None, **kw)


def test_takeoff_sends_the_amsl_altitude_and_returns_at_the_altitude() -> None:
    v = FakeVehicle()
    report = fly(v, 5.0)
    (cmd, params), = v.commands
    assert cmd == TAKEOFF and params[6] == pytest.approx(HOME + 5.0)
    assert all(math.isnan(p) for p in params[3:6])  # yaw, lat, lon: "as now"
    assert report.took_off and report.home_amsl == pytest.approx(HOME)
    assert abs(-report.state.z - 5.0) <= ALT_TOL and v.holds == 0


def test_arming_refused_is_one_line_and_nothing_else_is_sent() -> None:
    v = FakeVehicle(results={ARM: 1})
    with pytest.raises(SafesecError, match="arming refused"):
        fly(v)
    assert v.commands == []


def test_takeoff_refused_disarms_on_the_ground() -> None:
    v = FakeVehicle(results={TAKEOFF: 4})
    with pytest.raises(SafesecError, match=r"NAV_TAKEOFF refused \(MAV_RESULT 4\); disarmed"):
        fly(v)
    assert v.commands[-1] == (ARM, (0.0,)) and not v.armed and v.holds == 0


def test_a_slow_climb_times_out_into_hold() -> None:
    v = FakeVehicle(climb=0.1)
    with pytest.raises(SafesecError, match=r"not reached within 10 s.*Hold \(AUTO.LOITER\) commanded"):
        fly(v, 5.0, timeout=10.0)
    assert v.holds == 1


def test_a_signal_during_the_climb_commands_hold() -> None:
    v = FakeVehicle(climb=0.5)
    with pytest.raises(SafesecError, match=r"interrupted \(SIGINT\).*Hold"):
        fly(v, 5.0, stop=lambda: "SIGINT" if v.now > 2.0 else None)
    assert v.holds == 1 and 0.0 < v.alt < 5.0


def test_no_home_position_is_a_link_error_before_arming() -> None:
    v = FakeVehicle(home=False)
    with pytest.raises(LinkError, match="HOME_POSITION"):
        fly(v)
    assert not v.armed and [c for c, _ in v.commands] == [512]  # asked for it (REQUEST_MESSAGE), nothing else


@pytest.mark.parametrize("home_z", [3.0, -2.0])
def test_the_height_is_measured_above_home_not_above_the_ekf_origin(home_z: float) -> None:
    # The EKF origin is 3 m above home (or 2 m below): local z at 5 m above home is home_z - 5.
    v = FakeVehicle(home_z=home_z)
    report = fly(v, 5.0)
    assert report.took_off and report.home_z == home_z
    assert v.alt == pytest.approx(5.0, abs=ALT_TOL)  # the height above home, not -z
    assert report.state.z == pytest.approx(home_z - 5.0, abs=ALT_TOL)
    _, params = v.commands[-1]
    assert params[6] == pytest.approx(HOME + 5.0)  # the AMSL target is home's altitude + 5


def test_a_vehicle_in_the_air_is_not_taken_off_again() -> None:
    v = FakeVehicle(landed=IN_AIR, alt=7.0, armed=True)
    report = fly(v)
    assert not report.took_off and v.commands == []


def test_land_commands_auto_land_only_when_armed() -> None:
    said: list[str] = []
    v = FakeVehicle()
    land(v, say=said.append)
    assert v.commands == [] and said == []
    v.armed = True
    land(v, say=said.append)
    assert v.commands[0][0] == LAND and "AUTO.LAND commanded" in said[0]


def test_a_mis_takeoff_alt_above_the_altitude_is_refused_before_arming() -> None:
    v = FakeVehicle(mis_takeoff_alt=6.0)  # PX4 would climb to 6 m whatever param7 says
    with pytest.raises(SafesecError, match="MIS_TAKEOFF_ALT = 6 m is above --takeoff-alt 5 m"):
        fly(v, 5.0)
    assert not v.armed and v.commands == []


def test_an_unreadable_mis_takeoff_alt_is_said_and_the_climb_watched() -> None:
    said: list[str] = []
    v = FakeVehicle(mis_takeoff_alt=None)
    report = take_off(v, 5.0, 30.0, clock=v.clock, sleep=v.sleep, say=said.append)
    assert report.took_off and any("MIS_TAKEOFF_ALT unreadable" in t for t in said)
