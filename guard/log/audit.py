"""``safesec audit LOG [TRUTH]``.

Safety: every recorded state (the guard's ``x`` and, when present, the simulator's ground truth
``/sim/truth``) satisfies H x <= 1. Opacity of a guarded flight: the witness check
(:func:`guard.decide.opacity.witness_check`) on the recorded x, x_hat(0) and u_hat. A flight without
the guard (truth only): the Theorem 3.6 revelation test on the truth sampled at the control
period (for the double integrator with |u| bounded the reachable positions and velocities at
sample times are the same whether the input switches at sample times or anywhere in between,
so the test stays sound for a real-time flight). Exit 1 if safety or opacity fails.

Coverage on the truth (a certificate with a mismatch budget, a guard log with the simulator's truth):
at every step the guard called covered, the state it measured (a_hat included on a lag model) is
compared with the truth of the same instant against the budget's estimate_e, per state. A covered
step beyond it is a claim whose premise did not hold: reported with the state and the error, and
exit 1 (``budget_on_truth``).

Dimensions: both commands work for the certificate the log carries (``/guard/config``) or is
given (``--certificate``): planar (n = 4, m = 2) or three axes (n = 6, m = 3). The guard's
``/guard/step`` records carry n-long states and m-long inputs. ``/sim/truth`` records carry the
horizontal state and the altitude; for a three-axis certificate the truth state is
[p_n, v_n, p_e, v_e, p_d, v_d] with p_d = z_NED - z_ref = reference altitude - altitude and
v_d = -vertical_speed (:func:`guard.decide.opacity.ned_state`), the reference altitude taken from the
log's ``/guard/config`` (``reference_altitude_m``), else ``--reference-altitude``, else
:data:`guard.decide.opacity.DEFAULT_REFERENCE_ALTITUDE_M`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate
from certificates.errors import LogError
from certificates.verify import certified_mismatch
from guard.decide.axes import DEFAULT_REFERENCE_ALTITUDE_M
from guard.decide.opacity import RevelationAudit, is_lag, ned_state, reference_altitude, witness_check
from guard.log.flight import FlightLog, check_chain, finite_vector

__all__ = ["audit_log", "log_reference_altitude"]

Array = NDArray[np.float64]


def _truth_state(m: Mapping[str, Any], cert: Certificate, ref_alt: float) -> Array:
    """The certificate's state of one ``/sim/truth`` record (NaNs where it has none): ``x`` for a
    planar certificate; for three axes ``x``'s horizontal part with p_d, v_d from ``altitude`` and
    ``vertical_speed`` (:func:`guard.decide.opacity.ned_state`). A three-axis sim's ``x`` (6 numbers) read
    with a planar certificate is its horizontal part."""
    n = cert.n
    if is_lag(cert):  # [p, v, a] per axis: p, v from x, a from accel (accel_z), p_d from the altitude
        try:
            x = [float(v) for v in m.get("x", [])]
            horizontal = [x[0], x[1], x[3], x[4]] if len(x) in (6, 9) else x[:4]
            acc = [float(v) for v in m["accel"]] + ([float(m.get("accel_z", 0.0))] if cert.m == 3 else [])
            return ned_state(cert, horizontal, -float(m["altitude"]), -float(m["vertical_speed"]), ref_alt, acc)
        except (KeyError, TypeError, ValueError, IndexError):
            return np.full(n, np.nan)
    if n == 4:
        xs = m.get("x")
        try:
            if isinstance(xs, list) and len(xs) in (4, 6):
                return np.asarray(xs[:4], dtype=float)
        except (TypeError, ValueError):
            pass
        return np.full(n, np.nan)
    try:
        return ned_state(cert, m.get("x", [])[:4], -float(m["altitude"]), -float(m["vertical_speed"]), ref_alt)
    except (KeyError, TypeError, ValueError):
        return np.full(n, np.nan)


def _truth_states(truth: list[dict[str, Any]], cert: Certificate, ref_alt: float) -> Array:
    return np.array([_truth_state(m, cert, ref_alt) for m in truth]).reshape(-1, cert.n)


def _truth_samples(truth: list[dict[str, Any]], dt: float, n: int, states: Array | None = None) -> Array:
    """Truth states at t0 + k dt (nearest physics sample), in time order, from the engagement on
    (before it the vehicle sits disarmed or holds: the flight, and k = 0, start there).

    k = 0 is the state at the switch to armed OFFBOARD: the record just before the first armed
    OFFBOARD one. The sim records after each physics step and switches mode or arms between steps,
    at the time of the previous record, so that record is the state the vehicle engaged in (the
    guard's x0 with ``--arm``; what an eavesdropper sees last before the announcement,
    :mod:`sim.program.intruder`)."""
    start = next((i for i, m in enumerate(truth) if m.get("armed") and m.get("mode") == "OFFBOARD"), 0)
    start = max(start - 1, 0)
    truth = truth[start:]
    ts = np.array([float(m.get("t", np.nan)) for m in truth])
    if states is None:
        xs = np.array([np.asarray(m.get("x", [np.nan] * n), dtype=float) for m in truth])
    else:
        xs = states[start:]
    ok = np.isfinite(ts) & np.all(np.isfinite(xs), axis=1)
    ts, xs = ts[ok], xs[ok]
    if ts.size == 0:
        return np.empty((0, n))
    order = np.argsort(ts, kind="stable")
    ts, xs = ts[order], xs[order]
    grid = np.arange(ts[0], ts[-1] + 1e-9, dt)
    idx = np.clip(np.searchsorted(ts, grid), 0, ts.size - 1)
    prev = np.clip(idx - 1, 0, ts.size - 1)
    pick = np.where(np.abs(ts[prev] - grid) < np.abs(ts[idx] - grid), prev, idx)
    return xs[pick]


#: Room for the telemetry's float32 fields over the stated estimate error (the sim draws within the
#: bound less 1e-4 of it, so a reading within the bound reaches the guard within it).
_E_REL, _E_ABS = 1e-6, 1e-9


def _budget_on_truth(cert: Certificate, steps: list[dict[str, Any]], truth: list[dict[str, Any]],
                     states: Array) -> dict[str, Any] | None:
    """The estimate error the certificate's budget states, checked on the truth at every covered step:
    |x_measured(k) - x_true(t_k)| <= estimate_e per state (x_measured: the certificate state the guard
    measured at the telemetry's stamp t_k, a_hat included on a lag model; x_true: the truth record of
    that instant). A covered step beyond it is a coverage claim whose premise did not hold. None
    without a budget, or when no covered step has a truth record of its instant."""
    mm = certified_mismatch(cert)
    if mm is None:
        return None
    e = np.asarray(mm.estimate_e, dtype=np.float64)
    by_ms: dict[int, int] = {}
    for i, m in enumerate(truth):
        t = m.get("t")
        if isinstance(t, int | float) and math.isfinite(t):
            by_ms.setdefault(round(float(t) * 1000.0), i)
    checked, beyond, worst = 0, [], np.zeros(cert.n)
    for r in steps:
        if not r.get("covered", True) or not isinstance(r.get("t"), int | float):
            continue
        xm = finite_vector(r.get("x_measured"), cert.n)
        at = by_ms.get(round(float(r["t"]) * 1000.0))
        if xm is None or at is None or abs(float(truth[at]["t"]) - float(r["t"])) > 1e-6:
            continue
        xt = states[at]
        if not np.all(np.isfinite(xt)):
            continue
        checked += 1
        err = np.abs(np.asarray(xm, dtype=np.float64) - xt)
        ratio = np.divide(err, e, out=np.where(err > 0, np.inf, 0.0), where=e > 0)
        worst = np.maximum(worst, ratio)
        over = np.nonzero(err > e * (1.0 + _E_REL) + _E_ABS)[0]
        if over.size:
            j = int(over[np.argmax(ratio[over])])
            beyond.append({"k": int(r.get("k", -1)), "state": j, "error": float(err[j]), "bound": float(e[j])})
    if checked == 0:
        return None
    per = 3 if is_lag(cert) else 2
    names = [f"{k}_{'ned'[i]}" for i in range(cert.n // per) for k in "pva"[:per]]
    return {"checked": checked, "beyond": len(beyond), "first": beyond[:5], "states": names,
            "max_ratio": [round(float(v), 4) for v in worst], "estimate_e": e.tolist()}


def _witness_runs(cert: Certificate, steps: list[dict[str, Any]]) -> tuple[bool, str, float, int]:
    """The opacity witness check (:func:`guard.decide.opacity.witness_check`) on each run of consecutive
    steps; ``(ok, reason, max ||h(x) - h(x_hat)||, runs)``.

    A complete log is one run from k = 0, checked in full (x_hat(0) in X0 \\ Xs, u_hat in U, and
    ||C (x(k) - x_hat(k))|| <= delta along x_hat(k+1) = A x_hat(k) + B u_hat(k), Eq. (8)). Steps lost
    with a damaged part of a log split it into runs; a run after a gap restarts from its recorded
    x_hat (the witness state at its first step), which only the run from k = 0 can check against X0.
    """
    runs: list[list[dict[str, Any]]] = []
    for r in steps:
        if not runs or int(r.get("k", -1)) != int(runs[-1][-1].get("k", -2)) + 1:
            runs.append([])
        runs[-1].append(r)
    dmax = 0.0
    for i, run in enumerate(runs):
        X = np.array([np.asarray(r.get("x"), dtype=float) for r in run])
        xh0 = np.asarray(run[0].get("xhat"), dtype=float)
        UH = np.array([np.asarray(r.get("uhat"), dtype=float) for r in run[:-1]]).reshape(-1, cert.m)
        k0 = int(run[0].get("k", 0))
        res = witness_check(cert, X, xh0, UH, from_start=i == 0 and k0 == 0)
        dmax = max(dmax, res.max_output_distance)
        if not res.ok:
            at = f" (run from k = {k0})" if len(runs) > 1 else ""
            return False, res.reason + at, dmax, len(runs)
    return True, "", dmax, len(runs)


def log_reference_altitude(log: FlightLog, given: float | None = None) -> float:
    """The reference altitude a three-axis certificate's p_d is measured from: the log's
    ``/guard/config`` ``reference_altitude_m``, else ``given`` (``--reference-altitude``), else
    :data:`DEFAULT_REFERENCE_ALTITUDE_M`. LogError if the log's is malformed or ``given``
    contradicts it."""
    try:
        logged = reference_altitude(log.config)
    except ValueError as err:
        raise LogError(f"{log.path}: /guard/config {err}") from err
    if given is not None and not math.isfinite(given):
        raise LogError(f"--reference-altitude {given}: not a finite number")
    if logged is not None and given is not None and not math.isclose(logged, given, abs_tol=1e-9):
        raise LogError(f"--reference-altitude {given:g} differs from the log's reference_altitude_m {logged:g}")
    if logged is not None:
        return logged
    return DEFAULT_REFERENCE_ALTITUDE_M if given is None else float(given)


def audit_log(
    log: FlightLog,
    certificate: str | None = None,
    hmac_key: bytes | None = None,
    reference_alt: float | None = None,
) -> dict[str, Any]:
    """Safety, opacity, completeness (``integrity``) and the record chain (``chain``) of a flight.

    ``hmac_key``: mavlink.key (32 bytes) to check the chain's HMACs (:func:`check_chain`).
    ``reference_alt``: for a three-axis certificate, the reference altitude of the truth log's p_d
    when the log does not state it (:func:`log_reference_altitude`).
    """
    cert = log.certificate(certificate)
    out: dict[str, Any] = {"certificate_sha256": cert.sha256, "guarded": bool(log.steps)}
    ref_alt = log_reference_altitude(log, reference_alt)
    if log.truth and cert.n not in (4, 6) and not (is_lag(cert) and cert.n in (6, 9)):
        raise LogError(f"{log.path}: /sim/truth records carry a planar or three-axis state; certificate "
                       f"{cert.name} has n = {cert.n}")
    if cert.m == 3:
        out["dimensions"] = {"n": cert.n, "m": cert.m, "reference_altitude_m": ref_alt}
    XT_all = _truth_states(log.truth, cert, ref_alt) if log.truth else None
    out["integrity"] = log.integrity()
    out["chain"] = check_chain(log, hmac_key)
    # Safety on everything we have.
    H = cert.H
    for r in log.steps:
        if finite_vector(r.get("x"), cert.n) is None:
            raise LogError(f"{log.path}: step k = {r.get('k')} has no valid {cert.n}-long state x "
                           f"(certificate {cert.name}, n = {cert.n})")
    if log.steps:
        X = np.array([np.asarray(r.get("x"), dtype=float) for r in log.steps])
        viol = np.nonzero(np.any(X @ H.T > 1.0 + 1e-12, axis=1))[0]
        out["guard_states"] = int(X.shape[0])
        out["guard_safe"] = bool(viol.size == 0)
        if viol.size:
            out["guard_first_violation_k"] = int(log.steps[int(viol[0])].get("k", viol[0]))
        out["accepted_pct"] = round(
            100.0 * float(np.mean([r.get("verdict") == "accepted" for r in log.steps])), 2
        )
        out["guarantee_claimed"] = all(bool(r.get("guarantee", True)) for r in log.steps)
        # Coverage per step (a log from before coverage: a step is covered while the guarantee held).
        uncovered = [
            {"k": int(r.get("k", i)), "reason": str(r.get("uncovered") or "not_covered")}
            for i, r in enumerate(log.steps)
            if not bool(r.get("covered", r.get("guarantee", True)))
        ]
        out["steps"] = len(log.steps)
        out["covered_steps"] = len(log.steps) - len(uncovered)
        out["uncovered"] = uncovered
        # which source decided each step's application timing (real time; absent in lockstep logs)
        sources: dict[str, int] = {}
        for r in log.steps:
            src = r.get("timing_source")
            if src is not None:
                sources[str(src)] = sources.get(str(src), 0) + 1
        out["timing_sources"] = sources
        void = [e for e in log.events if any(w in str(e.get("text", "")) for w in ("not covered", "guarantee void"))]
        if void:
            out["guarantee_void_reason"] = str(void[0].get("text"))
            out["guarantee_void_t"] = void[0].get("t")
        holds = [e for e in log.events if "commanding Hold" in str(e.get("text", ""))]
        out["hold_commanded"] = str(holds[0].get("text")) if holds else None
    if log.truth:
        XT = XT_all if XT_all is not None else np.array([np.asarray(m.get("x"), dtype=float) for m in log.truth])
        margin = np.max(XT @ H.T, axis=1)
        out["truth_samples"] = int(XT.shape[0])
        out["truth_safe"] = bool(np.all(margin <= 1.0 + 1e-12))
        out["truth_max_Hx"] = round(float(np.max(margin)), 6)
        if log.steps:
            budget = _budget_on_truth(cert, log.steps, log.truth, XT)
            if budget is not None:
                out["budget_on_truth"] = budget
    safe_keys = [k for k in ("guard_safe", "truth_safe") if k in out]
    out["safe"] = all(out[k] for k in safe_keys) if safe_keys else None
    # Opacity.
    if log.steps:
        X = np.array([np.asarray(r.get("x"), dtype=float) for r in log.steps])
        secret = bool(cert.secret_set.contains(X[0], 1e-6))
        out["secret_start"] = secret
        ok, reason, wmax, runs = _witness_runs(cert, log.steps)
        out["witness_ok"] = ok
        out["witness_reason"] = reason
        out["max_output_distance"] = round(wmax, 6)
        out["witness_runs"] = runs
        out["opaque"] = ok
    elif log.truth:
        Xs = _truth_samples(log.truth, cert.dt, cert.n, XT_all)
        audit = RevelationAudit(cert, max(1, Xs.shape[0] - 1))
        revealed, first, dmax = audit.audit(Xs)
        out["secret_start"] = bool(cert.secret_set.contains(Xs[0], 1e-6)) if Xs.size else None
        out["revealed"] = bool(revealed[0])
        out["first_reveal_k"] = int(first[0]) if revealed[0] else None
        out["max_distance_to_reachable"] = round(float(dmax[0]), 4)
        out["opaque"] = not bool(revealed[0])
    else:
        raise LogError(f"{log.path}: neither /guard/step nor /sim/truth records")
    return out
