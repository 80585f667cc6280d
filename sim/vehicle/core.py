"""The vehicle's brain without IO: arming, modes, setpoints, offboard failsafe, physics. Pure.

:class:`VehicleCore` is driven by its caller (the MAVLink process, or a test) one physics step at
a time; simulated time is ``step_index / physics_rate`` and is never read from a clock, so the
same core runs in real time, in lockstep and in unit tests with made-up time.

Rules (PX4's, as far as the sim flies):

- Disarmed, the vehicle is *held*: the state does not change (the sim models the flight only;
  ``--initial-state`` is the state at the moment of arming). Arming is always accepted (pre-arm
  checks pass); disarming is refused in the air unless forced (param2 = 21196), as PX4 does.
- OFFBOARD is entered only while the offboard stream is alive: the last accepted setpoint is at
  most ``com_of_loss_t`` old. In OFFBOARD, a stream older than ``com_of_loss_t`` is a loss: the
  failsafe switches to AUTO.LOITER (Hold), flagged CRITICAL in the heartbeat until the next mode
  request, and announced by a critical event (STATUSTEXT). The sim never flies RTL.
- Rejected setpoints are counted by reason and reported as events, never applied.
- AUTO.LAND descends; two seconds after touchdown the vehicle disarms itself.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace

from sim.vehicle.control import ControllerConfig, Demand, HoldTarget, demand, hold_target
from sim.vehicle.dynamics import DynamicsConfig, Physics, PhysicsState
from sim.vehicle.modes import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    Mode,
    ModeDecision,
    decide,
)
from sim.vehicle.setpoints import Rejected, Setpoint

__all__ = ["ARM_FORCE_MAGIC", "CoreConfig", "Event", "VehicleCore"]

ARM_FORCE_MAGIC = 21196

# MAV_LANDED_STATE, MAV_STATE (common.xml)
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_LANDING = 1, 2, 4
STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL = 3, 4, 5


@dataclass(frozen=True)
class CoreConfig:
    initial: PhysicsState
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    com_of_loss_t: float = 1.0  #: COM_OF_LOSS_T, s
    initial_mode: Mode = Mode.AUTO_LOITER
    auto_disarm_after_land: float = 2.0  #: COM_DISARM_LAND, s
    sysid: int = 1
    compid: int = 1


@dataclass(frozen=True)
class Event:
    t: float
    level: str  #: "info" | "warning" | "critical"
    text: str
    statustext: bool = False  #: also announce over MAVLink


@dataclass
class _Counters:
    setpoints_accepted: int = 0
    setpoints_rejected: Counter[str] = field(default_factory=Counter)
    failsafes: int = 0


class VehicleCore:
    def __init__(self, config: CoreConfig) -> None:
        self.config = config
        self.physics = Physics(config.dynamics)
        self.state: PhysicsState = config.initial
        self.mode: Mode = config.initial_mode
        self.armed = False
        self.failsafe = False
        self.setpoint: Setpoint | None = None
        self.last_setpoint_t: float | None = None
        self.hold: HoldTarget | None = hold_target(self.state, config.controller)
        self.step_index = 0
        self.counters = _Counters()
        self._events: list[Event] = []
        self._ground_since: float | None = None

    # ------------------------------------------------------------------ time
    @property
    def rate(self) -> float:
        return self.config.dynamics.physics_rate_hz

    @property
    def t(self) -> float:
        return self.step_index / self.rate

    @property
    def time_boot_ms(self) -> int:
        return round(self.step_index * 1000 / self.rate)

    # ------------------------------------------------------------------ status
    def offboard_alive(self) -> bool:
        last = self.last_setpoint_t
        return last is not None and self.t - last <= self.config.com_of_loss_t + 1e-9

    @property
    def landed_state(self) -> int:
        if self.state.on_ground or not self.armed:
            return LANDED_ON_GROUND
        if self.mode is Mode.AUTO_LAND:
            return LANDED_LANDING
        return LANDED_IN_AIR

    @property
    def system_status(self) -> int:
        if self.failsafe:
            return STATE_CRITICAL
        return STATE_ACTIVE if self.armed else STATE_STANDBY

    def drain_events(self) -> list[Event]:
        out, self._events = self._events, []
        return out

    def note(self, level: str, text: str, statustext: bool = False) -> None:
        """Queue an event (the IO layer logs it, records it and may send it as STATUSTEXT)."""
        self._events.append(Event(self.t, level, text, statustext))

    # ------------------------------------------------------------------ inputs
    def receive_setpoint(self, parsed: Setpoint | Rejected) -> bool:
        """Store an accepted setpoint (it refreshes the offboard stream); count a rejection."""
        if isinstance(parsed, Rejected):
            self.counters.setpoints_rejected[parsed.reason] += 1
            self.note("warning", f"setpoint rejected: {parsed.reason}")
            return False
        self.setpoint = parsed
        self.last_setpoint_t = self.t
        self.counters.setpoints_accepted += 1
        return True

    def arm(self, arm: bool, force: bool = False) -> tuple[int, str]:
        """MAV_CMD_COMPONENT_ARM_DISARM -> (MAV_RESULT, reason)."""
        if arm:
            if not self.armed:
                self.armed = True
                self._ground_since = None
                if self.mode is not Mode.OFFBOARD:
                    self.hold = hold_target(self.state, self.config.controller)
                self.note("info", "Armed", statustext=True)
            return MAV_RESULT_ACCEPTED, "armed"
        if not self.armed:
            return MAV_RESULT_ACCEPTED, "already disarmed"
        if not (self.state.on_ground or force):
            return MAV_RESULT_DENIED, "disarm refused: vehicle in the air (force with 21196)"
        self._disarm("Disarmed")
        return MAV_RESULT_ACCEPTED, "disarmed"

    def _disarm(self, text: str) -> None:
        self.armed = False
        self.failsafe = False
        self.state = replace(self.state, a_applied=(0.0, 0.0), a_z=0.0)
        self.note("info", text, statustext=True)

    def request_mode(self, requested: Mode | None) -> ModeDecision:
        d = decide(self.mode, requested, offboard_alive=self.offboard_alive())
        if not d.accepted:
            label = requested.label if requested is not None else "unsupported mode"
            self.note("warning", f"mode change to {label} refused: {d.reason}", statustext=True)
            return d
        self.failsafe = False
        if d.mode is not self.mode:
            self._enter(d.mode)
        return d

    def _enter(self, mode: Mode) -> None:
        self.mode = mode
        if mode is not Mode.OFFBOARD:
            self.hold = hold_target(self.state, self.config.controller)
        self.note("info", f"mode {mode.label}")

    # ------------------------------------------------------------------ time step
    def _check_failsafe(self) -> None:
        if self.mode is Mode.OFFBOARD and not self.offboard_alive():
            self._enter(Mode.AUTO_LOITER)
            self.failsafe = True
            self.counters.failsafes += 1
            self.note("critical", "Failsafe: offboard signal lost, switching to Hold", True)

    def current_demand(self) -> Demand:
        return demand(self.mode, self.state, self.setpoint, self.hold, self.config.controller)

    def step(self) -> PhysicsState:
        """Advance one physics step (1 / physics_rate s) and return the new true state."""
        self._check_failsafe()
        if self.armed:
            d = self.current_demand()
            self.state = self.physics.step(self.state, (d.a_n, d.a_e), d.a_z)
        self.step_index += 1
        if self.armed and self.state.on_ground and self.mode is Mode.AUTO_LAND:
            if self._ground_since is None:
                self._ground_since = self.t
            elif self.t - self._ground_since >= self.config.auto_disarm_after_land:
                self._disarm("Landing detected, disarmed")
        return self.state
