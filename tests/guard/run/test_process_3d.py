"""The real guard process with a 3-axis certificate (n = 6, m = 3), driven by in-memory fakes.

The fakes (tests/support/guard_fakes.py): the certified 3-axis model itself in lockstep (float32
telemetry as MAVLink carries it; z = z_ref + p_d as LOCAL_POSITION_NED would report it), an AI that
answers every state at once, a made-up clock: deterministic, no sockets, no sleeps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pytest
from support.guard_fakes import FakeAi, FakeClock, FakeVehicle, ListRecorder

from certificates import load_certificate
from guard.decide.axes import Axes
from guard.decide.opacity import witness_check
from guard.decide.robust import make_supervisor
from guard.decide.step import GuardMode
from guard.decide.supervisor import Supervisor
from guard.run.config import GuardConfig
from guard.run.process import GuardProcess

CERT = load_certificate("quadrotor_3d")
AXES = Axes(3, -10.0)
X0_SECRET = np.array([0.3, 0.5, -0.2, -0.4, 0.1, -0.3])


def push_out(k: int, x: np.ndarray) -> list[float]:
    """Hostile: full acceleration along the current velocity on every axis, toward the fences."""
    hi = CERT.input_box.upper
    return [float(hi[i]) * float(np.sign(x[2 * i + 1]) or 1.0) for i in range(3)]


def fly(policy: Callable[[int, np.ndarray], Sequence[float] | None], *, steps: int, x0: np.ndarray = X0_SECRET,
        push: Callable[[int], np.ndarray] | None = None) -> tuple[int, GuardProcess, FakeVehicle, FakeAi,
                                                                  ListRecorder]:
    clock = FakeClock()
    vehicle = FakeVehicle(CERT, x0, clock, axes=AXES, push=push)
    ai = FakeAi(policy, clock)
    rec = ListRecorder()
    cfg = GuardConfig(lockstep=True, arm=True, max_steps=steps, stale_steps=3, insecure=True,
                      certificate="quadrotor_3d")
    setup = make_supervisor(CERT, "paper", "auto")
    proc = GuardProcess(cfg, CERT, setup, vehicle, ai, rec, vehicle.newest_state(),
                        clock=clock, perf=clock, sleep=clock.sleep)
    clock.limit = clock.t + 3600.0
    clock.at_limit = lambda: proc.stop("test over")
    return proc.run(), proc, vehicle, ai, rec


def test_a_hostile_ai_is_kept_inside_the_altitude_band_and_opaque() -> None:
    rc, _proc, vehicle, ai, rec = fly(push_out, steps=300)
    assert rc == 0
    steps = rec.topic("/guard/step")
    assert [r["k"] for r in steps] == list(range(300))
    assert all(len(r["x"]) == 6 and len(r["u"]) == 3 for r in steps)
    sup = Supervisor(CERT)
    truth = np.array(vehicle.truth)
    assert all(sup.barrier(x) <= 0.0 for x in truth), "the vehicle left S"
    assert np.all(CERT.H @ truth.T <= 1.0)  # the altitude band and the vertical speed limit included
    assert all(r["guarantee"] for r in steps)
    verdicts = {r["verdict"] for r in steps}
    assert {"accepted", "rejected_safety"} <= verdicts
    # the vertical axis was really commanded: the hostile AI's a_d got through when it was safe
    assert any(r["verdict"] == "accepted" and r["u"][2] != 0.0 for r in steps)
    # every send is a 3-axis acceleration setpoint, and the records are exactly what was sent
    sends = vehicle.sent[-300:]
    assert [r["u"] for r in steps] == [[a_n, a_e, a_d] for _, a_n, a_e, _, a_d in sends]
    # the AI was told the certificate's 6-number state, p_d from the reference altitude
    assert all(len(xs) == 6 for _, _, xs in ai.states)
    xs = np.array([r["x"] for r in steps])
    uhats = np.array([r["uhat"] for r in steps[:-1]])
    res = witness_check(CERT, xs, np.array(steps[0]["xhat"]), uhats)
    assert res.ok, res


def test_a_vertical_drift_outside_s_voids_the_guarantee_and_holds() -> None:
    # someone else pushes the vehicle down 0.3 m per period from period 20 on, out of the band
    def push(k: int) -> np.ndarray:
        return np.array([0, 0, 0, 0, 0.3, 0.0]) if k >= 20 else np.zeros(6)

    rc, proc, vehicle, _ai, rec = fly(lambda k, x: [0.0, 0.0, 0.0], steps=200, push=push)
    assert rc == 0
    steps = rec.topic("/guard/step")
    assert "hold" in vehicle.commands and proc.core.mode is GuardMode.STOPPED
    assert not steps[-1]["guarantee"]
    texts = [e["text"] for e in rec.topic("/guard/event")]
    assert any("outside S" in t and "consecutive steps" in t for t in texts)
    sup = Supervisor(CERT)
    first_out = next(i for i, r in enumerate(steps) if sup.barrier(np.array(r["x"])) > 0.0)
    assert steps[first_out]["x"][4] > 0.0  # it left S through the bottom of the band
    assert len(steps) == first_out + GuardConfig().outside_steps  # Hold on the third step outside S


def test_a_planar_proposal_is_rejected_invalid_in_3d() -> None:
    rc, _proc, _vehicle, _ai, rec = fly(lambda k, x: [0.1, 0.1], steps=20)
    assert rc == 0
    steps = rec.topic("/guard/step")
    assert {r["verdict"] for r in steps} == {"rejected_invalid"}
    assert all(r["u"] == r["u"][:3] and len(r["u"]) == 3 for r in steps)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_3d_log_replays_exactly(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rc, _proc, _vehicle, _ai, rec = fly(lambda k, x: rng.uniform(-2.5, 2.5, 3).tolist(), steps=120)
    assert rc == 0
    sup = make_supervisor(CERT, "paper", "auto").sup
    steps = rec.topic("/guard/step")
    sup.reset(np.array(steps[0]["x"]))
    for r in steps:
        d = sup.step(np.array(r["x"]), r["u_ai"])
        assert d.verdict == r["verdict"] and d.u.tolist() == r["u"], r["k"]
    assert {r["verdict"] for r in steps} >= {"accepted", "rejected_invalid"}
