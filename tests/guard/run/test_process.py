"""The real guard process (:class:`guard.run.process.GuardProcess`) driven by in-memory fakes of its links.

The fakes (tests/support/guard_fakes.py): the certified model itself in lockstep (float32 telemetry,
as MAVLink carries it), an AI that answers every state at once, a made-up clock: every run is
deterministic, needs no sockets and no sleeps, and the guarantee must hold exactly.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest
from support.guard_fakes import FakeAi, FakeClock, FakeVehicle, ListRecorder

from certificates import load_certificate
from guard.decide.opacity import witness_check
from guard.decide.robust import make_supervisor
from guard.decide.step import GuardMode
from guard.decide.supervisor import Supervisor
from guard.log.records import PUBLIC_FIELDS
from guard.run.config import GuardConfig
from guard.run.process import GuardProcess
from guard.vehicle.px4 import MAIN_OFFBOARD

CERT = load_certificate("quadrotor_2d")
X0_SECRET = np.array([0.3, 0.5, -0.2, -0.4])


def push_out(k: int, x: np.ndarray) -> list[float]:
    """A hostile AI: full acceleration along the current velocity, toward the fences."""
    return [2.0 * float(np.sign(x[1]) or 1.0), 2.0 * float(np.sign(x[3]) or 1.0)]


def fly(
    policy: Callable[[int, np.ndarray], Sequence[float] | None] = push_out,
    *,
    x0: np.ndarray = X0_SECRET,
    steps: int = 150,
    arm: bool = True,
    **vehicle_kw: Any,
) -> tuple[int, GuardProcess, FakeVehicle, FakeAi, ListRecorder]:
    clock = FakeClock()
    vehicle = FakeVehicle(CERT, x0, clock, **vehicle_kw)
    if not arm:  # the operator armed and switched to OFFBOARD already
        vehicle.armed, vehicle.main = True, MAIN_OFFBOARD
    ai = FakeAi(policy, clock)
    rec = ListRecorder()
    cfg = GuardConfig(lockstep=True, arm=arm, max_steps=steps, stale_steps=3, insecure=True)
    setup = make_supervisor(CERT, "paper", "auto")
    s0 = vehicle.newest_state()
    proc = GuardProcess(cfg, CERT, setup, vehicle, ai, rec, s0, clock=clock, perf=clock, sleep=clock.sleep)

    # a holding guard streams until it is stopped (SIGINT in real life): stop it after a while
    clock.limit = clock.t + 3600.0
    clock.at_limit = lambda: proc.stop("test over")
    return proc.run(), proc, vehicle, ai, rec


def test_a_hostile_ai_is_kept_safe_and_opaque_step_by_step() -> None:
    rc, _proc, vehicle, ai, rec = fly(push_out, steps=300)
    assert rc == 0
    steps = rec.topic("/guard/step")
    assert [r["k"] for r in steps] == list(range(300))
    assert vehicle.commands[:2] == ["offboard", "arm"] and vehicle.commands[-1] == "hold"
    sup = Supervisor(CERT)
    truth = np.array(vehicle.truth)
    assert all(sup.barrier(x) <= 0.0 for x in truth), "the vehicle left S"
    assert all(r["guarantee"] for r in steps)
    verdicts = {r["verdict"] for r in steps}
    assert "accepted" in verdicts and "rejected_safety" in verdicts
    # the records are exactly what was sent and what the AI was told
    engaged_sends = [s for s in vehicle.sent if s[0] >= 0][-300:]
    assert [r["u"] for r in steps] == [[a_n, a_e] for _, a_n, a_e, _, _ in engaged_sends]
    # observers get what was decided, never the state (it reveals the secret start)
    assert [d["k"] for d in ai.decisions] == [r["k"] for r in steps]
    assert [d["verdict"] for d in ai.decisions] == [r["verdict"] for r in steps]
    private = {"x", "xhat", "x_measured", "u_ai", "u", "uhat", "barrier", "barrier_o"}
    assert ai.decisions and not any(private & set(d) for d in ai.decisions)
    assert all(set(d) <= PUBLIC_FIELDS for d in ai.decisions)
    # the witness run is a valid certificate of opacity for the flown outputs
    xs = np.array([r["x"] for r in steps])
    uhats = np.array([r["uhat"] for r in steps[:-1]])
    res = witness_check(CERT, xs, np.array(steps[0]["xhat"]), uhats)
    assert res.ok, res


def test_an_operator_taking_over_stops_every_claim() -> None:
    rc, proc, _vehicle, _ai, rec = fly(push_out, steps=200, leave_offboard_at=40)
    assert rc == 0 and proc.core.mode is GuardMode.STOPPED
    texts = [e["text"] for e in rec.topic("/guard/event")]
    assert any("vehicle left armed OFFBOARD" in t for t in texts)
    assert any("no longer controls the vehicle" in t for t in texts)
    assert len(rec.topic("/guard/step")) < 45


def test_lost_telemetry_flies_the_prediction_then_holds() -> None:
    rc, _proc, vehicle, _ai, rec = fly(push_out, steps=200, telemetry_until=30)
    assert rc == 0
    steps = rec.topic("/guard/step")
    predicted = [r for r in steps if r["source"] == "predicted"]
    assert len(predicted) == 4  # stale_steps = 3, then Hold on the fourth
    assert all(r["verdict"] == "no_proposal" and r["u_ai"] is None for r in predicted)
    assert "hold" in vehicle.commands and not steps[-1]["guarantee"]
    assert any("commanding Hold" in e["text"] for e in rec.topic("/guard/event"))
    # a holding guard still ends at --max-steps: the periods it held count
    assert any("stopping (end of flight (" in e["text"] and "holding)" in e["text"] for e in rec.topic("/guard/event"))


def test_a_silent_ai_gets_the_fallback_and_is_reported() -> None:
    rc, _proc, _vehicle, _ai, rec = fly(lambda k, x: None if 10 <= k < 20 else [0.0, 0.0], steps=40)
    assert rc == 0
    steps = rec.topic("/guard/step")
    assert [r["verdict"] for r in steps[10:20]] == ["no_proposal"] * 10
    assert all(r["ai"] == "silent" for r in steps[10:20])
    texts = [e["text"] for e in rec.topic("/guard/event")]
    assert any("AI link: silent at step 10" in t for t in texts)
    assert any("AI link ok again at step 20" in t for t in texts)


def test_engagement_refused_outside_x0_exits_2_without_arming() -> None:
    # outside X0 at engagement: the start-up check of the CLI is bypassed on purpose here
    rc, _proc, vehicle, _ai, rec = fly(push_out, x0=np.array([5.0, 0.0, 5.0, 0.0]), steps=10)
    assert rc == 2 and "arm" not in vehicle.commands
    assert any("engagement refused" in e["text"] for e in rec.topic("/guard/event"))


def test_operator_engagement_without_arm() -> None:
    rc, _proc, vehicle, _ai, rec = fly(push_out, steps=50, arm=False)
    assert rc == 0 and "arm" not in vehicle.commands
    assert len(rec.topic("/guard/step")) == 50


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_log_replays_exactly(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rc, _proc, _vehicle, _ai, rec = fly(lambda k, x: rng.uniform(-2.5, 2.5, 2).tolist(), steps=120)
    assert rc == 0
    sup = make_supervisor(CERT, "paper", "auto").sup
    steps = rec.topic("/guard/step")
    sup.reset(np.array(steps[0]["x"]))
    for r in steps:
        d = sup.step(np.array(r["x"]), r["u_ai"])
        assert d.verdict == r["verdict"] and d.u.tolist() == r["u"], r["k"]
    assert {r["verdict"] for r in steps} >= {"accepted", "rejected_invalid"}
    assert list(itertools.accumulate(1 for _ in steps))[-1] == 120


class OutsideVehicle(FakeVehicle):
    """Someone else pushes the vehicle: from period 20 on it drifts out at 3.5 m/s whatever is sent."""

    def send_setpoint(self, time_boot_ms: int, a_n: float, a_e: float, z: float, a_d: float | None = None) -> None:
        if time_boot_ms >= self.T and self.T // 100 >= 20:
            self.x = self.x.copy()
            self.x[1] = 3.5
        super().send_setpoint(time_boot_ms, a_n, a_e, z, a_d)


def test_a_vehicle_outside_s_for_n_steps_is_put_on_hold() -> None:
    clock = FakeClock()
    vehicle = OutsideVehicle(CERT, X0_SECRET, clock)
    ai = FakeAi(lambda k, x: [0.0, 0.0], clock)
    rec = ListRecorder()
    cfg = GuardConfig(lockstep=True, arm=True, max_steps=200, outside_steps=3, insecure=True)
    s0 = vehicle.newest_state()
    proc = GuardProcess(cfg, CERT, make_supervisor(CERT), vehicle, ai, rec, s0, clock=clock, perf=clock,
                        sleep=clock.sleep)
    clock.limit = clock.t + 600.0
    clock.at_limit = lambda: proc.stop("test over")
    assert proc.run() == 0
    steps = rec.topic("/guard/step")
    outside = [r for r in steps if "outside S" in r["reason"]]
    assert len(outside) == 3 and "hold" in vehicle.commands
    assert any("outside S for 3 consecutive steps: commanding Hold" in e["text"] for e in rec.topic("/guard/event"))
    assert proc.core.faults["outside_S"] == 3


def test_one_gust_beyond_the_bound_leaves_that_step_uncovered_and_coverage_resumes() -> None:
    """A single kick far beyond the certified bound at period 40: the step that measures it is not
    covered (the AI gets no say in it), the next ones are covered again, and the AI is heard."""
    kick = np.array([0.0, 0.05, 0.0, 0.0])  # 5 cm/s in one period: 5x the stated bound

    def push(k: int) -> np.ndarray:
        return kick if k == 40 else np.zeros(4)

    rc, _proc, _vehicle, _ai, rec = fly(lambda k, x: [0.0, 0.0], steps=80, push=push)
    assert rc == 0
    steps = rec.topic("/guard/step")
    bad = [r for r in steps if not r["covered"]]
    assert [r["uncovered"] for r in bad] == ["beyond_bound"] and bad[0]["u_ai"] is None
    after = [r for r in steps if r["k"] > bad[0]["k"]]
    assert after and all(r["covered"] and r["uncovered"] is None for r in after)
    assert all(r["verdict"] == "accepted" for r in after)  # not locked out
    assert not steps[-1]["guarantee"]  # the flight as a whole was not covered at every step
