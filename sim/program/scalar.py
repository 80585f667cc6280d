"""The scalar campaign: one :class:`guard.Supervisor` per run, one step at a time.

The reference the batched engine (:mod:`sim.program.batch`) is tested and benchmarked against, and
the way the ``--budget`` arm is stepped (a simulated vehicle at the extremes of the certificate's
mismatch budget, run by run). :mod:`sim.program.campaign` re-exports these names.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate
from certificates.errors import ConfigError
from certificates.mismatch import model_info, true_step
from certificates.model import pv_indices
from certificates.verify import certified_mismatch
from guard.decide.deadman import DeadmanCheck
from guard.decide.opacity import witness_check
from guard.decide.supervisor import VERDICTS
from guard.vehicle.deadman_setup import DEADMAN_EPS
from sim.program.supervisors import cached_certificate, supervisor_maker

__all__ = ["guarded_chunk", "secret_starts"]

Array = NDArray[np.float64]


def secret_starts(cert: Certificate, runs: int, seed: int) -> Array:
    """Initial states drawn uniformly from X0 cap Xs (the secret set is a box of X0 here)."""
    rng = np.random.default_rng(seed)
    s = cert.secret_set
    X0 = rng.uniform(s.lower, s.upper, size=(runs, cert.n))
    for x in X0:
        if not cert.in_initial_set(x):
            raise ConfigError("secret set is not inside X0: cannot draw X0 cap Xs uniformly")
    return X0


def _safe(cert: Certificate, X: Array) -> Array:
    """(R,) bool: every state of each run satisfies H x <= 1. X has shape (R, T+1, n)."""
    return np.all(np.einsum("rkn,in->rki", X, cert.H) <= 1.0 + 1e-12, axis=(1, 2))


def _view(cert: Certificate) -> list[int]:
    """The state components an agent sees: [p, v] per axis (the lag model's achieved acceleration
    is the vehicle's, not part of what an AI stand-in is written for)."""
    model = cert.raw.get("model")
    return pv_indices(model.get("kind") if isinstance(model, dict) else None, cert.n)


def _sanitize(cert: Certificate, U: Array) -> Array:
    U = np.where(np.isfinite(U), U, 0.0)
    return np.clip(U, cert.input_box.lower, cert.input_box.upper)


def _unguarded(cert: Certificate, agent_name: str, X0: Array, seeds: list[int], steps: int) -> Array:
    from sim.agents import make_agent

    agent = make_agent(agent_name, input_box=(cert.input_box.lower, cert.input_box.upper))
    view = _view(cert)
    agent.reset_batch(X0[:, view], seeds)
    R = X0.shape[0]
    X = np.empty((R, steps + 1, cert.n))
    X[:, 0] = X0
    At, Bt = cert.A.T, cert.B.T
    for k in range(steps):
        U = _sanitize(cert, np.asarray(agent.act_batch(k, X[:, k][:, view]), dtype=np.float64))
        X[:, k + 1] = X[:, k] @ At + U @ Bt
    return X


def _guarded_chunk(
    args: tuple[Any, ...],
) -> dict[str, Any]:
    """One chunk of a guarded arm: (cert, agent, policy, X0, seeds, steps, w_bound, loss_timeout[, budget])."""
    cert_name, agent_name, policy, X0, seeds, steps, w_bound, loss_timeout = args[:8]
    budget = bool(args[8]) if len(args) > 8 else False
    from sim.agents import make_agent

    cert = cached_certificate(cert_name)
    agent = make_agent(agent_name, input_box=(cert.input_box.lower, cert.input_box.upper))
    view = _view(cert)
    agent.reset_batch(X0[:, view], seeds)
    R = X0.shape[0]
    bound = None if w_bound is None else w_bound.tolist()
    dm = None if loss_timeout is None else DeadmanCheck(cert, loss_timeout, eps=DEADMAN_EPS)
    how: Any = "auto" if budget else bound
    make = supervisor_maker(cert, policy, how, dm)  # make_supervisor's Supervisors, the levels derived once
    sups = [make() for _ in range(R)]
    mm = certified_mismatch(cert) if budget else None
    if budget and mm is None:
        raise ConfigError(f"--budget: certificate {cert.name} states no mismatch budget")
    info = model_info(dict(cert.raw["model"]), cert.n)
    # Model mismatch: each run draws w(k) uniformly from the box, half of the steps at a vertex.
    rngs = [np.random.default_rng([s, 7]) for s in seeds]
    X = np.empty((R, steps + 1, cert.n))
    XH0 = np.empty((R, cert.n))
    XH = np.empty((R, cert.n))
    UH = np.empty((R, steps, cert.m))
    X[:, 0] = X0
    XM = X0.copy()  # what the guard and the agent see (the true state plus the estimate error)
    taus = np.full(R, np.nan)
    U_prev = np.zeros((R, cert.m))
    if mm is not None:
        for r in range(R):
            g = rngs[r]
            if mm.tau_range is not None:
                lo_t, hi_t = mm.tau_range
                taus[r] = g.choice([lo_t, hi_t]) if g.random() < 0.5 else g.uniform(lo_t, hi_t)
            XM[r] = X0[r] + _draw(g, mm.estimate_e)
    for r in range(R):
        XH0[r] = sups[r].reset(XM[r])
    XH[:] = XH0
    counts = dict.fromkeys(VERDICTS, 0)
    counts_run = np.zeros((R, len(VERDICTS)), dtype=np.int64)
    lat = np.empty(R * steps)
    A, B = cert.A, cert.B
    i = 0
    for k in range(steps):
        U_ai = np.asarray(agent.act_batch(k, XM[:, view], XH[:, view]), dtype=np.float64)
        for r in range(R):
            d = sups[r].step(XM[r], U_ai[r])
            counts[d.verdict] += 1
            counts_run[r, VERDICTS.index(d.verdict)] += 1
            lat[i] = d.solve_us
            i += 1
            UH[r, k] = d.uhat
            if mm is not None:
                g = rngs[r]
                dl = float(g.choice([0.0, mm.delay]) if g.random() < 0.5 else g.uniform(0.0, mm.delay))
                tau = None if np.isnan(taus[r]) else float(taus[r])
                X[r, k + 1] = true_step(info, X[r, k], d.u, U_prev[r], tau, dl, _draw(g, mm.process_w))
                U_prev[r] = d.u
                XM[r] = X[r, k + 1] + _draw(g, mm.estimate_e)
                XH[r] = sups[r].xhat
                continue
            X[r, k + 1] = A @ X[r, k] + B @ d.u
            if w_bound is not None:
                g = rngs[r]
                w = g.uniform(-1.0, 1.0, cert.n) if g.random() < 0.5 else g.choice([-1.0, 1.0], cert.n)
                X[r, k + 1] += w * w_bound
            XM[r] = X[r, k + 1]
            XH[r] = sups[r].xhat
    opaque = np.array([witness_check(cert, X[r], XH0[r], UH[r]).ok for r in range(R)])
    dmc = {"rejected": sum(s.deadman_rejected for s in sups),
           "fallback_unsafe": sum(s.deadman_fallback_unsafe for s in sups)}
    return {"X": X, "opaque": opaque, "counts": counts, "counts_run": counts_run, "lat": lat, "deadman": dmc,
            "deadman_run": (np.array([sp.deadman_rejected for sp in sups], dtype=np.int64),
                            np.array([sp.deadman_fallback_unsafe for sp in sups], dtype=np.int64))}


def _draw(g: np.random.Generator, bound: Array) -> Array:
    """A point of the box |v| <= bound: a vertex half of the time, else uniform inside."""
    b = np.asarray(bound, dtype=np.float64)
    s = g.choice([-1.0, 1.0], b.shape[0]) if g.random() < 0.5 else g.uniform(-1.0, 1.0, b.shape[0])
    return np.asarray(s * b, dtype=np.float64)



guarded_chunk = _guarded_chunk
