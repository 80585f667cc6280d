"""The dead-man gate wired into the Supervisor, and the start-up handshake on a fake vehicle."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import pytest

from certificates import load_certificate
from certificates.errors import LinkError, SafesecError
from guard.decide.deadman import DeadmanCheck
from guard.decide.robust import make_supervisor
from guard.decide.supervisor import VERDICTS, Supervisor
from guard.vehicle.deadman_setup import DEADMAN_EPS, deadman_from_info, deadman_handshake

CERT = load_certificate("quadrotor_2d")


@pytest.fixture(scope="module")
def dm1() -> DeadmanCheck:
    return DeadmanCheck(CERT, 1.0, eps=DEADMAN_EPS)


def _samples(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    probe = Supervisor(CERT)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    while len(out) < n:
        x = np.array([rng.uniform(-20, 20), rng.uniform(-3, 3), rng.uniform(-20, 20), rng.uniform(-3, 3)])
        if probe.barrier(x) < -1e-6:
            out.append((x, rng.uniform(-2, 2, 2)))
    return out


def test_gate_rejects_exactly_the_dead_man_unsafe_inputs(dm1: DeadmanCheck) -> None:
    x0 = CERT.secret_set.center()
    gated_rejections = was_accepted = 0
    for x, u in _samples(400, 1):
        plain, gated = Supervisor(CERT), Supervisor(CERT, deadman=dm1)
        plain.reset(x0)
        gated.reset(x0)
        a, b = plain.step(x, u), gated.step(x, u)
        assert b.verdict in VERDICTS
        if b.accepted:
            assert a.accepted and dm1.safe(x, u)  # the gate only removes
        # the gate runs after the barrier (line 8) and before the OP (line 11)
        if a.verdict in ("accepted", "rejected_security") and not dm1.safe(x, u):
            gated_rejections += 1
            was_accepted += a.accepted
            assert b.verdict == "rejected_safety" and b.reason.startswith("dead-man: ")
            assert np.array_equal(b.u, gated.fallback(x))
        else:
            assert b.verdict == a.verdict and b.reason == a.reason and np.array_equal(b.u, a.u)
        assert gated.deadman_rejected == int(b.reason.startswith("dead-man"))
        # the fallback is checked the same way, and counted
        unsafe_fb = (not b.accepted) and not dm1.safe(x, b.u)
        assert gated.deadman_fallback_unsafe == int(unsafe_fb)
    assert gated_rejections > 20 and was_accepted >= 1, "the sample never exercised the gate"


def test_fallback_not_dead_man_safe_is_counted(dm1: DeadmanCheck) -> None:
    sup = Supervisor(CERT, deadman=dm1)
    sup.reset(CERT.secret_set.center())
    hits = 0
    for x, _u in _samples(600, 2):
        before = sup.deadman_fallback_unsafe
        d = sup.step(x, None)  # no proposal: the fallback
        assert d.verdict == "no_proposal"
        hits += not dm1.safe(x, d.u)
        assert sup.deadman_fallback_unsafe - before == int(not dm1.safe(x, d.u))
    assert sup.deadman_fallback_unsafe == hits


def test_make_supervisor_threads_the_gate_and_replay_rebuilds_it(dm1: DeadmanCheck) -> None:
    setup = make_supervisor(CERT, "paper", "auto", dm1)
    assert setup.sup.deadman is dm1 and setup.info["deadman"]["loss_timeout"] == 1.0
    rebuilt = deadman_from_info(CERT, setup.info["deadman"])
    assert rebuilt is not None
    for x, u in _samples(200, 3):
        assert rebuilt.margin(x, u) == dm1.margin(x, u)
    assert deadman_from_info(CERT, None) is None
    assert make_supervisor(CERT).sup.deadman is None


def test_a_check_for_another_certificate_is_refused(dm1: DeadmanCheck) -> None:
    import dataclasses

    other = dataclasses.replace(CERT, sha256="0" * 64)
    with pytest.raises(ValueError, match="another certificate"):
        Supervisor(other, deadman=dm1)


# --------------------------------------------------------------------------- handshake on a fake


def _f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


class FakeVehicle:
    """Answers like the sim (or not at all, per name), recording what was asked."""

    def __init__(self, params: dict[str, Any], refuse: frozenset[str] = frozenset()) -> None:
        self.params = dict(params)
        self.refuse = refuse
        self.calls: list[tuple[str, str]] = []

    def get_param(self, name: str, timeout: float = 0.5, retries: int = 3) -> float | int:
        self.calls.append(("get", name))
        if name not in self.params:
            raise LinkError(f"reading {name}: no PARAM_VALUE")
        return self.params[name]

    def set_param(self, name: str, value: float, kind: int, timeout: float = 0.5, retries: int = 3) -> float | int:
        self.calls.append(("set", name))
        if name not in self.params:
            raise LinkError(f"setting {name}: no PARAM_VALUE")
        if name not in self.refuse:
            self.params[name] = _f32(value)
        return self.params[name]


SIM = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 5, "MPC_ACC_HOR": 2.0, "SIM_HOLD_KP": 1.0,
       "SIM_HOLD_KD": _f32(1.8), "MPC_TILTMAX_AIR": 45.0}


def test_handshake_sets_checks_and_builds_the_check() -> None:
    v = FakeVehicle(SIM)
    out = deadman_handshake(v, CERT, 0.3)
    assert v.params["COM_OF_LOSS_T"] == _f32(0.3) and out.check.loss_timeout == _f32(0.3)
    assert out.check.eps == DEADMAN_EPS and out.check.hold.kd == _f32(1.8)
    assert out.info["COM_OBL_RC_ACT"] == 5 and not out.info["hold_params_defaulted"]
    assert all(level == "info" for level, _ in out.events)


@pytest.mark.parametrize("action", [0, 4, 5])
def test_covered_loss_actions_engage(action: int) -> None:
    deadman_handshake(FakeVehicle({**SIM, "COM_OBL_RC_ACT": action}), CERT, 0.3)


@pytest.mark.parametrize("action", [1, 2, 3, 6, 7, 2.0])
def test_uncovered_loss_actions_are_refused_in_one_line(action: Any) -> None:
    with pytest.raises(SafesecError, match="refusing to engage: COM_OBL_RC_ACT") as err:
        deadman_handshake(FakeVehicle({**SIM, "COM_OBL_RC_ACT": action}), CERT, 0.3)
    assert "\n" not in str(err.value)


def test_refusal_silence_and_bad_models() -> None:
    with pytest.raises(SafesecError, match="refused COM_OF_LOSS_T"):
        deadman_handshake(FakeVehicle(SIM, refuse=frozenset({"COM_OF_LOSS_T"})), CERT, 0.3)
    with pytest.raises(SafesecError, match="does not confirm COM_OF_LOSS_T"):
        deadman_handshake(FakeVehicle({k: v for k, v in SIM.items() if k != "COM_OF_LOSS_T"}), CERT, 0.3)
    with pytest.raises(SafesecError, match="does not report COM_OBL_RC_ACT"):
        deadman_handshake(FakeVehicle({k: v for k, v in SIM.items() if k != "COM_OBL_RC_ACT"}), CERT, 0.3)
    with pytest.raises(SafesecError, match="dead-man check"):  # braking would saturate the tilt
        deadman_handshake(FakeVehicle({**SIM, "SIM_HOLD_KP": 9.0, "MPC_TILTMAX_AIR": 5.0}), CERT, 0.3)


def test_a_px4_without_sim_hold_params_gets_defaults_and_a_warning() -> None:
    px4 = {k: v for k, v in SIM.items() if not k.startswith("SIM_")}
    out = deadman_handshake(FakeVehicle(px4), CERT, 0.3)
    assert out.info["hold_params_defaulted"] == ["SIM_HOLD_KP", "SIM_HOLD_KD"]
    assert [t for lv, t in out.events if lv == "warn"] == [
        "vehicle has no SIM_HOLD_KP, SIM_HOLD_KD: the sim's Hold model defaults are assumed"]


def test_campaign_reports_the_gate() -> None:
    from sim.program.campaign import run_campaign, table

    res = run_campaign(runs=6, steps=120, workers=1, quiet=True, policies=("paper",), loss_timeout=1.0)
    g, d = res["guarded"], res["guarded_deadman"]
    assert d["loss_timeout"] == 1.0 and d["safe_pct"] == 100.0
    assert d["deadman_rejected_pct"] > 0.0 and d["accepted_pct"] < g["accepted_pct"]
    assert "rejected by the dead-man check" in table(res)
    assert "guarded_deadman" not in run_campaign(runs=2, steps=5, workers=1, quiet=True, policies=("paper",))
