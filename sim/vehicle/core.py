"""The vehicle's brain without IO: arming, modes, setpoints, offboard failsafe, physics. Pure.

:class:`VehicleCore` is driven by its caller (the MAVLink process, or a test) one physics step at
a time; simulated time is ``step_index / physics_rate`` and is never read from a clock, so the
same core runs in real time, in lockstep and in unit tests with made-up time.

Rules (PX4's, as far as the sim flies):

- Disarmed, the vehicle is *held*: the state does not change (the sim models the flight only;
  ``--initial-state`` is the state at the moment of arming). Arming is always accepted (pre-arm
  checks pass); disarming is refused in the air unless forced (param2 = 21196), as PX4 does.
- OFFBOARD is entered only while the offboard stream is alive: the last accepted setpoint was
  received at most ``com_of_loss_t`` (COM_OF_LOSS_T) ago. In OFFBOARD, the failsafe fires at
  the first physics tick t_j = j h with t_j - t_rx > com_of_loss_t (+1e-9), t_rx the receive
  instant of the last accepted setpoint received at or before t_j: it enters the mode COM_OBL_RC_ACT selects
  (``offboard_loss_action``, below), flagged CRITICAL in the heartbeat until the next mode
  request, and announced by a critical event (STATUSTEXT). The sim never flies RTL.
- COM_OBL_RC_ACT (PX4: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold,
  6 Terminate, 7 Disarm), resolved as PX4's failsafe framework does
  (src/modules/commander/failsafe/failsafe.cpp, checkModeFallback): 0, 1 and 2 need manual
  control; with no RC (``rc=False``, ``safesec sim --no-rc``) the action becomes NAV_RCL_ACT's
  (fromNavDllOrRclActParam: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm; 0 and 7 no action).
  :func:`offboard_loss_action` gives the PX4 action and the mode the sim enters. The sim flies
  Position (POSCTL with centred sticks: the Hold law of :mod:`sim.vehicle.control`), Land
  (AUTO.LAND) and Hold (AUTO.LOITER); every other outcome (Altitude, Stabilized, Return,
  Terminate, Disarm, no action) is *not modelled*: the sim enters Hold instead, says so in the
  failsafe event ("... Return not modelled: Hold") and counts the PX4 action in
  ``counters.failsafe_actions`` (a test asserts no flight would have ended in Return). Defaults:
  COM_OBL_RC_ACT 5 and NAV_RCL_ACT 1 (PX4: 0 and 2; the sim has always gone to Hold on offboard
  loss); with RC present (``rc=True``, the default, sticks centred) 0 is Position as before.
  ``safesec sim --px4-defaults`` sets PX4's factory values (and no RC).
- RC loss in OFFBOARD (NAV_RCL_ACT unless COM_RCL_EXCEPT bit 2): PX4 ignores it while manual
  control has been missing since arming (failsafe.cpp, _manual_control_lost_at_arming), which is
  the sim's case with no RC; with RC the sim never loses it. So the sim never fires it; the
  parameters are readable and settable for the guard's audit.
- Loss-detection period (``commander_period``, ``--commander-period``): PX4 evaluates the
  offboard-loss check inside its health and arming checks, run at 10 Hz by Commander
  (src/modules/commander/Commander.cpp, "Run arming checks @ 10Hz";
  HealthAndArmingChecks/checks/offboardCheck.cpp). With a period P > 0 the sim checks only at
  the ticks t = k P, so the failsafe comes up to P later; 0 (the default, the sim's behaviour
  before) checks at every physics tick.
- Hold braking (``hold_model``, ``--hold-model``): "sim" (the default) is the PD law of
  :mod:`sim.vehicle.control`; "px4" enters AUTO.LOITER with PX4's loiter point and a jerk-limited
  approach (:mod:`sim.vehicle.braking`, ``self.plan``), advanced once per physics step.
- Setpoints and time: ``receive_setpoint(sp)`` (lockstep, tests) applies at once, from the
  current time t. ``receive_setpoint(sp, at=tau)`` (real time: tau = the datagram's kernel
  receive instant on the simulated clock) applies it *at* tau: the physics step containing tau
  is split there (:meth:`sim.vehicle.dynamics.Physics.piece`), the old demand acting over
  [t_j, tau) and the new one, computed from the state at tau, over [tau, t_j + h). A tau in the
  past applies at once (from t). Every application is queued for :meth:`drain_applied` with
  the instant it took effect (the IO layer reports it in POSITION_TARGET_LOCAL_NED).
  Deterministic: the same (tau, setpoint) sequence gives the same flight.
- Rejected setpoints are counted by reason and reported as events, never applied.
- Armed on the ground, the vehicle follows PX4's take-off handling (src/modules/mc_pos_control/
  Takeoff/Takeoff.cpp, TakeoffHandling::updateTakeoffState; MulticopterPositionControl.cpp): for
  COM_SPOOLUP_TIME s after arming (``com_spoolup_time``, PX4's default 1 s) the motors spool up
  and it does not leave the ground whatever is demanded; then it waits in ready_for_takeoff until a
  take-off is wanted, which in OFFBOARD PX4 decides from the setpoint alone (a position z above the
  vehicle, or an upward velocity, or an upward acceleration: the sim's "the demand points up"), and
  until then mc_pos_control replaces the setpoint by "no thrust": an acceleration setpoint that does
  not climb leaves it resting, horizontal part included (the physics, :mod:`sim.vehicle.dynamics`).
  The land detector (src/modules/land_detector/MulticopterLandDetector.cpp, with its thrust,
  velocity and hysteresis tests) is the sim's ground contact: landed while on the ground. Not
  modelled: the rampup (MPC_TKO_RAMP_T's climb-rate ramp; the sim climbs at the full demand). If
  it has not left the ground COM_DISARM_PRFLT s (default 10, PX4's; < 0 never) after arming, it
  disarms itself, as PX4's commander does. Arming an armed vehicle changes nothing (accepted).
- AUTO.LAND descends; COM_DISARM_LAND s after touchdown the vehicle disarms itself (a negative
  value disables this, as on PX4). The same after any touchdown of a vehicle that has been in
  the air since it was armed (a landing in OFFBOARD or Hold), never in AUTO.TAKEOFF.
- Take-off (PX4's MAV_CMD_NAV_TAKEOFF, AUTO.TAKEOFF): :meth:`VehicleCore.takeoff` (armed only)
  enters AUTO.TAKEOFF with the target z*; the vehicle climbs in place (the Hold law, climb rate
  MPC_TKO_SPEED) and, at the first physics tick with |z - z*| <= NAV_MC_ALT_RAD, enters
  AUTO.LOITER holding z* (PX4's navigator loiters after a take-off). A mode request for
  AUTO.TAKEOFF climbs to MIS_TAKEOFF_ALT above home. landed_state (EXTENDED_SYS_STATE): ON_GROUND
  while on the ground or disarmed, TAKEOFF in the air in AUTO.TAKEOFF, LANDING in AUTO.LAND,
  IN_AIR otherwise (PX4's MAVLink EXTENDED_SYS_STATE stream).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace

from sim.vehicle.braking import BrakePlan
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

__all__ = [
    "ARM_FORCE_MAGIC", "OBL_ACTIONS", "RCL_ACTIONS", "Applied", "CoreConfig", "Event", "VehicleCore",
    "offboard_loss_action",
]

#: COM_OBL_RC_ACT value -> (PX4 label, the mode the sim enters). Unmodelled actions enter Hold.
#: (failsafe.h offboard_loss_failsafe_mode; failsafe.cpp fromOffboardLossActParam.)
OBL_ACTIONS: dict[int, tuple[str, Mode]] = {
    0: ("Position", Mode.POSCTL),
    1: ("Altitude", Mode.AUTO_LOITER),
    2: ("Stabilized", Mode.AUTO_LOITER),
    3: ("Return", Mode.AUTO_LOITER),
    4: ("Land", Mode.AUTO_LAND),
    5: ("Hold", Mode.AUTO_LOITER),
    6: ("Terminate", Mode.AUTO_LOITER),
    7: ("Disarm", Mode.AUTO_LOITER),
}
OBL_MODELLED = frozenset({0, 4, 5})
#: COM_OBL_RC_ACT values that need manual control (failsafe.cpp manualControlFallbackAction).
OBL_NEEDS_RC = frozenset({0, 1, 2})
#: NAV_RCL_ACT / NAV_DLL_ACT value -> (PX4 action, the mode the sim enters or None: not modelled)
#: (failsafe.cpp fromNavDllOrRclActParam: 0 Disabled and 7 "Hold mode (no failsafe)" are no action).
RCL_ACTIONS: dict[int, tuple[str, Mode | None]] = {
    0: ("no action", None),
    1: ("Hold", Mode.AUTO_LOITER),
    2: ("Return", None),
    3: ("Land", Mode.AUTO_LAND),
    5: ("Terminate", None),
    6: ("Disarm", None),
    7: ("no action", None),
}


def offboard_loss_action(config: CoreConfig) -> tuple[str, Mode, bool]:
    """(PX4 action label, the mode the sim enters, modelled?) on offboard loss (module docstring)."""
    action = config.offboard_loss_action
    if action in OBL_NEEDS_RC and not config.rc:
        label, mode = RCL_ACTIONS.get(config.nav_rcl_act, ("?", None))
        full = f"{label} (no RC: NAV_RCL_ACT {config.nav_rcl_act})"
        return full, mode or Mode.AUTO_LOITER, mode is not None
    label, entered = OBL_ACTIONS.get(action, ("?", Mode.AUTO_LOITER))
    return label, entered, action in OBL_MODELLED

ARM_FORCE_MAGIC = 21196

# MAV_LANDED_STATE, MAV_STATE (common.xml)
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL = 3, 4, 5


@dataclass(frozen=True)
class CoreConfig:
    initial: PhysicsState
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    com_of_loss_t: float = 1.0  #: COM_OF_LOSS_T, s
    offboard_loss_action: int = 5  #: COM_OBL_RC_ACT (5 = Hold; see the module docstring)
    initial_mode: Mode = Mode.AUTO_LOITER
    auto_disarm_after_land: float = 2.0  #: COM_DISARM_LAND, s (< 0: never)
    com_disarm_prflt: float = 10.0  #: COM_DISARM_PRFLT, s: disarm if not taken off by then (< 0: never)
    com_spoolup_time: float = 1.0  #: COM_SPOOLUP_TIME, s: no take-off this long after arming (Takeoff.cpp)
    takeoff_alt: float = 2.5  #: MIS_TAKEOFF_ALT, m above home (AUTO.TAKEOFF without an altitude)
    alt_accept: float = 0.8  #: NAV_MC_ALT_RAD, m: take-off altitude reached within this
    sysid: int = 1
    compid: int = 1
    #: manual control (RC) present, sticks centred; False: none (PX4's no-RC fallback rule)
    rc: bool = True
    nav_rcl_act: int = 1  #: NAV_RCL_ACT (PX4 default 2 Return; see the module docstring)
    com_rcl_except: int = 0  #: COM_RCL_EXCEPT bitmask (bit 2: Offboard)
    nav_dll_act: int = 0  #: NAV_DLL_ACT (0 Disabled, PX4's default)
    com_low_bat_act: int = 0  #: COM_LOW_BAT_ACT (0 Warning, PX4's default; the sim's battery never runs low)
    gf_action: int = 2  #: GF_ACTION (2 Hold, PX4's default; the sim has no geofence)
    com_pos_low_act: int = 2  #: COM_POS_LOW_ACT (PX4 default 3 Return; the sim's position is never inaccurate)
    #: s between offboard-loss checks (PX4 Commander: 0.1); 0: every physics tick
    commander_period: float = 0.0
    #: "sim": the Hold PD law (SIM_HOLD_*); "px4": PX4's loiter point and jerk-limited approach
    hold_model: str = "sim"


@dataclass(frozen=True)
class Event:
    t: float
    level: str  #: "info" | "warn" | "error" (guard.ports.LEVELS)
    text: str
    statustext: bool = False  #: also announce over MAVLink


@dataclass(frozen=True)
class Applied:
    """A setpoint that took effect at simulated time ``t`` (s)."""

    t: float
    setpoint: Setpoint


@dataclass
class _Counters:
    setpoints_accepted: int = 0
    setpoints_rejected: Counter[str] = field(default_factory=Counter)
    failsafes: int = 0
    #: per PX4 action label the offboard-loss failsafe resolved to (e.g. "Return (no RC: ...)")
    failsafe_actions: Counter[str] = field(default_factory=Counter)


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
        self.setpoint_t: float | None = None  #: when the current setpoint took effect
        self.hold: HoldTarget | None = hold_target(self.state, config.controller)
        self.hold_t = 0.0  #: when the current Hold target was set
        self.plan: BrakePlan | None = None  #: the PX4 Hold model's trajectory (AUTO.LOITER, hold_model px4)
        self._pending: list[tuple[float, int, Setpoint]] = []  #: (tau, order, setpoint)
        self._last_applied_rx: float | None = None  #: receive instant of the last applied one
        self._entry_rx: float | None = None  #: last reception when OFFBOARD was entered
        self._order = 0
        self._applied: list[Applied] = []
        self.step_index = 0
        self.counters = _Counters()
        self._events: list[Event] = []
        self._ground_since: float | None = None
        self._airborne = False  #: left the ground since arming
        self._armed_t = 0.0  #: when the vehicle was last armed
        self._takeoff_z = -config.takeoff_alt  #: z* of the current or next take-off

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
    def offboard_alive(self, *, received_by_now: bool = False) -> bool:
        """The last accepted setpoint is at most COM_OF_LOSS_T old. With ``received_by_now``
        (the failsafe check at a tick t) only setpoints received at or before t count; without
        (a mode request), every accepted one counts, including one whose arrival instant lies
        inside the current physics step (it has arrived: the request was handled after it).
        The setpoint that made an OFFBOARD request acceptable counts from the entry on, so
        the failsafe never fires on the tick OFFBOARD was entered because of it."""
        last = self.last_setpoint_t
        if received_by_now:
            last = self.last_rx_by(self.t)
            entry = self._entry_rx
            if entry is not None and (last is None or entry > last):
                last = entry
        return last is not None and self.t - last <= self.config.com_of_loss_t + 1e-9

    def last_rx_by(self, t: float) -> float | None:
        """The receive instant of the last accepted setpoint received at or before ``t``."""
        last = self._last_applied_rx
        for tau, _, _ in self._pending:
            if tau <= t and (last is None or tau > last):
                last = tau
        return last

    @property
    def landed_state(self) -> int:
        if self.state.on_ground or not self.armed:
            return LANDED_ON_GROUND
        if self.mode is Mode.AUTO_LAND:
            return LANDED_LANDING
        if self.mode is Mode.AUTO_TAKEOFF:
            return LANDED_TAKEOFF
        return LANDED_IN_AIR

    @property
    def system_status(self) -> int:
        if self.failsafe:
            return STATE_CRITICAL
        return STATE_ACTIVE if self.armed else STATE_STANDBY

    def reconfigure(self, config: CoreConfig) -> None:
        """Replace the configuration (a parameter changed); effective from the next step."""
        self.config = config
        self.physics.config = config.dynamics

    def drain_applied(self) -> list[Applied]:
        """Setpoints that took effect since the last call, in order, with their instants."""
        out, self._applied = self._applied, []
        return out

    def drain_events(self) -> list[Event]:
        out, self._events = self._events, []
        return out

    def note(self, level: str, text: str, statustext: bool = False) -> None:
        """Queue an event (the IO layer logs it, records it and may send it as STATUSTEXT)."""
        self._events.append(Event(self.t, level, text, statustext))

    # ------------------------------------------------------------------ inputs
    def receive_setpoint(self, parsed: Setpoint | Rejected, at: float | None = None) -> bool:
        """Accept a setpoint (it refreshes the offboard stream) or count a rejection.

        ``at`` None: applies now (from ``t``). ``at`` = tau on the simulated clock: applies at
        tau (at once if tau <= t, else inside the physics step containing tau)."""
        if isinstance(parsed, Rejected):
            self.counters.setpoints_rejected[parsed.reason] += 1
            self.note("warn", f"setpoint rejected: {parsed.reason}")
            return False
        self.counters.setpoints_accepted += 1
        now = self.t
        if at is None or not at > now:
            last = self.last_setpoint_t
            self.last_setpoint_t = now if last is None else max(last, now)
            self._apply(parsed, now)
            self._last_applied_rx = now if at is None else max(at, self._last_applied_rx or at)
            return True
        self.last_setpoint_t = at if self.last_setpoint_t is None else max(self.last_setpoint_t, at)
        self._order += 1
        self._pending.append((at, self._order, parsed))
        self._pending.sort(key=lambda p: (p[0], p[1]))
        return True

    def _apply(self, sp: Setpoint, t: float) -> None:
        self.setpoint = sp
        self.setpoint_t = t
        self._applied.append(Applied(t, sp))

    def arm(self, arm: bool, force: bool = False) -> tuple[int, str]:
        """MAV_CMD_COMPONENT_ARM_DISARM -> (MAV_RESULT, reason)."""
        if arm:
            if not self.armed:
                self.armed = True
                self._ground_since = None
                self._airborne = not self.state.on_ground
                self._armed_t = self.t
                if self.mode is not Mode.OFFBOARD:
                    self._set_hold()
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

    def takeoff(self, z_target: float) -> tuple[int, str]:
        """MAV_CMD_NAV_TAKEOFF to ``z_target`` (NED z, m) -> (MAV_RESULT, reason)."""
        if not self.armed:
            return MAV_RESULT_DENIED, "takeoff refused: disarmed"
        if not z_target < self.state.z - self.config.alt_accept:
            return MAV_RESULT_DENIED, "takeoff refused: altitude not above the vehicle"
        self._takeoff_z = z_target
        self.failsafe = False
        self._enter(Mode.AUTO_TAKEOFF)
        return MAV_RESULT_ACCEPTED, "taking off"

    def request_mode(self, requested: Mode | None) -> ModeDecision:
        if requested is Mode.AUTO_TAKEOFF and self.mode is not Mode.AUTO_TAKEOFF:
            self._takeoff_z = -self.config.takeoff_alt
        d = decide(self.mode, requested, offboard_alive=self.offboard_alive())
        if not d.accepted:
            label = requested.label if requested is not None else "unsupported mode"
            self.note("warn", f"mode change to {label} refused: {d.reason}", statustext=True)
            return d
        self.failsafe = False
        if d.mode is not self.mode:
            if d.mode is Mode.OFFBOARD:
                self._entry_rx = self.last_setpoint_t
            self._enter(d.mode)
        return d

    def _set_hold(self, z: float | None = None) -> None:
        """A new Hold target (the stopping point); AUTO.TAKEOFF's z is the take-off altitude."""
        target = hold_target(self.state, self.config.controller)
        if z is None and self.mode is Mode.AUTO_TAKEOFF:
            z = self._takeoff_z
        self.plan = None
        if self.config.hold_model == "px4" and self.mode is Mode.AUTO_LOITER and z is None:
            ctl = self.config.controller
            p_n, v_n, p_e, v_e = self.state.x
            self.plan = BrakePlan.at_entry(p_n, p_e, v_n, v_e, ctl.brake_accel, ctl.jerk_auto)
            target = HoldTarget(*self.plan.target, self.state.z)
        self.hold = target if z is None else replace(target, z=z)
        self.hold_t = self.t

    def _enter(self, mode: Mode, z: float | None = None) -> None:
        self.mode = mode
        if mode is not Mode.OFFBOARD:
            self._set_hold(z)
        self.note("info", f"mode {mode.label}")

    # ------------------------------------------------------------------ time step
    def _commander_tick(self) -> bool:
        """Is this physics tick one at which PX4's commander runs its checks (module docstring)?"""
        period = self.config.commander_period
        if period <= 0.0:
            return True
        every = max(1, round(period * self.rate))
        return self.step_index % every == 0

    def _check_failsafe(self) -> None:
        if self.mode is not Mode.OFFBOARD or not self._commander_tick():
            return
        if not self.offboard_alive(received_by_now=True):
            label, mode, modelled = offboard_loss_action(self.config)
            self._enter(mode)
            self.failsafe = True
            self.counters.failsafes += 1
            self.counters.failsafe_actions[label] += 1
            if modelled:
                text = f"Failsafe: offboard signal lost, switching to {label}"
            else:
                text = f"Failsafe: offboard signal lost, {label} not modelled: Hold"
            self.note("error", text, True)

    def current_demand(self) -> Demand:
        d = demand(self.mode, self.state, self.setpoint, self.hold, self.config.controller, self.plan)
        if self.state.on_ground and self.armed and self.t - self._armed_t < self.config.com_spoolup_time:
            # TakeoffHandling's spoolup: on the ground, no climb yet (and so, resting, no motion at all)
            return Demand(d.a_n, d.a_e, max(d.a_z, 0.0))
        return d

    def step(self) -> PhysicsState:
        """Advance one physics step (1 / physics_rate s) and return the new true state.

        Pending setpoints whose instant tau falls before the step's end apply at tau: the step
        is split there (see the module docstring); without any, this is one unsplit step."""
        self._check_failsafe()
        t0 = self.t
        t1 = (self.step_index + 1) / self.rate
        due: list[tuple[float, int, Setpoint]] = []
        while self._pending and self._pending[0][0] < t1:
            due.append(self._pending.pop(0))
        if not self.armed:
            for tau, _, sp in due:
                self._apply(sp, max(tau, t0))
                self._last_applied_rx = tau
        elif not due:
            d = self.current_demand()
            self.state = self.physics.step(self.state, (d.a_n, d.a_e), d.a_z)
        else:
            cur, first = t0, True
            for tau, _, sp in due:
                if tau > cur:
                    d = self.current_demand()
                    self.state = self.physics.piece(
                        self.state, (d.a_n, d.a_e), d.a_z, tau - cur, fresh_gust=first
                    )
                    cur, first = tau, False
                self._apply(sp, max(tau, t0))
                self._last_applied_rx = tau
            d = self.current_demand()
            self.state = self.physics.piece(
                self.state, (d.a_n, d.a_e), d.a_z, t1 - cur, fresh_gust=first
            )
        self.step_index += 1
        if self.plan is not None and self.armed:
            self.plan.advance(t1 - t0)
        if self.armed and not self.state.on_ground:
            self._airborne = True
            self._ground_since = None
        hold = self.hold
        if self.mode is Mode.AUTO_TAKEOFF and self.armed and hold is not None and (
            abs(self.state.z - hold.z) <= self.config.alt_accept
        ):
            self.note("info", "Takeoff complete", statustext=True)
            self._enter(Mode.AUTO_LOITER, z=hold.z)
        prflt = self.config.com_disarm_prflt
        if self.armed and not self._airborne and 0.0 <= prflt <= self.t - self._armed_t:
            # PX4 Commander's pre-flight auto-disarm (COM_DISARM_PRFLT, commander_params.yaml): armed
            # on the ground and not taken off within the timeout (the land detector still says landed).
            self._disarm("Disarmed: no take-off within COM_DISARM_PRFLT")
            return self.state
        landed = self.mode is Mode.AUTO_LAND or (self._airborne and self.mode is not Mode.AUTO_TAKEOFF)
        if self.armed and self.state.on_ground and landed:
            if self._ground_since is None:
                self._ground_since = self.t
            elif 0.0 <= self.config.auto_disarm_after_land <= self.t - self._ground_since:
                self._disarm("Landing detected, disarmed")
        return self.state
