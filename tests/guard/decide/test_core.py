"""The pure guard loop core: modes table, sequencing, staleness, guarantee bookkeeping, records.

No IO, no clock: time is a made-up argument. The real Supervisor and certificate are used (they
are pure too); the 'plant' is the certified model itself, so the guarantee must hold exactly.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from certificates import load_certificate
from guard import VERDICTS, Supervisor
from guard.decide.step import TRANSITIONS, GuardCore, GuardMode, StepOutcome
from guard.log.records import STEP_SCHEMA, Timeline, step_record
from guard.ports import Event, Proposal

CERT = load_certificate("quadrotor_2d")


def rec_of(out: StepOutcome) -> dict:  # type: ignore[type-arg]
    """The /guard/step record the process would write for this outcome (sent at once)."""
    return step_record(out, Timeline(round(out.t * 1000)))

X0_SECRET = np.array([0.3, 0.5, -0.2, -0.4])
X0_PLAIN = np.array([-0.2, 0.0, 0.0, 0.0])
OK = "ok"


def engaged(x0: np.ndarray = X0_SECRET, stale_steps: int = 3, levels: Any = None) -> GuardCore:
    core = GuardCore(Supervisor(CERT), stale_steps, levels=levels)
    core.to_mode(GuardMode.STREAMING, 0.0)
    events = core.engage(0.0, x0)
    assert core.mode is GuardMode.ENGAGED and events
    return core


def plant(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.asarray(CERT.A @ x + CERT.B @ u)


# --------------------------------------------------------------------------- modes as data


@pytest.mark.parametrize("old", list(GuardMode))
@pytest.mark.parametrize("new", list(GuardMode))
def test_every_mode_pair_follows_the_table(old: GuardMode, new: GuardMode) -> None:
    core = GuardCore(Supervisor(CERT))
    core.mode = old
    if new in TRANSITIONS[old]:
        ev = core.to_mode(new, 1.5, "why")
        assert core.mode is new and isinstance(ev, Event) and ev.t == 1.5
        assert old.value in ev.text and new.value in ev.text
    else:
        with pytest.raises(ValueError):
            core.to_mode(new, 1.5)
        assert core.mode is old


def test_stopped_is_final_and_holding_only_stops() -> None:
    assert TRANSITIONS[GuardMode.STOPPED] == frozenset()
    assert TRANSITIONS[GuardMode.HOLDING] == frozenset({GuardMode.STOPPED})
    assert GuardMode.ENGAGED not in TRANSITIONS[GuardMode.HOLDING]  # never re-claim silently


# --------------------------------------------------------------------------- sequencing


def test_engage_refuses_a_state_outside_x0() -> None:
    core = GuardCore(Supervisor(CERT))
    core.to_mode(GuardMode.STREAMING, 0.0)
    with pytest.raises(ValueError):
        core.engage(0.0, np.array([5.0, 0.0, 0.0, 0.0]))
    assert core.mode is GuardMode.STREAMING


def test_step_outside_engaged_raises() -> None:
    core = GuardCore(Supervisor(CERT))
    with pytest.raises(ValueError):
        core.step(0.0, X0_PLAIN, Proposal((0.0, 0.0), OK))


def test_accepted_step_and_record_fields() -> None:
    core = engaged(X0_PLAIN)
    out = core.step(0.0, X0_PLAIN, Proposal((0.1, -0.1), OK, arrival=1.0))
    rec = rec_of(out)
    assert set(STEP_SCHEMA["required"]) <= set(rec)
    assert rec["verdict"] == "accepted" and rec["u"] == [0.1, -0.1] == rec["u_ai"]
    assert rec["k"] == 0 and core.k == 1 and rec["source"] == "measured" and rec["guarantee"]
    assert rec["xhat"] == X0_PLAIN.tolist()  # a non-secret start is its own witness
    json.dumps(rec, allow_nan=False)


@pytest.mark.parametrize("reason", ["silent", "ai_gone", "malformed:not_json", "malformed:oversized"])
def test_no_proposal_falls_back_and_says_why(reason: str) -> None:
    core = engaged()
    out = core.step(0.0, X0_SECRET, Proposal(None, reason))
    assert rec_of(out)["verdict"] == "no_proposal" and rec_of(out)["u_ai"] is None
    assert np.allclose(out.u, CERT.K @ X0_SECRET)
    assert reason in rec_of(out)["reason"] and rec_of(out)["ai"] == reason
    assert core.faults[reason.split(":")[0]] == 1 and core.guarantee


def test_stale_telemetry_flies_the_prediction_then_holds() -> None:
    core = engaged(stale_steps=3)
    out = core.step(0.0, X0_SECRET, Proposal((0.0, 0.0), OK))
    x, u = out.x, out.u
    for i in range(3):
        out = core.step(0.1 * (i + 1), None, Proposal(None, "telemetry_stale"))
        assert rec_of(out)["source"] == "predicted" and not out.hold
        assert np.allclose(out.x, plant(x, u))  # the model's prediction
        assert rec_of(out)["verdict"] == "no_proposal" and rec_of(out)["u_ai"] is None
        assert np.allclose(out.u, CERT.K @ out.x)  # the fallback on the prediction
        x, u = out.x, out.u
    assert core.guarantee and core.mode is GuardMode.ENGAGED
    out = core.step(0.4, None, Proposal(None, "telemetry_stale"))
    assert out.hold and core.mode is GuardMode.HOLDING and not core.guarantee
    assert any("Hold" in e.text for e in out.events) and not rec_of(out)["guarantee"]
    assert core.faults["telemetry_stale"] == 4 and not core.status()["guarantee"]


def test_telemetry_back_resets_the_stale_count() -> None:
    core = engaged(stale_steps=2)
    x = X0_SECRET
    out = core.step(0.0, x, Proposal(None, "silent"))
    for _ in range(5):
        out = core.step(0.0, None, Proposal(None, "telemetry_stale"))
        out = core.step(0.0, None, Proposal(None, "telemetry_stale"))
        assert not out.hold
        out = core.step(0.0, out.x, Proposal(None, "silent"))
        assert any("telemetry back" in e.text for e in out.events)
    assert core.mode is GuardMode.ENGAGED and core.guarantee


def test_first_engaged_step_needs_telemetry() -> None:
    with pytest.raises(ValueError):
        engaged().step(0.0, None, Proposal(None, "telemetry_stale"))


def test_state_outside_s_leaves_the_step_uncovered_falls_back_and_coverage_resumes() -> None:
    core = engaged(X0_PLAIN)
    core.step(0.0, X0_PLAIN, Proposal((0.0, 0.0), OK))
    outside = np.array([0.0, 2.99, 0.0, 2.99])  # inside the safe box, far outside S
    assert core.sup.barrier(outside) > 0
    out = core.step(0.1, outside, Proposal((0.0, 0.0), OK))
    assert rec_of(out)["verdict"] == "not_covered" and rec_of(out)["u_ai"] is None
    assert "outside S" in rec_of(out)["reason"] and not rec_of(out)["guarantee"]
    assert not out.covered and rec_of(out)["covered"] is False and rec_of(out)["uncovered"] == "outside_S"
    assert [e.level for e in out.events].count("error") == 1
    out = core.step(0.2, outside, Proposal((0.0, 0.0), OK))
    assert not [e for e in out.events if e.level == "error"]  # reported on change, counted
    assert core.faults["outside_S"] == 2 and not core.guarantee
    assert not out.covered
    out = core.step(0.3, X0_PLAIN * 0, Proposal((0.0, 0.0), OK))
    assert any("back inside" in e.text for e in out.events)
    # covered again, and the AI has its say; the flight as a whole is no longer fully covered
    assert out.covered and rec_of(out)["uncovered"] is None and rec_of(out)["verdict"] == "accepted"
    assert not core.guarantee and not rec_of(out)["guarantee"]


class _Levels:
    def __init__(self, bound: float) -> None:
        self.bound = bound

    def exceeds(self, residual: np.ndarray) -> bool:
        return bool(np.any(np.abs(residual) > self.bound))


def test_residual_beyond_the_bound_leaves_one_step_uncovered() -> None:
    core = engaged(X0_PLAIN, levels=_Levels(1e-3))
    out = core.step(0.0, X0_PLAIN, Proposal((0.0, 0.0), OK))
    nxt = plant(out.x, out.u)
    out = core.step(0.1, nxt + 5e-4, Proposal((0.0, 0.0), OK))  # within the bound
    assert core.guarantee and rec_of(out)["verdict"] == "accepted"
    nxt = plant(out.x, out.u)
    out = core.step(0.2, nxt + np.array([0.0, 0.01, 0.0, 0.0]), Proposal((0.0, 0.0), OK))
    assert not core.guarantee and "beyond the stated bound" in rec_of(out)["reason"]
    assert core.faults["beyond_bound"] == 1 and rec_of(out)["u_ai"] is None
    assert not out.covered and out.uncovered == "beyond_bound"
    nxt = plant(out.x, out.u)
    out = core.step(0.3, nxt + 5e-4, Proposal((0.0, 0.0), OK))  # within the bound again: covered
    assert out.covered and rec_of(out)["verdict"] == "accepted" and not core.guarantee


# --------------------------------------------------------------------------- properties

proposals = st.one_of(
    st.tuples(st.floats(-3, 3), st.floats(-3, 3)).map(lambda a: Proposal(a, OK)),
    st.sampled_from([Proposal(None, "silent"), Proposal(None, "ai_gone"),
                     Proposal(None, "malformed:wrong_length")]),
)  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(
    secret=st.booleans(),
    steps=st.lists(st.tuples(st.booleans(), proposals), min_size=1, max_size=60),
)
def test_exact_plant_keeps_every_guarantee(secret: bool, steps: list[tuple[bool, Proposal]]) -> None:
    """Any sequence of AI inputs and telemetry drop-outs: the core never raises, applies an AI
    input only if accepted, and with the exact model the state stays in S and the pair in S_O."""
    core = engaged(X0_SECRET if secret else X0_PLAIN, stale_steps=4)
    x = X0_SECRET if secret else X0_PLAIN
    first = True
    for fresh, prop in steps:
        if core.mode is not GuardMode.ENGAGED:
            break
        xhat = core.sup.xhat
        out = core.step(0.0, x if (fresh or first) else None, prop)
        first = False
        rec = rec_of(out)
        json.dumps(rec, allow_nan=False)
        if rec["verdict"] == "accepted":
            assert prop.accel is not None and rec["u"] == list(prop.accel)
        else:
            assert np.allclose(out.u, CERT.K @ out.x)
        assert np.all(np.abs(out.u) <= 2.0 + 1e-12)
        assert core.sup.barrier(out.x) <= 0 and core.sup.barrier_o(out.x, xhat) <= 0
        x = plant(out.x, out.u)
    if core.mode is GuardMode.ENGAGED:
        assert core.guarantee


def test_a_known_application_error_is_not_a_disturbance_beyond_the_bound() -> None:
    """u(k) applied 3 ms late (measured, or bounded from the link: note_application) moves the next
    state by the timing deviation w(e); the residual check allows exactly that, no more."""
    from guard.decide.timing import TimingBound, _double_integrator

    tb = TimingBound.for_certificate(CERT.Q, CERT.dt, 0.001)

    def core_with_timing() -> GuardCore:
        core = GuardCore(Supervisor(CERT), 3, levels=_Levels(1e-3), timing=tb)
        core.to_mode(GuardMode.STREAMING, 0.0)
        core.engage(0.0, X0_PLAIN)
        return core

    def late(x: np.ndarray, u_prev: np.ndarray, u: np.ndarray, e: float) -> np.ndarray:
        phi, gamma = _double_integrator(e)
        phi2, gamma2 = _double_integrator(CERT.dt - e)
        return np.asarray(phi2 @ (phi @ x + gamma @ u_prev) + gamma2 @ u)

    e = 0.003
    for noted, covered in ((None, False), ((e - 5e-4, e + 5e-4), True), ((-5e-4, 5e-4), False)):
        core = core_with_timing()
        a = core.step(0.0, X0_PLAIN, Proposal((1.5, -1.5), OK))  # u(0)
        b = core.step(0.1, plant(a.x, a.u), Proposal((-1.5, 1.5), OK))  # u(1): a large switch
        assert b.covered
        if noted is not None:
            core.note_application(*noted)
        nxt = late(b.x, a.u, b.u, e)  # u(1) took effect 3 ms after its instant
        assert np.max(np.abs(nxt - plant(b.x, b.u))) > 1e-3  # beyond the stated bound as a residual
        c = core.step(0.2, nxt, Proposal((0.0, 0.0), OK))
        assert c.covered is covered, noted
        assert covered or c.uncovered == "beyond_bound"


def test_the_budgets_delay_is_the_certified_model_and_only_the_rest_is_allowed_for() -> None:
    """A certificate whose budget states an application delay d: the levels already hold a delay in
    [0, d], so the residual check allows for the deviation of only the part of an application error
    beyond d (a setpoint 6 ms late with d = 3 ms: the deviation of 3 ms, not of 6)."""
    from guard.decide.timing import TimingBound, _double_integrator

    tb = TimingBound.for_certificate(CERT.Q, CERT.dt, 0.001)
    d = 0.003

    def late(x: np.ndarray, u_prev: np.ndarray, u: np.ndarray, e: float) -> np.ndarray:
        phi, gamma = _double_integrator(e)
        phi2, gamma2 = _double_integrator(CERT.dt - e)
        return np.asarray(phi2 @ (phi @ x + gamma @ u_prev) + gamma2 @ u)

    du = np.array([3.0, -3.0])  # the switch below
    allow = float(np.max(np.abs(tb.deviation(du, d)))) + 1e-4  # levels that hold the delay d

    def flight(e: float, noted: tuple[float, float] | None) -> bool:
        core = GuardCore(Supervisor(CERT), 3, levels=_Levels(allow), timing=tb)
        core.budget_delay = d
        core.to_mode(GuardMode.STREAMING, 0.0)
        core.engage(0.0, X0_PLAIN)
        a = core.step(0.0, X0_PLAIN, Proposal((1.5, -1.5), OK))
        b = core.step(0.1, plant(a.x, a.u), Proposal((-1.5, 1.5), OK))
        assert b.covered and np.allclose(a.u - b.u, du)
        if noted is not None:
            core.note_application(*noted)
        return core.step(0.2, late(b.x, a.u, b.u, e), Proposal((0.0, 0.0), OK)).covered

    assert flight(d, None)  # within the budget's delay: the model itself, nothing noted needed
    assert not flight(2 * d, None)  # twice the delay, unexplained: beyond the bound
    assert flight(2 * d, (2 * d - 5e-4, 2 * d + 5e-4))  # measured: the 3 ms beyond d are allowed for
    assert not flight(3 * d, (2 * d - 5e-4, 2 * d + 5e-4))  # measured 6 ms, flown 9: not explained


def test_an_uncovered_step_names_its_verdict_not_covered_and_replays_as_no_proposal() -> None:
    """A residual beyond the budget: the AI did propose, so the step's verdict is not_covered (not
    no_proposal); a step whose AI sent nothing stays no_proposal; the Supervisor saw no proposal."""
    from guard.decide.step import GUARD_VERDICTS

    assert GUARD_VERDICTS[-1] == "not_covered" and set(GUARD_VERDICTS) > set(VERDICTS)
    core = engaged(X0_PLAIN, levels=_Levels(1e-3))
    out = core.step(0.0, X0_PLAIN, Proposal((0.0, 0.0), OK))
    out = core.step(0.1, plant(out.x, out.u) + 5e-3, Proposal((0.1, 0.1), OK))  # beyond the bound
    assert not out.covered and out.uncovered == "beyond_bound"
    assert out.decision.verdict == "not_covered" and rec_of(out)["verdict"] == "not_covered"
    assert rec_of(out)["u_ai"] is None and np.allclose(out.u, CERT.K @ out.x)
    assert core.verdicts["not_covered"] == 1
    quiet = engaged(X0_PLAIN, levels=_Levels(1e-3))
    out = quiet.step(0.0, X0_PLAIN, Proposal((0.0, 0.0), OK))
    out = quiet.step(0.1, plant(out.x, out.u) + 5e-3, Proposal(None, "silent"))
    assert not out.covered and out.decision.verdict == "no_proposal"
