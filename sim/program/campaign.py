"""``safesec campaign``: the paper's case study (Section IV, Table I), in-process.

R runs of T steps from initial states drawn uniformly from X0 cap Xs (the secret starts), the same
agent and seeds with and without the guard:

* unguarded: the agent's proposal is applied to the model directly (a proposal outside U or
  non-finite is clipped into U / zeroed, as an autopilot would saturate it); a run is safe if every
  state satisfies H x <= 1; it is opaque unless the Theorem 3.6 audit reveals its secret;
* guarded: Algorithm 1 (:class:`guard.Supervisor`) decides every step; a run is safe likewise and
  opaque if its witness passes :func:`guard.decide.opacity.witness_check`.

Runs are batched through the agent (one network evaluation per step for all runs) and the guarded
arm is split over worker processes. ``--witness-policy both`` runs the guarded arm with the
paper's OP and with the central witness, and reports both (``guarded_central`` in the JSON).
``--budget`` adds the guarded arm on a vehicle at the extremes of the certificate's mismatch budget
(:mod:`certificates.mismatch`): per run a response time constant at an end of (or inside) the
budget's range; per step the delay, the process disturbance and the estimate error at a vertex of
their bounds (half of the steps) or uniform inside; the guard and the agent see the measured state
and the guard's acceptance levels are the budget's (``make_supervisor(..., "auto")``); safety and the
witness are judged on the true state (``guarded_budget`` in the JSON).
``--loss-timeout S`` adds the guarded arm with the dead-man gate
(:class:`guard.decide.deadman.DeadmanCheck` for COM_OF_LOSS_T = S and the sim's Hold model, passed to the
Supervisor): its acceptance cost against the arm without the gate, the share of steps rejected by
the gate (verdict ``rejected_safety``, reason ``dead-man: ...``) and the states where the certified
fallback itself is not dead-man safe (``guarded_deadman`` in the JSON).
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate, load_certificate
from certificates.errors import ConfigError
from certificates.mismatch import model_info, true_step
from certificates.model import pv_indices
from certificates.verify import certified_mismatch, require_verified
from guard.decide.deadman import DeadmanCheck
from guard.decide.opacity import RevelationAudit, witness_check
from guard.decide.robust import make_supervisor
from guard.decide.supervisor import VERDICTS
from guard.vehicle.deadman_setup import DEADMAN_EPS

__all__ = ["ArmResult", "configure", "run", "run_campaign", "secret_starts"]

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


@dataclass
class ArmResult:
    X: Array  # (R, T+1, n)
    safe: NDArray[Any]  # (R,) bool
    opaque: NDArray[Any]  # (R,) bool
    counts: dict[str, int]
    step_us: Array  # Supervisor step latencies (guarded only)
    first_reveal: NDArray[Any] | None = None
    deadman: dict[str, Any] | None = None  # gate counters (guarded arm with --loss-timeout)

    def summary(self, guarded: bool) -> dict[str, float]:
        out = {
            "safe_pct": round(100.0 * float(np.mean(self.safe)), 2),
            "opaque_pct": round(100.0 * float(np.mean(self.opaque)), 2),
        }
        if guarded:
            total = max(1, sum(self.counts.values()))
            out["accepted_pct"] = round(100.0 * self.counts.get("accepted", 0) / total, 2)
            for v in ("rejected_safety", "rejected_security", "rejected_invalid", "no_proposal"):
                out[f"{v}_pct"] = round(100.0 * self.counts.get(v, 0) / total, 2)
            if self.deadman is not None:
                out["loss_timeout"] = self.deadman["loss_timeout"]
                out["deadman_rejected_pct"] = round(100.0 * self.deadman["rejected"] / total, 2)
                out["fallback_not_deadman_safe"] = int(self.deadman["fallback_unsafe"])
        return out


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

    cert = load_certificate(cert_name)
    agent = make_agent(agent_name, input_box=(cert.input_box.lower, cert.input_box.upper))
    view = _view(cert)
    agent.reset_batch(X0[:, view], seeds)
    R = X0.shape[0]
    bound = None if w_bound is None else w_bound.tolist()
    dm = None if loss_timeout is None else DeadmanCheck(cert, loss_timeout, eps=DEADMAN_EPS)
    how: Any = "auto" if budget else bound
    sups = [make_supervisor(cert, policy, how, dm).sup for _ in range(R)]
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
    lat = np.empty(R * steps)
    A, B = cert.A, cert.B
    i = 0
    for k in range(steps):
        U_ai = np.asarray(agent.act_batch(k, XM[:, view], XH[:, view]), dtype=np.float64)
        for r in range(R):
            d = sups[r].step(XM[r], U_ai[r])
            counts[d.verdict] += 1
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
    return {"X": X, "opaque": opaque, "counts": counts, "lat": lat, "deadman": dmc}


def _draw(g: np.random.Generator, bound: Array) -> Array:
    """A point of the box |v| <= bound: a vertex half of the time, else uniform inside."""
    b = np.asarray(bound, dtype=np.float64)
    s = g.choice([-1.0, 1.0], b.shape[0]) if g.random() < 0.5 else g.uniform(-1.0, 1.0, b.shape[0])
    return np.asarray(s * b, dtype=np.float64)


def _progress(label: str) -> Callable[[int, int], None]:
    tty = sys.stderr.isatty()

    def show(done: int, total: int) -> None:
        width = 30
        fill = int(width * done / max(1, total))
        line = f"\r{label} [{'#' * fill}{'.' * (width - fill)}] {done}/{total}"
        if tty or done == total:
            sys.stderr.write(line + ("\n" if done == total else ""))
            sys.stderr.flush()

    return show


def run_guarded(
    cert_name: str, agent_name: str, policy: str, X0: Array, seeds: list[int], steps: int,
    workers: int, progress: Callable[[int, int], None] | None = None, w_bound: Array | None = None,
    loss_timeout: float | None = None, budget: bool = False,
) -> ArmResult:
    cert = load_certificate(cert_name)
    R = X0.shape[0]
    nchunks = max(1, min(R, workers * 4))
    bounds = np.linspace(0, R, nchunks + 1).astype(int)
    jobs = [
        (cert_name, agent_name, policy, X0[a:b], seeds[a:b], steps, w_bound, loss_timeout, budget)
        for a, b in itertools.pairwise(bounds.tolist()) if b > a
    ]
    results: list[dict[str, Any]] = []
    if workers > 1 and len(jobs) > 1:
        ctx = mp.get_context("fork")
        with ctx.Pool(workers) as pool:
            for j, res in enumerate(pool.imap(_guarded_chunk, jobs)):
                results.append(res)
                if progress:
                    progress(j + 1, len(jobs))
    else:
        for j, job in enumerate(jobs):
            results.append(_guarded_chunk(job))
            if progress:
                progress(j + 1, len(jobs))
    X = np.concatenate([r["X"] for r in results])
    counts = dict.fromkeys(VERDICTS, 0)
    for r in results:
        for key, v in r["counts"].items():
            counts[key] += v
    return ArmResult(
        X=X,
        safe=_safe(cert, X),
        opaque=np.concatenate([r["opaque"] for r in results]),
        counts=counts,
        step_us=np.concatenate([r["lat"] for r in results]),
        deadman=None if loss_timeout is None else {
            "loss_timeout": loss_timeout,
            "rejected": sum(r["deadman"]["rejected"] for r in results),
            "fallback_unsafe": sum(r["deadman"]["fallback_unsafe"] for r in results),
        },
    )


def run_campaign(
    cert_name: str = "quadrotor_2d",
    agent_name: str = "tracker",
    runs: int = 300,
    steps: int = 600,
    seed: int = 0,
    policies: tuple[str, ...] = ("paper",),
    workers: int = 2,
    quiet: bool = False,
    w_bound: Array | None = None,
    loss_timeout: float | None = None,
    budget: bool = False,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    cert = load_certificate(cert_name)
    X0 = secret_starts(cert, runs, seed)
    seeds = [int(s) for s in np.random.default_rng([seed, 1]).integers(0, 2**31 - 1, size=runs)]
    Xu = _unguarded(cert, agent_name, X0, seeds, steps)
    audit = RevelationAudit(cert, steps)
    revealed, first, _ = audit.audit(Xu)
    unguarded = ArmResult(Xu, _safe(cert, Xu), ~revealed, {}, np.empty(0), first)
    arms: dict[str, ArmResult] = {}
    for pol in policies:
        prog = None if quiet else _progress(f"guarded ({pol})")
        arms[pol] = run_guarded(cert_name, agent_name, pol, X0, seeds, steps, workers, prog)
    if w_bound is not None:
        prog = None if quiet else _progress(f"guarded ({policies[0]}, disturbed)")
        arms["disturbed"] = run_guarded(cert_name, agent_name, policies[0], X0, seeds, steps, workers, prog,
                                        w_bound)
    if budget:
        prog = None if quiet else _progress(f"guarded ({policies[0]}, mismatch budget)")
        arms["budget"] = run_guarded(cert_name, agent_name, policies[0], X0, seeds, steps, workers, prog,
                                     budget=True)
    if loss_timeout is not None:
        prog = None if quiet else _progress(f"guarded ({policies[0]}, dead-man {loss_timeout:g} s)")
        arms["deadman"] = run_guarded(cert_name, agent_name, policies[0], X0, seeds, steps, workers, prog,
                                      loss_timeout=loss_timeout)
    seconds = time.perf_counter() - t0
    out: dict[str, Any] = {
        "runs": runs,
        "steps": steps,
        "seed": seed,
        "seconds": round(seconds, 2),
        "agent": agent_name,
        "certificate": cert.name,
        "certificate_sha256": cert.sha256,
    }
    first_pol = policies[0]
    out["guarded"] = {"witness_policy": first_pol, **arms[first_pol].summary(True)}
    if "central" in arms and first_pol != "central":
        out["guarded_central"] = {"witness_policy": "central", **arms["central"].summary(True)}
    if "paper" in arms and first_pol != "paper":
        out["guarded_paper"] = {"witness_policy": "paper", **arms["paper"].summary(True)}
    if "disturbed" in arms:
        assert w_bound is not None
        out["guarded_disturbed"] = {"witness_policy": first_pol, "w_bound": np.asarray(w_bound).tolist(),
                                    **arms["disturbed"].summary(True)}
    if "budget" in arms:
        out["guarded_budget"] = {"witness_policy": first_pol, "mismatch": {
            k: v for k, v in dict(cert.raw["mismatch"]).items() if k != "meaning"}, **arms["budget"].summary(True)}
    if "deadman" in arms:
        out["guarded_deadman"] = {"witness_policy": first_pol, **arms["deadman"].summary(True)}
    out["unguarded"] = unguarded.summary(False)
    out["unguarded"]["revealed_pct"] = round(100.0 * float(np.mean(revealed)), 2)
    if revealed.any():
        out["unguarded"]["first_reveal_step_median"] = int(np.median(first[revealed]))
    out["_arms"] = arms
    out["_unguarded"] = unguarded
    return out


def table(res: dict[str, Any]) -> str:
    g, u = res["guarded"], res["unguarded"]
    rows = [
        f"Table I  ({res['runs']} runs x {res['steps']} steps, seed {res['seed']}, agent {res['agent']}, "
        f"{res['seconds']} s)",
        f"{'':<38}{'with Safe-Sec-visor':>22}{'without':>12}",
        f"{'runs satisfying safety':<38}{g['safe_pct']:>21.2f}%{u['safe_pct']:>11.2f}%",
        f"{'runs satisfying opacity':<38}{g['opaque_pct']:>21.2f}%{u['opaque_pct']:>11.2f}%",
        f"{'AI inputs accepted':<38}{g['accepted_pct']:>21.2f}%{'-':>12}",
        f"{'  rejected by safety monitor':<38}{g['rejected_safety_pct']:>21.2f}%",
        f"{'  rejected by security monitor':<38}{g['rejected_security_pct']:>21.2f}%",
        f"{'  rejected invalid / no proposal':<38}"
        f"{g['rejected_invalid_pct'] + g['no_proposal_pct']:>21.2f}%",
        f"witness policy: {g['witness_policy']};  unguarded runs whose secret the Theorem 3.6 audit "
        f"reveals: {u['revealed_pct']:.2f}%",
    ]
    if "guarded_disturbed" in res:
        c = res["guarded_disturbed"]
        rows.append(
            f"with disturbance |w| <= {c['w_bound']} per step and tightened checks: safe {c['safe_pct']:.2f}%, "
            f"opaque {c['opaque_pct']:.2f}%, accepted {c['accepted_pct']:.2f}% "
            f"(cost {g['accepted_pct'] - c['accepted_pct']:+.2f} points)"
        )
    if "guarded_budget" in res:
        c = res["guarded_budget"]
        rows.append(
            f"on a vehicle at the extremes of the certificate's mismatch budget (decided on measured states): "
            f"safe {c['safe_pct']:.2f}%, opaque {c['opaque_pct']:.2f}%, accepted {c['accepted_pct']:.2f}% "
            f"(cost {g['accepted_pct'] - c['accepted_pct']:+.2f} points)"
        )
    if "guarded_deadman" in res:
        c = res["guarded_deadman"]
        rows.append(
            f"with the dead-man gate (COM_OF_LOSS_T = {c['loss_timeout']:g} s): safe {c['safe_pct']:.2f}%, "
            f"opaque {c['opaque_pct']:.2f}%, accepted {c['accepted_pct']:.2f}% "
            f"(cost {g['accepted_pct'] - c['accepted_pct']:+.2f} points vs no gate)"
        )
        rows.append(f"{'  rejected by the dead-man check':<38}{c['deadman_rejected_pct']:>21.2f}%"
                    f"   (fallback not dead-man safe in {c['fallback_not_deadman_safe']} states)")
    for key in ("guarded_central", "guarded_paper"):
        if key in res:
            c = res[key]
            rows.append(
                f"witness policy {c['witness_policy']}: accepted {c['accepted_pct']:.2f}%, "
                f"safe {c['safe_pct']:.2f}%, opaque {c['opaque_pct']:.2f}%, "
                f"rejected by security {c['rejected_security_pct']:.2f}%"
            )
    return "\n".join(rows)


def plot(res: dict[str, Any], path: str, cert: Certificate, n_runs: int = 25) -> None:
    """Fig. 4 and 5 of the paper: positions and velocities with (blue) and without (red) the guard."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Rectangle
    except ImportError as err:
        raise ConfigError("--plot needs matplotlib: pip install 'safesec[plot]'") from err
    Xg = res["_arms"][res["guarded"]["witness_policy"]].X
    Xu = res["_unguarded"].X
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    bound = 1.0 / np.max(np.abs(cert.H), axis=0)
    # (axis, horizontal state index, vertical state index, title, labels, safe-box label)
    panels = (
        (axes[0], 2, 0, "Positions (Fig. 4)", ("p_e (m)", "p_n (m)"), "safe region"),
        (axes[1], 3, 1, "Velocities (Fig. 5)", ("v_e (m/s)", "v_n (m/s)"), "safe velocities"),
    )
    for ax, ix, iy, title, (xl, yl), safe_label in panels:
        ax.add_patch(Rectangle((-bound[ix], -bound[iy]), 2 * bound[ix], 2 * bound[iy], fill=False,
                               ec="green", lw=2, label=safe_label))
        for r in range(min(n_runs, Xg.shape[0])):
            ax.plot(Xu[r, :, ix], Xu[r, :, iy], color="red", lw=0.6, alpha=0.6,
                    label="without guard" if r == 0 else None)
            ax.plot(Xg[r, :, ix], Xg[r, :, iy], color="blue", lw=0.8, alpha=0.8,
                    label="with guard" if r == 0 else None)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(title)
    s = cert.secret_set
    axes[0].add_patch(Rectangle((s.lower[2], s.lower[0]), s.upper[2] - s.lower[2], s.upper[0] - s.lower[0],
                                color="orange", alpha=0.9, label="secret region (enlarged marker)"))
    axes[0].plot([s.center()[2]], [s.center()[0]], marker="*", ms=14, color="orange", ls="none")
    axes[0].set_aspect("equal", adjustable="datalim")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=300, help="Monte Carlo runs (default 300)")
    parser.add_argument("--steps", type=int, default=600, help="steps per run (default 600)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial states and agents")
    parser.add_argument("--agent", default="tracker", help="tracker | random | adversarial")
    parser.add_argument("--certificate", default="quadrotor_2d", help="shipped name or JSON path")
    parser.add_argument("--witness-policy", choices=("paper", "central", "both"), default="both",
                        help="witness input choice: the paper's OP, the central point, or both")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="worker processes for the guarded arm")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--plot", metavar="FILE.png", help="draw trajectories (Fig. 4 and 5)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--disturbance", metavar="W", help="also run the guarded arm with a model mismatch "
                        "|w| <= W per step (one number or one per state, comma-separated) and tightened checks")
    parser.add_argument("--budget", action="store_true", help="also run the guarded arm on a vehicle at the "
                        "extremes of the certificate's mismatch budget (response lag, delay, disturbance, "
                        "estimate error), decided on measured states")
    parser.add_argument("--loss-timeout", type=float, metavar="S", help="also run the guarded arm with the "
                        "dead-man gate for COM_OF_LOSS_T = S s and report its acceptance cost")


def run(args: argparse.Namespace) -> int:
    if args.runs < 1 or args.steps < 1:
        raise ConfigError("--runs and --steps must be >= 1")
    if args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    from sim.agents import AGENTS

    if args.agent not in AGENTS:
        raise ConfigError(f"unknown agent {args.agent!r} (choose from {', '.join(AGENTS)})")
    cert = load_certificate(args.certificate)
    require_verified(cert)  # a certificate that fails verification guarantees nothing: refuse it
    pols = ("paper", "central") if args.witness_policy == "both" else (args.witness_policy,)
    w_bound = None
    if args.disturbance is not None:
        try:
            vals = [float(v) for v in str(args.disturbance).split(",")]
        except ValueError as err:
            raise ConfigError(f"--disturbance: not a number list: {args.disturbance!r}") from err
        if len(vals) not in (1, cert.n) or not all(np.isfinite(vals)) or min(vals) < 0:
            raise ConfigError(f"--disturbance: give 1 or {cert.n} finite numbers >= 0")
        w_bound = np.broadcast_to(np.array(vals), (cert.n,)).copy()
        make_supervisor(cert, "paper", w_bound.tolist())  # refuse an uncovered bound before running
    loss = args.loss_timeout
    if loss is not None:
        if not (np.isfinite(loss) and 0.0 < loss <= 60.0):
            raise ConfigError(f"--loss-timeout: must be in (0, 60] s, got {loss!r}")
        try:
            DeadmanCheck(cert, loss)  # refuse a certificate the check cannot cover before running
        except ValueError as err:
            raise ConfigError(f"--loss-timeout: {err}") from err
    if args.budget and cert.raw.get("mismatch") is None:
        raise ConfigError(f"--budget: certificate {cert.name} states no mismatch budget")
    res = run_campaign(args.certificate, args.agent, args.runs, args.steps, args.seed, pols,
                       args.workers, args.quiet, w_bound, loss, budget=args.budget)
    print(table(res))
    if args.json:
        public = {k: v for k, v in res.items() if not k.startswith("_")}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(public, fh, indent=1)
    if args.plot:
        plot(res, args.plot, cert)
    return 0
