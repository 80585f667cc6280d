"""The start-up parameter handshake of the dead-man check: make the vehicle's offboard-loss behaviour the one
the dead-man check (:mod:`guard.decide.deadman`) assumes, and build that check once.

In order (each a one-line refusal to engage, exit 2, unless marked):

1. read COM_OF_LOSS_T, set it to ``offboard_loss_timeout`` (REAL32) and check the echo (float32
   equality): a vehicle that does not answer (retries, timeouts: real PX4 sends nothing on a type
   mismatch) or echoes another value (the sim echoes the unchanged value on a refusal) is refused;
2. read COM_OBL_RC_ACT (INT32, byte-wise): the loss action must end in a braking mode the dead-man
   model covers, 0 Position, 4 Land or 5 Hold (the sim flies the same horizontal Hold law in all
   three, :mod:`guard.decide.deadman`, Model 2). Any other action (1 Altitude, 2 Manual, 3 RTL, 6
   Terminate, 7 Disarm) is reported in one line (warn) and *refused*: the guard's claim is that
   every command it sends stays safe if it dies; with such an action the claim would be false for
   every step (RTL even flies to the start and reveals the secret), and the fix is one parameter;
3. which Hold law the vehicle flies: ``safesec sim`` answers SIM_HOLD_MODEL (0 its PD law, 1 PX4's);
   a vehicle without that parameter is PX4, whose Hold is the navigator's braking point and a
   jerk-limited approach (:func:`guard.decide.deadman._px4_tables`), acted on by the commander at
   10 Hz; then read the Hold parameters of :data:`guard.decide.deadman.PARAM_NAMES` (MPC_ACC_HOR,
   SIM_HOLD_KP, SIM_HOLD_KD, MPC_TILTMAX_AIR): for PX4's law MPC_ACC_HOR must answer (refused
   otherwise); a SIM_HOLD_* that does not answer takes the sim's default, with a warn event;
4. ``DeadmanCheck(cert, echoed COM_OF_LOSS_T, HoldModel.from_params(...), eps=1e-6)`` (float32
   telemetry, :mod:`guard.decide.deadman`); a model the check cannot cover (braking would saturate) is
   refused.

With a 3-axis certificate (``axes=3``) the vertical Hold parameters
(:data:`guard.decide.deadman.VERTICAL_PARAM_NAMES`: MPC_Z_P, MPC_Z_VEL_P_ACC, MPC_Z_VEL_MAX_UP/_DN) are
read too (missing ones default, with the same warn event), and COM_OBL_RC_ACT 4 (Land) is refused:
it descends instead of holding the altitude, out of the altitude band the certificate keeps.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Any, Protocol

from certificates.errors import ConfigError, LinkError, SafesecError
from certificates.format import Certificate
from guard.decide.deadman import PARAM_NAMES, VERTICAL_PARAM_NAMES, DeadmanCheck, HoldModel
from guard.decide.deadman_lag import LagDeadmanCheck

#: MAV_PARAM_TYPE_REAL32 (as guard.vehicle.link; not imported: replay must not need pymavlink)
MAV_PARAM_TYPE_REAL32 = 9

__all__ = ["COVERED_LOSS_ACTIONS", "DeadmanSetup", "ParamPort", "deadman_from_info", "deadman_handshake"]

#: COM_OBL_RC_ACT values whose braking the dead-man model covers: Position, Land, Hold.
COVERED_LOSS_ACTIONS = {0: "Position", 4: "Land", 5: "Hold"}
#: ... with the vertical axis guarded too (3 axes): Land descends, so Position and Hold only.
COVERED_LOSS_ACTIONS_3D = {0: "Position", 5: "Hold"}
#: Measured float32 telemetry: one ulp moves the trajectory by < 1e-6 in H-row units (deadman.py).
DEADMAN_EPS = 1e-6


class ParamPort(Protocol):
    def get_param(self, name: str, timeout: float = ..., retries: int = ...) -> float | int: ...

    def set_param(self, name: str, value: float, kind: int, timeout: float = ...,
                  retries: int = ...) -> float | int: ...


@dataclass
class DeadmanSetup:
    """The check, what was read and set (for ``/guard/config``), and the events to log."""

    check: DeadmanCheck
    info: dict[str, Any]
    events: list[tuple[str, str]] = field(default_factory=list)


def _f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


def _is_lag(cert: Certificate) -> bool:
    model = cert.raw.get("model")
    return isinstance(model, dict) and model.get("kind") == "lag_double_integrator"


def _check_for(cert: Certificate, loss_timeout: float, hold: HoldModel, eps: float) -> DeadmanCheck:
    """The dead-man check for the certificate's model (a response-lag certificate: its own)."""
    if _is_lag(cert):
        return LagDeadmanCheck(cert, loss_timeout, hold, eps=eps)  # type: ignore[return-value]
    return DeadmanCheck(cert, loss_timeout, hold, eps=eps)


def deadman_handshake(link: ParamPort, cert: Certificate, loss_timeout: float,
                      *, timeout: float = 0.5, retries: int = 3, axes: int = 2) -> DeadmanSetup:
    """Run the handshake (module docstring; ``axes`` 2 or 3, the certificate's). SafesecError (one
    line) for a refusal to engage."""
    covered_actions = COVERED_LOSS_ACTIONS_3D if axes == 3 else COVERED_LOSS_ACTIONS
    names = list(PARAM_NAMES) + (list(VERTICAL_PARAM_NAMES) if axes == 3 else [])
    events: list[tuple[str, str]] = []
    try:
        before = link.get_param("COM_OF_LOSS_T", timeout, retries)
        echo = link.set_param("COM_OF_LOSS_T", loss_timeout, MAV_PARAM_TYPE_REAL32, timeout, retries)
    except LinkError as err:
        raise SafesecError(f"refusing to engage: the vehicle does not confirm COM_OF_LOSS_T ({err})") from err
    if isinstance(echo, int) or not math.isfinite(echo) or echo != _f32(loss_timeout):
        raise SafesecError(
            f"refusing to engage: the vehicle refused COM_OF_LOSS_T = {loss_timeout:g} s (echoed {echo!r})"
        )
    events.append(("info", f"COM_OF_LOSS_T set: {before:g} -> {echo:g} s (echo checked)"))
    try:
        action = link.get_param("COM_OBL_RC_ACT", timeout, retries)
    except LinkError as err:
        raise SafesecError(f"refusing to engage: the vehicle does not report COM_OBL_RC_ACT ({err})") from err
    if not isinstance(action, int) or action not in covered_actions:
        which = ", ".join(f"{k} {v}" for k, v in covered_actions.items())
        text = (f"COM_OBL_RC_ACT = {action!r}: offboard loss would not end in a braking mode the dead-man "
                f"check covers ({which}{'; Land leaves the altitude band' if axes == 3 else ''}); set it to 5")
        events.append(("warn", text))
        raise SafesecError(f"refusing to engage: {text}")
    covered = covered_actions[action]
    events.append(("info", f"COM_OBL_RC_ACT = {action} ({covered}): covered by the dead-man check"))
    try:
        law = link.get_param("SIM_HOLD_MODEL", timeout, retries)
    except LinkError:
        law = 1  # no such parameter: PX4 itself
    if law not in (0, 1):
        raise SafesecError(f"refusing to engage: SIM_HOLD_MODEL = {law!r} names no Hold law the check covers")
    kind = "px4" if law == 1 else "sim"
    if kind == "px4":
        names = [n for n in names if not n.startswith("SIM_")]
    params: dict[str, float] = {}
    missing: list[str] = []
    for name in names:
        try:
            v = link.get_param(name, timeout, retries)
        except LinkError:
            missing.append(name)
            continue
        params[name] = float(v)
    if kind == "px4" and "MPC_ACC_HOR" in missing:
        raise SafesecError("refusing to engage: the vehicle does not report MPC_ACC_HOR, which sizes PX4's Hold "
                           "braking")
    if missing:
        events.append(("warn", f"vehicle has no {', '.join(missing)}: the sim's Hold model defaults are assumed"))
    try:
        hold = HoldModel.from_params(params, kind=kind)
        check = _check_for(cert, float(echo), hold, DEADMAN_EPS)
    except (ConfigError, ValueError) as err:
        raise SafesecError(f"refusing to engage: dead-man check: {err}") from err
    info = {
        "COM_OF_LOSS_T": {"read": before, "set": loss_timeout, "echo": echo},
        "COM_OBL_RC_ACT": action,
        "hold_params": params,
        "hold_model": kind,
        "track_allowance_m": hold.track_allowance,
        "hold_params_defaulted": missing,
        "fly_window": list(check.fly_window),
        "eps": check.eps,
    }
    law_text = ("PX4's Hold (braking point v^2/(2 MPC_ACC_HOR) + 0.6 s v, tracked within "
                f"{hold.track_allowance:g} m)" if kind == "px4" else "the sim's Hold law")
    events.append(("info", f"dead-man check: u flown {check.fly_window[0]:g}-{check.fly_window[1]:.3g} s, then "
                           f"{law_text} with {params or 'defaults'}"))
    return DeadmanSetup(check, info, events)


def deadman_from_info(cert: Certificate, info: Any) -> DeadmanCheck | None:
    """The check a guard logged (``/guard/config`` supervisor.deadman), rebuilt for replay; None if
    the guard ran without one. ConfigError / ValueError for a record that cannot be rebuilt."""
    if info is None:
        return None
    if not isinstance(info, dict):
        raise ConfigError(f"deadman record must be an object, got {type(info).__name__}")
    kind = str(info.get("hold_model", "sim"))
    hold = HoldModel.from_params(dict(info.get("hold") or info.get("hold_params") or {}), kind=kind)
    win = info.get("fly_window")
    if _is_lag(cert):
        return LagDeadmanCheck(cert, float(info["loss_timeout"]), hold,  # type: ignore[return-value]
                               eps=float(info.get("eps", DEADMAN_EPS)),
                               fly_window=tuple(info["fly_window"]) if "fly_window" in info else None)
    return DeadmanCheck(cert, float(info["loss_timeout"]), hold, eps=float(info.get("eps", DEADMAN_EPS)),
                        fly_window=None if win is None else (float(win[0]), float(win[1])))
