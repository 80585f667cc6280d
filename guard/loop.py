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
"""

from __future__ import annotations

from collections import Counter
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

    def engage(self, t: float, x0: Array) -> list[Event]:
        """Algorithm 1, lines 1-4, at the engagement state. ValueError if x0 is not in X0."""
        xhat0 = self.sup.reset(np.asarray(x0, dtype=np.float64))
        self.k = 0
        self._x_prev, self._u_prev, self._stale = None, None, 0
        ev = self.to_mode(GuardMode.ENGAGED, t, "vehicle armed in OFFBOARD")
        return [ev, Event(t, "info", f"engaged at x0 = {_floats(x0)}, x_hat(0) = {_floats(xhat0)}")]

    # ------------------------------------------------------------------ one engaged step

    def step(self, t: float, x_measured: Array | None, proposal: Proposal) -> StepOutcome:
        if self.mode is not GuardMode.ENGAGED:
            raise ValueError(f"step() in guard mode {self.mode.value}")
        events: list[Event] = []
        k = self.k
        hold = False
        if x_measured is not None:
            x = np.asarray(x_measured, dtype=np.float64).reshape(-1)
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
            beyond = False
            if self.levels is not None and self._x_prev is not None and self._u_prev is not None:
                residual = x - self.sup.predict(self._x_prev, self._u_prev)
                beyond = bool(self.levels.exceeds(residual))
            if b > 0.0 or bo > 0.0 or beyond:
                if b > 0.0:
                    what, fault = "state outside S", "outside_S"
                elif bo > 0.0:
                    what, fault = "(x, x_hat) outside S_O", "outside_SO"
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
