"""Acceptance cost of the dead-man check on the Table I campaign (read-only use of sim.program.campaign).

Each guarded step first asks :class:`guard.deadman.DeadmanCheck` whether a valid u_ai (finite, in U;
invalid ones go to the Supervisor, which rejects them) is dead-man safe at x(k); if not, the
Supervisor is given no proposal (so it applies the certified fallback and advances
the witness exactly as on any rejection). States where the fallback itself is not dead-man safe are
counted. Run::

    PYTHONPATH=$PWD python -m sim.program.deadman_campaign [runs] [steps] [loss_timeout ...]
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from certificates import load_certificate
from guard.deadman import DeadmanCheck
from guard.opacity import witness_check
from guard.supervisor import VERDICTS, Supervisor
from sim.program.campaign import _safe, secret_starts

__all__ = ["run_deadman_arm"]


def run_deadman_arm(loss_timeout: float | None, runs: int = 300, steps: int = 600,
                    seed: int = 0, agent_name: str = "tracker") -> dict[str, Any]:
    """The guarded arm of ``safesec campaign`` (paper witness), optionally with the dead-man gate."""
    from sim.agents import make_agent

    cert = load_certificate("quadrotor_2d")
    X0 = secret_starts(cert, runs, seed)
    seeds = [int(s) for s in np.random.default_rng([seed, 1]).integers(0, 2**31 - 1, size=runs)]
    agent = make_agent(agent_name)
    agent.reset_batch(X0, seeds)
    dm = DeadmanCheck(cert, loss_timeout) if loss_timeout is not None else None
    sups = [Supervisor(cert, "paper") for _ in range(runs)]
    X = np.empty((runs, steps + 1, cert.n))
    X[:, 0] = X0
    XH0 = np.array([s.reset(x) for s, x in zip(sups, X0, strict=True)])
    XH = XH0.copy()
    UH = np.empty((runs, steps, cert.m))
    counts = dict.fromkeys(VERDICTS, 0)
    deadman_rejected = fallback_not_deadman = accepted_unsafe = 0
    A, B = cert.A, cert.B
    for k in range(steps):
        U_ai = np.asarray(agent.act_batch(k, X[:, k], XH), dtype=np.float64)
        for r in range(runs):
            x = X[r, k]
            proposal: Any = U_ai[r]
            valid = cert.input_box.contains(U_ai[r])  # False for NaN too
            if dm is not None and valid and not dm.safe(x.tolist(), U_ai[r].tolist()):
                deadman_rejected += 1
                proposal = None
            d = sups[r].step(x, proposal)
            counts[d.verdict] += 1
            if dm is not None and not d.accepted and not dm.safe(x.tolist(), d.u.tolist()):
                fallback_not_deadman += 1
            if dm is not None and d.accepted and not dm.safe(x.tolist(), d.u.tolist()):
                accepted_unsafe += 1  # cannot happen: the gate ran first
            UH[r, k] = d.uhat
            X[r, k + 1] = A @ x + B @ d.u
            XH[r] = sups[r].xhat
    total = runs * steps
    opaque = np.array([witness_check(cert, X[r], XH0[r], UH[r]).ok for r in range(runs)])
    return {
        "loss_timeout": loss_timeout,
        "safe_pct": round(100.0 * float(np.mean(_safe(cert, X))), 2),
        "opaque_pct": round(100.0 * float(np.mean(opaque)), 2),
        "accepted_pct": round(100.0 * counts["accepted"] / total, 2),
        "deadman_rejected_pct": round(100.0 * deadman_rejected / total, 2),
        "fallback_not_deadman_safe": fallback_not_deadman,
        "accepted_not_deadman_safe": accepted_unsafe,
        "counts": counts,
    }


def main(argv: list[str]) -> int:
    runs = int(argv[0]) if argv else 300
    steps = int(argv[1]) if len(argv) > 1 else 600
    timeouts: list[float | None] = [float(a) for a in argv[2:]] or [None, 0.3, 1.0]
    for t in timeouts:
        print(run_deadman_arm(t, runs, steps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
