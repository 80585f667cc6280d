"""``safesec cert verify|synth|show``: certificates from the command line.

    safesec cert show quadrotor_2d
    safesec cert verify quadrotor_2d [--json FILE]      # exit 1 if any condition fails
    safesec cert synth SPEC.toml -o FILE.json           # needs the 'synth' extra (cvxpy)
    safesec cert synth SPEC.toml -o FILE.json --robust-max   # largest certified disturbance scale
    safesec cert synth SPEC.toml -o FILE.json --set mismatch.delay=0.01   # a spec key overridden
    safesec cert fit TRUTH.mcap [GUARD.mcap] --json FIT.json   # tau and the budget from flights

``cert synth`` exit codes: 0 a certificate that verifies was written; 2 the spec has problems
(each printed on its own line, naming the key and the rule; nothing is solved); 1 synthesis could
not produce a certificate that verifies (a stage infeasible, saying which condition binds; every
solver of the spec failed; or the answer fails numpy verification, each failing check on its own
line). Nothing is written unless the certificate verifies.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from certificates.format import Certificate, certificate_to_dict, load_certificate, save_certificate
from certificates.verify import verify

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="verify|synth|show|fit")
    p = sub.add_parser("verify", help="verify every condition with numpy; exit 1 on a failure")
    p.add_argument("certificate", help="shipped name (e.g. quadrotor_2d) or path to a JSON file")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    p = sub.add_parser("show", help="print a certificate readably")
    p.add_argument("certificate", help="shipped name or path")
    p = sub.add_parser("synth", help="synthesise a certificate from a problem spec (TOML or JSON)")
    p.add_argument("spec", help="problem spec, e.g. certificates/specs/quadrotor_2d.toml")
    p.add_argument("-o", "--output", required=True, metavar="FILE",
                   help="certificate JSON to write (only if it verifies)")
    p.add_argument("--robust-max", action="store_true",
                   help="bisect the scale of synthesis.robust_w for the largest bound whose certificate verifies")
    p.add_argument("--rel-tol", type=float, default=0.01, metavar="R",
                   help="relative precision of --robust-max (default 0.01)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="override one spec key before checking it, e.g. mismatch.delay=0.01 or "
                        "'mismatch.tau_range=[0.12, 0.18]' (repeatable; for feasibility tables)")
    p = sub.add_parser("fit", help="identify tau and the mismatch budget from flight logs (sim truth, guard)")
    p.add_argument("logs", nargs="+", metavar="LOG", help="MCAP files: the sim's --truth log, and the guard's log")
    p.add_argument("--dt", type=float, default=0.1, help="the certificate's period in s (default 0.1)")
    p.add_argument("--quantile", type=float, default=0.999,
                   help="quantile of the residuals the bounds are taken at (default 0.999; the max is shown too)")
    p.add_argument("--json", metavar="FILE", help="write {tau, process_w, estimate_e, samples, ...} as JSON")
    for action in sub.choices.values():
        action.error = parser.error  # type: ignore[method-assign]  # one-line errors, exit 2


def _fmt_matrix(a: np.ndarray, indent: str = "    ") -> str:
    rows = [" ".join(f"{v:>12.6g}" for v in row) for row in np.atleast_2d(a)]
    return "\n".join(indent + r for r in rows)


def show(cert: Certificate) -> str:
    lines = [
        f"certificate {cert.name}  ({cert.raw.get('format')})  sha256 {cert.sha256}",
        f"  {cert.description}" if cert.description else "",
        f"model: dt = {cert.dt} s, n = {cert.n} states, m = {cert.m} inputs, q = {cert.q} outputs",
        "  A =", _fmt_matrix(cert.A), "  B =", _fmt_matrix(cert.B), "  C =", _fmt_matrix(cert.C),
        f"input box U: lower {cert.input_box.lower.tolist()} upper {cert.input_box.upper.tolist()}",
        f"safe set: H x <= 1 with {cert.H.shape[0]} rows",
        _fmt_matrix(cert.H),
        "initial set X0:",
        *[f"    [{b.lower.tolist()} .. {b.upper.tolist()}]" for b in cert.initial_set],
        f"secret set Xs: [{cert.secret_set.lower.tolist()} .. {cert.secret_set.upper.tolist()}]",
        f"xhat0 set:     [{cert.xhat0_set.lower.tolist()} .. {cert.xhat0_set.upper.tolist()}]",
        f"delta = {cert.delta}",
        f"CBF   B(x) = x' Q^-1 x - c1, c1 = {cert.c1}", "  Q =", _fmt_matrix(cert.Q),
        "  K =", _fmt_matrix(cert.K),
        f"ACBF  B_O(z) = z' Qo^-1 z - c2, c2 = {cert.c2}", "  Qo =", _fmt_matrix(cert.Qo),
        "  Ko =", _fmt_matrix(cert.Ko),
    ]
    syn = cert.raw.get("synthesis")
    if syn:
        lines.append(f"synthesis: {json.dumps(syn)}")
    return "\n".join(line for line in lines if line != "")


def run(args: argparse.Namespace) -> int:
    if args.action == "show":
        print(show(load_certificate(args.certificate)))
        return 0
    if args.action == "fit":
        from certificates.fit import fit_logs

        fit = fit_logs(args.logs, dt=args.dt, quantile=args.quantile)
        print(fit.spec_section())
        for note in fit.notes:
            print(f"# note: {note}")
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(fit.to_json(), fh, indent=1)
        return 0
    if args.action == "verify":
        cert = load_certificate(args.certificate)
        report = verify(cert)
        print(report.table())
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(report.to_json(), fh, indent=1)
        return 0 if report.ok else 1
    return synth(args)


def _err(text: str) -> None:
    print(f"safesec cert: {text}", file=sys.stderr)


def _write(obj: dict[str, Any], path: str) -> None:
    """Validate and write atomically (a reader never sees half a file; a failure leaves no file)."""
    tmp = Path(f"{path}.tmp{os.getpid()}")
    try:
        save_certificate(obj, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _override(obj: dict[str, Any], item: str) -> str | None:
    """Apply KEY=JSON (dotted key) to a decoded spec; the reason if it cannot be applied."""
    key, sep, text = item.partition("=")
    if not sep or not key:
        return "must be KEY=JSON"
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        return f"the value is not JSON ({err.msg})"
    node: Any = obj
    parts = key.split(".")
    for part in parts[:-1]:
        if not isinstance(node, dict):
            return f"{part!r} is not a table"
        node = node.setdefault(part, {})
    if not isinstance(node, dict):
        return f"{parts[-2]!r} is not a table"
    node[parts[-1]] = value
    return None


def synth(args: argparse.Namespace) -> int:
    from certificates.errors import CertificateError
    from certificates.format import parse_certificate
    from certificates.spec import build_spec, check_spec, read_spec
    from certificates.synthesis import RobustTrial, robust_max, synthesize

    raw_spec = read_spec(args.spec)
    for item in args.set:
        why = _override(raw_spec, item)
        if why:
            _err(f"--set {item}: {why}")
            return 2
    problems = check_spec(raw_spec)
    if problems:
        for line in problems:
            _err(line)
        _err(f"{len(problems)} problem(s) in {args.spec}; nothing solved, nothing written")
        return 2
    spec = build_spec(raw_spec)
    t0 = time.perf_counter()
    robust: dict[str, Any] | None = None
    try:
        if args.robust_max:
            if not 0.0 < args.rel_tol < 1.0:
                _err("--rel-tol must be in (0, 1)")
                return 2

            def show_trial(t: RobustTrial) -> None:
                what = "mismatch" if spec.mismatch is not None else "robust_w"
                print(f"  {what} x {t.scale:.4g}: {'verifies' if t.ok else t.reason}", file=sys.stderr)

            scale, best, trials = robust_max(spec, rel_tol=args.rel_tol, on_trial=show_trial)
            if best is None:
                _err("synthesis failed: no scale of robust_w gives a certificate that verifies; nothing written")
                return 1
            failing = min((t.scale for t in trials if not t.ok), default=None)
            bound = best["mismatch"] if spec.mismatch is not None else best["robust"]["w_bound"]
            shape = spec.mismatch.to_json() if spec.mismatch is not None else list(spec.robust_w or ())
            robust = {"scale": scale, "w_bound": bound, "shape": shape,
                      "first_failing_scale": failing, "rel_tol": args.rel_tol, "trials": len(trials),
                      "rho": spec.rho, "rho_o": spec.rho_o, "coverage": spec.coverage}
            obj = best
        else:
            obj = synthesize(spec)
    except CertificateError as err:
        for i, line in enumerate(str(err).splitlines()):
            _err(("synthesis failed: " if i == 0 else "  ") + line.removeprefix("synthesis: "))
        _err("nothing written")
        return 1
    seconds = time.perf_counter() - t0
    for note in obj["synthesis"]["notes"]:
        _err(f"note: {note}")
    cert = parse_certificate(obj)
    report = verify(cert)
    if not report.ok:
        print(report.table())
        _err(f"not written: the synthesised certificate fails verification ({len(report.failed)} checks):")
        for line in report.failure_lines():
            _err(f"  {line}")
        return 1
    obj["synthesis"]["spec"] = args.spec
    obj["synthesis"]["total_seconds"] = round(seconds, 2)
    obj["synthesis"]["made"] = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    flag = " --robust-max" if args.robust_max else ""
    flag += "".join(f" --set '{item}'" for item in args.set)
    obj["synthesis"]["command"] = f"safesec cert synth {args.spec} -o {args.output}{flag}"
    if robust is not None:
        obj["synthesis"]["robust_max"] = robust
    obj["verification"] = {
        "ok": report.ok,
        "tool": "certificates.verify (numpy only)",
        "tol_rule": report.tol_rule,
        "figures": report.figures,
        "margins": {c.name: c.margin for c in report.checks},
    }
    _write(certificate_to_dict(parse_certificate(obj)), args.output)
    print(report.table())
    if robust is not None and spec.mismatch is not None:
        mm = robust["w_bound"]
        print(f"largest certified budget: mismatch x {robust['scale']:.4g}: process_w {mm['process_w']}, "
              f"estimate_e {mm['estimate_e']}, delay {mm['delay']:.4g}, tau_range {mm.get('tau_range')} "
              f"(first failing x {robust['first_failing_scale']}; rho {spec.rho:g}, rho_o {spec.rho_o:g}, "
              f"coverage {spec.coverage:g})")
    elif robust is not None:
        w = ", ".join(f"{v:.4g}" for v in robust["w_bound"])
        print(f"largest certified disturbance: robust_w x {robust['scale']:.4g} = [{w}] "
              f"(first failing x {robust['first_failing_scale']}; rho {spec.rho:g}, rho_o {spec.rho_o:g}, "
              f"coverage {spec.coverage:g})")
    print(f"wrote {args.output} ({seconds:.1f} s of synthesis)", file=sys.stderr)
    return 0
