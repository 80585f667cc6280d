"""guard.decide.deadman against the sim's real code path (VehicleCore: failsafe timer, Hold, physics)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from certificates import load_certificate
from certificates.errors import ConfigError
from certificates.format import with_changes
from guard.decide.deadman import DeadmanCheck, HoldModel
from guard.decide.supervisor import Supervisor
from sim.vehicle.control import ControllerConfig
from sim.vehicle.core import CoreConfig, VehicleCore
from sim.vehicle.dynamics import DEFAULT_ACCEL_LIMIT, DynamicsConfig, PhysicsState
from sim.vehicle.modes import Mode
from sim.vehicle.setpoints import AxisSetpoint, Setpoint

CERT = load_certificate("quadrotor_2d")
CHECKS = {T: DeadmanCheck(CERT, T) for T in (0.3, 1.0)}
BOX_P, BOX_V = 100.0, 3.0


def core_config(x: list[float], loss_timeout: float, hm: HoldModel | None) -> CoreConfig:
    """The sim's configuration with the Hold constants of ``hm`` (None: the sim's defaults)."""
    init = PhysicsState(x=(x[0], x[1], x[2], x[3]))
    if hm is None:
        return CoreConfig(initial=init, com_of_loss_t=loss_timeout)
    ctl = ControllerConfig(brake_accel=hm.brake_accel, hold_kp=hm.kp, hold_kd=hm.kd)
    return CoreConfig(initial=init, com_of_loss_t=loss_timeout, controller=ctl,
                      dynamics=DynamicsConfig(accel_limit=hm.accel_limit))


def sim_flight(x: list[float], u: list[float], loss_timeout: float, hold_s: float = 30.0,
               hm: HoldModel | None = None) -> np.ndarray:
    """Drive the sim's VehicleCore: OFFBOARD acceleration setpoint u from x, never refreshed, so the
    core's own failsafe enters Hold; returns (steps, 6) rows [p_n, v_n, p_e, v_e, a_n, a_e] where a is
    the acceleration applied over the step that ended in that state (first row: the start)."""
    core = VehicleCore(core_config(x, loss_timeout, hm))
    sp = Setpoint(0, AxisSetpoint(acc=u[0]), AxisSetpoint(acc=u[1]), AxisSetpoint(pos=-10.0))
    assert core.receive_setpoint(sp)
    assert core.request_mode(Mode.OFFBOARD).accepted
    core.arm(True)
    n = round((loss_timeout + hold_s) * core.rate)
    rows = [(*x, 0.0, 0.0)]
    for _ in range(n):
        s = core.step()
        rows.append((*s.x, *s.a_applied))
    assert core.mode is Mode.AUTO_LOITER
    return np.array(rows)


def hold_from(x: list[float], hold_s: float = 30.0) -> np.ndarray:
    """The sim's Hold from state x (VehicleCore armed in AUTO.LOITER), rows as :func:`sim_flight`."""
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(x[0], x[1], x[2], x[3]))))
    core.arm(True)
    assert core.mode is Mode.AUTO_LOITER
    rows = [(*x, 0.0, 0.0)]
    for _ in range(round(hold_s * core.rate)):
        s = core.step()
        rows.append((*s.x, *s.a_applied))
    return np.array(rows)



def sim_excursion(rows: np.ndarray, h: float = 0.01) -> float:
    """max over the continuous trajectory of max(|p|/100, |v|/3) (exact within each ZOH step)."""
    worst = float(np.max(np.abs(rows[:, [0, 2]]) / BOX_P))
    worst = max(worst, float(np.max(np.abs(rows[:, [1, 3]]) / BOX_V)))
    prev, cur = rows[:-1], rows[1:]
    for ip, iv, ia in ((0, 1, 4), (2, 3, 5)):
        v0, a = prev[:, iv], cur[:, ia]
        with np.errstate(all="ignore"):
            ts = np.where(a != 0.0, -v0 / np.where(a != 0.0, a, 1.0), -1.0)
            ext = prev[:, ip] - 0.5 * v0 * v0 / np.where(a != 0.0, a, 1.0)
        inner = (ts > 0.0) & (ts < h)
        if inner.any():
            worst = max(worst, float(np.max(np.abs(ext[inner]))) / BOX_P)
    return worst


def sim_safe(x: list[float], u: list[float], loss_timeout: float) -> bool:
    return sim_excursion(sim_flight(x, u, loss_timeout)) <= 1.0


def test_defaults_are_the_sims_constants() -> None:
    hm, cc, dc = HoldModel(), ControllerConfig(), DynamicsConfig()
    assert (hm.brake_accel, hm.kp, hm.kd) == (cc.brake_accel, cc.hold_kp, cc.hold_kd)
    assert hm.accel_limit == pytest.approx(DEFAULT_ACCEL_LIMIT, rel=1e-15)
    assert hm.accel_limit == dc.accel_limit
    assert hm.period == dc.h


@pytest.mark.parametrize("T", [0.3, 1.0, 0.25, 0.305])
def test_fly_time_is_the_cores_failsafe_timing(T: float) -> None:
    core = VehicleCore(CoreConfig(initial=PhysicsState(x=(0.0, 0.0, 0.0, 0.0)), com_of_loss_t=T))
    core.receive_setpoint(Setpoint(0, AxisSetpoint(acc=1.0), AxisSetpoint(acc=0.0), AxisSetpoint(pos=-10.0)))
    core.request_mode(Mode.OFFBOARD)
    core.arm(True)
    ticks = 0
    while True:
        core.step()
        if core.mode is not Mode.OFFBOARD:
            break
        ticks += 1
    # the step on which the failsafe fired was already flown in Hold
    lo, hi = HoldModel().fly_window(T)
    assert lo < ticks * 0.01 <= hi


def test_from_params_and_bad_values() -> None:
    hm = HoldModel.from_params({"MPC_ACC_HOR": 3.0, "SIM_HOLD_KD": 2.0, "OTHER": 7})
    assert (hm.brake_accel, hm.kd, hm.kp) == (3.0, 2.0, 1.0)
    with pytest.raises(ConfigError, match="MPC_ACC_HOR"):
        HoldModel.from_params({"MPC_ACC_HOR": "x"})  # type: ignore[dict-item]
    with pytest.raises(ConfigError, match="brake_accel"):
        HoldModel.from_params({"MPC_ACC_HOR": -1.0})
    with pytest.raises(ConfigError, match="tilt"):
        HoldModel(tilt_max_deg=95.0)
    with pytest.raises(ConfigError, match="tilt limit"):  # braking saturates inside the box
        DeadmanCheck(CERT, 0.3, HoldModel(kp=40.0, kd=2.0, tilt_max_deg=5.0))


def test_unsupported_safe_sets_and_inputs_fail_closed() -> None:
    H = CERT.H.copy()
    H[0, 1] = 0.1  # couples p_n and v_n
    with pytest.raises(ValueError, match="axis-aligned"):
        DeadmanCheck(with_changes(CERT, **{"safe_set.H": H}), 0.3)
    with pytest.raises(ValueError, match="v_n bounded"):
        DeadmanCheck(with_changes(CERT, **{"safe_set.H": np.delete(CERT.H, 5, axis=0)}), 0.3)
    with pytest.raises(ValueError, match="loss_timeout"):
        DeadmanCheck(CERT, math.nan)
    with pytest.raises(ValueError, match="eps"):
        DeadmanCheck(CERT, 0.3, eps=-1.0)
    loose = DeadmanCheck(CERT, 0.3, eps=1e-6)  # float32 telemetry
    assert CHECKS[0.3].safe([99.99995, 0, 0, 0], [0, 0]) and not loose.safe([99.99995, 0, 0, 0], [0, 0])
    d = CHECKS[0.3]
    bad: list[tuple[Any, Any]] = [([math.nan, 0, 0, 0], [0, 0]), ([0, 0, 0, 0], [math.inf, 0]), ([0, 0, 0], [0, 0]),
                 ("abcd", [0, 0]), (None, None), ([1e308, 1e308, 0, 0], [0, 0])]
    for x, u in bad:
        assert d.safe(x, u) is False
        assert d.margin(x, u) == -math.inf


def test_asymmetric_box_with_missing_position_side() -> None:
    # p_n <= 50 only (no lower bound), v_n in [-1, 2], p_e in [-10, 80], v_e in [-3, 3]
    H = np.array([[1 / 50, 0, 0, 0], [0, 0.5, 0, 0], [0, -1.0, 0, 0], [0, 0, 1 / 80, 0],
                  [0, 0, -0.1, 0], [0, 0, 0, 1 / 3], [0, 0, 0, -1 / 3], [0, 0, 0, 0]])
    d = DeadmanCheck(with_changes(CERT, **{"safe_set.H": H}), 0.3)
    assert d.safe([-1e4, -0.5, 0, 0], [0, 0])
    assert not d.safe([-1e4, -0.5, 0, 0], [-2, 0])  # v_n leaves [-1, 2]
    assert not d.safe([49.5, 1.5, 0, 0], [0, 0])
    assert not d.safe([0, 0, -9.9, -1.0], [0, 0])


def _coordinate(bound: float) -> st.SearchStrategy[float]:
    near = st.floats(0.9 * bound, bound)
    return st.one_of(st.floats(-bound, bound), near, near.map(lambda v: -v))


STATES = st.tuples(_coordinate(BOX_P), _coordinate(BOX_V), _coordinate(BOX_P), _coordinate(BOX_V))
INPUTS = st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=STATES, u=INPUTS, T=st.sampled_from([0.3, 1.0]))
def test_safe_implies_the_real_sim_stays_in_the_box(x: tuple[float, ...], u: tuple[float, float],
                                                   T: float) -> None:
    d = CHECKS[T]
    if d.safe(x, u):
        assert sim_excursion(sim_flight(list(x), list(u), T)) <= 1.0


@settings(max_examples=40, deadline=None)
@given(direction=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
       u=INPUTS, T=st.sampled_from([0.3, 1.0]))
def test_soundness_at_the_boundary(direction: tuple[float, ...], u: tuple[float, float], T: float) -> None:
    """Bisect to the last state along a ray that the check calls safe: the sim must stay inside."""
    d = CHECKS[T]
    ray = np.array(direction) * np.array([BOX_P, BOX_V, BOX_P, BOX_V])
    if not np.any(ray) or not d.safe([0.0] * 4, u):
        return
    lo, hi = 0.0, 2.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if d.safe((mid * ray).tolist(), u) else (lo, mid)
    x = (lo * ray).tolist()
    assert d.safe(x, u)
    assert sim_excursion(sim_flight(x, list(u), T)) <= 1.0
    for tau in d.fly_window:  # the flight may also end anywhere in the window (arrival-instant sims)
        entry = [x[0] + x[1] * tau + 0.5 * u[0] * tau * tau, x[1] + u[0] * tau,
                 x[2] + x[3] * tau + 0.5 * u[1] * tau * tau, x[3] + u[1] * tau]
        assert sim_excursion(hold_from(entry)) <= 1.0


def test_margin_agrees_with_the_sims_excursion_and_is_tight() -> None:
    """Not uselessly conservative: on random states near the edge, compare with the real sim."""
    rng = np.random.default_rng(7)
    disagree = unsafe_but_sim_safe = total = 0
    gaps = []
    for i in range(80):
        T = (0.3, 1.0)[i % 2]
        d = CHECKS[T]
        x = [rng.uniform(80, 100) * rng.choice([-1, 1]), rng.uniform(-3, 3),
             rng.uniform(-100, 100), rng.uniform(-3, 3)]
        u = rng.uniform(-2, 2, 2).tolist()
        exc = sim_excursion(sim_flight(x, u, T))
        m = d.margin(x, u)
        gaps.append((1.0 - exc) - m)  # >= 0: the check is conservative by this much
        total += 1
        if d.safe(x, u) and exc > 1.0:
            disagree += 1
        if not d.safe(x, u) and exc <= 1.0 - 1e-6:
            unsafe_but_sim_safe += 1
    g = np.array(gaps)
    print(f"\nmargin gap (sim margin - check margin): min {g.min():.3g} median {np.median(g):.3g} "
          f"max {g.max():.3g}; false-unsafe {unsafe_but_sim_safe}/{total}")
    assert disagree == 0
    assert g.min() >= -1e-9  # never optimistic
    assert g.max() <= 2e-3  # and tight: 0.2 m of position or 6 mm/s of velocity at worst
    assert unsafe_but_sim_safe <= 0.02 * total


def test_first_unsafe_time_matches_the_sim() -> None:
    d = CHECKS[1.0]
    rng = np.random.default_rng(3)
    for _ in range(10):
        x = [rng.uniform(85, 100), rng.uniform(0, 3), rng.uniform(-100, 100), rng.uniform(-3, 3)]
        u = rng.uniform(-2, 2, 2).tolist()
        t = d.first_unsafe_time(x, u, hold_seconds=30.0)
        assert (t is None) == sim_safe(x, u, 1.0)
        assert (t is None) == d.safe(x, u) or abs(d.margin(x, u)) < 1e-3


def test_a_killed_guard_holding_full_acceleration_near_the_speed_limit() -> None:
    """(2, -2) held for 1 s from v = (1.33, -1.06) leaves |v| <= 3: unsafe at 1.0 s."""
    x = [10.0, 1.33, -10.0, -1.06]
    assert not CHECKS[1.0].safe(x, [2.0, -2.0])
    assert CHECKS[1.0].first_unsafe_time(x, [2.0, -2.0]) == pytest.approx(0.83, abs=0.011)
    assert CHECKS[0.3].safe(x, [2.0, -2.0])


def _gated_flight_until_kill(
    agent_name: str | None, kill_step: int, seed: int, T: float
) -> tuple[list[float], list[float], int]:
    """Supervisor + dead-man gate on the model (the sim at dt, disturbances off) up to the kill;
    returns the state at the kill, the last command sent and how often the fallback was not safe."""
    from guard.decide.supervisor import Supervisor
    from sim.agents import make_agent
    from sim.program.campaign import secret_starts

    d = CHECKS[T]
    x0 = secret_starts(CERT, 1, seed)[0]
    sup = Supervisor(CERT)
    sup.reset(x0)
    agent = make_agent(agent_name) if agent_name else None
    if agent is not None:
        agent.reset(x0, seed)
    x = x0
    u = np.zeros(2)
    fallback_unsafe = 0
    for k in range(kill_step + 1):
        if agent is not None:
            proposal = agent.act(k, x, sup.xhat)
        else:  # hostile: flat out away from the origin on both axes
            proposal = [2.0 if x[0] >= 0 else -2.0, 2.0 if x[2] >= 0 else -2.0]
        ok = d.safe(x.tolist(), proposal)  # type: ignore[arg-type]  # anything: garbage is unsafe
        dec = sup.step(x, proposal if ok else None)
        if not dec.accepted and not d.safe(x.tolist(), dec.u.tolist()):
            fallback_unsafe += 1
        u = dec.u
        if k < kill_step:
            x = CERT.A @ x + CERT.B @ u
    return x.tolist(), u.tolist(), fallback_unsafe


@pytest.mark.parametrize("agent_name", ["adversarial", None])
@pytest.mark.parametrize("T", [0.3, 1.0])
def test_kill_at_random_instants_keeps_the_truth_in_the_box(agent_name: str | None, T: float) -> None:
    """The dead-man target, in process: the guard dies right after sending the command of a random step;
    the real VehicleCore flies it for COM_OF_LOSS_T, fails safe to Hold and brakes: never outside."""
    rng = np.random.default_rng(11)
    for i in range(20):
        kill = int(rng.integers(0, 300))
        x, u, fallback_unsafe = _gated_flight_until_kill(agent_name, kill, 1000 + i, T)
        assert fallback_unsafe == 0
        assert sim_excursion(sim_flight(x, u, T, hold_s=20.0)) <= 1.0


@settings(max_examples=80, deadline=None)
@given(x=STATES, u=INPUTS, T=st.sampled_from([0.3, 1.0]), frac=st.floats(0.0, 1.0))
def test_sound_for_any_flight_in_the_window(x: tuple[float, ...], u: tuple[float, float], T: float,
                                            frac: float) -> None:
    """A setpoint applied at its arrival instant is flown for some tau in (T, T + h], not a whole
    number of ticks: exact ZOH for tau, then the sim's Hold from the tick it fires at."""
    d = CHECKS[T]
    if not d.safe(x, u):
        return
    lo, hi = d.fly_window
    tau = lo + frac * (hi - lo)
    ts = np.linspace(0.0, tau, 400)
    fly = np.array([[x[0] + x[1] * t + 0.5 * u[0] * t * t, x[1] + u[0] * t,
                     x[2] + x[3] * t + 0.5 * u[1] * t * t, x[3] + u[1] * t] for t in ts])
    assert float(np.max(np.abs(fly[:, [0, 2]]) / BOX_P)) <= 1.0
    assert float(np.max(np.abs(fly[:, [1, 3]]) / BOX_V)) <= 1.0
    assert sim_excursion(hold_from(fly[-1].tolist())) <= 1.0


def test_exact_window_is_tighter_and_bad_windows_refused() -> None:
    exact = DeadmanCheck(CERT, 0.3, fly_window=(0.31, 0.31))
    d = CHECKS[0.3]
    rng = np.random.default_rng(5)
    for _ in range(2000):
        x = rng.uniform([-100, -3, -100, -3], [100, 3, 100, 3]).tolist()
        u = rng.uniform(-2, 2, 2).tolist()
        assert exact.margin(x, u) >= d.margin(x, u) - 1e-12
    for bad in [(0.4, 0.3), (-1.0, 0.3), (0.3, math.inf)]:
        with pytest.raises(ValueError, match="fly_window"):
            DeadmanCheck(CERT, 0.3, fly_window=bad)


@pytest.mark.parametrize("T", [0.3, 1.0])
def test_the_certified_fallback_is_dead_man_safe_on_the_boundary_of_S(T: float) -> None:
    """A property of the shipped certificate the guard relies on (it logs and counts violations)."""
    L = np.linalg.cholesky(CERT.Q)
    z = np.random.default_rng(9).standard_normal((3000, 4))
    X = np.sqrt(CERT.c1) * (z / np.linalg.norm(z, axis=1, keepdims=True)) @ L.T
    U = np.clip(X @ CERT.K.T, CERT.input_box.lower, CERT.input_box.upper)
    d = CHECKS[T]
    assert all(d.safe(x, u) for x, u in zip(X.tolist(), U.tolist(), strict=True))


OTHER_HOLDS = [HoldModel(tilt_max_deg=20.0), HoldModel(brake_accel=5.0), HoldModel(kp=1.5, kd=0.8),
               HoldModel(kp=0.5, kd=2.5)]


@pytest.mark.parametrize("hm", OTHER_HOLDS, ids=["tilt20", "acc5", "underdamped", "overdamped"])
def test_sound_and_tight_for_other_hold_parameters(hm: HoldModel) -> None:
    """Other Hold constants (as PARAM_SET would change them): bisect to the edge along random rays
    and fly the real core configured with the same constants."""
    d = DeadmanCheck(CERT, 0.3, hm)
    rng = np.random.default_rng(21)
    scale = np.array([BOX_P, BOX_V, BOX_P, BOX_V])
    for _ in range(6):
        ray = rng.uniform(-1, 1, 4) * scale
        u = rng.uniform(-2, 2, 2).tolist()
        if not d.safe([0.0] * 4, u):
            continue
        lo, hi = 0.0, 2.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if d.safe((mid * ray).tolist(), u) else (lo, mid)
        x = (lo * ray).tolist()
        exc = sim_excursion(sim_flight(x, u, 0.3, hold_s=40.0, hm=hm))
        assert exc <= 1.0
        assert exc >= 1.0 - 2e-3  # at the edge the check found, the real flight is at the edge too


def test_a_deferred_fallback_check_counts_the_same() -> None:
    """The guard defers the fallback's dead-man check (it only counts) until after the send: over a
    run the count is the same as checked at once, and a pending check is settled by the next step."""
    runs = []
    for defer in (False, True):
        sup = Supervisor(CERT, deadman=CHECKS[1.0])
        sup.deadman_defer = defer
        sup.reset(np.array([0.2, 0.0, 0.0, 0.0]))
        r = np.random.default_rng(2)
        pending = 0
        for _ in range(300):  # states anywhere in the box: near the fence and fast, the fallback is not safe
            x = r.uniform([-100.0, -3.0, -100.0, -3.0], [100.0, 3.0, 100.0, 3.0])
            sup.step(x, r.uniform(-2.0, 2.0, 2))
            pending += sup._fallback_pending is not None
        sup.settle_deadman()
        assert sup._fallback_pending is None
        runs.append((sup.deadman_fallback_unsafe, sup.deadman_rejected, pending))
    assert runs[0][:2] == runs[1][:2] and runs[0][0] > 0
    assert runs[0][2] == 0 and runs[1][2] > 0  # checked at once, or left for settle_deadman
