"""``safesec cert verify|synth|show``: certificates from the command line.

    safesec cert show quadrotor_2d
    safesec cert verify quadrotor_2d [--json FILE]      # exit 1 if any condition fails
    safesec cert synth SPEC.toml -o FILE.json           # needs the 'synth' extra (cvxpy)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime

import numpy as np

from certificates.format import Certificate, certificate_to_dict, load_certificate, save_certificate
from certificates.verify import verify

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="verify|synth|show")
    p = sub.add_parser("verify", help="verify every condition with numpy; exit 1 on a failure")
    p.add_argument("certificate", help="shipped name (e.g. quadrotor_2d) or path to a JSON file")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    p = sub.add_parser("show", help="print a certificate readably")
    p.add_argument("certificate", help="shipped name or path")
    p = sub.add_parser("synth", help="synthesise a certificate from a problem spec (TOML or JSON)")
    p.add_argument("spec", help="problem spec, e.g. certificates/specs/quadrotor_2d.toml")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="certificate JSON to write")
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
    if args.action == "verify":
        cert = load_certificate(args.certificate)
        report = verify(cert)
        print(report.table())
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(report.to_json(), fh, indent=1)
        return 0 if report.ok else 1
    # synth
    from certificates.format import parse_certificate
    from certificates.synthesis import load_spec, synthesize

    spec = load_spec(args.spec)
    t0 = time.perf_counter()
    obj = synthesize(spec)
    seconds = time.perf_counter() - t0
    cert = parse_certificate(obj)
    report = verify(cert)
    obj["synthesis"]["spec"] = args.spec
    obj["synthesis"]["total_seconds"] = round(seconds, 2)
    obj["synthesis"]["made"] = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    obj["synthesis"]["command"] = f"safesec cert synth {args.spec} -o {args.output}"
    obj["verification"] = {
        "ok": report.ok,
        "tool": "certificates.verify (numpy only)",
        "tol_rule": report.tol_rule,
        "figures": report.figures,
        "margins": {c.name: c.margin for c in report.checks},
    }
    save_certificate(certificate_to_dict(parse_certificate(obj)), args.output)
    print(report.table())
    print(f"wrote {args.output} ({seconds:.1f} s of synthesis)", file=sys.stderr)
    return 0 if report.ok else 1
