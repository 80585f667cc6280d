"""``safesec replay LOG`` and ``safesec audit LOG``: check a flight from its MCAP log alone.

replay
    Re-runs :class:`guard.Supervisor` (same certificate, witness policy and check levels, from the
    log's ``/guard/config``) over the recorded ``x`` and ``u_ai`` of every ``/guard/step`` and
    reports each step whose verdict, input ``u`` or witness input ``uhat`` differs. Exit 1 on any
    difference. A truncated log (guard killed) replays up to its last intact step.

audit
    Safety: every recorded state (the guard's ``x`` and, when present, the simulator's ground
    truth ``/sim/truth``) satisfies H x <= 1. Opacity of a guarded flight: the witness check
    (:func:`guard.opacity.witness_check`) on the recorded x, x_hat(0) and u_hat. A flight without
    the guard (truth only): the Theorem 3.6 revelation test on the truth sampled at the control
    period (for the double integrator with |u| bounded the reachable positions and velocities at
    sample times are the same whether the input switches at sample times or anywhere in between,
    so the test stays sound for a real-time flight). Exit 1 if safety or opacity fails, 0 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate, load_certificate, parse_certificate
from certificates.errors import CertificateError, ConfigError, LogError
from guard.mcaplog import read_messages
from guard.opacity import RevelationAudit, witness_check
from guard.robust import make_supervisor

__all__ = [
    "FlightLog",
    "audit_log",
    "cmd_audit",
    "cmd_replay",
    "configure_audit",
    "configure_replay",
    "read_flight",
    "replay_log",
]

Array = NDArray[np.float64]


@dataclass
class FlightLog:
    path: str
    config: dict[str, Any] | None = None
    steps: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)

    def certificate(self, fallback: str | None = None) -> Certificate:
        if self.config is not None:
            try:
                return parse_certificate(
                    self.config["certificate"], source=f"{self.path} /guard/config"
                )
            except (KeyError, TypeError) as err:
                raise LogError(f"{self.path}: /guard/config has no certificate") from err
        if fallback:
            return load_certificate(fallback)
        raise LogError(f"{self.path}: no /guard/config in the log; pass --certificate")


def read_flight(paths: Iterable[str | Path]) -> FlightLog:
    """Read one or more MCAP files (e.g. the guard's log and the simulator's truth log)."""
    paths = list(paths)
    log = FlightLog(", ".join(str(p) for p in paths))
    for p in paths:
        for topic, _t, msg in read_messages(p):
            if topic == "/guard/config" and log.config is None:
                log.config = msg
            elif topic == "/guard/step":
                log.steps.append(msg)
            elif topic == "/guard/event":
                log.events.append(msg)
            elif topic == "/sim/truth":
                log.truth.append(msg)
    log.steps.sort(key=lambda m: int(m.get("k", 0)))
    return log


def _vec(v: Any, n: int) -> Array | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        return None
    return a


def replay_log(log: FlightLog, *, atol: float = 1e-9) -> dict[str, Any]:
    """Re-run the Supervisor over the log; returns counts and the differing steps."""
    cert = log.certificate()
    if not log.steps:
        raise LogError(f"{log.path}: no /guard/step records to replay")
    cfg = log.config or {}
    opts = cfg.get("options", {}) or {}
    sup_info = cfg.get("supervisor", {}) or {}
    policy = str(opts.get("witness_policy", "paper"))
    try:
        sup = make_supervisor(cert, policy, sup_info.get("disturbance_bound")).sup  # type: ignore[arg-type]
    except (ConfigError, ValueError) as err:
        raise LogError(f"{log.path}: the logged supervisor options cannot be rebuilt: {err}") from err
    for name, built in (("c1_check", sup.c1_check), ("c2_check", sup.c2_check)):
        logged = sup_info.get(name)
        if logged is not None and not math.isclose(float(logged), built, rel_tol=1e-12, abs_tol=0.0):
            raise LogError(f"{log.path}: logged {name} {logged} differs from the rebuilt level {built}")
    first = log.steps[0]
    x0 = _vec(first.get("x"), cert.n)
    if x0 is None:
        raise LogError(f"{log.path}: step {first.get('k')} has no valid state")
    sup.reset(x0)
    diffs: list[dict[str, Any]] = []
    prev_k = int(first.get("k", 0)) - 1
    replayed = 0
    for rec in log.steps:
        k = int(rec.get("k", -1))
        if k != prev_k + 1:
            diffs.append({"k": k, "what": f"gap in the log (previous k = {prev_k})"})
            break
        prev_k = k
        x = _vec(rec.get("x"), cert.n)
        if x is None:
            diffs.append({"k": k, "what": "invalid state in the log"})
            break
        xh = _vec(rec.get("xhat"), cert.n)
        if xh is not None and not np.allclose(xh, sup.xhat, atol=atol, rtol=1e-9):
            diffs.append(
                {
                    "k": k,
                    "what": "xhat differs",
                    "log": rec.get("xhat"),
                    "replay": sup.xhat.tolist(),
                }
            )
        d = sup.step(x, rec.get("u_ai"))
        replayed += 1
        what = []
        if d.verdict != rec.get("verdict"):
            what.append(f"verdict {rec.get('verdict')} -> {d.verdict}")
        u_log = _vec(rec.get("u"), cert.m)
        if u_log is None or not np.allclose(u_log, d.u, atol=atol, rtol=1e-9):
            what.append("u differs")
        uh_log = _vec(rec.get("uhat"), cert.m)
        if uh_log is None or not np.allclose(uh_log, d.uhat, atol=atol, rtol=1e-9):
            what.append("uhat differs")
        if what:
            diffs.append({"k": k, "what": "; ".join(what), "replay_verdict": d.verdict})
    return {
        "steps": len(log.steps),
        "replayed": replayed,
        "differences": diffs,
        "witness_policy": policy,
        "certificate_sha256": cert.sha256,
    }


def _truth_samples(truth: list[dict[str, Any]], dt: float, n: int) -> Array:
    """Truth states at t0 + k dt (nearest physics sample), in time order, from the first armed
    OFFBOARD sample on (before it the vehicle sits disarmed: the flight, and k = 0, start there)."""
    start = next((i for i, m in enumerate(truth) if m.get("armed") and m.get("mode") == "OFFBOARD"), 0)
    truth = truth[start:]
    ts = np.array([float(m.get("t", np.nan)) for m in truth])
    xs = np.array([np.asarray(m.get("x", [np.nan] * n), dtype=float) for m in truth])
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


def audit_log(log: FlightLog, certificate: str | None = None) -> dict[str, Any]:
    cert = log.certificate(certificate)
    out: dict[str, Any] = {"certificate_sha256": cert.sha256, "guarded": bool(log.steps)}
    # Safety on everything we have.
    H = cert.H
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
        void = [e for e in log.events if "guarantee void" in str(e.get("text", ""))]
        if void:
            out["guarantee_void_reason"] = str(void[0].get("text"))
            out["guarantee_void_t"] = void[0].get("t")
    if log.truth:
        XT = np.array([np.asarray(m.get("x"), dtype=float) for m in log.truth])
        margin = np.max(XT @ H.T, axis=1)
        out["truth_samples"] = int(XT.shape[0])
        out["truth_safe"] = bool(np.all(margin <= 1.0 + 1e-12))
        out["truth_max_Hx"] = round(float(np.max(margin)), 6)
    safe_keys = [k for k in ("guard_safe", "truth_safe") if k in out]
    out["safe"] = all(out[k] for k in safe_keys) if safe_keys else None
    # Opacity.
    if log.steps:
        X = np.array([np.asarray(r.get("x"), dtype=float) for r in log.steps])
        xh0 = np.asarray(log.steps[0].get("xhat"), dtype=float)
        UH = np.array([np.asarray(r.get("uhat"), dtype=float) for r in log.steps[:-1]])
        secret = bool(cert.secret_set.contains(X[0], 1e-6))
        out["secret_start"] = secret
        res = witness_check(cert, X, xh0, UH.reshape(-1, cert.m))
        out["witness_ok"] = res.ok
        out["witness_reason"] = res.reason
        out["max_output_distance"] = round(res.max_output_distance, 6)
        out["opaque"] = res.ok
    elif log.truth:
        Xs = _truth_samples(log.truth, cert.dt, cert.n)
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


def configure_replay(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="guard MCAP log (finished or truncated)")
    parser.add_argument("--json", metavar="FILE", help="write the report as JSON")


def configure_audit(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", help="MCAP logs: the guard's and/or the sim's truth log")
    parser.add_argument("--certificate", help="certificate for a log without /guard/config")
    parser.add_argument("--json", metavar="FILE", help="write the report as JSON")


def _dump(path: str | None, obj: dict[str, Any]) -> None:
    if path:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1)


def cmd_replay(args: argparse.Namespace) -> int:
    try:
        res = replay_log(read_flight([args.log]))
    except CertificateError as err:
        raise LogError(f"{args.log}: {err}") from err
    diffs = res["differences"]
    print(
        f"replayed {res['replayed']} of {res['steps']} steps ({res['witness_policy']} witness): "
        + ("all verdicts and inputs identical" if not diffs else f"{len(diffs)} differing steps")
    )
    for d in diffs[:20]:
        print(f"  k={d['k']}: {d['what']}", file=sys.stderr)
    _dump(args.json, res)
    return 1 if diffs else 0


def cmd_audit(args: argparse.Namespace) -> int:
    log = read_flight(args.logs)
    res = audit_log(log, args.certificate)
    lines = []
    if res.get("safe") is not None:
        lines.append(
            f"safety: {'SAFE' if res['safe'] else 'VIOLATED'}"
            + (f" (truth max H x = {res['truth_max_Hx']})" if "truth_max_Hx" in res else "")
        )
    if res["guarded"]:
        lines.append(
            f"opacity witness: {'valid' if res['witness_ok'] else 'INVALID ' + res['witness_reason']}"
            f" (max ||h(x) - h(x_hat)|| = {res['max_output_distance']}, secret start: "
            f"{res['secret_start']}); AI inputs accepted {res['accepted_pct']}%"
        )
    else:
        lines.append(
            "without the guard, Theorem 3.6: "
            + (
                f"secret REVEALED at k = {res['first_reveal_k']}"
                if res["revealed"]
                else "not revealed"
            )
            + f" (max distance to reachable outputs {res['max_distance_to_reachable']} m)"
        )
    print("\n".join(lines))
    _dump(args.json, res)
    ok = res.get("safe") is not False and res.get("opaque", True)
    return 0 if ok else 1
