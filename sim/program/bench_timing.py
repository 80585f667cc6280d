"""``safesec bench --timing-bounds MS,...``: what a timing bound costs in acceptance (in process).

The real-time guard folds an application error |e| <= eps into its safety monitor
(:func:`guard.decide.step.supervise` with :class:`guard.decide.timing.TimingBound`): a proposal
whose worst case over e leaves the certified robust level is rejected. A larger eps tolerates a
worse machine or link (a bound from the link, PX4's controller period) and costs acceptance. This
flies the tracker from the campaign's secret starts on the certified model, through the guard's
own decision function and its default tightened levels (``--disturbance-bound auto``), once per eps,
on the same starts and seeds, and counts the verdicts. The flight is the model's (x(k+1) = A x + B
u): what changes between eps is only the decision.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from certificates import load_certificate
from guard.decide.robust import make_supervisor
from guard.decide.step import supervise
from guard.decide.timing import TimingBound

__all__ = ["timing_acceptance"]


def timing_acceptance(cert_name: str, eps_ms: list[float], runs: int, steps: int, seed: int) -> list[dict[str, Any]]:
    """Per eps (ms): accepted share of the AI's proposals, and the share rejected only by the timing
    bound (the nominal next state passed), over ``runs`` x ``steps`` tracker steps."""
    from sim.agents import make_agent
    from sim.program.scalar import secret_starts

    cert = load_certificate(cert_name)
    X0 = secret_starts(cert, runs, seed)
    seeds = [seed * 100_003 + r for r in range(runs)]
    out: list[dict[str, Any]] = []
    for eps in eps_ms:
        tb = None if eps <= 0.0 else TimingBound.for_certificate(cert.Q, cert.dt, eps / 1e3)
        agent = make_agent("tracker", input_box=(cert.input_box.lower, cert.input_box.upper))
        agent.reset_batch(X0, seeds)
        sups = [make_supervisor(cert, "paper", "auto", None).sup for _ in range(runs)]
        X = X0.copy()
        XH = np.array([s.reset(x) for s, x in zip(sups, X, strict=True)])
        U_prev: list[np.ndarray | None] = [None] * runs
        accepted = timing = 0
        for k in range(steps):
            U_ai = np.asarray(agent.act_batch(k, X, XH), dtype=np.float64)
            for r in range(runs):
                d = supervise(sups[r], X[r], U_ai[r], tb, U_prev[r])
                accepted += d.verdict == "accepted"
                timing += "timing bound" in d.reason
                U_prev[r] = np.asarray(d.u, dtype=np.float64)
                X[r] = cert.A @ X[r] + cert.B @ d.u
                XH[r] = sups[r].xhat
        n = runs * steps
        out.append({"eps_ms": eps, "steps": n, "accepted_pct": round(100.0 * accepted / n, 2),
                    "rejected_by_timing_pct": round(100.0 * timing / n, 2)})  # fmt: skip
    return out


def _wake_probe(cpu: int, seconds: float, period: float, conn: Any) -> None:
    """In a process of its own: pinned to ``cpu``, SCHED_FIFO 50 where permitted, sleep ``period``
    again and again; send back how late each wake-up was (s)."""
    import os
    import time

    fifo = True
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (OSError, AttributeError):
        fifo = False
    late: list[float] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        due = time.monotonic() + period
        time.sleep(period)
        late.append(time.monotonic() - due)
    conn.send((fifo, late))
    conn.close()


def wake_lateness(seconds: float, period: float = 0.1, keep_awake: str = "off") -> list[dict[str, Any]]:
    """How late a sleeping SCHED_FIFO process wakes, per CPU (what a send worker does before it
    spins): p50 / p99 / p99.9 / max in us and the count over 1 ms. On a VM an idle vCPU halts and
    wakes late; a busy one (``--load``) wakes on time. ``keep_awake`` is the guard's
    ``--keep-awake`` mode held while measuring (:class:`guard.vehicle.awake.KeepAwake`)."""
    import multiprocessing as mp
    import os

    from guard.vehicle.awake import KeepAwake

    getaff = getattr(os, "sched_getaffinity", None)
    cpus = sorted(getaff(0)) if getaff is not None else [0]
    ctx = mp.get_context("fork")
    procs, pipes, got = [], [], []
    with KeepAwake(keep_awake, cpus):
        for cpu in cpus:
            a, b = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_wake_probe, args=(cpu, seconds, period, b))
            p.start()
            procs.append(p)
            pipes.append(a)
        for p, a in zip(procs, pipes, strict=True):
            got.append(a.recv())
            p.join()
    out = []
    for cpu, (fifo, late) in zip(cpus, got, strict=True):
        v = np.sort(np.asarray(late)) * 1e6
        q = np.percentile(v, [50, 99, 99.9, 100])
        out.append({"cpu": cpu, "fifo": fifo, "keep_awake": keep_awake, "wakeups": int(v.size),
                    "late_us": [round(float(x)) for x in q],
                    "over_1ms": int(np.sum(v > 1000.0))})  # fmt: skip
    return out
