"""``safesec replay LOG``: re-runs :class:`guard.Supervisor` (same certificate, witness policy and
check levels, from the log's ``/guard/config``) over the recorded ``x`` and ``u_ai`` of every ``/guard/step`` and
reports each step whose verdict, input ``u`` or witness input ``uhat`` differs. Exit 1 on any
difference. A truncated log (guard killed) replays up to its last intact step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate
from certificates.errors import ConfigError, LogError
from guard.decide.robust import PER_STEP_CHECKS, make_supervisor
from guard.decide.step import supervise
from guard.decide.timing import TimingBound
from guard.log.flight import FlightLog, finite_vector
from guard.vehicle.deadman_setup import deadman_from_info

__all__ = ["replay_log"]

Array = NDArray[np.float64]


def _timing_bound(opts: Mapping[str, Any], cert: Certificate) -> TimingBound | None:
    """The guard's application-timing bound from its logged options (None: lockstep, no apply
    offset, or none), as guard.run.cli.timing_bound built it."""
    try:
        eps_ms = float(opts.get("timing_bound_ms") or 0.0)
        on = not opts.get("lockstep") and float(opts.get("apply_offset_ms") or 0.0) > 0.0
    except (TypeError, ValueError):
        return None
    if not on or eps_ms <= 0.0:
        return None
    try:
        model = cert.raw.get("model")
        if isinstance(model, dict) and model.get("kind") == "lag_double_integrator":
            return TimingBound.for_lag(cert.Q, cert.dt, eps_ms / 1e3, float(model["tau"]))
        return TimingBound.for_certificate(cert.Q, cert.dt, eps_ms / 1e3)
    except ValueError:
        return None


def _per_step(sup_info: Mapping[str, Any]) -> bool | str:
    """The guard's per-step safety check from its logged supervisor record: the vertex check where
    it says so (with the delay term's sign: "signed"), else the level of a log recorded before it
    ("per_step": true), else none."""
    if not sup_info.get("per_step"):
        return False
    check = sup_info.get("per_step_check", "box")
    if check not in PER_STEP_CHECKS:
        raise ValueError(f"unknown per-step check {check!r}")
    return str(check)


def replay_log(log: FlightLog, *, atol: float = 1e-9, per_step_check: str | None = None) -> dict[str, Any]:
    """Re-run the Supervisor over the log; returns counts and the differing steps.

    ``per_step_check`` ("box", "vertex" or "signed"; None: the logged one): a what-if, the recorded states and
    proposals decided with that per-step safety check instead (the flight itself would have gone
    elsewhere; the differences are then what the other check decides on the same steps)."""
    cert = log.certificate()
    if not log.steps:
        raise LogError(f"{log.path}: no /guard/step records to replay")
    cfg = log.config or {}
    opts = cfg.get("options", {}) or {}
    sup_info = cfg.get("supervisor", {}) or {}
    policy = str(opts.get("witness_policy", "paper"))
    try:
        dm = deadman_from_info(cert, sup_info.get("deadman"))
        # a certificate's mismatch budget sized the levels ("auto"): rebuilt from the certificate
        bound = "auto" if sup_info.get("mismatch") is not None else sup_info.get("disturbance_bound")
        check = _per_step(sup_info)
        if per_step_check is not None:
            if not check:
                raise ValueError(f"the log's guard had no per-step check to replace with {per_step_check!r}")
            check = per_step_check
        setup = make_supervisor(cert, policy, bound, dm, per_step=check)  # type: ignore[arg-type]
        sup = setup.sup
        per_step = None if setup.levels is None else setup.levels.per_step
    except (ConfigError, ValueError, KeyError, TypeError) as err:
        raise LogError(f"{log.path}: the logged supervisor options cannot be rebuilt: {err}") from err
    for name, built in (("c1_check", sup.c1_check), ("c2_check", sup.c2_check)):
        logged = sup_info.get(name)
        if per_step_check is not None and name == "c1_check":
            continue  # the what-if's Supervisor level is the other check's
        if logged is not None and not math.isclose(float(logged), built, rel_tol=1e-12, abs_tol=0.0):
            raise LogError(f"{log.path}: logged {name} {logged} differs from the rebuilt level {built}")
    first = log.steps[0]
    x0 = finite_vector(first.get("x"), cert.n)
    if x0 is None:
        raise LogError(f"{log.path}: step {first.get('k')} has no valid state")
    sup.reset(x0)
    diffs: list[dict[str, Any]] = []
    stopped: str | None = None
    prev_k = int(first.get("k", 0)) - 1
    replayed = 0
    accepted = {"log": 0, "replay": 0}
    timing = _timing_bound(opts, cert)
    u_prev: np.ndarray | None = None  # u(k-1) (unknown before step 0: the check starts at step 1)
    for rec in log.steps:
        k = int(rec.get("k", -1))
        if k != prev_k + 1:
            if not log.complete:  # records lost with the damaged or missing part of the file
                stopped = f"stopped at the gap after k = {prev_k} (lost with the damaged part of the log)"
                break
            diffs.append({"k": k, "what": f"gap in the log (previous k = {prev_k})"})
            break
        prev_k = k
        x = finite_vector(rec.get("x"), cert.n)
        if x is None:
            diffs.append({"k": k, "what": "invalid state in the log"})
            break
        xh = finite_vector(rec.get("xhat"), cert.n)
        if xh is not None and not np.allclose(xh, sup.xhat, atol=atol, rtol=1e-9):
            diffs.append(
                {
                    "k": k,
                    "what": "xhat differs",
                    "log": rec.get("xhat"),
                    "replay": sup.xhat.tolist(),
                }
            )
        try:
            d = supervise(sup, x, rec.get("u_ai"), timing, u_prev, per_step)
        except ValueError as err:  # e.g. a timing bound built for another state dimension
            raise LogError(f"{log.path}: step k = {k} cannot be replayed (n = {cert.n}, timing bound "
                           f"{'on' if timing is not None else 'off'}): {err}") from err
        u_prev = np.asarray(d.u, dtype=np.float64)
        replayed += 1
        accepted["log"] += rec.get("verdict") == "accepted"
        accepted["replay"] += d.verdict == "accepted"
        what = []
        logged = rec.get("verdict")
        # not_covered: the guard gave the Supervisor no proposal (the step was not covered), so the
        # Supervisor's verdict for it is no_proposal (guard.decide.step.GUARD_VERDICTS)
        expected = "no_proposal" if logged == "not_covered" and rec.get("uncovered") else logged
        if d.verdict != expected:
            what.append(f"verdict {logged} -> {d.verdict}")
        u_log = finite_vector(rec.get("u"), cert.m)
        if u_log is None or not np.allclose(u_log, d.u, atol=atol, rtol=1e-9):
            what.append("u differs")
        uh_log = finite_vector(rec.get("uhat"), cert.m)
        if uh_log is None or not np.allclose(uh_log, d.uhat, atol=atol, rtol=1e-9):
            what.append("uhat differs")
        if what:
            diffs.append({"k": k, "what": "; ".join(what), "replay_verdict": d.verdict})
    return {
        "steps": len(log.steps),
        "replayed": replayed,
        "differences": diffs,
        "accepted": accepted,
        "per_step_check": per_step_check,
        "stopped": stopped,
        "witness_policy": policy,
        "certificate_sha256": cert.sha256,
    }
