"""What an observer may see of a step: an allow-list (guard.log.records.PUBLIC_FIELDS)."""

from __future__ import annotations

from guard.log.records import PUBLIC_FIELDS, STEP_SCHEMA, public_decision

#: The step record's fields that are (or follow from) the state or the inputs: they reveal the start.
PRIVATE = {"x", "xhat", "x_measured", "u_ai", "u", "uhat", "barrier", "barrier_o", "solve_us"}


def test_every_field_of_the_step_record_is_decided_public_or_private() -> None:
    """A field added to the record is neither until someone decides, here: this test then fails."""
    fields = set(STEP_SCHEMA["properties"])
    assert fields - PUBLIC_FIELDS == PRIVATE
    assert fields >= PUBLIC_FIELDS and not PUBLIC_FIELDS & PRIVATE


def test_a_new_field_is_not_published() -> None:
    record = {f: 1.0 for f in STEP_SCHEMA["properties"]} | {"x_filtered": [1.0, 2.0], "margin": -0.01}
    out = public_decision(record)
    assert set(out) == PUBLIC_FIELDS
    assert "x_filtered" not in out and "margin" not in out and not PRIVATE & set(out)


# --------------------------------------------------------------------------- reasons: codes, never numbers

#: Published fields that are this machine's clock readings, not the step's inputs: latencies and the
#: timeline. (They are published for operations; what they reveal is timing, not a value of x or u.)
CLOCK_FIELDS = {"latency_us", "latency_ready_us", "send_lag_us", "ai_rtt_us", "apply_error_us",
                "apply_bound_us", "timeline"}  # fmt: skip


def test_the_timing_source_and_the_link_bound_are_public_clock_readings() -> None:
    """Which source decided a step's application timing, and the link bound, are about this link and
    this machine's clocks (TIMESYNC, the send window), not the state: published, in the schema."""
    assert {"timing_source", "apply_bound_us"} <= PUBLIC_FIELDS
    assert STEP_SCHEMA["properties"]["timing_source"]["enum"] == ["reported", "link_bound", "unbounded", None]


def test_every_private_reason_has_a_public_code_without_numbers() -> None:
    from guard.log.records import reason_code

    samples = {
        "element 0 = 2.5371 outside U [-2.0, 2.0]": "outside_U",
        "dead-man: margin -0.0145 (u_ai for 0.5 s then Hold leaves the box)": "deadman",
        "B(f(x,u_ai)) > 0": "barrier",
        "B(f(x,u_ai) + w(e)) > 0 for an application error |e| <= 4 ms (timing bound)": "timing_bound",
        "OP infeasible": "op_infeasible", "exact re-check failed": "recheck_failed", "no proposal": "no_proposal",
        "wrong length 3 (expected 2)": "invalid_input", "non-finite element 1": "invalid_input",
        "not a sequence (str)": "invalid_input", "non-numeric element str": "invalid_input",
        "ai silent": "ai_silent", "ai ai_gone": "ai_gone", "ai malformed:bad_signature": "ai_malformed",
        "telemetry stale: fallback on the model's prediction": "telemetry_stale",
        "telemetry stale for 4 steps: Hold": "telemetry_stale_hold", "outside S for 3 steps: Hold": "outside_S_hold",
        "state outside S (B = 0.012, B_O = -0.5): guarantee void": "outside_S",
        "(x, x_hat) outside S_O (B = -0.1, B_O = 0.02): guarantee void": "outside_SO",
        "raw measurement outside the safe set (B = 0.1, B_O = 0.2): guarantee void": "measured_unsafe",
        "disturbance beyond the stated bound (B = -0.1, B_O = -0.2): guarantee void": "beyond_bound",
        "attitude shows a = [0.1, 0.2] m/s^2, the model a_hat = [0.1, 0.3] (off by 0.1 > 0.05) (B = -0.1, "
        "B_O = -0.2): step not covered": "attitude_mismatch",
        "no ATTITUDE of the state's instant (a not measured there) (B = -0.1, B_O = -0.2): step not covered":
            "attitude_stale",
        "the model-only a of axis 2 may be off by up to 0.0523 m/s^2 (its running bound), beyond the budget's "
        "0.05 (B = -0.1, B_O = -0.2): step not covered": "accel_bound",
        "safety check failed (ZeroDivisionError): not applied": "check_failed",
        "": "",
    }  # fmt: skip
    for reason, code in samples.items():
        assert reason_code(reason) == code, reason
        assert not any(c.isdigit() for c in code)
        assert public_decision({"reason": reason, "x": [1.0]}) == {"reason": code}


def test_no_published_field_varies_with_the_state_beyond_the_verdict() -> None:
    """A guard flies the certified model from its secret start with random proposals (in U, a corner
    of U, outside U, none, NaN); per verdict and kind of proposal, every published field but the step's index, its
    time and the clock readings is one and the same value whatever the state and the input were."""
    import numpy as np

    from certificates import load_certificate
    from guard import Supervisor
    from guard.decide.step import GuardCore, GuardMode
    from guard.log.records import Timeline, step_record
    from guard.ports import Proposal

    cert = load_certificate("quadrotor_2d")
    core = GuardCore(Supervisor(cert), 3)
    core.to_mode(GuardMode.STREAMING, 0.0)
    x = np.array([0.3, 0.5, -0.2, -0.4])
    core.engage(0.0, x)
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(cert.input_box.lower), np.asarray(cert.input_box.upper)
    groups: dict[tuple[str, str], list[dict[str, object]]] = {}
    states: dict[tuple[str, str], set[tuple[float, ...]]] = {}
    for k in range(400):
        kind = ("in_U", "corner", "corner", "corner", "outside_U", "none", "nan")[k % 7]
        if kind == "in_U":
            u: object = tuple(rng.uniform(lo, hi))
        elif kind == "corner":  # full thrust one way, the AI an attacker would be: the barrier rejects it
            u = tuple(hi if (k // 70) % 2 else lo)
        elif kind == "outside_U":
            u = tuple(hi + rng.uniform(0.01, 3.0, size=hi.shape))
        elif kind == "nan":
            u = (float("nan"), 0.0)
        else:
            u = None
        prop = Proposal(None, "silent") if u is None else Proposal(u, "ok", 0.0, "ai-uav1")  # type: ignore[arg-type]
        t = 0.1 * (k + 1)
        out = core.step(t, x, prop)
        pub = public_decision(step_record(out, Timeline(round(t * 1000))))
        key = (str(pub["verdict"]), kind)
        groups.setdefault(key, []).append({f: v for f, v in pub.items() if f not in CLOCK_FIELDS | {"k", "t",
                                           "time_boot_ms"}})  # fmt: skip
        states.setdefault(key, set()).add(tuple(np.round(x, 12)))
        x = np.asarray(cert.A @ x + cert.B @ np.asarray(out.decision.u))
    seen = {verdict for verdict, _ in groups}
    assert {"accepted", "rejected_invalid", "no_proposal"} <= seen and seen & {"rejected_safety", "rejected_security"}
    for key, rows in groups.items():
        assert len(states[key]) == len(rows), key  # every step of a group had its own state
        assert all(row == rows[0] for row in rows), (key, rows[0], next(r for r in rows if r != rows[0]))
        assert not any(ch.isdigit() for ch in str(rows[0]["reason"]))
        assert rows[0]["reason"] != "other"
