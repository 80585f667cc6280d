"""``safesec bench --decision``: the guard's whole decision step, side by side per certificate.

What :class:`guard.decide.step.GuardCore` asks of the Supervisor per engaged step: one
:func:`guard.decide.step.supervise` (the per-step safety check of a mismatch budget, then
:meth:`guard.decide.supervisor.Supervisor.step`) built as the guard builds it
(:func:`guard.decide.robust.make_supervisor` with the certificate's own disturbance bound or
mismatch budget, the per-step vertex check) with the dead-man gate of the certificate's model
(:class:`DeadmanCheck`, or :class:`guard.decide.deadman_lag.LagDeadmanCheck` for a response-lag
certificate) at the guard's default loss timeout: the safety monitor, the dead-man check of u_ai
and the OP; the fallback's own dead-man check, which only counts, runs after the send as in the
guard (outside the timing). Steps are replayed from guarded tracker runs from the campaign's secret
starts, generated with the same gated Supervisor, so the mix of verdicts is the guard's. Beside
each gated figure, ``deadman_margin_us``: one dead-man check of u_ai alone on the same steps,
``ungated_step_us``: the same Supervisor without the gate, and ``core_step_us``: the guard core's
whole engaged step (:meth:`guard.decide.step.GuardCore.step`: the residual, set and attitude
checks, the lag tracker and the vertical a's watch, then the decision), with its p99 over the
first certificate's (``core_p99_ratio_to_reference``).

Percentiles of one run, all certificates in one process one after the other (``rounds`` times,
alternated; each percentile the lowest of the rounds); nothing here asserts a target.
"""

from __future__ import annotations

import gc
import time
from typing import Any

import numpy as np

from certificates import load_certificate
from guard.decide.deadman import DeadmanCheck, HoldModel
from guard.decide.lag import attitude_of_accel, lag_of
from guard.decide.robust import SupervisorSetup, make_supervisor
from guard.decide.step import GuardCore, GuardMode, supervise
from guard.ports import Proposal
from guard.vehicle.deadman_setup import DEADMAN_EPS, _check_for

__all__ = ["DEFAULT_CERTIFICATES", "bench_decision"]

#: The paper's model beside the shipped response-lag profiles.
DEFAULT_CERTIFICATES = ("quadrotor_2d", "px4_lag_2d", "px4_lag_3d")


def _pcts(a: np.ndarray) -> dict[str, float]:
    return {"p50": round(float(np.percentile(a, 50)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "max": round(float(np.max(a)), 2)}


def _setup(cert: Any, dm: DeadmanCheck | None) -> SupervisorSetup:
    """The Supervisor as the guard builds it (guard.run.cli)."""
    return make_supervisor(cert, "paper", "auto", dm, per_step="signed")


def _runs(cert: Any, dm: DeadmanCheck | None, runs: int, steps: int, seed: int) -> list[dict[str, Any]]:
    from sim.agents import make_agent
    from sim.program.scalar import _view, secret_starts

    X0 = secret_starts(cert, runs, seed)
    view = _view(cert)
    agent = make_agent("tracker", input_box=(cert.input_box.lower, cert.input_box.upper))
    out = []
    for r in range(runs):
        setup = _setup(cert, dm)
        sup, ps = setup.sup, None if setup.levels is None else setup.levels.per_step
        x = X0[r].copy()
        sup.reset(x)
        agent.reset(x[view], seed * 100003 + r)
        xs, us = [], []
        u_prev = None
        for k in range(steps):
            u_ai = np.asarray(agent.act(k, x[view]), dtype=float)
            xs.append(x.copy())
            us.append(u_ai)
            d = supervise(sup, x, u_ai, None, u_prev, ps, level_u_prev=k > 0)
            u_prev = np.asarray(d.u, dtype=np.float64)
            x = cert.A @ x + cert.B @ d.u
        out.append({"x0": X0[r], "x": xs, "u": us})
    return out


def _time(cert: Any, dm: DeadmanCheck | None, trajs: list[dict[str, Any]]) -> tuple[np.ndarray, dict[str, int]]:
    lat: list[float] = []
    verdicts: dict[str, int] = {}
    rejected = unsafe = 0
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for tr in trajs:
            setup = _setup(cert, dm)
            sup, ps = setup.sup, None if setup.levels is None else setup.levels.per_step
            sup.deadman_defer = True  # as the guard: the fallback's count after the send
            sup.reset(tr["x0"])
            u_prev = None
            for k, (x, u) in enumerate(zip(tr["x"], tr["u"], strict=True)):
                t0 = time.perf_counter_ns()
                d = supervise(sup, x, u, None, u_prev, ps, level_u_prev=k > 0)
                lat.append((time.perf_counter_ns() - t0) / 1e3)
                sup.settle_deadman()
                u_prev = d.u
                verdicts[d.verdict] = verdicts.get(d.verdict, 0) + 1
            rejected += sup.deadman_rejected
            unsafe += sup.deadman_fallback_unsafe
    finally:
        if gc_was:
            gc.enable()
    verdicts["deadman_rejected"] = rejected
    verdicts["fallback_not_deadman_safe"] = unsafe
    return np.array(lat), verdicts


def _core(cert: Any, dm: DeadmanCheck | None) -> GuardCore:
    """The guard's core as the guard process builds it (guard.run.process): the Supervisor, the
    budget's levels, and on a lag certificate the tracker, the attitude source and the watch."""
    setup = _setup(cert, dm)
    setup.sup.deadman_defer = True
    core = GuardCore(setup.sup, levels=setup.levels, safe_H=cert.H)
    core.use_lag(cert)
    return core


def _time_core(cert: Any, dm: DeadmanCheck | None, trajs: list[dict[str, Any]]) -> tuple[np.ndarray, dict[str, int]]:
    """GuardCore.step per engaged step (lockstep: t = k dt, the telemetry's [p, v] of the recorded
    state and, on a lag certificate, the ATTITUDE of its instant): everything the guard decides
    between a state and its setpoint, the decision included."""
    lag = lag_of(cert)
    pv = [i for i in range(cert.n) if lag is None or i % 3 != 2]
    lat: list[float] = []
    verdicts: dict[str, int] = {}
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for tr in trajs:
            core = _core(cert, dm)
            core.to_mode(GuardMode.STREAMING, 0.0)
            core.engage(0.0, np.asarray(tr["x0"])[pv])
            for k, (x, u) in enumerate(zip(tr["x"], tr["u"], strict=True)):
                t = k * cert.dt
                att = None
                if lag is not None:
                    att = (t, *attitude_of_accel(float(x[2]), float(x[5])), 0.0)
                prop = Proposal(tuple(float(v) for v in u), "ok")
                xm = x[pv]
                t0 = time.perf_counter_ns()
                out = core.step(t, xm, prop, attitude=att)
                lat.append((time.perf_counter_ns() - t0) / 1e3)
                core.sup.settle_deadman()
                verdicts[out.decision.verdict] = verdicts.get(out.decision.verdict, 0) + 1
    finally:
        if gc_was:
            gc.enable()
    return np.array(lat), verdicts


def _time_margin(dm: DeadmanCheck, trajs: list[dict[str, Any]]) -> np.ndarray:
    lat: list[float] = []
    for tr in trajs:
        for x, u in zip(tr["x"], tr["u"], strict=True):
            xl, ul = x.tolist(), u.tolist()  # as the Supervisor passes them
            t0 = time.perf_counter_ns()
            dm.margin(xl, ul)
            lat.append((time.perf_counter_ns() - t0) / 1e3)
    return np.array(lat)


def bench_decision(certificates: tuple[str, ...] = DEFAULT_CERTIFICATES, steps_total: int = 12000,
                   seed: int = 0, loss_timeout: float = 0.3, rounds: int = 3) -> dict[str, Any]:
    """Per certificate: ``step_us`` (gated), ``ungated_step_us``, ``deadman_margin_us``, the verdict
    counts; and ``p99_ratio_to_reference`` (``p50_ratio_to_reference``): each gated step p99 (p50)
    over the first certificate's ungated step p99 (p50). ``rounds`` rounds alternated over the
    certificates, each percentile the lowest of the rounds."""
    steps = 600
    runs = max(1, -(-steps_total // steps))
    prep = []
    for name in certificates:
        cert = load_certificate(name)
        t0 = time.perf_counter()
        dm = _check_for(cert, loss_timeout, HoldModel(), DEADMAN_EPS)
        build_s = time.perf_counter() - t0
        trajs = _runs(cert, dm, runs, steps, seed)
        _time(cert, dm, trajs[:1])  # warm-up
        prep.append((name, cert, dm, trajs, build_s))
    best: dict[str, dict[str, Any]] = {}
    for _ in range(max(1, rounds)):
        for name, cert, dm, trajs, build_s in prep:
            gated, verdicts = _time(cert, dm, trajs)
            ungated, _ = _time(cert, None, trajs)
            marg = _time_margin(dm, trajs)
            core, core_verdicts = _time_core(cert, dm, trajs)
            res: dict[str, Any] = {"steps": int(gated.size), "step_us": _pcts(gated), "ungated_step_us": _pcts(ungated),
                                   "deadman_margin_us": _pcts(marg), "core_step_us": _pcts(core),
                                   "core_verdicts": core_verdicts, "verdicts": verdicts,
                                   "deadman": type(dm).__name__, "deadman_build_s": round(build_s, 3)}
            old = best.get(name)
            if old is not None:  # each percentile the lowest of the rounds (a shared machine's stalls)
                for key in ("step_us", "ungated_step_us", "deadman_margin_us", "core_step_us"):
                    res[key] = {k: min(v, old[key][k]) for k, v in res[key].items()}
            best[name] = res
    ref_name = certificates[0]
    ref = best[ref_name]["ungated_step_us"]["p99"]
    out: dict[str, Any] = {"loss_timeout": loss_timeout, "rounds": rounds, "reference": f"{ref_name} ungated step p99",
                           "certificates": best}
    try:
        import os

        out["load_average"] = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        out["load_average"] = None
    ref50 = best[ref_name]["ungated_step_us"]["p50"]
    core_ref = best[ref_name]["core_step_us"]["p99"]
    for name in certificates:
        best[name]["p99_ratio_to_reference"] = round(best[name]["step_us"]["p99"] / ref, 2)
        best[name]["p50_ratio_to_reference"] = round(best[name]["step_us"]["p50"] / ref50, 2)
        best[name]["core_p99_ratio_to_reference"] = round(best[name]["core_step_us"]["p99"] / core_ref, 2)
    return out


def print_decision(res: dict[str, Any]) -> None:
    print(f"decision step (Supervisor + dead-man gate, loss timeout {res['loss_timeout']:g} s; each figure the "
          f"lowest of {res['rounds']} rounds; load average {res['load_average']}), us p50 / p99 / max:")
    for name, r in res["certificates"].items():
        s, u, m = r["step_us"], r["ungated_step_us"], r["deadman_margin_us"]
        print(f"  {name:14s} gated {s['p50']:>8} {s['p99']:>8} {s['max']:>9}   ungated {u['p50']:>7} {u['p99']:>8}"
              f"   dead-man check {m['p50']:>8} {m['p99']:>8}   p99 / {res['reference']}: "
              f"{r['p99_ratio_to_reference']}x (p50: {r['p50_ratio_to_reference']}x)  ({r['steps']} steps, "
              f"{r['verdicts'].get('accepted', 0)} accepted, "
              f"{r['verdicts']['deadman_rejected']} dead-man rejected)")
        c = r["core_step_us"]
        print(f"  {'':14s} the guard's whole step (GuardCore.step) {c['p50']:>8} {c['p99']:>8} {c['max']:>9}   p99 / "
              f"{next(iter(res['certificates']))}'s: {r['core_p99_ratio_to_reference']}x")
