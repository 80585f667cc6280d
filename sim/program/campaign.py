"""``safesec campaign``: the paper's case study (Section IV, Table I), and campaigns of any size.

R runs of T steps from initial states drawn uniformly from X0 cap Xs (the secret starts), the same
agent and seeds with and without the guard:

* unguarded: the agent's proposal is applied to the model directly (a proposal outside U or
  non-finite is clipped into U / zeroed, as an autopilot would saturate it); a run is safe if every
  state satisfies H x <= 1; it is opaque unless the Theorem 3.6 audit reveals its secret;
* guarded: Algorithm 1 decides every step; a run is safe likewise and opaque if its witness passes
  :func:`guard.decide.opacity.witness_check`.

The runs are stepped in batches (:mod:`sim.program.batch`: the decisions of one scalar
:class:`guard.Supervisor` per run, bit for bit) in chunks of runs (:mod:`sim.program.chunks`: run i's
initial state and seed depend on i only) on an executor (:mod:`sim.program.executors`: this process,
local processes or a Dask cluster); the figures are exact integer sums over runs, so the JSON is the
same whatever the executor, worker count or chunk size (``seconds`` aside). ``--witness-policy
both`` runs the guarded arm with the paper's OP and with the central witness (``guarded_central``).
``--disturbance W`` adds the guarded arm under a model mismatch with tightened checks
(``guarded_disturbed``). ``--budget`` adds the guarded arm on a vehicle at the extremes of the
certificate's mismatch budget (:mod:`certificates.mismatch`: per run a response time constant, per
step the delay, the process disturbance and the estimate error at a vertex of their bounds or inside;
the guard and the agent see the measured state, the acceptance levels are the budget's; safety and
the witness are judged on the true state; ``guarded_budget``). That arm is stepped by the scalar
campaign (one Supervisor per run) inside each chunk. ``--loss-timeout S`` adds the guarded arm with the dead-man gate
(:class:`guard.decide.deadman.DeadmanCheck` for COM_OF_LOSS_T = S and the sim's Hold model): its acceptance
cost, the share of steps rejected by the gate (verdict ``rejected_safety``, reason ``dead-man: ...``)
and the states where the certified fallback itself is not dead-man safe (``guarded_deadman``).
``--sweep`` runs a grid of settings (:mod:`sim.program.sweep`); ``--runs-out`` keeps per-run results.
Every rate in the JSON has a 95 % interval beside it (``ci95``, with the number of runs).

:func:`run_guarded` / :func:`_guarded_chunk` are the scalar campaign (one Supervisor per run, one
step at a time), kept as the reference the batched engine is tested and benchmarked against.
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
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate, load_certificate
from certificates.errors import ConfigError
from certificates.verify import require_verified
from guard.decide.deadman import DeadmanCheck
from guard.decide.robust import make_supervisor
from guard.decide.supervisor import VERDICTS
from sim.program.chunks import (
    ArmSpec,
    ArmTotals,
    CampaignSpec,
    ChunkResult,
    campaign_seeds,
    deadman_hold,
    mean_ci,
    run_chunk,
    wilson,
)
from sim.program.executors import parse_executor, run_jobs
from sim.program.outputs import check_output, pyplot
from sim.program.scalar import _draw, _guarded_chunk, _safe, _sanitize, _unguarded, _view, secret_starts
from sim.program.sweep import KEYS, parse_sweeps, plot_sweep, sweep_table

__all__ = ["ArmResult", "configure", "run", "run_campaign", "secret_starts"]
# the scalar campaign's names, re-exported (tests and callers import them from here)
_SCALAR = (_draw, _guarded_chunk, _safe, _sanitize, _unguarded, _view)

Array = NDArray[np.float64]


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


def _arm_specs(policies: tuple[str, ...], w_bound: Array | None, loss_timeout: float | None,
               budget: bool = False, hold_model: str = "sim") -> tuple[ArmSpec, ...]:
    arms = [ArmSpec(pol, pol) for pol in policies]
    if w_bound is not None:
        arms.append(ArmSpec("disturbed", policies[0], tuple(float(v) for v in np.asarray(w_bound).tolist())))
    if loss_timeout is not None:
        arms.append(ArmSpec("deadman", policies[0], None, float(loss_timeout), hold_model=hold_model))
    if budget:
        arms.append(ArmSpec("budget", policies[0], budget=True))
    return tuple(arms)


def default_chunk(runs: int, executor: str, workers: int, parts: int = 1) -> int:
    """Runs per chunk: up to 1000 (about 50 MB of arrays per arm in 2D). On a parallel executor, where
    each arm of a chunk (``parts`` of them) is a job of its own, at least one job per worker and no
    smaller chunks than that: a batch's cost per run-step falls with its size, so Table I on two
    workers is one chunk whose two arms run side by side. The results do not depend on it."""
    if executor == "local":
        return max(1, min(runs, 1000))
    return max(1, min(runs, 1000, -(-runs * parts // max(1, workers))))


def arm_parts(spec: CampaignSpec) -> list[CampaignSpec]:
    """The spec split into one spec per arm (the guarded arms in order, then the unguarded arm,
    which costs least: the longest jobs first): each is a job of its own, run on the same runs;
    merged, their chunks are the whole spec's (:func:`run_chunk` runs the arms independently)."""
    parts = [replace(spec, arms=(arm,), unguarded=False) for arm in spec.arms]
    return parts + ([replace(spec, arms=(), unguarded=True)] if spec.unguarded else [])


def _rate(k: int, n: int) -> float:
    return round(100.0 * (k / n), 2) if n else 0.0


def summarize(tot: ArmTotals, guarded: bool, loss_timeout: float | None = None) -> dict[str, Any]:
    """The JSON block of one arm (the figures of :meth:`ArmResult.summary`, from exact totals), and
    a 95 % interval beside every rate: Wilson over runs for run rates, over the per-run rates for
    step rates (``ci95``)."""
    out: dict[str, Any] = {"safe_pct": _rate(tot.safe, tot.runs), "opaque_pct": _rate(tot.opaque, tot.runs)}
    ci: dict[str, Any] = {"runs": tot.runs, "safe_pct": list(wilson(tot.safe, tot.runs)),
                          "opaque_pct": list(wilson(tot.opaque, tot.runs))}
    if guarded:
        total = max(1, sum(tot.counts.values()))
        out["accepted_pct"] = round(100.0 * tot.counts.get("accepted", 0) / total, 2)
        for v in ("rejected_safety", "rejected_security", "rejected_invalid", "no_proposal"):
            out[f"{v}_pct"] = round(100.0 * tot.counts.get(v, 0) / total, 2)
        steps = tot.steps // max(1, tot.runs)
        for v in ("accepted", "rejected_safety", "rejected_security", "rejected_invalid", "no_proposal"):
            ci[f"{v}_pct"] = list(mean_ci(tot.counts[v], tot.sq_counts[v], tot.runs, steps))
        if loss_timeout is not None:
            out["loss_timeout"] = loss_timeout
            out["deadman_rejected_pct"] = round(100.0 * tot.deadman_rejected / total, 2)
            out["fallback_not_deadman_safe"] = int(tot.fallback_unsafe)
    else:
        out["revealed_pct"] = _rate(tot.revealed, tot.runs)
        ci["revealed_pct"] = list(wilson(tot.revealed, tot.runs))
        med = tot.first_reveal_median()
        if med is not None:
            out["first_reveal_step_median"] = med
    out["ci95"] = ci
    return out


class _RunWriter:
    """Per-run results as JSON lines (or Parquet, with the parquet extra), in run order."""

    FIELDS = ("arm", "run", "seed", *VERDICTS, "safe", "opaque", "revealed", "max_barrier", "max_hx",
              "deadman_rejected", "fallback_not_deadman_safe")

    def __init__(self, path: str) -> None:
        self.path = path
        self._pq: Any = None
        self._schema: Any = None
        if path.endswith(".parquet"):
            try:
                import pyarrow.parquet as pq
            except ImportError as err:
                raise ConfigError("--runs-out FILE.parquet needs pyarrow: pip install 'safesec[parquet]', "
                                  "or use FILE.jsonl") from err
            self._fh = None
            self._schema = self._parquet_schema()
            self._pq = pq.ParquetWriter(path, self._schema)  # opened now, as the JSON lines' file
        else:
            self._fh = open(path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())

    def add(self, chunk: ChunkResult, arms: list[tuple[str, str]]) -> None:
        """The chunk's rows, run by run and within a run arm by arm (``arms``: (name, label)), so the
        file is the same whatever the chunk size."""
        rows = []
        for j in range(chunk.stop - chunk.start):
            for name, label in arms:
                ra = chunk.arms[name]
                guarded = ra.revealed is None
                row: dict[str, Any] = {"arm": label, "run": chunk.start + j, "seed": int(chunk.seeds[j])}
                for i, v in enumerate(VERDICTS):
                    row[v] = int(ra.counts[j, i]) if guarded else None
                row["safe"] = bool(ra.safe[j])
                row["opaque"] = bool(ra.opaque[j])
                row["revealed"] = None if ra.revealed is None else bool(ra.revealed[j])
                row["max_barrier"] = float(ra.max_barrier[j])
                row["max_hx"] = float(ra.max_hx[j])
                row["deadman_rejected"] = int(ra.deadman_rejected[j]) if guarded else None
                row["fallback_not_deadman_safe"] = int(ra.fallback_unsafe[j]) if guarded else None
                rows.append(row)
        if self._fh is not None:
            self._fh.write("".join(json.dumps(r) + "\n" for r in rows))
        else:
            self._write_parquet(rows)

    @staticmethod
    def _parquet_schema() -> Any:
        """The Parquet columns, typed as the JSON lines' values (a null where an arm has no such
        figure: the unguarded arm's verdict counts, a guarded arm's ``revealed``), so every chunk's
        table has the same schema whichever arms it holds."""
        import pyarrow as pa

        types = {"arm": pa.string(), "run": pa.int64(), "seed": pa.int64(), "safe": pa.bool_(),
                 "opaque": pa.bool_(), "revealed": pa.bool_(), "max_barrier": pa.float64(),
                 "max_hx": pa.float64()}
        return pa.schema([(f, types.get(f, pa.int64())) for f in _RunWriter.FIELDS])

    def _write_parquet(self, rows: list[dict[str, Any]]) -> None:
        import pyarrow as pa

        self._pq.write_table(pa.Table.from_pylist(rows, schema=self._schema))

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
        if self._pq is not None:
            self._pq.close()


def run_specs(
    specs: list[CampaignSpec],
    executor: str = "local",
    workers: int = 1,
    chunk_size: int | None = None,
    quiet: bool = False,
    runs_out: str | None = None,
    labels: dict[tuple[int, str], str] | None = None,
) -> list[dict[str, ArmTotals]]:
    """Every spec's runs in chunks on ``executor``, each arm of a chunk a job of its own (so two
    workers step Table I's guarded and unguarded arms side by side); per spec, the totals of each
    arm. Per-run rows go to ``runs_out`` in (spec, run) order whatever order the jobs finish in."""
    jobs: list[tuple[Any, ...]] = []
    job_chunk: list[int] = []  # the chunk each job (one arm of a chunk) belongs to
    owner: list[int] = []  # the spec of each chunk
    chunk_runs: list[int] = []
    parts_left: list[int] = []
    for si, spec in enumerate(specs):
        seeds = campaign_seeds(spec.runs, spec.seed)
        parts = arm_parts(spec)
        size = chunk_size or default_chunk(spec.runs, executor, workers, len(parts))
        for a in range(0, spec.runs, size):
            b = min(spec.runs, a + size)
            for part in parts:
                jobs.append((part, a, b, seeds[a:b]))
                job_chunk.append(len(owner))
            owner.append(si)
            chunk_runs.append(b - a)
            parts_left.append(len(parts))
    totals: list[dict[str, ArmTotals]] = [
        {**({"unguarded": ArmTotals()} if s.unguarded else {}), **{a.name: ArmTotals() for a in s.arms}}
        for s in specs
    ]
    writer = None if runs_out is None else _RunWriter(runs_out)
    partial: dict[int, ChunkResult] = {}
    pending: dict[int, ChunkResult] = {}
    next_out = 0
    done_runs = 0
    total_runs = sum(chunk_runs)
    prog = None if quiet else _progress("campaign runs")

    def consume(i: int, res: ChunkResult) -> None:
        nonlocal next_out, done_runs
        ci = job_chunk[i]
        whole = partial.setdefault(ci, res)  # the chunk's first arm to finish holds the others
        if whole is not res:
            whole.arms.update(res.arms)
            whole.stats.update(res.stats)
        parts_left[ci] -= 1
        if parts_left[ci]:
            return
        del partial[ci]
        spec = specs[owner[ci]]
        for name, tot in totals[owner[ci]].items():
            tot.add(whole.arms[name], spec.steps, whole.stats.get(name))
        if writer is not None:
            # keep the per-run arrays only until the rows before them are written
            pending[ci] = whole
            while next_out in pending:
                r = pending.pop(next_out)
                si = owner[next_out]
                writer.add(r, [(name, name if labels is None else labels.get((si, name), name)) for name in totals[si]])
                next_out += 1
        done_runs += chunk_runs[ci]
        if prog:
            prog(done_runs, total_runs)  # a run is done when every arm of it is

    try:
        run_jobs(run_chunk, jobs, executor, workers, consume=consume)
    finally:
        if writer is not None:
            writer.close()
    return totals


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
    executor: str = "local",
    chunk_size: int | None = None,
    runs_out: str | None = None,
    keep: int = 25,
    budget: bool = False,
    hold_model: str = "sim",
    unguarded: bool = True,
) -> dict[str, Any]:
    """Table I: the unguarded arm and the guarded arms (one per witness policy, plus the disturbed
    and dead-man arms when asked), batched, in chunks on ``executor``. The figures are those of the
    scalar Supervisor (module docstring); ``keep`` runs' trajectories are kept for the plot.
    ``unguarded`` False: the guarded arms only (``"unguarded"`` is then None; the guarded figures
    are the same runs' as with it)."""
    t0 = time.perf_counter()
    cert = load_certificate(cert_name)
    arms = _arm_specs(policies, w_bound, loss_timeout, budget, hold_model)
    spec = CampaignSpec(cert_name, agent_name, runs, steps, seed, arms, unguarded, keep)
    tot = run_specs([spec], executor, workers, chunk_size, quiet, runs_out)[0]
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
    out["guarded"] = {"witness_policy": first_pol, **summarize(tot[first_pol], True)}
    if "central" in tot and first_pol != "central":
        out["guarded_central"] = {"witness_policy": "central", **summarize(tot["central"], True)}
    if "paper" in tot and first_pol != "paper":
        out["guarded_paper"] = {"witness_policy": "paper", **summarize(tot["paper"], True)}
    if "disturbed" in tot:
        assert w_bound is not None
        out["guarded_disturbed"] = {"witness_policy": first_pol, "w_bound": np.asarray(w_bound).tolist(),
                                    **summarize(tot["disturbed"], True)}
    if "deadman" in tot:
        out["guarded_deadman"] = {"witness_policy": first_pol, **summarize(tot["deadman"], True, loss_timeout)}
        out["deadman_hold_model"] = hold_model
    if "budget" in tot:
        out["guarded_budget"] = {"witness_policy": first_pol, "mismatch": {
            k: v for k, v in dict(cert.raw["mismatch"]).items() if k != "meaning"}, **summarize(tot["budget"], True)}
    out["unguarded"] = summarize(tot["unguarded"], False) if unguarded else None
    out["engine"] = {name: {"run_steps_batched": t.stats.batched, "run_steps_batched_osqp": t.stats.scalar_osqp,
                            "run_steps_scalar": t.stats.scalar_uncertain}
                     for name, t in tot.items() if name != "unguarded"}

    def traj(t: ArmTotals) -> Array:
        return np.concatenate(t.traj) if t.traj else np.empty((0, steps + 1, cert.n))

    out["_arms"] = {name: ArmResult(traj(t), np.empty(0, bool), np.empty(0, bool), dict(t.counts), np.empty(0))
                    for name, t in tot.items() if name != "unguarded"}
    if unguarded:
        out["_unguarded"] = ArmResult(traj(tot["unguarded"]), np.empty(0, bool), np.empty(0, bool), {}, np.empty(0))
    return out


def table(res: dict[str, Any]) -> str:
    g, u = res["guarded"], res["unguarded"]

    def without(key: str) -> str:  # the unguarded arm's column ("not run" with --guarded-only)
        return f"{'-':>12}" if u is None else f"{u[key]:>11.2f}%"

    rows = [
        f"Table I  ({res['runs']} runs x {res['steps']} steps, seed {res['seed']}, agent {res['agent']}, "
        f"{res['seconds']} s)",
        f"{'':<38}{'with Safe-Sec-visor':>22}{'without':>12}",
        f"{'runs satisfying safety':<38}{g['safe_pct']:>21.2f}%{without('safe_pct')}",
        f"{'runs satisfying opacity':<38}{g['opaque_pct']:>21.2f}%{without('opaque_pct')}",
        f"{'AI inputs accepted':<38}{g['accepted_pct']:>21.2f}%{'-':>12}",
        f"{'  rejected by safety monitor':<38}{g['rejected_safety_pct']:>21.2f}%",
        f"{'  rejected by security monitor':<38}{g['rejected_security_pct']:>21.2f}%",
        f"{'  rejected invalid / no proposal':<38}"
        f"{g['rejected_invalid_pct'] + g['no_proposal_pct']:>21.2f}%",
        f"witness policy: {g['witness_policy']};  unguarded runs whose secret the Theorem 3.6 audit "
        f"reveals: {u['revealed_pct']:.2f}%" if u is not None else
        f"witness policy: {g['witness_policy']};  the unguarded arm was not run (--guarded-only)",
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
            f"with the dead-man gate (COM_OF_LOSS_T = {c['loss_timeout']:g} s, {res.get('deadman_hold_model', 'sim')} "
            "Hold): "
            f"safe {c['safe_pct']:.2f}%, "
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
    plt = pyplot()
    from matplotlib.patches import Rectangle
    Xg = res["_arms"][res["guarded"]["witness_policy"]].X
    Xu = res["_unguarded"].X if "_unguarded" in res else None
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
            if Xu is not None:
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


def run_sweep(
    cert_name: str, combos: list[dict[str, Any]], runs: int, steps: int, seed: int, executor: str = "local",
    workers: int = 1, chunk_size: int | None = None, quiet: bool = False, runs_out: str | None = None,
    unguarded: bool = True,
) -> dict[str, Any]:
    """Every combination of :func:`sim.program.sweep.parse_sweeps` over the same runs: one spec per
    agent (its unguarded arm once, one guarded arm per other setting), all chunks on ``executor``."""
    t0 = time.perf_counter()
    cert = load_certificate(cert_name)
    agents = list(dict.fromkeys(c["agent"] for c in combos))
    specs: list[CampaignSpec] = []
    where: list[tuple[int, str]] = []
    labels: dict[tuple[int, str], str] = {}
    for si, agent in enumerate(agents):
        arms: list[ArmSpec] = []
        for c in combos:
            if c["agent"] != agent:
                continue
            name = f"g{len(arms)}"
            arms.append(ArmSpec(name, c["witness-policy"], c["disturbance"], c["loss-timeout"], bool(c["budget"])))
            where.append((si, name))
            labels[(si, name)] = (f"{agent}/{c['witness-policy']}/w={c['disturbance']}/"
                                  f"loss={c['loss-timeout']}" + ("/budget" if c["budget"] else "")).replace(" ", "")
        labels[(si, "unguarded")] = f"{agent}/unguarded"
        specs.append(CampaignSpec(cert_name, agent, runs, steps, seed, tuple(arms), unguarded, 0))
    totals = run_specs(specs, executor, workers, chunk_size, quiet, runs_out, labels)
    rows = []
    for (si, name), c in zip(where, combos, strict=True):
        rows.append({
            "agent": c["agent"], "witness_policy": c["witness-policy"],
            "disturbance": None if c["disturbance"] is None else list(c["disturbance"]),
            "loss_timeout": c["loss-timeout"], "budget": bool(c["budget"]),
            "guarded": summarize(totals[si][name], True, c["loss-timeout"]),
            "unguarded": summarize(totals[si]["unguarded"], False) if unguarded else None,
        })
    return {
        "runs": runs, "steps": steps, "seed": seed, "seconds": round(time.perf_counter() - t0, 2),
        "certificate": cert.name, "certificate_sha256": cert.sha256,
        "sweep": {"keys": list(KEYS), "rows": rows},
    }


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=300, help="Monte Carlo runs (default 300)")
    parser.add_argument("--steps", type=int, default=600, help="steps per run (default 600)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial states and agents")
    parser.add_argument("--agent", default="tracker", help="tracker | random | adversarial")
    parser.add_argument("--certificate", default="quadrotor_2d", help="shipped name or JSON path")
    parser.add_argument("--witness-policy", choices=("paper", "central", "both"), default="both",
                        help="witness input choice: the paper's OP, the central point, or both")
    parser.add_argument("--executor", default="local", metavar="E",
                        help="where the chunks of runs are stepped: local (this process, default), processes "
                        "(--workers local processes), dask (a Dask LocalCluster of --workers processes) or "
                        "dask://HOST:PORT (an existing Dask scheduler; its workers need safesec installed). "
                        "The results are identical with every executor")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="worker processes for --executor processes or dask")
    parser.add_argument("--chunk-size", type=int, metavar="N",
                        help="runs per chunk (default up to 1000; the results do not depend on it)")
    parser.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2",
                        help="run every value of KEY (agent, disturbance, witness-policy, loss-timeout, budget=on,off; "
                        "several --sweep make a grid) and print one table with 95 %% intervals")
    parser.add_argument("--runs-out", metavar="FILE", help="per-run results (seed, verdict counts, safe, opaque, "
                        "revealed, max barrier, max H x) as JSON lines, or Parquet for FILE.parquet "
                        "(the parquet extra)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--plot", metavar="FILE.png", help="draw trajectories (Fig. 4 and 5), or the sweep's rates")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--guarded-only", action="store_true", help="skip the unguarded arm (the same runs "
                        "without the guard, the comparison of Table I): the guarded figures are unchanged; "
                        "\"unguarded\" is null in --json")
    parser.add_argument("--disturbance", metavar="W", help="also run the guarded arm with a model mismatch "
                        "|w| <= W per step (one number or one per state, comma-separated) and tightened checks")
    parser.add_argument("--loss-timeout", type=float, metavar="S", help="also run the guarded arm with the "
                        "dead-man gate for COM_OF_LOSS_T = S s and report its acceptance cost")
    parser.add_argument("--hold-model", choices=("sim", "px4"), default="sim",
                        help="the Hold the dead-man gate assumes after the loss: the sim's PD law (default) or "
                        "PX4's own braking (navigator's loiter point v^2/(2 MPC_ACC_HOR) + 0.6 s v, a jerk-limited "
                        "approach, the loss acted on by the commander at 10 Hz); same MPC_ACC_HOR")
    parser.add_argument("--budget", action="store_true", help="also run the guarded arm on a vehicle at the "
                        "extremes of the certificate's mismatch budget (response lag, delay, disturbance, "
                        "estimate error), decided on measured states")


def run(args: argparse.Namespace) -> int:
    if args.runs < 1 or args.steps < 1:
        raise ConfigError("--runs and --steps must be >= 1")
    if args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise ConfigError("--chunk-size must be >= 1")
    parse_executor(args.executor)
    for path, flag in ((args.json, "--json"), (args.runs_out, "--runs-out"), (args.plot, "--plot")):
        check_output(path, flag)  # before the campaign, not after it
    if args.plot:
        pyplot()  # the plotting library, before the campaign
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
            DeadmanCheck(cert, loss, deadman_hold(args.hold_model))  # refuse an uncovered certificate now
        except ValueError as err:
            raise ConfigError(f"--loss-timeout: {err}") from err
    if args.executor.startswith("dask"):
        try:
            import distributed  # noqa: F401
        except ImportError as err:
            raise ConfigError("--executor dask needs Dask: pip install 'safesec[cluster]'") from err
    if args.sweep and args.hold_model != "sim":
        raise ConfigError("--hold-model px4 does not combine with --sweep: run one campaign per Hold model")
    if args.budget and cert.raw.get("mismatch") is None:
        raise ConfigError(f"--budget: certificate {cert.name} states no mismatch budget")
    if args.sweep:
        base = {"agent": [args.agent], "witness-policy": list(pols),
                "disturbance": [None if w_bound is None else tuple(w_bound.tolist())], "loss-timeout": [loss],
                "budget": [bool(args.budget)]}
        combos = parse_sweeps(args.sweep, cert, base)
        res = run_sweep(args.certificate, combos, args.runs, args.steps, args.seed, args.executor, args.workers,
                        args.chunk_size, args.quiet, args.runs_out, not args.guarded_only)
        print(sweep_table(res))
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(res, fh, indent=1)
        if args.plot:
            plot_sweep(res, args.plot)
        return 0
    res = run_campaign(args.certificate, args.agent, args.runs, args.steps, args.seed, pols,
                       args.workers, args.quiet, w_bound, loss, args.executor, args.chunk_size, args.runs_out,
                       budget=args.budget, hold_model=args.hold_model, unguarded=not args.guarded_only)
    print(table(res))
    if args.json:
        public = {k: v for k, v in res.items() if not k.startswith("_")}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(public, fh, indent=1)
    if args.plot:
        plot(res, args.plot, cert)
    return 0
