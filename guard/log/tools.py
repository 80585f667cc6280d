"""``safesec replay LOG`` and ``safesec audit LOG``: check a flight from its MCAP log alone.

replay
    Re-runs :class:`guard.Supervisor` (same certificate, witness policy and check levels, from the
    log's ``/guard/config``) over the recorded ``x`` and ``u_ai`` of every ``/guard/step`` and
    reports each step whose verdict, input ``u`` or witness input ``uhat`` differs. Exit 1 on any
    difference. A truncated log (guard killed) replays up to its last intact step.

audit
    Safety: every recorded state (the guard's ``x`` and, when present, the simulator's ground
    truth ``/sim/truth``) satisfies H x <= 1. Opacity of a guarded flight: the witness check
    (:func:`guard.decide.opacity.witness_check`) on the recorded x, x_hat(0) and u_hat. A flight without
    the guard (truth only): the Theorem 3.6 revelation test on the truth sampled at the control
    period (for the double integrator with |u| bounded the reachable positions and velocities at
    sample times are the same whether the input switches at sample times or anywhere in between,
    so the test stays sound for a real-time flight). Exit 1 if safety or opacity fails.

Dimensions: both commands work for the certificate the log carries (``/guard/config``) or is
given (``--certificate``): planar (n = 4, m = 2) or three axes (n = 6, m = 3). The guard's
``/guard/step`` records carry n-long states and m-long inputs. ``/sim/truth`` records carry the
horizontal state and the altitude; for a three-axis certificate the truth state is
[p_n, v_n, p_e, v_e, p_d, v_d] with p_d = z_NED - z_ref = reference altitude - altitude and
v_d = -vertical_speed (:func:`guard.decide.opacity.ned_state`), the reference altitude taken from the
log's ``/guard/config`` (``reference_altitude_m``), else ``--reference-altitude``, else
:data:`guard.decide.opacity.DEFAULT_REFERENCE_ALTITUDE_M`.

Integrity (both commands): every file is read with :func:`guard.log.mcaplog.read_log`, which says
whether it was read *completely* (footer and summary present, every chunk's CRC and the data
section CRC valid, every record decoded, the summary's counts and indexes matching). A truncated
or damaged file is INCOMPLETE: what was read is still checked and its verdict printed, with which
damage, how many records were read and the last good log time. The ``/guard/step`` hash chain
(:mod:`guard.log.chain`) is verified; ``--key mavlink.key`` also checks every link's HMAC.

Exit codes (DESIGN.md, "Deployment contracts"), first match wins:

    1  a violation, an opacity failure or a replay difference in what was read, or the record chain
       broken (an edited, dropped, reordered, duplicated or forged record: tampering), or, with
       ``--key``, a log that carries no HMACs (it cannot be authenticated)
    3  INCOMPLETE: a file truncated or damaged (nothing wrong in the part that was read)
    2  bad usage, a file that is not MCAP or cannot be read (via SafesecError in guard.run.cli)
    0  every file complete, and it holds

A violation found in the part that was read is definite (more records cannot undo it), so 1 wins
over 3. A log with no chain at all (written before chaining, like ``tests/data/*.mcap``) is
reported as "record chain: absent (log predates chaining)" and does not change the exit code
without ``--key``: an unkeyed chain only detects a change by someone who does not recompute it,
and stripping it is no easier than recomputing it, so its absence proves nothing either way; the
file's completeness is still checked by its CRCs. With ``--key`` the audit requires the HMACs and
fails closed (exit 1) on a log without them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate, load_certificate, parse_certificate
from certificates.errors import CertificateError, ConfigError, LogError
from guard.decide.opacity import (
    DEFAULT_REFERENCE_ALTITUDE_M,
    TOL,
    RevelationAudit,
    WitnessResult,
    ned_state,
    reference_altitude,
    witness_check,
)
from guard.decide.robust import make_supervisor
from guard.decide.step import supervise
from guard.decide.timing import TimingBound
from guard.log.chain import END_METADATA, ChainEnd, ChainReport, anchor_of, verify_chain, verify_end
from guard.log.mcaplog import LogRead, LogRecord, read_log
from guard.vehicle.deadman_setup import deadman_from_info

__all__ = [
    "EXIT_INCOMPLETE",
    "EXIT_VIOLATED",
    "FlightLog",
    "audit_log",
    "check_chain",
    "cmd_audit",
    "cmd_replay",
    "configure_audit",
    "configure_replay",
    "read_flight",
    "replay_log",
]

Array = NDArray[np.float64]

EXIT_VIOLATED = 1
EXIT_INCOMPLETE = 3
#: Topics whose records the guard chains (an absent chain on them is reported).
CHAINED_TOPICS = ("/guard/step",)


@dataclass
class FlightLog:
    path: str
    config: dict[str, Any] | None = None
    steps: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)
    files: list[LogRead] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """Every file was read completely (see :func:`guard.log.mcaplog.read_log`)."""
        return all(f.complete for f in self.files)

    def integrity(self) -> dict[str, Any]:
        return {
            "complete": self.complete,
            "files": [
                {
                    "path": f.path,
                    "status": f.status,
                    "records": len(f.records),
                    "messages": f.messages,
                    "expected_messages": f.expected_messages,
                    "last_good_log_time_ns": f.last_good_ns,
                    "read_to_byte": f.read_to,
                    "size": f.size,
                    "bad_chunks": f.bad_chunks,
                    "data_crc": f.data_crc,
                    "damage": list(f.damage),
                }
                for f in self.files
            ],
        }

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
    """Read one or more MCAP files (e.g. the guard's log and the simulator's truth log) with
    :func:`guard.log.mcaplog.read_log`: everything intact is read, and ``files`` says whether each
    file was read completely."""
    paths = list(paths)
    log = FlightLog(", ".join(str(p) for p in paths))
    for p in paths:
        read = read_log(p)
        log.files.append(read)
        for topic, _t, msg, _seg in read.records:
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


def _chain_of(read: LogRead, topic: str, hmac_key: bytes | None) -> dict[str, Any] | None:
    """Verify ``topic``'s chain in one file; None when the file has no record of it."""
    idx = [i for i, r in enumerate(read.records) if r.topic == topic]
    recs = [read.records[i] for i in idx]
    ends = [ChainEnd.parse(m) for name, m in read.metadata if name == END_METADATA]
    end = next((e for e in ends if e is not None and e.topic == topic), None)
    if not recs and end is None:
        return None
    out: dict[str, Any] = {"file": read.path, "topic": topic, "records": len(recs), "links": 0,
                           "authenticated": False, "resumed_after_damage": 0, "end_checked": False}
    if end is None and not any("chain" in r.message for r in recs):
        out["status"] = "unauthenticated" if hmac_key is not None else "absent"
        return out

    def broken(at: int, reason: str) -> dict[str, Any]:
        k = recs[at].message.get("k") if at < len(recs) else None
        out.update(status="broken", broken_index=at, broken_k=k, reason=reason)
        return out

    groups: list[list[int]] = []  # positions in recs, split where a damaged stretch was skipped
    for j, r in enumerate(recs):
        if not groups or r.segment != recs[groups[-1][-1]].segment:
            groups.append([])
        groups[-1].append(j)
    report: ChainReport | None = None
    for gi, g in enumerate(groups):
        first: LogRecord = recs[g[0]]
        configs = [r for r in read.records[: idx[g[0]]] if r.topic == "/guard/config"]
        if gi == 0 and configs and configs[-1].segment == first.segment:  # the writer's anchor, read intact
            start: bytes | None = anchor_of(configs[-1].message)
        elif gi == 0 and first.segment == 0 and not configs:  # written without a config record: the genesis
            start = anchor_of(None)
        else:
            start = None  # the chain's start was lost with a damaged chunk: resume here
            out["resumed_after_damage"] += 1
        report = verify_chain([recs[j].message for j in g], hmac_key, anchor=start)
        out["links"] += report.links
        if not report.ok:
            return broken(g[0] + int(report.first_broken_index or 0), report.reason)
    out["authenticated"] = hmac_key is not None
    if read.complete:
        if end is None:
            return broken(len(recs), "no chain end record (the log was re-finished, records may be cut off the end)")
        if report is None:
            report = verify_chain([], hmac_key, anchor=anchor_of(next(
                (r.message for r in read.records if r.topic == "/guard/config"), None)))
        why = verify_end(end, report, len(recs), hmac_key)
        if why is not None:
            return broken(len(recs), why)
        out["end_checked"] = True
    out["status"] = "ok"
    return out


def check_chain(log: FlightLog, hmac_key: bytes | None = None) -> dict[str, Any]:
    """The record chain of every chained topic in every file (:mod:`guard.log.chain`).

    ``status``: ``none`` (no chained topic in the log), ``absent`` (records without a chain: a log
    written before chaining), ``ok``, ``broken`` (the first broken link is in ``topics``) or
    ``unauthenticated`` (``hmac_key`` given, the log has no chain to check it against).
    """
    topics: list[dict[str, Any]] = []
    for read in log.files:
        names = dict.fromkeys(
            [*CHAINED_TOPICS, *(r.topic for r in read.records if "chain" in r.message)]
        )
        for topic in names:
            res = _chain_of(read, topic, hmac_key)
            if res is not None:
                topics.append(res)
    found = {t["status"] for t in topics}
    status = next((s for s in ("broken", "unauthenticated", "ok", "absent") if s in found), "none")
    return {"status": status, "topics": topics}


def _chain_line(chain: dict[str, Any]) -> str | None:
    status = chain["status"]
    if status == "none":
        return None
    bad = next((t for t in chain["topics"] if t["status"] in ("broken", "unauthenticated")), None)
    if bad is not None and bad["status"] == "broken":
        where = f"k={bad['broken_k']}" if bad.get("broken_k") is not None else "the end"
        return (f"record chain broken at {where} (record {bad['broken_index']} of {bad['topic']} in "
                f"{bad['file']}): {bad['reason']}")
    if bad is not None:
        return "record chain: absent, but --key was given: the log cannot be authenticated"
    if status == "absent":
        return "record chain: absent (log predates chaining)"
    parts = []
    for t in chain["topics"]:
        if t["status"] != "ok":
            continue
        extra = ", HMAC verified" if t["authenticated"] else ""
        extra += ", end verified" if t["end_checked"] else ", end not checked (file incomplete)"
        if t["resumed_after_damage"]:
            extra += f", resumed after {t['resumed_after_damage']} damaged stretch(es)"
        parts.append(f"{t['topic']}: {t['links']} links intact{extra}")
    return "record chain: " + "; ".join(parts)


def _vec(v: Any, n: int) -> Array | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        return None
    return a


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
        return TimingBound.for_certificate(cert.Q, cert.dt, eps_ms / 1e3)
    except ValueError:
        return None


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
        dm = deadman_from_info(cert, sup_info.get("deadman"))
        sup = make_supervisor(cert, policy, sup_info.get("disturbance_bound"), dm).sup  # type: ignore[arg-type]
    except (ConfigError, ValueError, KeyError, TypeError) as err:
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
    stopped: str | None = None
    prev_k = int(first.get("k", 0)) - 1
    replayed = 0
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
        try:
            d = supervise(sup, x, rec.get("u_ai"), timing, u_prev)
        except ValueError as err:  # e.g. a timing bound built for another state dimension
            raise LogError(f"{log.path}: step k = {k} cannot be replayed (n = {cert.n}, timing bound "
                           f"{'on' if timing is not None else 'off'}): {err}") from err
        u_prev = np.asarray(d.u, dtype=np.float64)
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
        "stopped": stopped,
        "witness_policy": policy,
        "certificate_sha256": cert.sha256,
    }


def _truth_state(m: Mapping[str, Any], cert: Certificate, ref_alt: float) -> Array:
    """The certificate's state of one ``/sim/truth`` record (NaNs where it has none): ``x`` for a
    planar certificate; for three axes ``x``'s horizontal part with p_d, v_d from ``altitude`` and
    ``vertical_speed`` (:func:`guard.decide.opacity.ned_state`). A three-axis sim's ``x`` (6 numbers) read
    with a planar certificate is its horizontal part."""
    n = cert.n
    if n == 4:
        x = m.get("x")
        try:
            if isinstance(x, list) and len(x) in (4, 6):
                return np.asarray(x[:4], dtype=float)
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
        res = witness_check(cert, X, xh0, UH) if i == 0 and k0 == 0 else _distance_only(cert, X, xh0, UH)
        dmax = max(dmax, res.max_output_distance)
        if not res.ok:
            at = f" (run from k = {k0})" if len(runs) > 1 else ""
            return False, res.reason + at, dmax, len(runs)
    return True, "", dmax, len(runs)


def _distance_only(cert: Certificate, X: Array, xh0: Array, UH: Array) -> WitnessResult:
    """The witness distance check of a run that does not start at k = 0 (no X0 test for x_hat)."""
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(xh0)) and np.all(np.isfinite(UH))):
        return WitnessResult(False, "non-finite values in the run", float("inf"), 0)
    if X.shape[0] != UH.shape[0] + 1:
        return WitnessResult(False, "shapes: need T+1 states and T witness inputs", float("inf"), 0)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    bad = np.nonzero(np.any((lo > UH) | (hi < UH), axis=1))[0]
    if bad.size:
        return WitnessResult(False, f"u_hat({int(bad[0])}) outside U", float("inf"), int(bad[0]))
    xh = np.empty_like(X)
    xh[0] = xh0
    for k in range(UH.shape[0]):
        xh[k + 1] = cert.A @ xh[k] + cert.B @ UH[k]
    dist = np.linalg.norm((X - xh) @ cert.C.T, axis=1)
    over = np.nonzero(dist > cert.delta + TOL)[0]
    if over.size:
        k = int(over[0])
        return WitnessResult(False, f"||h(x) - h(x_hat)|| = {dist[k]:.4g} > delta at k = {k}", float(dist.max()), k)
    return WitnessResult(True, "", float(dist.max()), None)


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
    if log.truth and cert.n not in (4, 6):
        raise LogError(f"{log.path}: /sim/truth records carry a planar or three-axis state; certificate "
                       f"{cert.name} has n = {cert.n}")
    if cert.n != 4:
        out["dimensions"] = {"n": cert.n, "m": cert.m, "reference_altitude_m": ref_alt}
    XT_all = _truth_states(log.truth, cert, ref_alt) if log.truth else None
    out["integrity"] = log.integrity()
    out["chain"] = check_chain(log, hmac_key)
    # Safety on everything we have.
    H = cert.H
    for r in log.steps:
        if _vec(r.get("x"), cert.n) is None:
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
        void = [e for e in log.events if "guarantee void" in str(e.get("text", ""))]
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


def configure_replay(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="guard MCAP log (finished or truncated)")
    parser.add_argument("--key", metavar="FILE", help="mavlink.key: also check the record chain's HMACs")
    parser.add_argument("--json", metavar="FILE", help="write the report as JSON")


def configure_audit(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", help="MCAP logs: the guard's and/or the sim's truth log")
    parser.add_argument("--certificate", help="certificate for a log without /guard/config")
    parser.add_argument("--key", metavar="FILE", help="mavlink.key: check the record chain's HMACs")
    parser.add_argument("--reference-altitude", type=float, default=None, metavar="M",
                        help="three-axis certificates: the altitude above home p_d is measured from, for a truth "
                        "log without the guard's /guard/config (default: the config's reference_altitude_m, "
                        f"else {DEFAULT_REFERENCE_ALTITUDE_M:g})")
    parser.add_argument("--json", metavar="FILE", help="write the report as JSON")


def _dump(path: str | None, obj: dict[str, Any]) -> None:
    if path:
        try:
            with open(path, "w", encoding="utf-8") as fh:
                json.dump(obj, fh, indent=1)
        except OSError as err:
            raise ConfigError(f"--json {path}: cannot write ({err.strerror or err})") from err


def _load_key(path: str | None) -> bytes | None:
    """mavlink.key, read as the guard reads its signing key (so the HMACs' K_log matches)."""
    if path is None:
        return None
    from guard.vehicle.signing import load_signing_key  # pymavlink: only when a key is asked for

    return load_signing_key(path)


def _integrity_lines(log: FlightLog) -> list[str]:
    lines = [f.describe() for f in log.files if not f.complete]
    for f in log.files:
        lines += [f"  {f.path}: {d}" for d in f.damage[1:6]]
    return lines


def _exit_code(bad: bool, log: FlightLog, chain: dict[str, Any]) -> int:
    if bad or chain["status"] in ("broken", "unauthenticated"):
        return EXIT_VIOLATED
    return 0 if log.complete else EXIT_INCOMPLETE


def cmd_replay(args: argparse.Namespace) -> int:
    key = _load_key(args.key)
    log = read_flight([args.log])
    chain = check_chain(log, key)
    head = _integrity_lines(log)
    try:
        res = replay_log(log)
    except (CertificateError, LogError) as err:
        if log.complete:
            raise LogError(f"{args.log}: {err}") from err
        print("\n".join([*head, f"nothing to replay in what was read: {err}"]))
        return EXIT_INCOMPLETE
    diffs = res["differences"]
    res["integrity"], res["chain"] = log.integrity(), chain
    of = "" if log.complete else " read"
    if head:
        print("\n".join(head))
    print(
        f"replayed {res['replayed']} of {res['steps']}{of} steps ({res['witness_policy']} witness): "
        + ("all verdicts and inputs identical" if not diffs else f"{len(diffs)} differing steps")
        + (f"; {res['stopped']}" if res["stopped"] else "")
    )
    line = _chain_line(chain)
    if line:
        print(line)
    for d in diffs[:20]:
        print(f"  k={d['k']}: {d['what']}", file=sys.stderr)
    if not log.complete and not diffs:
        print("INCOMPLETE: the replay covers only the part of the log that was read")
    _dump(args.json, res)
    return _exit_code(bool(diffs), log, chain)


def cmd_audit(args: argparse.Namespace) -> int:
    key = _load_key(args.key)
    log = read_flight(args.logs)
    head = _integrity_lines(log)
    try:
        res = audit_log(log, args.certificate, key, getattr(args, "reference_altitude", None))
    except (CertificateError, LogError) as err:
        if log.complete:
            raise
        print("\n".join([*head, f"nothing to audit in what was read: {err}"]))
        return EXIT_INCOMPLETE
    lines = list(head)
    dims = res.get("dimensions")
    if dims is not None:
        lines.append(f"certificate: n = {dims['n']}, m = {dims['m']}; p_d measured from the reference altitude "
                     f"{dims['reference_altitude_m']:g} m above home")
    if res.get("safe") is not None:
        lines.append(
            f"safety: {'SAFE' if res['safe'] else 'VIOLATED'}"
            + (f" (truth max H x = {res['truth_max_Hx']})" if "truth_max_Hx" in res else "")
            + ("" if log.complete else " on the part that was read")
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
    line = _chain_line(res["chain"])
    if line:
        lines.append(line)
    bad = res.get("safe") is False or not res.get("opaque", True)
    code = _exit_code(bad, log, res["chain"])
    if code == EXIT_INCOMPLETE:
        lines.append("INCOMPLETE: the verdict covers only the part of the log that was read")
    print("\n".join(lines))
    _dump(args.json, res)
    return code
