"""The guard loop's pure part: modes, per-step sequencing, staleness, counters, log records.

No IO and no clock (STYLE.md, 1-2): the process passes the step's time ``t`` (vehicle clock, s),
the measured state (or None when telemetry is stale) and the AI's :class:`Proposal`, and gets back
a :class:`StepOutcome` with the input to send, the ``/guard/step`` record and any events. The
same code therefore runs in real time, in lockstep and in unit tests with made-up numbers.

One engaged step (Algorithm 1, lines 6-21, with the faults of issue 4), fail closed throughout:

1. telemetry fresh -> x is the measurement; stale -> x is the model's prediction f(x, u) of the
   previous step, flown on the fallback, for at most ``stale_steps`` steps; one more and the core
   asks for Hold and stops claiming the guarantee (mode HOLDING);
2. measured x outside S (B(x) > 0) or (x, x_hat) outside S_O: fallback, an error event, and the
   guarantee is marked void for the rest of the flight (the log says so; the core never pretends);
3. otherwise the Supervisor decides on the AI's input (None when the AI was late, silent, gone or
   malformed: that is an ordinary ``no_proposal`` fallback).

Delay compensation (real time, :class:`ApplyOffset`). The vehicle cannot apply u(k) at the instant
t_k its state was measured: the AI and the Supervisor take time, and a variable delay delta_k turns
into a model mismatch (u(k-1) flown for delta_k too long). With a *fixed* application offset delta,
the step is decided on the predicted state at the application instant,

    x~(k) = Phi(delta) x(t_k) + Gamma(delta) u(k-1)          (exact ZOH of x'' = u over delta)

and the process sends u(k) so that the vehicle applies it at t_k + delta (:meth:`ApplyOffset.send_time`,
with the vehicle-to-local clock offset of :class:`ClockOffset`). The applied states then follow
x~(k+1) = A x~(k) + B u(k) (II.9) up to jitter, so the guarantee, the residual check and the log are
about x~; the raw measurement is still checked against the safe set. ``offset=None``: x~ = x.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CONFIG_SCHEMA",
    "EVENT_SCHEMA",
    "STEP_SCHEMA",
    "TRANSITIONS",
    "ApplyOffset",
    "ClockOffset",
    "Event",
    "GuardCore",
    "GuardMode",
    "Proposal",
    "StepOutcome",
    "SupervisorLike",
]

Array = NDArray[np.float64]


class GuardMode(Enum):
    STARTING = "starting"  # links opening, certificate checked
    STREAMING = "streaming"  # fallback setpoints streamed, waiting for arm + OFFBOARD
    ENGAGED = "engaged"  # Algorithm 1 running, the guarantee claimed
    HOLDING = "holding"  # Hold commanded, the guarantee no longer claimed
    STOPPED = "stopped"


#: Allowed mode changes (modes as data, STYLE.md 9). Anything else is a bug and raises.
TRANSITIONS: dict[GuardMode, frozenset[GuardMode]] = {
    GuardMode.STARTING: frozenset({GuardMode.STREAMING, GuardMode.STOPPED}),
    GuardMode.STREAMING: frozenset({GuardMode.ENGAGED, GuardMode.HOLDING, GuardMode.STOPPED}),
    GuardMode.ENGAGED: frozenset({GuardMode.HOLDING, GuardMode.STOPPED}),
    GuardMode.HOLDING: frozenset({GuardMode.STOPPED}),
    GuardMode.STOPPED: frozenset(),
}


@dataclass(frozen=True)
class Proposal:
    """The AI's input for one step as the guard loop sees it: two floats, or None and why."""

    accel: tuple[float, float] | None
    reason: str  # "ok", "silent", "ai_gone", "malformed:<why>", ...
    arrival: float | None = None  # time.perf_counter() when the applied sample arrived
    source: str | None = None  # who sent it: "<cert CN>@<zenoh id>" (AiLink.source_of), None if unknown


@dataclass(frozen=True)
class Event:
    """One ``/guard/event``: ``{t, level, text}`` (level: info | warn | error)."""

    t: float
    level: str
    text: str

    def to_json(self) -> dict[str, Any]:
        return {"t": self.t, "level": self.level, "text": self.text}


class DecisionLike(Protocol):
    verdict: str
    u: Array
    uhat: Array
    barrier: float | None
    barrier_o: float | None
    reason: str
    solve_us: float


class SupervisorLike(Protocol):
    """What the core needs of :class:`guard.Supervisor` (a fake will do in tests)."""

    @property
    def xhat(self) -> Array: ...
    def reset(self, x0: Array) -> Array: ...
    def step(self, x: Array, u_ai: object) -> Any: ...
    def predict(self, x: Array, u: Array) -> Array: ...
    def barrier(self, x: Array) -> float: ...
    def barrier_o(self, x: Array, xhat: Array) -> float: ...


@dataclass(frozen=True)
class ApplyOffset:
    """A fixed application offset: step k's input takes effect at vehicle time t_k + ``delta``.

    ``Phi``, ``Gamma`` are the exact zero-order hold of the certificate's model over ``delta``
    (II.9 with dt -> delta); ``lead`` is how long before the application instant (vehicle clock,
    s) the setpoint is sent: positive for a vehicle that applies a setpoint at its next control
    tick after receipt (PX4), negative for one that applies it from the tick it arrived in
    (``safesec sim`` integrates each physics tick at its end with the newest setpoint).
    """

    delta: float
    lead: float
    Phi: Array
    Gamma: Array

    @classmethod
    def for_double_integrator(cls, A: Any, B: Any, dt: float, delta: float, lead: float = 0.0) -> ApplyOffset:
        """The offset for a certificate whose model is x'' = u per axis, x = [p_n, v_n, p_e, v_e].

        Phi(tau) = blockdiag([[1, tau], [0, 1]]), Gamma(tau) = blockdiag([[tau^2 / 2], [tau]]): the
        dt-scaling of the model. ValueError unless Phi(dt), Gamma(dt) are the certificate's A, B
        (any other model needs its own continuous-time form) or delta is not in [0, dt).
        """
        A = np.asarray(A, dtype=np.float64)
        B = np.asarray(B, dtype=np.float64)
        if not (np.isfinite(delta) and 0.0 <= delta < dt):
            raise ValueError(f"apply offset {delta * 1e3:g} ms must be in [0, dt = {dt * 1e3:g} ms)")
        phi_dt, gamma_dt = _double_integrator(dt)
        if A.shape != phi_dt.shape or B.shape != gamma_dt.shape:
            raise ValueError(f"model is {A.shape[0]}-state, {B.shape[1]}-input, not the 2-axis double integrator")
        scale = max(1.0, float(np.max(np.abs(A))), float(np.max(np.abs(B))))
        err = max(float(np.max(np.abs(A - phi_dt))), float(np.max(np.abs(B - gamma_dt))))
        if err > 1e-9 * scale:
            raise ValueError(f"model (A, B) is not the exact ZOH of x'' = u per axis at dt (off by {err:.3g})")
        Phi, Gamma = _double_integrator(delta)
        return cls(float(delta), float(lead), Phi, Gamma)

    def predict(self, x: Array, u_flying: Array) -> Array:
        """x~ = Phi(delta) x(t_k) + Gamma(delta) u(k-1): the state when u(k) takes effect."""
        return np.asarray(self.Phi @ np.asarray(x, np.float64) + self.Gamma @ np.asarray(u_flying, np.float64))

    def send_time(self, t_step: float, clock_offset: float) -> float:
        """Local time (the clock of ``clock_offset``) at which to send step k's setpoint, for the
        step's vehicle time ``t_step``: vehicle time t_k + delta - lead, as local = vehicle + offset."""
        return t_step + self.delta - self.lead + clock_offset


def _double_integrator(tau: float) -> tuple[Array, Array]:
    a = np.array([[1.0, tau], [0.0, 1.0]])
    b = np.array([[tau * tau / 2.0], [tau]])
    z, zb = np.zeros((2, 2)), np.zeros((2, 1))
    return np.block([[a, z], [z, a]]), np.block([[b, zb], [zb, b]])


class ClockOffset:
    """Vehicle clock -> local clock: offset = local - vehicle, robustly from telemetry arrivals.

    Every arrival is ``local = vehicle + offset + latency`` with latency >= 0, so the minimum of
    (arrival - time_boot_ms) over a sliding window of vehicle time is the offset plus the smallest
    latency seen (a monotonic deque: O(1) per sample). Pure: both times are arguments. A vehicle
    clock that goes backwards (a reboot) starts the window again.
    """

    def __init__(self, window_s: float = 2.0) -> None:
        self.window = float(window_s)
        self._q: deque[tuple[float, float]] = deque()  # (vehicle time, offset), offsets increasing
        self._last_t: float | None = None

    def observe(self, t_vehicle: float, t_local: float) -> None:
        if self._last_t is not None and t_vehicle < self._last_t:
            self._q.clear()
        self._last_t = t_vehicle
        off = t_local - t_vehicle
        while self._q and self._q[-1][1] >= off:
            self._q.pop()
        self._q.append((t_vehicle, off))
        while self._q[0][0] < t_vehicle - self.window:
            self._q.popleft()

    @property
    def offset(self) -> float | None:
        """local - vehicle (s), or None before the first sample."""
        return self._q[0][1] if self._q else None

    def local(self, t_vehicle: float) -> float | None:
        off = self.offset
        return None if off is None else t_vehicle + off


@dataclass(frozen=True)
class StepOutcome:
    k: int
    t: float
    x: Array  # the state the step was decided on (measured or predicted)
    u: Array  # the input to send
    record: dict[str, Any]  # the /guard/step record (latency added by the process)
    events: tuple[Event, ...]
    hold: bool  # command Hold now: the guarantee is no longer claimed


def _floats(a: Any) -> list[float] | None:
    return None if a is None else [float(v) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def _opt(v: float | None) -> float | None:
    return None if v is None else float(v)


@dataclass
class GuardCore:
    """Sequencing of engaged steps around a Supervisor. Stateful, but pure: no IO, no clock."""

    sup: SupervisorLike
    stale_steps: int = 5
    #: Optional :class:`guard.robust.RobustLevels` (anything with ``exceeds(residual)``): a measured
    #: one-step residual x - f(x_prev, u_prev) beyond the stated bound voids the guarantee.
    levels: Any = None
    #: Real time: the fixed application offset (None: decide on the measurement itself).
    offset: ApplyOffset | None = None
    #: The safe set's rows H (safe iff H x <= 1): the raw measurement is checked against it too.
    safe_H: Array | None = None
    mode: GuardMode = GuardMode.STARTING
    k: int = 0
    guarantee: bool = True
    verdicts: Counter[str] = field(default_factory=Counter)
    faults: Counter[str] = field(default_factory=Counter)
    _stale: int = 0
    _x_prev: Array | None = None
    _u_prev: Array | None = None
    _outside: bool = False

    # ------------------------------------------------------------------ modes

    def to_mode(self, new: GuardMode, t: float, why: str = "") -> Event:
        if new not in TRANSITIONS[self.mode]:
            raise ValueError(f"guard mode {self.mode.value} -> {new.value} is not allowed")
        old, self.mode = self.mode, new
        text = f"guard mode {old.value} -> {new.value}" + (f": {why}" if why else "")
        return Event(t, "error" if new is GuardMode.HOLDING else "info", text)

    def engage(self, t: float, x0: Array, u_flying: Array | None = None) -> list[Event]:
        """Algorithm 1, lines 1-4, at the engagement state. ValueError if x0 is not in X0.

        ``u_flying``: the input the vehicle flies when x0 is measured (with an offset, x~(0) is
        predicted with it); None for a vehicle held still (disarmed): x~(0) = x0.
        """
        self._x_prev, self._stale = None, 0
        self._u_prev = None if u_flying is None else np.asarray(u_flying, dtype=np.float64).reshape(-1)
        x_dec = self.decision_state(np.asarray(x0, dtype=np.float64))
        xhat0 = self.sup.reset(x_dec)
        self.k = 0
        ev = self.to_mode(GuardMode.ENGAGED, t, "vehicle armed in OFFBOARD")
        return [ev, Event(t, "info", f"engaged at x0 = {_floats(x_dec)}, x_hat(0) = {_floats(xhat0)}")]

    def decision_state(self, x_measured: Array) -> Array:
        """The state the step is decided on: x~(k) = Phi x(t_k) + Gamma u(k-1) with an offset
        (u(k-1): the last input decided, or the one given at engagement), else x(t_k) itself."""
        x = np.asarray(x_measured, dtype=np.float64).reshape(-1)
        if self.offset is None or self._u_prev is None:
            return x
        return self.offset.predict(x, self._u_prev)

    # ------------------------------------------------------------------ one engaged step

    def step(self, t: float, x_measured: Array | None, proposal: Proposal) -> StepOutcome:
        if self.mode is not GuardMode.ENGAGED:
            raise ValueError(f"step() in guard mode {self.mode.value}")
        events: list[Event] = []
        k = self.k
        hold = False
        x_raw: Array | None = None
        if x_measured is not None:
            x_raw = np.asarray(x_measured, dtype=np.float64).reshape(-1)
            x = self.decision_state(x_raw)
            if self._stale:
                events.append(Event(t, "info", f"telemetry back after {self._stale} stale steps"))
            self._stale = 0
            source = "measured"
        else:
            if self._x_prev is None or self._u_prev is None:
                raise ValueError("no telemetry for the first engaged step")
            self._stale += 1
            self.faults["telemetry_stale"] += 1
            x = self.sup.predict(self._x_prev, self._u_prev)
            source = "predicted"
            if self._stale == 1:
                events.append(Event(t, "warn", "telemetry stale: flying the fallback on the model's prediction"))
            if self._stale > self.stale_steps:
                hold = True
        xhat_k = self.sup.xhat
        u_ai: Any = proposal.accel
        reason_override = ""
        if source == "measured":
            b = self.sup.barrier(x)
            bo = self.sup.barrier_o(x, xhat_k)
            raw_unsafe = self.safe_H is not None and x_raw is not None and bool(np.any(self.safe_H @ x_raw > 1.0))
            beyond = False
            if self.levels is not None and self._x_prev is not None and self._u_prev is not None:
                residual = x - self.sup.predict(self._x_prev, self._u_prev)
                beyond = bool(self.levels.exceeds(residual))
            if b > 0.0 or bo > 0.0 or raw_unsafe or beyond:
                if b > 0.0:
                    what, fault = "state outside S", "outside_S"
                elif bo > 0.0:
                    what, fault = "(x, x_hat) outside S_O", "outside_SO"
                elif raw_unsafe:
                    what, fault = "raw measurement outside the safe set", "measured_unsafe"
                else:
                    what, fault = "disturbance beyond the stated bound", "beyond_bound"
                self.faults[fault] += 1
                reason_override = f"{what} (B = {b:.3g}, B_O = {bo:.3g}): guarantee void"
                if not self._outside:
                    events.append(Event(t, "error", f"measured {reason_override}; falling back"))
                if self.guarantee:
                    events.append(
                        Event(
                            t,
                            "error",
                            "guarantee void from here on (disturbance or model mismatch)",
                        )
                    )
                self.guarantee = False
                self._outside = True
                u_ai = None
            elif self._outside:
                self._outside = False
                events.append(Event(t, "info", "measured state back inside S and S_O (guarantee stays void)"))
        else:
            u_ai = None
            reason_override = "telemetry stale: fallback on the model's prediction"
        if proposal.reason != "ok" and source == "measured":
            self.faults[proposal.reason.split(":", 1)[0]] += 1
        d = self.sup.step(x, u_ai)
        self.verdicts[d.verdict] += 1
        reason = reason_override or (d.reason if proposal.reason == "ok" else f"ai {proposal.reason}")
        if hold:
            self.guarantee = False
            reason = f"telemetry stale for {self._stale} steps: Hold"
            events.append(self.to_mode(GuardMode.HOLDING, t, f"telemetry stale for {self._stale} steps"))
            events.append(Event(t, "error", "commanding Hold; the guarantee is no longer claimed"))
        record: dict[str, Any] = {
            "k": k,
            "t": float(t),
            "x": _floats(x),
            "xhat": _floats(xhat_k),
            "u_ai": _floats(u_ai),
            "u": _floats(d.u),
            "uhat": _floats(d.uhat),
            "verdict": d.verdict,
            "reason": reason,
            "barrier": _opt(d.barrier),
            "barrier_o": _opt(d.barrier_o),
            "solve_us": float(d.solve_us),
            "source": source,
            "ai": proposal.reason,
            "guarantee": self.guarantee,
            "x_measured": _floats(x_raw),
            "apply_offset_ms": 0.0 if self.offset is None else self.offset.delta * 1e3,
        }
        self._x_prev = x
        self._u_prev = np.asarray(d.u, dtype=np.float64)
        self.k = k + 1
        return StepOutcome(k, float(t), x, self._u_prev, record, tuple(events), hold)

    def status(self) -> dict[str, Any]:
        return {
            "mode": self.mode.value,
            "step": self.k,
            "verdicts": dict(self.verdicts),
            "faults": dict(self.faults),
            "guarantee": self.guarantee and self.mode is GuardMode.ENGAGED,
        }


# --------------------------------------------------------------------------- MCAP schemas

_NUM = {"type": "number"}
_VEC = {"type": "array", "items": _NUM}
_OPT_NUM = {"type": ["number", "null"]}
_OPT_VEC = {"type": ["array", "null"], "items": _NUM}

CONFIG_SCHEMA: Mapping[str, Any] = {
    "title": "safesec.GuardConfig",
    "type": "object",
    "properties": {
        "certificate": {"type": "object", "description": "the whole certificate JSON"},
        "sha256": {"type": "string"},
        "version": {"type": "string"},
        "options": {"type": "object"},
        "supervisor": {"type": "object"},
    },
    "required": ["certificate", "sha256", "version", "options"],
}

STEP_SCHEMA: Mapping[str, Any] = {
    "title": "safesec.GuardStep",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "t": _NUM,
        "x": _VEC,
        "xhat": _VEC,
        "u_ai": _OPT_VEC,
        "u": _VEC,
        "uhat": _VEC,
        "verdict": {
            "type": "string",
            "enum": [
                "accepted",
                "rejected_safety",
                "rejected_security",
                "rejected_invalid",
                "no_proposal",
            ],
        },
        "reason": {"type": "string"},
        "barrier": _OPT_NUM,
        "barrier_o": _OPT_NUM,
        "solve_us": _NUM,
        "source": {"type": "string", "enum": ["measured", "predicted"]},
        "ai": {
            "type": "string",
            "description": "what the AI link delivered: ok, silent, ai_gone, malformed:...",
        },
        "guarantee": {"type": "boolean"},
        "time_boot_ms": {"type": "integer"},
        "latency_us": {**_OPT_NUM, "description": "AI setpoint arrival -> MAVLink send"},
        "ai_rtt_us": {**_OPT_NUM, "description": "<ns>/state published -> AI setpoint arrival"},
        "x_measured": {
            **_OPT_VEC,
            "description": "the raw measurement x(t_k) (null when stale); x is x~(k), the state "
            "predicted at the application instant t + apply_offset_ms, that the step was decided on",
        },
        "apply_offset_ms": {**_NUM, "description": "fixed application offset (0: x is the measurement)"},
        "send_lag_us": {**_OPT_NUM, "description": "setpoint sent this late after its scheduled instant"},
        "latency_ready_us": {
            **_OPT_NUM,
            "description": "AI setpoint arrival -> setpoint ready to send (latency_us less the wait for the "
            "scheduled instant)",
        },
    },
    "required": [
        "k",
        "t",
        "x",
        "xhat",
        "u_ai",
        "u",
        "uhat",
        "verdict",
        "reason",
        "barrier",
        "barrier_o",
        "solve_us",
    ],
}

EVENT_SCHEMA: Mapping[str, Any] = {
    "title": "safesec.GuardEvent",
    "type": "object",
    "properties": {
        "t": _NUM,
        "level": {"type": "string", "enum": ["info", "warn", "error"]},
        "text": {"type": "string"},
    },
    "required": ["t", "level", "text"],
}
