"""``safesec guard --arm --takeoff-alt M``: take off from the ground before the guarded flight.

A PX4 vehicle starts landed (EXTENDED_SYS_STATE landed_state ON_GROUND). Before the guard streams
its fallback and takes OFFBOARD, :func:`take_off` flies PX4's own take-off, unsupervised (the
certificate says nothing about the climb; the guarded flight starts at engagement, where x0 is
checked against X0):

1. home from HOME_POSITION (:func:`read_home`; asked for with MAV_CMD_REQUEST_MESSAGE if none has
   come yet): its altitude AMSL, since MAV_CMD_NAV_TAKEOFF's param7 is an altitude AMSL on PX4 (the
   target is home + M), and its local z, since LOCAL_POSITION_NED's z is measured from the EKF
   origin, which need not be home (PX4 sets home at arming, the origin at the first position fix;
   mavlink/streams/HOME_POSITION.hpp sends home's local x, y, z): the height above home is
   home z - z, and every check below compares that with M (like with like);
2. MIS_TAKEOFF_ALT: PX4's navigator climbs to at least home + MIS_TAKEOFF_ALT whatever param7 says
   (src/modules/navigator/takeoff.cpp, set_takeoff_position), so a value above M would overshoot M
   and never settle: refused in one line before arming (unreadable: said, and the climb is watched
   as below);
3. arm (MAV_CMD_COMPONENT_ARM_DISARM); refused: one line, exit 2;
4. MAV_CMD_NAV_TAKEOFF (param4 yaw, param5/6 lat/lon NaN: "here, as now"): PX4 enters
   AUTO.TAKEOFF; refused: disarm (still on the ground), one line, exit 2;
5. wait until landed_state is IN_AIR (PX4 reports TAKEOFF while its take-off item is current,
   IN_AIR after it, when it loiters), the height above home within :data:`ALT_TOL` of M and the
   vertical speed below :data:`VZ_TOL` (settled: the guard holds the z it engages at). For a
   3-axis certificate (``settle``) M is the reference altitude, and x0 must lie in X0, whose
   non-secret box allows p_d within +-5 cm only: the wait goes on (in PX4's loiter, which keeps
   converging to M) until within :data:`SETTLE_ALT_TOL` and :data:`SETTLE_VZ_TOL`.

Any failure in the air (timeout, a signal, the link lost) commands Hold (AUTO.LOITER; never RTL:
it would fly to the start and reveal it) before the one-line error. A vehicle already in the air
(landed_state IN_AIR) is not taken off again: the guard says so and goes on.

After the guarded flight, ``--land`` (:func:`land`) commands AUTO.LAND (MAV_CMD_NAV_LAND) instead
of leaving the vehicle in Hold; PX4 disarms itself COM_DISARM_LAND s after touchdown.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType
from typing import Any, Protocol

from certificates.errors import LinkError, SafesecError
from guard.ports import StateSample, VehicleStatus

__all__ = [
    "ALT_TOL",
    "LANDED",
    "SETTLE_ALT_TOL",
    "SETTLE_VZ_TOL",
    "Home",
    "TakeoffPort",
    "TakeoffReport",
    "land",
    "read_home",
    "run_takeoff",
    "take_off",
]

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_REQUEST_MESSAGE = 512
MSG_HOME_POSITION = 242
MAV_RESULT_ACCEPTED = 0
#: MAV_LANDED_STATE (common.xml)
LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
ON_GROUND, IN_AIR = 1, 2
#: The take-off is over when the altitude above home is within this of the requested one (m) ...
ALT_TOL = 0.3
#: ... and the vertical speed below this (m/s): the vehicle loiters there, settled.
VZ_TOL = 0.3
#: 3-axis certificate: settle to within this of the reference altitude (m; X0 allows +-5 cm) ...
SETTLE_ALT_TOL = 0.04
#: ... and below this vertical speed (m/s).
SETTLE_VZ_TOL = 0.05
#: Slowest climb rate assumed for the time-out (m/s): timeout = engage_timeout + M / this.
MIN_CLIMB = 0.5
POLL = 0.05


class TakeoffPort(Protocol):
    """What the take-off needs of the vehicle link (:class:`guard.vehicle.link.VehicleLink`)."""

    def status(self) -> VehicleStatus | None: ...
    def newest_state(self) -> StateSample | None: ...
    def latest(self, kind: str) -> Any | None: ...
    def arm(self, **kw: Any) -> int: ...
    def get_param(self, name: str, timeout: float = ..., retries: int = ...) -> float | int: ...
    def set_hold(self, **kw: Any) -> int: ...
    def command(self, command: int, params: tuple[float, ...], *, retries: int = ..., timeout: float = ...) -> int: ...


@dataclass(frozen=True)
class TakeoffReport:
    """What happened: the requested altitude above home, home AMSL, and the state reached."""

    altitude: float
    home_amsl: float
    state: StateSample
    took_off: bool  #: False: the vehicle was in the air already
    seconds: float  #: from the arm command to the altitude reached
    home_z: float = 0.0  #: home's local NED z (HOME_POSITION): height above home = home_z - state.z


@dataclass(frozen=True)
class Home:
    """Home as PX4 reports it in HOME_POSITION: altitude AMSL (m) and local NED z (m)."""

    amsl: float
    z: float

    def height(self, s: StateSample) -> float:
        """Metres above home of a LOCAL_POSITION_NED sample (its z is from the EKF origin)."""
        return self.z - s.z


def _say(text: str) -> None:
    print(f"safesec guard: take-off: {text}", file=sys.stderr, flush=True)


def _landed(link: TakeoffPort) -> int | None:
    msg = link.latest("EXTENDED_SYS_STATE")
    return None if msg is None else int(msg.landed_state)


def read_home(
    link: TakeoffPort, until: float, clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> Home:
    """Home from the vehicle's HOME_POSITION (altitude mm AMSL, z local NED): asked for once with
    MAV_CMD_REQUEST_MESSAGE if none has arrived, then waited for until ``until``. PX4 sends it only
    once home is set (streams/HOME_POSITION.hpp: valid_hpos); none: LinkError (one line)."""
    asked = False
    while True:
        hp = link.latest("HOME_POSITION")
        if hp is not None:
            amsl, z = int(hp.altitude) / 1000.0, float(hp.z)
            if math.isfinite(amsl) and math.isfinite(z):
                return Home(amsl, z)
        if not asked:
            asked = True
            with contextlib.suppress(LinkError):  # a vehicle that does not answer may still stream it
                link.command(MAV_CMD_REQUEST_MESSAGE, (float(MSG_HOME_POSITION),), retries=2, timeout=0.3)
        if clock() >= until:
            raise LinkError("take-off: no HOME_POSITION from the vehicle (home not set?): needed for the "
                            "altitude above home")
        sleep(POLL)


def _hold(link: TakeoffPort, why: str) -> str:
    try:
        res = link.set_hold(retries=3, timeout=0.3)
    except LinkError as err:
        return f"{why}; Hold not acknowledged ({err})"
    return f"{why}; Hold (AUTO.LOITER) commanded (MAV_RESULT {res})"


def take_off(
    link: TakeoffPort,
    altitude: float,
    timeout: float,
    *,
    stop: Callable[[], str | None] = lambda: None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    say: Callable[[str], None] = _say,
    settle: bool = False,
    home: Home | None = None,
) -> TakeoffReport:
    """Arm, MAV_CMD_NAV_TAKEOFF to ``altitude`` m above home, wait for IN_AIR at that height above
    home (``settle``: to within :data:`SETTLE_ALT_TOL` / :data:`SETTLE_VZ_TOL`, a 3-axis certificate).

    ``stop`` returns a reason to abort (a signal) or None. ``home``: already read (:func:`read_home`),
    else read here. SafesecError/LinkError (one line) on any failure, after Hold if the vehicle may
    be in the air. The caller has seen a HEARTBEAT."""
    alt_tol, vz_tol = (SETTLE_ALT_TOL, SETTLE_VZ_TOL) if settle else (ALT_TOL, VZ_TOL)
    if not (math.isfinite(altitude) and altitude > 0.0):
        raise SafesecError(f"take-off: altitude must be > 0 m, got {altitude!r}")
    start = clock()
    if home is None:
        home = read_home(link, start + min(timeout, 10.0), clock, sleep)
    s = link.newest_state()
    if _landed(link) == IN_AIR and s is not None:
        say(f"the vehicle is in the air already ({home.height(s):.1f} m above home): no take-off")
        return TakeoffReport(altitude, home.amsl, s, False, 0.0, home.z)
    target = home.amsl + altitude
    try:
        least = float(link.get_param("MIS_TAKEOFF_ALT"))
    except (LinkError, ValueError) as err:
        say(f"MIS_TAKEOFF_ALT unreadable ({err}): PX4 climbs to at least it")
    else:
        if least > altitude + 1e-6:
            raise SafesecError(f"take-off: MIS_TAKEOFF_ALT = {least:g} m is above --takeoff-alt {altitude:g} m: PX4 "
                               "would climb to it (navigator takeoff.cpp); set it to at most the take-off altitude")
    res = link.arm(retries=5, timeout=0.3)
    if res != MAV_RESULT_ACCEPTED:
        raise SafesecError(f"take-off: arming refused (MAV_RESULT {res}): not flying")
    say(f"armed; MAV_CMD_NAV_TAKEOFF to {altitude:g} m above home ({target:.1f} m AMSL)")
    nan = math.nan
    res = link.command(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, nan, nan, nan, target), retries=5, timeout=0.3)
    if res != MAV_RESULT_ACCEPTED:
        try:
            link.command(MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), retries=3, timeout=0.3)
            what = "disarmed"
        except LinkError as err:
            what = f"disarm not acknowledged ({err})"
        raise SafesecError(f"take-off: MAV_CMD_NAV_TAKEOFF refused (MAV_RESULT {res}); {what}")
    until = start + timeout
    last_landed: int | None = None
    while True:
        why = stop()
        if why is not None:
            raise SafesecError(_hold(link, f"take-off interrupted ({why})"))
        st, s, landed = link.status(), link.newest_state(), _landed(link)
        if landed != last_landed and landed is not None:
            say(f"landed_state {LANDED.get(landed, landed)}" + (f" at {home.height(s):.1f} m" if s is not None else ""))
            last_landed = landed
        if st is not None and not st.armed and clock() - start > 1.0:
            raise SafesecError("take-off: the vehicle disarmed itself during the take-off")
        if s is not None and landed == IN_AIR and abs(home.height(s) - altitude) <= alt_tol and abs(s.vz) <= vz_tol:
            mode = st.mode if st is not None else "?"
            elapsed = clock() - start
            say(f"in the air at {home.height(s):.2f} m above home after {elapsed:.1f} s ({mode}); "
                "handing over to the guard")
            return TakeoffReport(altitude, home.amsl, s, True, elapsed, home.z)
        if clock() >= until:
            at = f"{home.height(s):.1f} m" if s is not None else "unknown altitude"
            state = LANDED.get(landed, "?") if landed is not None else "no EXTENDED_SYS_STATE"
            why = f"take-off: {altitude:g} m not reached within {timeout:g} s ({at}, {state})"
            raise SafesecError(_hold(link, why))
        sleep(POLL)


def run_takeoff(link: TakeoffPort, altitude: float, engage_timeout: float, *, settle: bool = False,
                home: Home | None = None) -> TakeoffReport:
    """:func:`take_off` with SIGINT/SIGTERM turned into an abort (Hold), handlers restored after."""
    caught: list[str] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        caught.append(signal.Signals(signum).name)

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        timeout = engage_timeout + altitude / MIN_CLIMB
        return take_off(link, altitude, timeout, stop=lambda: caught[0] if caught else None, settle=settle,
                        home=home)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _say_land(text: str) -> None:
    print(f"safesec guard: --land: {text}", file=sys.stderr, flush=True)


def land(link: TakeoffPort, say: Callable[[str], None] = _say_land) -> None:
    """``--land``: AUTO.LAND (MAV_CMD_NAV_LAND) if the vehicle is armed; one line either way."""
    st = link.status()
    if st is None or not st.armed:
        return
    try:
        here = (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)  # land where it is
        res = link.command(MAV_CMD_NAV_LAND, here, retries=3, timeout=0.3)
    except LinkError as err:
        say(f"error: AUTO.LAND not acknowledged ({err}); the vehicle holds")
        return
    if res == MAV_RESULT_ACCEPTED:
        say("AUTO.LAND commanded; the vehicle disarms itself after touchdown (COM_DISARM_LAND)")
    else:
        say(f"error: AUTO.LAND refused (MAV_RESULT {res}); the vehicle holds")
