"""``safesec bench``: performance figures, measured side by side in one run.

* ``step_us``: :meth:`guard.Supervisor.step` wall time (perf_counter_ns around the call) over
  >= 20,000 steps replayed from guarded campaign trajectories (the tracker agent, secret starts);
* ``cvxpy_step_us``: the same step written the way a user would with cvxpy (numpy safety check,
  then the OP of Algorithm 1 line 11 built and solved with cvxpy + Clarabel each step), on a
  sample of the steps that reach the OP; ``speedup_p50`` compares both on that same sample;
* ``campaign`` (with ``--campaign``): Table I timed whole, and ``batched_us_per_run_step`` /
  ``scalar_us_per_run_step`` / ``speedup``: the guarded arm per run-step, the batched engine against
  the scalar campaign, alternated in one run (:func:`bench_campaign`);
* ``decision`` (with ``--decision``): the guard's whole decision step, the Supervisor with the
  dead-man gate, for the paper's model and the response-lag certificates side by side
  (:mod:`sim.program.bench_decision`);
* ``e2e_us`` / ``lockstep_realtime_factor`` (with ``--e2e``): the whole stack, see
  :mod:`sim.program.bench_e2e` when present.

Percentiles, not means: the machines are shared and noisy. Nothing here asserts a target.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time
from typing import Any

import numpy as np

from certificates import load_certificate
from certificates.errors import ConfigError
from guard.decide.supervisor import EPS_B, Supervisor
from sim.program.outputs import check_output

__all__ = ["bench_campaign", "bench_supervisor", "configure", "run"]


def _pcts(a: np.ndarray) -> dict[str, float]:
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "max": round(float(np.max(a)), 2),
    }


def _trajectories(cert_name: str, runs: int, steps: int, seed: int, policy: str) -> list[dict[str, Any]]:
    """Guarded tracker runs: the (x, u_ai) sequences a Supervisor sees in the campaign."""
    from sim.agents import make_agent
    from sim.program.campaign import secret_starts

    cert = load_certificate(cert_name)
    X0 = secret_starts(cert, runs, seed)
    agent = make_agent("tracker", input_box=(cert.input_box.lower, cert.input_box.upper))
    out = []
    for r in range(runs):
        sup = Supervisor(cert, policy)  # type: ignore[arg-type]
        x = X0[r].copy()
        sup.reset(x)
        agent.reset(x, seed * 100003 + r)
        xs, us = [], []
        for k in range(steps):
            u_ai = np.asarray(agent.act(k, x), dtype=float)
            xs.append(x.copy())
            us.append(u_ai)
            d = sup.step(x, u_ai)
            x = cert.A @ x + cert.B @ d.u
        out.append({"x0": X0[r], "x": np.array(xs), "u": np.array(us)})
    return out


def _time_steps(cert_name: str, trajs: list[dict[str, Any]], policy: str) -> tuple[np.ndarray, list[tuple]]:
    cert = load_certificate(cert_name)
    lat: list[float] = []
    op_steps: list[tuple] = []  # (x, u_ai, xhat) of steps that reach the OP
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for tr in trajs:
            sup = Supervisor(cert, policy)  # type: ignore[arg-type]
            sup.reset(tr["x0"])
            for x, u in zip(tr["x"], tr["u"], strict=True):
                xh = sup.xhat
                t0 = time.perf_counter_ns()
                d = sup.step(x, u)
                lat.append((time.perf_counter_ns() - t0) / 1e3)
                if d.verdict in ("accepted", "rejected_security"):
                    op_steps.append((x, u, xh, d.verdict))
    finally:
        if gc_was:
            gc.enable()
    return np.array(lat), op_steps


def _cvxpy_step(cp: Any, cert: Any, Pinv: np.ndarray, Winv: np.ndarray, T: np.ndarray,
                x: np.ndarray, u_ai: np.ndarray, xh: np.ndarray) -> str:
    """Algorithm 1, lines 8-14, as a user would write it with cvxpy (problem built every step)."""
    xp = cert.A @ x + cert.B @ u_ai
    if xp @ Pinv @ xp - cert.c1 > 0:
        return "rejected_safety"
    uh = cp.Variable(cert.m)
    xhp = cert.A @ xh + cert.B @ uh
    z = cp.hstack([xp, xhp])
    cons = [cp.quad_form(T @ z, Winv) - cert.c2 <= 0, uh >= cert.input_box.lower, uh <= cert.input_box.upper]
    prob = cp.Problem(cp.Minimize(cp.norm(cert.C @ xp - cert.C @ xhp)), cons)
    prob.solve(solver="CLARABEL")
    return "accepted" if prob.status in ("optimal", "optimal_inaccurate") else "rejected_security"


def bench_supervisor(cert_name: str = "quadrotor_2d", steps_total: int = 24000, seed: int = 0,
                     policy: str = "paper", cvxpy_samples: int = 300) -> dict[str, Any]:
    steps = 600
    runs = max(1, -(-steps_total // steps))
    trajs = _trajectories(cert_name, runs, steps, seed, policy)
    _time_steps(cert_name, trajs[:2], policy)  # warm-up (imports, caches)
    lat, op_steps = _time_steps(cert_name, trajs, policy)
    out: dict[str, Any] = {
        "certificate": cert_name,
        "witness_policy": policy,
        "steps": int(lat.size),
        "step_us": _pcts(lat),
        "op_steps": len(op_steps),
    }
    try:
        import cvxpy as cp
    except ImportError:
        out["cvxpy_step_us"] = None
        out["note"] = "cvxpy not installed (extra 'synth'): no reference timing"
        return out
    if cvxpy_samples == 0 or not op_steps:
        out["cvxpy_step_us"] = None
        out["note"] = "no cvxpy reference timed (--cvxpy-samples 0 or no step reached the OP)"
        return out
    cert = load_certificate(cert_name)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(op_steps), size=min(cvxpy_samples, len(op_steps)), replace=False)
    sample = [op_steps[i] for i in sorted(idx)]
    Pinv = np.linalg.inv(cert.Q)
    Tm = np.block([[np.eye(cert.n), np.zeros((cert.n, cert.n))], [np.eye(cert.n), -np.eye(cert.n)]])
    W = Tm @ cert.Qo @ Tm.T
    Winv = np.linalg.inv((W + W.T) / 2)
    Winv = (Winv + Winv.T) / 2
    ref_lat, ours_lat, agree = [], [], 0
    refs = []
    for x, u, xh, _verdict in sample:
        t0 = time.perf_counter_ns()
        refs.append(_cvxpy_step(cp, cert, Pinv, Winv, Tm, x, u, xh))
        ref_lat.append((time.perf_counter_ns() - t0) / 1e3)
    sup = Supervisor(cert, policy)  # type: ignore[arg-type]
    for (x, u, xh, _verdict), v_ref in zip(sample, refs, strict=True):
        sup._xhat = np.array(xh)  # the same pair (x, x_hat) as the reference saw
        t0 = time.perf_counter_ns()
        d = sup.step(x, u)
        ours_lat.append((time.perf_counter_ns() - t0) / 1e3)
        agree += int(v_ref == d.verdict)
    ref = np.array(ref_lat)
    ours = np.array(ours_lat)
    out["cvxpy_step_us"] = {k: v for k, v in _pcts(ref).items() if k != "max"}
    out["same_sample_step_us"] = {k: v for k, v in _pcts(ours).items() if k != "max"}
    out["cvxpy_samples"] = len(sample)
    out["cvxpy_verdict_agreement"] = round(agree / max(1, len(sample)), 4)
    out["speedup_p50"] = round(float(np.percentile(ref, 50) / np.percentile(ours, 50)), 1)
    out["eps_b"] = EPS_B
    return out


def _children_cpu() -> float:
    """User + system CPU seconds of this process's finished (waited-for) children."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def bench_campaign(cert_name: str, seed: int = 0, scalar_runs: int = 40, repeats: int = 3) -> dict[str, Any]:
    """Table I (300 x 600, tracker, paper witness, guarded and unguarded arms) with the default
    executor, timed whole, and with both witness policies (the CLI's default), then both again on two
    local worker processes (each arm of the chunk a job: the arms side by side); then the guarded arm
    per run-step, batched engine (300 runs in one chunk) and scalar campaign (the first
    ``scalar_runs`` of them, one Supervisor per run) alternated ``repeats`` times in this process
    (best of each, wall and CPU time), each time also the guarded arm in one chunk of 1000 runs (a
    large campaign's default chunk; its best against the same scalar figure); and the peak of
    traced allocations while one chunk of 1000 runs x 600 steps is stepped (what one worker holds);
    and, from the fastest run of each chunk size, where its time went per run-step (a clock around
    each part: agent, Supervisor step, model, statistics)."""
    import tracemalloc

    from sim.agents.mlp import batch_activation
    from sim.program.campaign import _guarded_chunk, run_campaign, secret_starts
    from sim.program.chunks import ArmSpec, CampaignSpec, campaign_seeds, clear_scratch, run_chunk
    from sim.program.executors import limit_blas_threads

    limit_blas_threads()  # both sides alike
    runs, steps = 300, 600
    t0, c0 = time.perf_counter(), time.process_time()
    table = run_campaign(cert_name, "tracker", runs, steps, seed, quiet=True)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    run_campaign(cert_name, "tracker", runs, steps, seed, ("paper", "central"), quiet=True)  # the CLI's default
    seconds_both, cpu_both = time.perf_counter() - t0, time.process_time() - c0
    # the same on two local worker processes (each arm a job of its own), CPU time of the workers included
    par: dict[str, float] = {}
    for key, pols in (("", ("paper",)), ("_both_policies", ("paper", "central"))):
        t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu()
        same = run_campaign(cert_name, "tracker", runs, steps, seed, pols, workers=2, quiet=True, executor="processes")
        par[f"seconds{key}"] = round(time.perf_counter() - t0, 2)
        par[f"cpu_seconds{key}"] = round(time.process_time() - c0 + _children_cpu() - k0, 2)
        if key == "" and same["guarded"] != table["guarded"]:
            raise RuntimeError("bench: Table I on two worker processes differs from the local executor's")
    cert = load_certificate(cert_name)
    seeds = campaign_seeds(runs, seed)
    X0 = secret_starts(cert, runs, seed)
    spec = CampaignSpec(cert_name, "tracker", runs, steps, seed, (ArmSpec("paper", "paper"),), False)
    big = 1000
    spec_k = CampaignSpec(cert_name, "tracker", big, steps, seed, (ArmSpec("paper", "paper"),), False)
    seeds_k = campaign_seeds(big, seed)
    bw, bc, sw, sc, kw, kc = [], [], [], [], [], []
    parts: dict[str, dict[str, float]] = {}  # where the guarded arm's time goes, in the fastest repeat
    for _ in range(repeats):
        timers: dict[str, float] = {}
        w, c = time.perf_counter(), time.process_time()
        run_chunk(spec, 0, runs, seeds, timers)
        bw.append((time.perf_counter() - w) / (runs * steps))
        bc.append((time.process_time() - c) / (runs * steps))
        if bw[-1] == min(bw):
            parts[str(runs)] = {k: round(1e6 * v / (runs * steps), 3) for k, v in timers.items()}
        timers = {}
        w, c = time.perf_counter(), time.process_time()
        run_chunk(spec_k, 0, big, seeds_k, timers)  # a campaign's default chunk
        kw.append((time.perf_counter() - w) / (big * steps))
        kc.append((time.process_time() - c) / (big * steps))
        if kw[-1] == min(kw):
            parts[str(big)] = {k: round(1e6 * v / (big * steps), 3) for k, v in timers.items()}
        w, c = time.perf_counter(), time.process_time()
        _guarded_chunk((cert_name, "tracker", "paper", X0[:scalar_runs], seeds[:scalar_runs].tolist(), steps,
                        None, None))
        sw.append((time.perf_counter() - w) / (scalar_runs * steps))
        sc.append((time.process_time() - c) / (scalar_runs * steps))
    bw_k, bc_k = min(kw), min(kc)
    spec_big = CampaignSpec(cert_name, "tracker", big, steps, seed, (ArmSpec("paper", "paper"),), True)
    clear_scratch()  # the chunk's buffers are made inside the measurement
    tracemalloc.start()
    run_chunk(spec_big, 0, big, campaign_seeds(big, seed))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"runs": runs, "steps": steps, "agent": "tracker", "executor": "local", "workers": 1,
            "seconds": round(seconds, 2), "seconds_both_policies": round(seconds_both, 2),
            "processes_2_workers": par,
            "cpu_seconds": round(cpu, 2), "cpu_seconds_both_policies": round(cpu_both, 2),
            "accepted_pct": table["guarded"]["accepted_pct"],
            "batched_us_per_run_step": round(1e6 * min(bw), 3), "scalar_us_per_run_step": round(1e6 * min(sw), 3),
            "speedup": round(min(sw) / min(bw), 1),
            "batched_cpu_us_per_run_step": round(1e6 * min(bc), 3),
            "scalar_cpu_us_per_run_step": round(1e6 * min(sc), 3),
            "scalar_runs_timed": scalar_runs,
            "batched_us_per_run_step_chunk1000": round(1e6 * bw_k, 3), "speedup_chunk1000": round(min(sw) / bw_k, 1),
            "batched_cpu_us_per_run_step_chunk1000": round(1e6 * bc_k, 3),
            "cpu_speedup_chunk1000": round(min(sc) / bc_k, 1),
            "chunk_runs": big, "chunk_peak_mb": round(peak / 2**20, 1), "parts_us_per_run_step": parts,
            "network_activation": batch_activation()}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=24000, help="Supervisor steps to time (>= 20000)")
    parser.add_argument("--cvxpy-samples", type=int, default=300, help="steps solved with cvxpy")
    parser.add_argument("--witness-policy", choices=("paper", "central"), default="paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--certificate", default="quadrotor_2d")
    parser.add_argument("--e2e", action="store_true",
                        help="also measure the whole stack (sim + guard + agent processes)")
    parser.add_argument("--e2e-seconds", type=float, default=30.0, metavar="S",
                        help="with --e2e: length of the real-time flight timed per segment (0: none)")
    parser.add_argument("--campaign", action="store_true",
                        help="also time the Table I campaign (300 runs x 600 steps, tracker) for the certificate, "
                        "and the batched engine against the scalar campaign per run-step, side by side")
    parser.add_argument("--decision", action="store_true",
                        help="also time the guard's whole decision step (Supervisor + dead-man gate) for quadrotor_2d "
                        "and the response-lag certificates side by side (--decision-certificates)")
    parser.add_argument("--decision-certificates", metavar="C[,C...]", default="quadrotor_2d,px4_lag_2d,px4_lag_3d",
                        help="with --decision: the certificates, the first the reference (default %(default)s)")
    parser.add_argument("--decision-rounds", type=int, default=3, metavar="N",
                        help="with --decision: rounds alternated over the certificates, each percentile the lowest "
                        "(default %(default)s)")
    parser.add_argument("--trust", action="store_true",
                        help="also time state -> setpoint round trips over zenoh: TCP, mutual TLS + ACL, and with "
                        "the end-to-end layer of --keys (its added latency per step)")
    parser.add_argument("--trust-steps", type=int, default=2000, metavar="N",
                        help="with --trust: round trips per transport (default 2000)")
    parser.add_argument("--timing-bounds", metavar="MS[,MS...]",
                        help="also measure the acceptance each timing bound costs: the tracker from the campaign's "
                             "secret starts through the guard's decision (--timing-runs x 600 steps each)")  # fmt: skip
    parser.add_argument("--timing-runs", type=int, default=20, metavar="N",
                        help="with --timing-bounds: runs per bound (default 20)")  # fmt: skip
    parser.add_argument("--wake", type=float, default=0.0, metavar="S",
                        help="also measure for S s how late a sleeping SCHED_FIFO process wakes on each CPU (what a "
                             "send worker does before it spins; beside `safesec demo --load N` or alone), then S s "
                             "more with the guard's --keep-awake spin held, side by side")  # fmt: skip
    parser.add_argument("--json", metavar="FILE", help="write the figures as JSON")


def run(args: argparse.Namespace) -> int:
    if args.steps < 1 or args.cvxpy_samples < 0:
        raise ConfigError("--steps must be >= 1 and --cvxpy-samples >= 0")
    check_output(args.json, "--json")  # before the measurements, not after them
    res = bench_supervisor(args.certificate, args.steps, args.seed, args.witness_policy, args.cvxpy_samples)
    if args.e2e:
        try:
            from sim.program.bench_e2e import bench_e2e
        except ImportError as err:
            raise ConfigError("end-to-end benchmark is not available in this build") from err
        if not (0.0 <= args.e2e_seconds <= 3600.0):
            raise ConfigError("--e2e-seconds must be in [0, 3600]")
        res.update(bench_e2e(args.certificate, realtime_seconds=args.e2e_seconds))
    if args.trust:
        from sim.program.bench_zenoh_tls import bench_trust

        if not 100 <= args.trust_steps <= 1_000_000:
            raise ConfigError("--trust-steps must be in [100, 1000000]")
        res["trust"] = bench_trust(args.trust_steps)
    if args.campaign:
        res["campaign"] = bench_campaign(args.certificate, args.seed)
    if args.decision:
        from sim.program.bench_decision import bench_decision

        names = tuple(v.strip() for v in str(args.decision_certificates).split(",") if v.strip())
        if not names:
            raise ConfigError("--decision-certificates: at least one certificate")
        if not 1 <= args.decision_rounds <= 20:
            raise ConfigError("--decision-rounds must be in [1, 20]")
        res["decision"] = bench_decision(names, min(args.steps, 12000), args.seed, rounds=args.decision_rounds)
    if args.timing_bounds:
        from sim.program.bench_timing import timing_acceptance

        try:
            eps = [float(v) for v in str(args.timing_bounds).split(",")]
        except ValueError as err:
            raise ConfigError(f"--timing-bounds: comma-separated ms, got {args.timing_bounds!r}") from err
        if not all(np.isfinite(e) and 0.0 <= e < 50.0 for e in eps) or not 1 <= args.timing_runs <= 10_000:
            raise ConfigError("--timing-bounds must be in [0, 50) ms and --timing-runs in [1, 10000]")
        res["timing_bounds"] = timing_acceptance(args.certificate, eps, args.timing_runs, 600, args.seed)
    if args.wake:
        from sim.program.bench_timing import wake_lateness

        if not 1.0 <= args.wake <= 3600.0:
            raise ConfigError("--wake must be in [1, 3600] s")
        res["wake"] = wake_lateness(args.wake)
        res["wake_keep_awake"] = wake_lateness(args.wake, keep_awake="spin")
        try:
            res["wake_load_average"] = [round(v, 2) for v in os.getloadavg()]
        except OSError:
            res["wake_load_average"] = None
    s = res["step_us"]
    print(f"Supervisor.step over {res['steps']} campaign steps ({res['witness_policy']} witness): "
          f"p50 {s['p50']} us  p99 {s['p99']} us  max {s['max']} us")
    if res.get("cvxpy_step_us"):
        c, o = res["cvxpy_step_us"], res["same_sample_step_us"]
        print(f"cvxpy reference on {res['cvxpy_samples']} OP steps: p50 {c['p50']} us  p99 {c['p99']} us; "
              f"ours on the same steps: p50 {o['p50']} us  p99 {o['p99']} us; speedup at p50 "
              f"{res['speedup_p50']}x; verdicts agree on {100 * res['cvxpy_verdict_agreement']:.1f}%")
    if "campaign" in res:
        c = res["campaign"]
        print(f"Table I campaign ({c['runs']} x {c['steps']}, {c['agent']}, guarded and unguarded, executor "
              f"{c['executor']}): {c['seconds']} s ({c['cpu_seconds']} s CPU), {c['accepted_pct']} % accepted; "
              f"with both witness policies (the CLI's default) {c['seconds_both_policies']} s "
              f"({c['cpu_seconds_both_policies']} s CPU)")
        p2 = c["processes_2_workers"]
        print(f"  the same on --executor processes --workers 2 (each arm a job): {p2['seconds']} s "
              f"({p2['cpu_seconds']} s CPU, workers included); both witness policies {p2['seconds_both_policies']} s "
              f"({p2['cpu_seconds_both_policies']} s CPU)")
        print(f"guarded arm per run-step, side by side: batched {c['batched_us_per_run_step']} us, scalar "
              f"{c['scalar_us_per_run_step']} us (speedup {c['speedup']}x; CPU time {c['batched_cpu_us_per_run_step']}"
              f" / {c['scalar_cpu_us_per_run_step']} us); in a chunk of {c['chunk_runs']} runs (a campaign's "
              f"default) batched {c['batched_us_per_run_step_chunk1000']} us (speedup {c['speedup_chunk1000']}x; "
              f"CPU {c['batched_cpu_us_per_run_step_chunk1000']} us, {c['cpu_speedup_chunk1000']}x), peak "
              f"{c['chunk_peak_mb']} MB of arrays")
        for R, pt in c["parts_us_per_run_step"].items():
            print(f"  where it goes, {R} runs (us per run-step): " + ", ".join(f"{k} {v}" for k, v in pt.items()))
        if "network_activation" in c:
            print(f"  the batched network's hidden activations: {c['network_activation']} (the faster here, "
                  "measured once per process; the same integers either way)")
    if "decision" in res:
        from sim.program.bench_decision import print_decision

        print_decision(res["decision"])
    if "e2e_us" in res:
        e = res["e2e_us"]
        print(f"end to end (setpoint arrival -> MAVLink send): p50 {e['p50']} us  p99 {e['p99']} us; "
              f"lockstep demo {res.get('lockstep_realtime_factor')}x real time")
    for w in res.get("wake", []) + res.get("wake_keep_awake", []):
        print(f"wake-up of a sleeping {'SCHED_FIFO ' if w['fifo'] else ''}process on CPU {w['cpu']} (keep-awake "
              f"{w['keep_awake']}): late by p50 / p99 "
              f"/ p99.9 / max {w['late_us']} us, {w['over_1ms']} of {w['wakeups']} over 1 ms (load average "
              f"{res.get('wake_load_average')})")
    for tb in res.get("timing_bounds", []):
        print(f"timing bound {tb['eps_ms']:g} ms: {tb['accepted_pct']} % of {tb['steps']} tracker proposals "
              f"accepted, {tb['rejected_by_timing_pct']} % rejected by the timing bound alone")
    if "trust" in res:
        from sim.program.bench_zenoh_tls import print_trust

        print_trust(res["trust"])
    segs = res.get("realtime_segments_us")
    if segs:
        print(f"real-time flight of {res['realtime_seconds']:g} s, per segment (us, p50 / p99 / p99.9 / max), "
              f"model guarantee {'held' if segs.get('held') else 'VOID'}:")
        for name, v in segs.items():
            if isinstance(v, dict):
                print(f"  {name:24s} {v['p50']:>9} {v['p99']:>9} {v['p99.9']:>9} {v['max']:>9}  ({v['n']} steps)")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(res, fh, indent=1)
    return 0
