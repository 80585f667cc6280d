"""``safesec demo``: the loopback vehicle, the guard and the tracker AI, together in one command.

Three separate processes over real UDP MAVLink and real zenoh on 127.0.0.1 (free ports are
picked, multicast scouting is off): ``safesec sim`` (secret start, ground truth recorded),
``safesec agent tracker`` and ``safesec guard --arm``. The demo follows the guard's decisions
on ``<ns>/guard/decision`` for a live progress line, then audits the logs:

    safe on the truth?      every /sim/truth state inside |p| <= 100, |v| <= 3
    opacity witness valid?  guard.opacity.witness_check on the guard's log
    AI inputs accepted      share of steps whose verdict is "accepted"

``--no-guard`` replaces the guard with an unguarded relay (:mod:`sim.program.passthrough`) and shows the
violation and whether the Theorem 3.6 audit reveals the secret. ``--lockstep`` runs the whole
flight as fast as the stack allows, deterministically.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from certificates import load_certificate
from certificates.errors import ConfigError, SafesecError
from guard.logtools import audit_log, read_flight

__all__ = ["configure", "run"]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sim", *args]


class _Progress:
    def __init__(self, total_steps: int, quiet: bool) -> None:
        self.total = total_steps
        self.quiet = quiet
        self.counts: Counter[str] = Counter()
        self.k = -1
        self.fence = float("inf")
        self.lock = threading.Lock()
        self._last = 0.0
        self.tty = sys.stderr.isatty()
        self.first_t: float | None = None
        self.last_t: float | None = None

    def update(self, k: int, x: list[float], verdict: str | None) -> None:
        with self.lock:
            now = time.monotonic()
            if self.first_t is None:
                self.first_t = now
            self.last_t = now
            self.k = max(self.k, k)
            if verdict:
                self.counts[verdict] += 1
            p = max(abs(x[0]), abs(x[2]))
            v = max(abs(x[1]), abs(x[3]))
            self.fence = min(100.0 - p, 3.0 - v)
            self.draw()

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or (not force and now - self._last < (0.2 if self.tty else 5.0)):
            return
        self._last = now
        c = self.counts
        line = (
            f"step {self.k + 1:>4}/{self.total}  accepted {c['accepted']:>4}  "
            f"safety {c['rejected_safety']:>4}  security {c['rejected_security']:>3}  "
            f"invalid {c['rejected_invalid'] + c['no_proposal']:>3}  "
            f"margin to fence {self.fence:6.2f}"
        )
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        sys.stderr.flush()


def _follow_decisions(endpoint: str, vehicle_id: str, progress: _Progress, stop: threading.Event) -> None:
    from guard.zenoh_link import open_session

    try:
        session = open_session(connect=[endpoint])
    except Exception:  # progress is cosmetic: never fail the demo for it
        return

    def on_sample(sample: Any) -> None:
        try:
            rec = json.loads(sample.payload.to_bytes())
            progress.update(int(rec["k"]), list(rec["x"]), str(rec["verdict"]))
        except Exception:
            return

    sub = session.declare_subscriber(f"safesec/{vehicle_id}/guard/decision", on_sample)
    stop.wait()
    with contextlib.suppress(Exception):
        sub.undeclare()
        session.close()


def _stop(proc: subprocess.Popen[bytes] | None, timeout: float = 5.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _flight_factor(progress: _Progress, dt: float) -> float | None:
    """Simulated flight time over the wall time between the first and the last step seen."""
    if progress.first_t is None or progress.last_t is None or progress.k < 1:
        return None
    wall = progress.last_t - progress.first_t
    return round(progress.k * dt / wall, 2) if wall > 0 else None


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="flight length (default 60)")
    parser.add_argument("--lockstep", action="store_true", help="run as fast as possible, deterministic")
    parser.add_argument("--no-guard", action="store_true", help="wire the AI straight to the vehicle")
    parser.add_argument("--log", default="demo.mcap", help="guard log (default demo.mcap)")
    parser.add_argument("--truth", default="demo_truth.mcap", help="sim truth log (default demo_truth.mcap)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the secret start and the AI")
    parser.add_argument("--agent", default="tracker", help="tracker | random | adversarial")
    parser.add_argument("--certificate", default="quadrotor_2d")
    parser.add_argument("--witness-policy", choices=("paper", "central"), default="paper")
    parser.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    parser.add_argument("-q", "--quiet", action="store_true", help="no live progress line")


def _timing(log: str) -> dict[str, Any]:
    """Real time: the guard's measured send-instant and application errors (empty in lockstep)."""
    from guard.mcaplog import read_messages

    lag, app = [], []
    for _, _, m in read_messages(log, ["/guard/step"]):
        if m.get("send_lag_us") is not None:
            lag.append(float(m["send_lag_us"]))
        if m.get("apply_error_us") is not None:
            app.append(float(m["apply_error_us"]))
    if not lag:
        return {}
    out: dict[str, Any] = {
        "send_error_us": [round(float(v)) for v in np.percentile(lag, [50, 99, 99.9, 100])],
        "apply_reported": len(app),
        "apply_error_us": [round(float(v)) for v in np.percentile(app, [1, 50, 99])] if app else None,
    }
    return out


def run(args: argparse.Namespace) -> int:
    if not (0 < args.seconds <= 24 * 3600):
        raise ConfigError("--seconds must be in (0, 86400]")
    cert = load_certificate(args.certificate)
    steps = round(args.seconds / cert.dt)
    companion, gcs, bind = (_free_port(socket.SOCK_DGRAM) for _ in range(3))
    zport = _free_port(socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    vid = "uav1"
    for p in (args.log, args.truth):
        Path(p).parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    clock = ["--lockstep"] if args.lockstep else []
    quiet_io = subprocess.DEVNULL
    procs: list[subprocess.Popen[bytes]] = []
    stop = threading.Event()
    progress = _Progress(steps, args.quiet)
    t0 = time.monotonic()
    guard_rc = 0
    stats = None
    try:
        sim = subprocess.Popen(
            _cmd("sim", "--companion", f"127.0.0.1:{companion}", "--gcs", f"127.0.0.1:{gcs}",
                 "--bind", f"127.0.0.1:{bind}", "--certificate", args.certificate,
                 "--initial-set", "secret", "--seed", str(args.seed), "--truth", args.truth, "-q", *clock),
            env=env, stdout=quiet_io, stderr=subprocess.PIPE)
        procs.append(sim)
        agent = subprocess.Popen(
            _cmd("agent", args.agent, "--zenoh-connect", endpoint, "--vehicle-id", vid, "--seed", str(args.seed)),
            env=env, stdout=quiet_io, stderr=subprocess.PIPE)
        procs.append(agent)
        if not args.quiet:
            mode = "lockstep" if args.lockstep else "real time"
            who = "NO GUARD (AI straight to the vehicle)" if args.no_guard else "guarded"
            print(f"demo: {args.seconds:g} s, {mode}, {who}; sim udp {bind}->{companion}, zenoh {endpoint}",
                  file=sys.stderr)
        if args.no_guard:
            from sim.program.passthrough import run_passthrough

            def on_step(k: int, x: np.ndarray, _s: Any) -> None:
                progress.update(k, x.tolist(), None)

            stats = run_passthrough(cert, f"udpin:127.0.0.1:{companion}", vid, [endpoint], steps,
                                    args.lockstep, on_step)
        else:
            follower = threading.Thread(target=_follow_decisions, args=(endpoint, vid, progress, stop),
                                        daemon=True)
            guard = subprocess.Popen(
                _cmd("guard", "--vehicle", f"udpin:127.0.0.1:{companion}", "--zenoh-listen", endpoint, "--insecure",
                     "--vehicle-id", vid, "--certificate", args.certificate, "--arm", "--max-steps", str(steps),
                     "--log", args.log, "--wait-ai", "10", "--witness-policy", args.witness_policy, *clock),
                env=env, stdout=quiet_io, stderr=subprocess.PIPE)
            procs.append(guard)
            time.sleep(0.3)
            follower.start()
            _, err = guard.communicate()
            guard_rc = guard.returncode
            if guard_rc != 0:
                text = err.decode(errors="replace").strip().splitlines()
                raise SafesecError(f"guard exited {guard_rc}: {text[-1] if text else 'no message'}")
    finally:
        stop.set()
        for p in reversed(procs):
            _stop(p)
        progress.draw(force=True)
        if not args.quiet and sys.stderr.isatty():
            sys.stderr.write("\n")
    seconds = time.monotonic() - t0
    if sim.returncode not in (0, -signal.SIGINT, 130):
        tail = (sim.stderr.read() if sim.stderr else b"").decode(errors="replace").strip().splitlines()
        raise SafesecError(f"sim exited {sim.returncode}: {tail[-1] if tail else ''}")
    files = [args.truth] if args.no_guard else [args.log, args.truth]
    res = audit_log(read_flight(files), args.certificate)
    summary: dict[str, Any] = {
        "guarded": not args.no_guard,
        "seconds_wall": round(seconds, 2),
        "flight_seconds": args.seconds,
        "lockstep": bool(args.lockstep),
        "realtime_factor_with_startup": round(args.seconds / seconds, 2) if seconds > 0 else None,
        "realtime_factor": _flight_factor(progress, cert.dt),
        "safe_on_truth": res.get("truth_safe"),
        "truth_max_Hx": res.get("truth_max_Hx"),
    }
    print("-" * 60)
    print(f"flight: {args.seconds:g} s of the paper's scenario from a secret start "
          f"({summary['realtime_factor']}x real time in flight, "
          f"{summary['realtime_factor_with_startup']}x with start-up)")
    print(f"safe on the truth:      {'yes' if res.get('truth_safe') else 'NO'}"
          f"  (max over the flight of max_i a_i x = {res.get('truth_max_Hx')}, fence at 1)")
    if args.no_guard:
        summary.update(revealed=res.get("revealed"), first_reveal_k=res.get("first_reveal_k"))
        if stats is not None:
            summary.update(max_speed=round(stats.max_speed, 3), max_abs_position=round(stats.max_abs_p, 2))
            print(f"without the guard:      max speed {stats.max_speed:.2f} m/s (limit 3), "
                  f"max |p| {stats.max_abs_p:.1f} m (limit 100)")
        print("Theorem 3.6 audit:      " + (f"secret REVEALED at k = {res['first_reveal_k']}"
                                            if res.get("revealed") else "secret not revealed by this flight"))
    else:
        summary.update(witness_ok=res.get("witness_ok"), accepted_pct=res.get("accepted_pct"),
                       guarantee_claimed=res.get("guarantee_claimed"),
                       guarantee_void_reason=res.get("guarantee_void_reason"))
        print(f"opacity witness valid:  {'yes' if res.get('witness_ok') else 'NO ' + str(res.get('witness_reason'))}"
              f"  (max ||h(x) - h(x_hat)|| = {res.get('max_output_distance')} m, delta = {cert.delta:g})")
        print(f"AI inputs accepted:     {res.get('accepted_pct')} %")
        timing = _timing(args.log)
        summary.update(timing)
        if timing:
            print(f"send-instant error:     p50 / p99 / p99.9 / max {timing['send_error_us']} us; application "
                  f"error p1 / p50 / p99 {timing['apply_error_us']} us ({timing['apply_reported']} reported)")
        if res.get("guarantee_claimed") is False:
            print("model guarantee:        VOID in this flight: "
                  f"{res.get('guarantee_void_reason', 'see the /guard/event log')} "
                  "(the vehicle did not follow the model within the certified bound; see README, "
                  "'Real-world mismatch')")
        else:
            print("model guarantee:        held at every step (residuals within the certified bound)")
        print(f"logs: guard {args.log}, truth {args.truth}  (safesec replay {args.log}; "
              f"safesec audit {args.log} {args.truth})")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=1)
    return 0
