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
