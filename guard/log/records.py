"""What the guard records: the ``/guard/step``, ``/guard/event`` and ``/guard/config`` records and
their jsonschemas (DESIGN.md, "MCAP log") (the event levels are :data:`guard.ports.LEVELS`).

A step record is built once per step, after the send, from the core's
:class:`~guard.decide.step.StepOutcome` (what was decided, on what) and the process's :class:`Timeline`
(when it happened), so a late step explains itself from the log (STYLE.md, 14). Nothing here does
IO; :mod:`guard.log.recorder` writes the records, :mod:`guard.ai.zenoh_link` publishes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from guard.decide.step import GUARD_VERDICTS
from guard.ports import LEVELS

if TYPE_CHECKING:
    from guard.decide.step import StepOutcome

__all__ = [
    "CONFIG_SCHEMA",
    "EVENT_SCHEMA",
    "PUBLIC_FIELDS",
    "REASON_CODES",
    "STEP_SCHEMA",
    "Timeline",
    "public_decision",
    "reason_code",
    "step_record",
]

#: The fields of a step record that an observer may see on ``<ns>/guard/decision`` (an allow-list,
#: STYLE.md 16): what was decided and when. Every other field, above all the state, the inputs and
#: the barrier values (they reveal the start: DESIGN.md, the state reaches only the AI), stays in the
#: guard's own log, and so does any field added later until it is named here, in a test. The solve
#: time stays private too: which path the decision took (closed form, active sets, OSQP) follows
#: from the state, so its duration is a side channel.
PUBLIC_FIELDS = frozenset({
    "k", "t", "verdict", "reason", "source", "ai", "ai_source", "guarantee", "covered", "uncovered",
    "apply_offset_ms",
    "time_boot_ms", "latency_us", "latency_ready_us", "send_lag_us", "ai_rtt_us", "apply_error_us", "timeline",
    "timing_source", "apply_bound_us",
})  # fmt: skip

@dataclass(frozen=True)
class Timeline:
    """When one step happened, on the process's performance counter (s) unless noted.

    ``time_boot_ms`` is the vehicle-clock stamp of the state the step answers; ``published`` the
    instant ``<ns>/state`` went out; ``arrival`` the AI setpoint's arrival (None: none applied);
    ``ready`` the decision done; ``sent`` the MAVLink send; ``send_lag`` how late the send was
    after its scheduled instant (s, None when sent at once); ``after_arming``: step 0 of ``--arm``,
    sent after the arm command's round trip, so arrival -> send is not a latency of the guard.
    ``stamped``: the state's stamp mapped to the local clock (clock offset: the smallest link
    latency seen counts as 0); ``received``: the state's local receive time; ``applied``: the
    vehicle's reported application instant (POSITION_TARGET_LOCAL_NED, vehicle clock mapped to
    the local one with the clock offset); ``apply_error_ms``: reported - intended application
    instant (vehicle clock, ms); ``timing_source``: what decided the step's application timing
    (``reported``, ``link_bound``, ``unbounded``; None: not checked, e.g. lockstep);
    ``apply_bound_ms``: with ``link_bound``, the interval the application error lies in (ms).
    """

    time_boot_ms: int
    stamped: float | None = None
    received: float | None = None
    published: float | None = None
    arrival: float | None = None
    ready: float | None = None
    sent: float | None = None
    send_lag: float | None = None
    after_arming: bool = False
    applied: float | None = None
    apply_error_ms: float | None = None
    timing_source: str | None = None
    apply_bound_ms: tuple[float, float] | None = None


def _floats(a: Any) -> list[float] | None:
    return None if a is None else [float(v) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def _opt(v: float | None) -> float | None:
    return None if v is None else float(v)


def _us(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else (b - a) * 1e6


def step_record(out: StepOutcome, tl: Timeline) -> dict[str, Any]:
    """The ``/guard/step`` record of one step (STEP_SCHEMA), from what was decided and when."""
    d = out.decision
    return {
        "k": out.k,
        "t": tl.time_boot_ms / 1000.0,
        "x": _floats(out.x),
        "xhat": _floats(out.xhat),
        "u_ai": _floats(out.u_ai),
        "u": _floats(d.u),
        "uhat": _floats(d.uhat),
        "verdict": d.verdict,
        "reason": out.reason,
        "barrier": _opt(d.barrier),
        "barrier_o": _opt(d.barrier_o),
        "solve_us": float(d.solve_us),
        "source": out.source,
        "ai": out.ai,
        "ai_source": out.ai_source,
        "guarantee": out.guarantee,
        "covered": out.covered,
        "uncovered": out.uncovered,
        "x_measured": _floats(out.x_measured),
        "apply_offset_ms": out.apply_offset_ms,
        "time_boot_ms": int(tl.time_boot_ms),
        "latency_us": None if tl.after_arming else _us(tl.arrival, tl.sent),
        "latency_ready_us": None if tl.after_arming else _us(tl.arrival, tl.ready),
        "send_lag_us": None if tl.send_lag is None else tl.send_lag * 1e6,
        "ai_rtt_us": _us(tl.published, tl.arrival),
        "apply_error_us": None if tl.apply_error_ms is None else float(tl.apply_error_ms) * 1e3,
        "timing_source": tl.timing_source,
        "apply_bound_us": None if tl.apply_bound_ms is None else [float(v) * 1e3 for v in tl.apply_bound_ms],
        "timeline": {
            "stamped": _opt(tl.stamped),
            "received": _opt(tl.received),
            "published": _opt(tl.published),
            "proposal": _opt(tl.arrival),
            "decided": _opt(tl.ready),
            "sent": _opt(tl.sent),
            "applied": _opt(tl.applied),
        },
    }


#: (prefix of a private reason, its public code), first match wins: the codes are constants, the
#: numbers in a reason (an input, a barrier, a dead-man margin, a count) stay in the private record.
REASON_CODES: tuple[tuple[str, str], ...] = (
    ("no proposal", "no_proposal"), ("not a sequence", "invalid_input"), ("wrong length", "invalid_input"),
    ("non-numeric element", "invalid_input"), ("unreadable proposal", "invalid_input"),
    ("non-finite element", "invalid_input"), ("element ", "outside_U"), ("B(f(x,u_ai)) > 0", "barrier"),
    ("B(f(x,u_ai) + w(e)) > 0", "timing_bound"), ("dead-man", "deadman"), ("OP infeasible", "op_infeasible"),
    ("exact re-check failed", "recheck_failed"), ("ai silent", "ai_silent"), ("ai ai_gone", "ai_gone"),
    ("ai malformed", "ai_malformed"), ("telemetry stale for", "telemetry_stale_hold"),
    ("telemetry stale", "telemetry_stale"), ("outside S for", "outside_S_hold"), ("state outside S", "outside_S"),
    ("(x, x_hat) outside S_O", "outside_SO"), ("raw measurement outside", "measured_unsafe"),
    ("disturbance beyond", "beyond_bound"), ("attitude shows a", "attitude_mismatch"),
    ("no ATTITUDE of the state", "attitude_stale"), ("the model-only a", "accel_bound"),
    ("safety check failed", "check_failed"),
)  # fmt: skip


def reason_code(reason: str) -> str:
    """The public code of a private reason (``"element 0 = 2.54 outside U [-2, 2]"`` -> ``"outside_U"``;
    ``""`` for an accepted step, ``"other"`` for a reason not in :data:`REASON_CODES`)."""
    if not reason:
        return ""
    return next((code for prefix, code in REASON_CODES if reason.startswith(prefix)), "other")


def public_decision(record: Mapping[str, Any]) -> dict[str, Any]:
    """The part of a step record an observer may see on ``<ns>/guard/decision``: the fields of
    :data:`PUBLIC_FIELDS`, nothing else, and the reason as its public code (:func:`reason_code`)."""
    out = {k: v for k, v in record.items() if k in PUBLIC_FIELDS}
    if "reason" in out:
        out["reason"] = reason_code(str(out["reason"]))
    return out


# --------------------------------------------------------------------------- jsonschemas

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
        "verdict": {"type": "string", "enum": list(GUARD_VERDICTS)},
        "reason": {"type": "string"},
        "barrier": _OPT_NUM,
        "barrier_o": _OPT_NUM,
        "solve_us": _NUM,
        "source": {"type": "string", "enum": ["measured", "predicted"]},
        "ai": {
            "type": "string",
            "description": "what the AI link delivered: ok, silent, ai_gone, malformed:...",
        },
        "ai_source": {
            "type": ["string", "null"],
            "description": "who sent the proposal: ai@<zenoh id> (TLS name ai), unverified:<id>, or null",
        },
        "guarantee": {"type": "boolean"},
        "covered": {"type": "boolean"},
        "uncovered": {"type": ["string", "null"]},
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
        "apply_error_us": {
            **_OPT_NUM,
            "description": "the vehicle's reported application instant (POSITION_TARGET_LOCAL_NED) minus "
            "the intended one t + apply_offset_ms (vehicle clock, 1 ms resolution)",
        },
        "timing_source": {
            "type": ["string", "null"],
            "enum": ["reported", "link_bound", "unbounded", None],
            "description": "what decided the step's application timing: the vehicle's report of the instant "
            "(apply_error_us), a bound from the link (apply_bound_us: TIMESYNC, send window, controller period; "
            "PX4 does not report it), or neither (the step is not covered); null: not checked (lockstep)",
        },
        "apply_bound_us": {
            **_OPT_VEC,
            "description": "with timing_source link_bound: [lo, hi], the application instant less the intended "
            "one lies in it (vehicle clock)",
        },
        "timeline": {
            "type": "object",
            "description": "one step's instants (s, the guard's monotonic clock; null: did not happen). The "
            "state is stamped at t (vehicle clock); applied is the vehicle's report mapped with the clock offset",
            "properties": {
                k: _OPT_NUM for k in ("stamped", "received", "published", "proposal", "decided", "sent", "applied")
            },
        },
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
        "level": {"type": "string", "enum": list(LEVELS)},
        "text": {"type": "string"},
    },
    "required": ["t", "level", "text"],
}
