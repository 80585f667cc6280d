"""``safesec replay LOG`` and ``safesec audit LOG``: check a flight from its MCAP log alone
(:mod:`guard.log.replay`, :mod:`guard.log.audit`), with the log's integrity (:mod:`guard.log.flight`).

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
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import CertificateError, ConfigError, LogError
from guard.decide.axes import DEFAULT_REFERENCE_ALTITUDE_M
from guard.decide.robust import PER_STEP_CHECKS
from guard.log.audit import audit_log
from guard.log.flight import FlightLog, check_chain, read_flight
from guard.log.replay import replay_log

__all__ = ["EXIT_INCOMPLETE", "EXIT_VIOLATED", "cmd_audit", "cmd_replay", "configure_audit", "configure_replay"]

Array = NDArray[np.float64]


EXIT_VIOLATED = 1


EXIT_INCOMPLETE = 3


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


def configure_replay(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="guard MCAP log (finished or truncated)")
    parser.add_argument("--key", metavar="FILE", help="mavlink.key: also check the record chain's HMACs")
    parser.add_argument("--per-step-check", choices=PER_STEP_CHECKS, default=None,
                        help="what-if: decide the recorded steps with this per-step safety check instead of the "
                        "logged one and count what it accepts (a budget certificate's log; exit 0 unless unreadable)")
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
        res = replay_log(log, per_step_check=args.per_step_check)
    except (CertificateError, LogError) as err:
        if log.complete:
            raise LogError(f"{args.log}: {err}") from err
        print("\n".join([*head, f"nothing to replay in what was read: {err}"]))
        return EXIT_INCOMPLETE
    diffs = res["differences"]
    if args.per_step_check is not None:  # a what-if: differences are its answer, not a failure
        acc = res["accepted"]
        other = len({d["k"] for d in diffs})
        print("\n".join([*head, f"what-if, the {args.per_step_check} per-step check on the recorded steps: "
                         f"{res['replayed']} of {res['steps']} replayed, accepted {acc['replay']} (logged "
                         f"{acc['log']}), {other} steps decided otherwise (the flight itself would have gone "
                         "elsewhere)"]))
        _dump(args.json, res)
        return EXIT_INCOMPLETE if not log.complete else 0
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
        if res.get("steps") is not None:
            src = ", ".join(f"{k} {v}" for k, v in sorted((res.get("timing_sources") or {}).items()))
            lines.append(
                f"coverage: {res['covered_steps']} of {res['steps']} steps"
                + (f"; application timing by source: {src}" if src else "")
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
    budget = res.get("budget_on_truth")
    if budget is not None:
        names = budget["states"]
        if budget["beyond"]:
            f = budget["first"][0]
            lines.append(f"coverage on the truth: {budget['beyond']} of {budget['checked']} covered steps measured "
                         f"beyond the budget's estimate error (first k = {f['k']}: {names[f['state']]} off by "
                         f"{f['error']:.3g} > {f['bound']:g}): coverage CLAIMED WRONGLY")
        else:
            worst = max(range(len(names)), key=lambda j: budget["max_ratio"][j])
            lines.append(f"coverage on the truth: {budget['checked']} covered steps within the budget's estimate "
                         f"error (closest: {names[worst]} at {budget['max_ratio'][worst]:.4g} of its bound)")
    line = _chain_line(res["chain"])
    if line:
        lines.append(line)
    bad = res.get("safe") is False or not res.get("opaque", True) or bool((budget or {}).get("beyond"))
    code = _exit_code(bad, log, res["chain"])
    if code == EXIT_INCOMPLETE:
        lines.append("INCOMPLETE: the verdict covers only the part of the log that was read")
    print("\n".join(lines))
    _dump(args.json, res)
    return code
