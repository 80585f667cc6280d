"""``safesec demo``: the loopback vehicle, the guard and the tracker AI, together in one command.

Separate processes over real UDP MAVLink and real zenoh on 127.0.0.1 (free ports are picked,
multicast scouting is off): ``safesec sim`` (secret start, ground truth recorded),
``safesec agent tracker`` and ``safesec guard --arm``. The demo follows the guard's decisions
on ``<ns>/guard/decision`` for a live progress line, then audits the logs:

    safe on the truth?      every /sim/truth state inside |p| <= 100, |v| <= 3
    opacity witness valid?  guard.decide.opacity.witness_check on the guard's log
    AI inputs accepted      share of steps whose verdict is "accepted"

Secure by default: each run makes an ephemeral key directory (``safesec keys init``
into a fresh 0700 temporary directory, deleted at the end), so MAVLink is signed and zenoh is
mutual TLS with access control; the demo's own follower connects as ``observer``. ``--keys
DIR`` uses a given directory instead (kept); ``--insecure`` runs unsigned plain TCP as before.

``--vehicles N``: a fleet. One ``safesec router`` and, per vehicle ``uav1..uavN``, a
sim, a guard and an agent on their own ports, every zenoh session connecting only to the
router, with keys per vehicle (``safesec keys init --vehicles uav1,...``: no AI reads or steers
another vehicle); one progress line per vehicle, a summary per vehicle and for the fleet. ``--json``
then writes ``{"vehicles": [...], "fleet": {...}}``, each vehicle's entry with the keys of the
single-vehicle summary (which keeps its shape).

``--intruder`` adds a fourth process, ``safesec intruder`` (:mod:`sim.program.intruder`) on the
sim's GCS port: the Theorem 3.6 test live on what a ground station receives; its verdict goes to
the summary (``"intruder": {"revealed", "revealed_k", "complete"}``; details in
``<truth>.intruder.json``) and, without ``-q``, its engagement and reveal lines to stderr live
(per vehicle in a fleet). ``--foxglove HOST:PORT`` is passed to the guard (one vehicle).

``--no-guard`` replaces the guard with an unguarded relay (:mod:`sim.program.passthrough`) and
shows the violation and whether the Theorem 3.6 audit reveals the secret (one vehicle, no keys:
the unguarded baseline is the insecure one). ``--lockstep`` runs the whole flight as fast as
the stack allows, deterministically.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from certificates import load_certificate
from certificates.errors import ConfigError, SafesecError
from certificates.format import Certificate
from certificates.verify import require_verified
from guard.decide.axes import vehicle_axes
from guard.log.audit import audit_log
from guard.log.flight import read_flight
from guard.vehicle.awake import KEEP_AWAKE
from sim.program.outputs import check_output
from sim.vehicle.cli import SHAPE_FLAGS, add_profile_arguments, profile_argv
from sim.vehicle.profile import PROFILES, certificate_problems, describe_record

__all__ = ["configure", "fleet_summary", "run"]

MAX_VEHICLES = 64


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sim", *args]


class _Progress:
    """One vehicle's live progress, fed by its guard's decision records."""

    def __init__(self, total_steps: int, quiet: bool, label: str = "") -> None:
        self.total = total_steps
        self.quiet = quiet
        self.label = label
        self.counts: Counter[str] = Counter()
        self.k = -1
        self.uncovered = 0  # steps the guard says its proof does not cover (decisions carry no state)
        self.lock = threading.Lock()
        self._last = 0.0
        self.tty = sys.stderr.isatty()
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.board: _Board | None = None

    def update(self, k: int, verdict: str | None, covered: bool | None) -> None:
        with self.lock:
            now = time.monotonic()
            if self.first_t is None:
                self.first_t = now
            self.last_t = now
            self.k = max(self.k, k)
            if verdict:
                self.counts[verdict] += 1
            if covered is False:
                self.uncovered += 1
        if self.board is not None:
            self.board.draw()
        else:
            self.draw()

    def catch_up(self, log: str) -> None:
        """Take the counts from the guard's log where the live follower missed decisions (it joins
        after the guard listens; a short lockstep flight can be over by then). The log is the record."""
        from guard.log.reader import read_messages

        try:
            steps = [m for t, _, m in read_messages(log) if t == "/guard/step"]
        except Exception:  # progress is cosmetic: never fail the demo for it
            return
        with self.lock:
            if len(steps) <= self.k + 1:
                return
            self.counts = Counter(str(m.get("verdict")) for m in steps)
            self.uncovered = sum(1 for m in steps if m.get("covered", m.get("guarantee")) is False)
            self.k = max(int(m.get("k", -1)) for m in steps)

    def line(self) -> str:
        c = self.counts
        head = f"{self.label:<6} " if self.label else ""
        return (
            f"{head}step {self.k + 1:>4}/{self.total}  accepted {c['accepted']:>4}  "
            f"safety {c['rejected_safety']:>4}  security {c['rejected_security']:>3}  "
            f"invalid {c['rejected_invalid'] + c['no_proposal']:>3}  "
            f"not covered {self.uncovered:>3}"
        )

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or (not force and now - self._last < (0.2 if self.tty else 5.0)):
            return
        self._last = now
        line = self.line()
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        sys.stderr.flush()


class _Board:
    """One progress line per vehicle: redrawn in place on a terminal, a block every 5 s otherwise."""

    def __init__(self, rows: Sequence[_Progress], quiet: bool) -> None:
        self.rows = list(rows)
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self._last = 0.0
        self._drawn = False
        self._lock = threading.Lock()
        for r in self.rows:
            r.board = self

    def draw(self, force: bool = False) -> None:
        with self._lock:
            now = time.monotonic()
            if self.quiet or (not force and now - self._last < (0.2 if self.tty else 5.0)):
                return
            self._last = now
            text = "\n".join(r.line() for r in self.rows) + "\n"
            if self.tty and self._drawn:
                text = f"\x1b[{len(self.rows)}F" + text
            self._drawn = True
            sys.stderr.write(text)
            sys.stderr.flush()


@dataclass
class _Vehicle:
    """One vehicle of the demo: its namespace, ports, log files and processes."""

    vid: str
    seed: int
    log: str
    truth: str
    companion: int = field(default_factory=lambda: _free_port(socket.SOCK_DGRAM))
    gcs: int = field(default_factory=lambda: _free_port(socket.SOCK_DGRAM))
    bind: int = field(default_factory=lambda: _free_port(socket.SOCK_DGRAM))
    sim: subprocess.Popen[bytes] | None = None
    agent: subprocess.Popen[bytes] | None = None
    guard: subprocess.Popen[bytes] | None = None
    intruder: subprocess.Popen[bytes] | None = None
    guard_rc: int | None = None
    guard_err: str = ""
    sim_priority: str = "ordinary"
    progress: _Progress | None = None


@dataclass
class _Net:
    """The zenoh wiring: the endpoint every session uses, whether the guard listens on it, keys."""

    endpoint: str
    guard_listens: bool
    keys: str | None


def _suffixed(path: str, vid: str) -> str:
    p = Path(path)
    return str(p.with_name(f"{p.stem}_{vid}{p.suffix}"))


def _follow_decisions(net: _Net, vids: Sequence[str], progress: dict[str, _Progress], stop: threading.Event) -> None:
    """The demo's observer: one subscriber per vehicle on <ns>/guard/decision (as ``observer``)."""
    from guard.ai.session import open_session
    from guard.trust.keys import KeyDir

    try:
        keys = None if net.keys is None else KeyDir.load(net.keys, identities=("observer",))
        ns = f"safesec/{vids[0]}" if len(vids) == 1 else "safesec/*"
        session = open_session(connect=[net.endpoint], keys=keys, role="observer", namespace=ns)
    except Exception:  # progress is cosmetic: never fail the demo for it
        return

    def on_sample_for(prog: _Progress) -> Any:
        def on_sample(sample: Any) -> None:
            try:
                rec = json.loads(sample.payload.to_bytes())
                prog.update(int(rec["k"]), str(rec["verdict"]), rec.get("covered", rec.get("guarantee")))
            except Exception:
                return

        return on_sample

    subs = []
    with contextlib.suppress(Exception):
        for vid in vids:  # exact keys: the guards' ACLs grant the observer its own namespace only
            subs.append(session.declare_subscriber(f"safesec/{vid}/guard/decision", on_sample_for(progress[vid])))
    stop.wait()
    with contextlib.suppress(Exception):
        for sub in subs:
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


def _start_intruder(args: argparse.Namespace, gcs: int, out: str, env: dict[str, str]) -> subprocess.Popen[bytes]:
    """``safesec intruder`` on the GCS port, its lines on our stderr; returns once it listens."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(out)
    proc = subprocess.Popen(
        _cmd("intruder", "--listen", f"udpin:127.0.0.1:{gcs}", "--certificate", args.certificate,
             "--json", out, "-q", *_reference(args)),
        env=env, stdout=subprocess.DEVNULL if args.quiet else 2, stderr=subprocess.PIPE)  # 2: our stderr
    assert proc.stderr is not None
    line = proc.stderr.readline().decode(errors="replace")
    if "listening" not in line:
        _stop(proc)
        raise SafesecError(f"intruder did not start: {line.strip() or 'no message'}")
    return proc


def _intruder_verdict(proc: subprocess.Popen[bytes], path: str) -> dict[str, Any]:
    """The stopped intruder's verdict from its --json (exit 0, 1 or 3 are verdicts)."""
    try:
        with open(path, encoding="utf-8") as fh:
            res = json.load(fh)
    except (OSError, ValueError) as err:
        tail = (proc.stderr.read() if proc.stderr else b"").decode(errors="replace").strip().splitlines()
        raise SafesecError(f"intruder exited {proc.returncode} without a verdict: "
                           f"{tail[-1] if tail else err}") from err
    return {"revealed": bool(res["revealed"]), "revealed_k": res["revealed_k"],
            "complete": bool(res["complete"])}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="flight length (default 60)")
    parser.add_argument("--lockstep", action="store_true", help="run as fast as possible, deterministic")
    parser.add_argument("--no-guard", action="store_true", help="wire the AI straight to the vehicle")
    parser.add_argument("--log", default="demo.mcap", help="guard log (default demo.mcap; _uavI added per vehicle)")
    parser.add_argument("--truth", default="demo_truth.mcap", help="sim truth log (default demo_truth.mcap)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the secret start and the AI (vehicle i: +i-1)")
    parser.add_argument("--agent", default="tracker", help="tracker | random | adversarial")
    parser.add_argument("--certificate", default=None,
                        help="certificate (default quadrotor_2d; with --profile the profile's)")
    parser.add_argument("--witness-policy", choices=("paper", "central"), default="paper")
    parser.add_argument(
        "--reference-altitude",
        type=float,
        metavar="M",
        help="3-axis certificate: metres above home of p_d = 0, for sim, guard and intruder (default 10)",
    )
    parser.add_argument(
        "--realtime-priority",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="real time: the guard's SCHED_FIFO sender where permitted (default on; --no-realtime-priority "
        "measures without it)",
    )
    parser.add_argument("--load", type=int, default=0, metavar="N",
                        help="real-time measurement: run N CPU-bound processes beside the flight (stopped with it; "
                             "stated in the summary with the load average)")  # fmt: skip
    parser.add_argument("--keep-awake", choices=KEEP_AWAKE, default="spin",
                        help="real time: passed to the guard (default spin: a VM's idle vCPU halts and wakes ms "
                             "late; a SCHED_IDLE spinner per CPU keeps it from halting and gives way to everything "
                             "else)")  # fmt: skip
    parser.add_argument("--send-spin-ms", type=float, metavar="MS",
                        help="passed to the guard (its default if not given)")  # fmt: skip
    parser.add_argument("--timing-bound-ms", type=float, metavar="MS",
                        help="passed to the guard (its default if not given)")  # fmt: skip
    parser.add_argument("--setpoint-report", choices=("apply", "px4"), default="apply",
                        help="the sim's POSITION_TARGET_LOCAL_NED: the application instant (default) or as PX4 "
                             "builds it (the guard then bounds the application from the link)")  # fmt: skip
    parser.add_argument("--controller-period-ms", type=float, metavar="MS",
                        help="passed to the guard (default 0: the demo's sim applies at arrival)")  # fmt: skip
    parser.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    parser.add_argument("--foxglove", metavar="HOST:PORT", help="the guard serves its channels live to Foxglove")
    parser.add_argument("--foxglove-allow-remote", action="store_true", help="let --foxglove bind beyond 127.0.0.1")
    parser.add_argument("-q", "--quiet", action="store_true", help="no live progress line")
    parser.add_argument("--intruder", action="store_true",
                        help="also run `safesec intruder` on the sim's GCS port (a fourth process)")  # fmt: skip
    parser.add_argument("--vehicles", type=int, default=1, metavar="N",
                        help="fly N vehicles uav1..uavN through one zenoh router (default 1)")  # fmt: skip
    parser.add_argument("--router", action="store_true", help="use a zenoh router even for one vehicle")
    add_profile_arguments(parser)
    parser.add_argument("--accel-estimate", choices=("auto", "model", "attitude"), default=None,
                        help="response-lag certificate: the guard's achieved acceleration from its own inputs "
                        "(model) or measured from ATTITUDE (attitude); passed to the guard (default the guard's: "
                        "auto, the model where the budget covers its drift, else the attitude)")
    parser.add_argument("--wind", metavar="A_N,A_E[,A_D]",
                        help="with --profile: the constant part of the wind (m/s^2), passed to the sim")
    parser.add_argument("--gust-tau", metavar="S", help="with --profile: the gust time constant, passed to the sim")
    trust = parser.add_mutually_exclusive_group()
    trust.add_argument("--keys", metavar="DIR", help="use this key directory (default: an ephemeral one per run)")
    trust.add_argument("--insecure", action="store_true", help="no keys: unsigned MAVLink, plain zenoh TCP")


def _timing(log: str) -> dict[str, Any]:
    """Real time: the guard's measured send-instant and application errors (empty in lockstep)."""
    from guard.log.reader import read_messages

    lag, app, bound = [], [], []
    sources: Counter[str] = Counter()
    for _, _, m in read_messages(log, ["/guard/step"]):
        if m.get("send_lag_us") is not None:
            lag.append(float(m["send_lag_us"]))
        if m.get("apply_error_us") is not None:
            app.append(float(m["apply_error_us"]))
        if m.get("apply_bound_us") is not None:
            bound.append([float(v) for v in m["apply_bound_us"]])
        if m.get("timing_source") is not None:
            sources[str(m["timing_source"])] += 1
    if not lag:
        return {}
    b = np.array(bound) if bound else None
    out: dict[str, Any] = {
        "send_error_us": [round(float(v)) for v in np.percentile(lag, [50, 99, 99.9, 100])],
        "apply_reported": len(app),
        "apply_error_us": [round(float(v)) for v in np.percentile(app, [1, 50, 99])] if app else None,
        "timing_sources": dict(sources),
        # with link_bound: p1 of the lower ends, p99 of the upper ends (us)
        "apply_bound_us": None if b is None else [round(float(np.percentile(b[:, 0], 1))),
                                                  round(float(np.percentile(b[:, 1], 99)))],
    }
    return out


def _check(args: argparse.Namespace) -> None:
    if not (0 < args.seconds <= 24 * 3600):
        raise ConfigError("--seconds must be in (0, 86400]")
    if not 1 <= args.vehicles <= MAX_VEHICLES:
        raise ConfigError(f"--vehicles must be in [1, {MAX_VEHICLES}]")
    if args.no_guard and (args.vehicles > 1 or args.router):
        raise ConfigError("--no-guard flies one vehicle without a router")
    if args.foxglove and (args.vehicles > 1 or args.router):
        raise ConfigError("--foxglove serves one guard: fly one vehicle")
    if args.no_guard and args.keys:
        raise ConfigError("--no-guard runs without keys (the unguarded baseline is the insecure one)")
    if not 0 <= args.load <= MAX_LOAD:
        raise ConfigError(f"--load must be in [0, {MAX_LOAD}]")
    if args.profile is None:
        given = [flag for dest, flag in {**SHAPE_FLAGS, "wind": "--wind", "gust_tau": "--gust-tau"}.items()
                 if getattr(args, dest, None) is not None]
        if given:
            raise ConfigError(f"{given[0]} shapes a vehicle profile: give --profile NAME")


def _profile_check(args: argparse.Namespace, cert: Certificate) -> None:
    """One line when the certificate does not cover the profile (before anything starts)."""
    if args.profile is None:
        return
    problems = certificate_problems(PROFILES[args.profile], cert)
    if problems:
        raise ConfigError(f"profile {args.profile} does not match certificate {cert.name}: {problems[0]}")


def _sim_profile_args(args: argparse.Namespace) -> list[str]:
    extra = [] if args.wind is None else [f"--wind={args.wind}"]  # a leading minus is not a flag
    extra += [] if args.gust_tau is None else ["--gust-tau", str(args.gust_tau)]
    return [*profile_argv(args), *extra]


def _profile_record(truth: str) -> dict[str, Any] | None:
    """The flight's /sim/profile record from the truth log (None without a profile)."""
    from guard.log.reader import read_messages

    for topic, _, m in read_messages(truth, ["/sim/profile"]):
        if topic == "/sim/profile":
            return dict(m)
    return None


#: ``--load``: at most this many CPU-bound processes.
MAX_LOAD = 64
#: The argument that names a ``--load`` process in ``ps`` (it does nothing else).
LOAD_MARK = "safesec-demo-load"


def _start_load(n: int) -> list[subprocess.Popen[bytes]]:
    """``--load N``: N CPU-bound processes (a Python busy loop each, ordinary priority) for a
    measurement under load; stopped with the flight."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass", LOAD_MARK], stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(n)]  # fmt: skip


def _load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


@contextlib.contextmanager
def _key_dir(args: argparse.Namespace) -> Any:
    """The run's key directory: --keys, or an ephemeral one (0700, removed at the end), or None.

    A fleet's ephemeral directory has identities per vehicle (``keys init --vehicles uav1,...``):
    each vehicle's AI can read only its own vehicle's state and steer only its own guard."""
    if args.insecure or args.no_guard:
        yield None
        return
    vids = [f"uav{i}" for i in range(1, args.vehicles + 1)]
    if args.keys is not None:
        from guard.trust.keys import KeyDir

        for vid in vids:  # every identity the demo plays, checked before anything starts
            KeyDir.load(args.keys, ("guard", "ai"), vehicle=vid, mavlink=True)
        KeyDir.load(args.keys, ("observer", "router"))
        yield args.keys
        return
    from guard.trust.keys import init_keys

    tmp = tempfile.mkdtemp(prefix="safesec-demo-keys-")  # 0700 by construction
    try:
        os.chmod(tmp, 0o700)
        init_keys(tmp, vehicles=vids if len(vids) > 1 else None)
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _reference(args: argparse.Namespace) -> list[str]:
    """``--reference-altitude M`` for sim, guard and intruder when the user gave one."""
    return [] if args.reference_altitude is None else ["--reference-altitude", repr(float(args.reference_altitude))]


def _start_sim(v: _Vehicle, args: argparse.Namespace, keys: str | None, env: dict[str, str]) -> None:
    clock = ["--lockstep"] if args.lockstep else []
    trust = ["--keys", keys] if keys else []
    v.sim = subprocess.Popen(
        _cmd("sim", "--companion", f"127.0.0.1:{v.companion}", "--gcs", f"127.0.0.1:{v.gcs}",
             "--bind", f"127.0.0.1:{v.bind}", "--certificate", args.certificate,
             "--initial-set", "secret", "--seed", str(v.seed), "--truth", v.truth, "-q", "--vehicle-id", v.vid,
             *trust, *clock, *_sim_profile_args(args),
             *(["--setpoint-report", "px4"] if args.setpoint_report == "px4" else []),
             *_reference(args)),
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    if not args.lockstep and args.realtime_priority:
        v.sim_priority = _sim_priority(v.sim.pid)


#: Real time, with --realtime-priority: the sim's scheduling priority (SCHED_FIFO, below the guard's
#: threads, 40, and its send workers, 50). The sim stands for the flight controller, a computer of its
#: own: the companion's load (--load, other programs) must not slow the vehicle's clock and streams.
SIM_PRIORITY = 30


def _sim_priority(pid: int) -> str:
    """SCHED_FIFO :data:`SIM_PRIORITY` for the sim process (its threads started later inherit it);
    what it got, for the summary."""
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None or not hasattr(os, "SCHED_FIFO"):
        return "ordinary (SCHED_FIFO not available)"
    try:
        setter(pid, os.SCHED_FIFO, os.sched_param(SIM_PRIORITY))
    except OSError as err:
        return f"ordinary (SCHED_FIFO not permitted: {err.strerror or err})"
    return f"SCHED_FIFO {SIM_PRIORITY}"


def _start_agent(v: _Vehicle, args: argparse.Namespace, net: _Net, env: dict[str, str]) -> None:
    trust = ["--keys", net.keys] if net.keys else []
    v.agent = subprocess.Popen(
        _cmd("agent", args.agent, "--zenoh-connect", net.endpoint, "--vehicle-id", v.vid, "--seed", str(v.seed),
             "--certificate", args.certificate, *trust),
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip


def _guard_args(v: _Vehicle, args: argparse.Namespace, net: _Net, steps: int) -> list[str]:
    """The guard's command line (a list a new flag can extend, e.g. a recorder or an intruder)."""
    zenoh = ["--zenoh-listen" if net.guard_listens else "--zenoh-connect", net.endpoint]
    trust = ["--keys", net.keys] if net.keys else ["--insecure"]
    return [
        "guard", "--vehicle", f"udpin:127.0.0.1:{v.companion}", *zenoh, *trust,
        "--vehicle-id", v.vid, "--certificate", args.certificate, "--arm", "--max-steps", str(steps),
        "--log", v.log, "--wait-ai", "10", "--witness-policy", args.witness_policy,
        "--set-failsafes",  # its own sim: consent to failsafes that end in Hold
        *(["--lockstep"] if args.lockstep else []),
        *_reference(args),
        *([] if args.realtime_priority else ["--no-realtime-priority"]),
        *([] if args.accel_estimate is None else ["--accel-estimate", args.accel_estimate]),
        *([] if args.send_spin_ms is None else ["--send-spin-ms", repr(args.send_spin_ms)]),
        "--keep-awake", args.keep_awake,
        *([] if args.timing_bound_ms is None else ["--timing-bound-ms", repr(args.timing_bound_ms)]),
        # the demo's own sim applies a setpoint at its arrival: a controller period of 0 where the
        # application is bounded from the link (its report missing, or --setpoint-report px4)
        "--controller-period-ms", repr(0.0 if args.controller_period_ms is None else args.controller_period_ms),
        *([] if args.foxglove is None else ["--foxglove", args.foxglove]),
        *(["--foxglove-allow-remote"] if args.foxglove_allow_remote else []),
    ]  # fmt: skip


def _run_guard(v: _Vehicle, cmd: list[str], env: dict[str, str]) -> None:
    """Start the guard and wait for it (in its own thread per vehicle); keep rc and last error line."""
    v.guard = subprocess.Popen(_cmd(*cmd), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, err = v.guard.communicate()
    v.guard_rc = v.guard.returncode
    text = err.decode(errors="replace").strip().splitlines()
    v.guard_err = text[-1] if text else "no message"


def _start_router(net_port: int, keys: str | None, env: dict[str, str]) -> tuple[subprocess.Popen[bytes], str]:
    endpoint = f"{'tls' if keys else 'tcp'}/127.0.0.1:{net_port}"
    trust = ["--keys", keys] if keys else ["--insecure"]
    proc = subprocess.Popen(_cmd("router", "--listen", endpoint, *trust), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline().decode(errors="replace")  # "router <zid> listening on ...": ready
    if "listening" not in line:
        _stop(proc)
        err = (proc.stderr.read() if proc.stderr else b"").decode(errors="replace").strip().splitlines()
        raise SafesecError(f"router did not start: {err[-1] if err else line.strip()}")
    return proc, endpoint


def _vehicle_summary(
    args: argparse.Namespace, cert: Certificate, v: _Vehicle, seconds: float, stats: Any, keyed: bool
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Audit one vehicle's logs; its summary (today's single-vehicle keys) and the audit result."""
    assert v.progress is not None
    files = [v.truth] if args.no_guard else [v.log, v.truth]
    res = audit_log(read_flight(files), args.certificate)
    summary: dict[str, Any] = {
        "guarded": not args.no_guard,
        "seconds_wall": round(seconds, 2),
        "flight_seconds": args.seconds,
        "lockstep": bool(args.lockstep),
        "realtime_factor_with_startup": round(args.seconds / seconds, 2) if seconds > 0 else None,
        "realtime_factor": _flight_factor(v.progress, cert.dt),
        "safe_on_truth": res.get("truth_safe"),
        "truth_max_Hx": res.get("truth_max_Hx"),
    }
    if args.no_guard:
        summary.update(revealed=res.get("revealed"), first_reveal_k=res.get("first_reveal_k"))
        if stats is not None:
            summary.update(max_speed=round(stats.max_speed, 3), max_abs_position=round(stats.max_abs_p, 2))
    else:
        summary.update(witness_ok=res.get("witness_ok"), accepted_pct=res.get("accepted_pct"),
                       guarantee_claimed=res.get("guarantee_claimed"),
                       guarantee_void_reason=res.get("guarantee_void_reason"),
                       steps=res.get("steps"), covered_steps=res.get("covered_steps"),
                       uncovered=res.get("uncovered"),
                       hold_commanded=res.get("hold_commanded"))  # fmt: skip
        summary.update(_timing(v.log))  # real time: measured send-instant and application errors
        bt = res.get("budget_on_truth")
        if bt is not None:  # the budget's estimate error at the covered steps, judged on the truth
            summary["coverage_on_truth"] = {"checked": bt["checked"], "beyond": bt["beyond"], "first": bt["first"]}
    summary["secure"] = keyed
    if args.profile is not None:
        summary["profile"] = _profile_record(v.truth)
    return summary, res


#: What an uncovered step's reason says, for the summary.
_WHY = {"accel_bound": "the model-only vertical a could not be shown within the budget there"}


def _uncovered_why(res: dict[str, Any]) -> str:
    reasons = {u.get("reason") for u in res.get("uncovered") or []}
    said = [_WHY[r] for r in sorted(reasons, key=str) if r in _WHY]
    if reasons - set(_WHY):
        said.insert(0, "the vehicle left the model's stated bounds there")
    return "; ".join(said) or "the vehicle left the model's stated bounds there"


def _episodes(uncovered: list[dict[str, Any]], most: int = 6) -> str:
    """Uncovered steps as episodes of consecutive k with one reason: ``k 301 (beyond_timing_bound),
    k 410-412 (beyond_bound)``, at most ``most`` of them, then how many more."""
    runs: list[list[Any]] = []
    for u in uncovered:
        k, why = int(u["k"]), str(u["reason"])
        if runs and runs[-1][1] == k - 1 and runs[-1][2] == why:
            runs[-1][1] = k
        else:
            runs.append([k, k, why])
    text = ", ".join(f"k {a}" + (f"-{b}" if b != a else "") + f" ({why})" for a, b, why in runs[:most])
    return text + (f", and {len(runs) - most} more episodes" if len(runs) > most else "")


def _print_single(args: argparse.Namespace, cert: Certificate, v: _Vehicle, s: dict[str, Any],
                  res: dict[str, Any], stats: Any) -> None:  # fmt: skip
    print("-" * 60)
    print(f"flight: {args.seconds:g} s of the paper's scenario from a secret start "
          f"({s['realtime_factor']}x real time in flight, "
          f"{s['realtime_factor_with_startup']}x with start-up)")  # fmt: skip
    if args.profile is not None:
        rec = s.get("profile")
        what = describe_record(rec) if rec else f"{args.profile} (no record in the truth log)"
        print(f"vehicle profile:        {what}; certificate {cert.name}")
        if rec and rec.get("beyond") and res.get("guarantee_claimed") is True:
            print("                        (beyond the profile, yet every step covered: the guard's checks did "
                  "not see it; its coverage assumes the stated budget, the truth is judged below)")
    print(f"safe on the truth:      {'yes' if res.get('truth_safe') else 'NO'}"
          f"  (max over the flight of max_i a_i x = {res.get('truth_max_Hx')}, fence at 1)")  # fmt: skip
    if args.no_guard:
        if stats is not None:
            print(f"without the guard:      max speed {stats.max_speed:.2f} m/s (limit 3), "
                  f"max |p| {stats.max_abs_p:.1f} m (limit 100)")  # fmt: skip
        reveal = f"secret REVEALED at k = {res['first_reveal_k']}" if res.get("revealed") else None
        print("Theorem 3.6 audit:      " + (reveal or "secret not revealed by this flight"))
        return
    print(f"opacity witness valid:  {'yes' if res.get('witness_ok') else 'NO ' + str(res.get('witness_reason'))}"
          f"  (max ||h(x) - h(x_hat)|| = {res.get('max_output_distance')} m, delta = {cert.delta:g})")  # fmt: skip
    print(f"AI inputs accepted:     {res.get('accepted_pct')} %")
    if s.get("send_error_us"):
        print(f"send-instant error:     p50 / p99 / p99.9 / max {s['send_error_us']} us; application "
              f"error p1 / p50 / p99 {s['apply_error_us']} us ({s['apply_reported']} reported)")
        src = ", ".join(f"{k} {v}" for k, v in sorted((s.get("timing_sources") or {}).items())) or "none"
        linkb = f"; link bound p1 low / p99 high {s['apply_bound_us']} us" if s.get("apply_bound_us") else ""
        print(f"application timing:     steps by source: {src} (reported: the vehicle's report; link_bound: "
              f"TIMESYNC + send window + controller period){linkb}")
    if res.get("guarantee_claimed") is False:
        print(f"model guarantee:        covered at {res.get('covered_steps')} of {res.get('steps')} steps; "
              f"not covered: {_episodes(res.get('uncovered') or [], most=30)} ({_uncovered_why(res)}; the "
              "truth is judged above; see README, 'Real-world mismatch')")  # fmt: skip
    else:
        print("model guarantee:        held at every step (residuals within the certified bound)")
    bt = res.get("budget_on_truth")
    if bt is not None and bt["beyond"]:
        f = bt["first"][0]
        print(f"coverage on the truth:  WRONG at {bt['beyond']} of {bt['checked']} covered steps: the measured "
              f"state was beyond the budget's estimate error (first k = {f['k']}: {bt['states'][f['state']]} "
              f"off by {f['error']:.3g} > {f['bound']:g})")
    elif bt is not None:
        print(f"coverage on the truth:  the budget's estimate error held at all {bt['checked']} covered steps")
    if res.get("hold_commanded"):
        print(f"Hold commanded:         {res['hold_commanded']}")
    print(f"links:                  {'signed MAVLink, zenoh mTLS + ACL' if s['secure'] else 'INSECURE (--insecure)'}")
    print(f"logs: guard {v.log}, truth {v.truth}  (safesec replay {v.log}; safesec audit {v.log} {v.truth})")


def _print_intruder(s: dict[str, Any], v: _Vehicle) -> None:
    k = s["intruder"]["revealed_k"]
    print("intruder (GCS link):    " + (f"secret REVEALED at k = {k}" if k is not None else "secret not revealed")
          + f"  (safesec intruder, {v.truth}.intruder.json)")  # fmt: skip


def fleet_summary(summaries: Sequence[dict[str, Any]], seconds_wall: float) -> dict[str, Any]:
    """The fleet's line: every vehicle safe and opaque? accepted share, real-time factors (worst)."""
    factors = [s["realtime_factor"] for s in summaries if s.get("realtime_factor") is not None]
    accepted = [s["accepted_pct"] for s in summaries if s.get("accepted_pct") is not None]
    return {
        "vehicles": len(summaries),
        "all_safe_on_truth": all(s.get("safe_on_truth") is True for s in summaries),
        "all_witness_ok": all(s.get("witness_ok") is True for s in summaries),
        "all_guarantee_claimed": all(s.get("guarantee_claimed") is True for s in summaries),
        "accepted_pct_mean": round(sum(accepted) / len(accepted), 1) if accepted else None,
        "realtime_factor_min": min(factors) if factors else None,
        "seconds_wall": round(seconds_wall, 2),
        "secure": all(s.get("secure") for s in summaries),
    }


def _print_fleet(summaries: Sequence[dict[str, Any]], vehicles: Sequence[_Vehicle], fleet: dict[str, Any]) -> None:
    print("-" * 60)
    for v, s in zip(vehicles, summaries, strict=True):
        print(f"{v.vid:<6} safe {'yes' if s['safe_on_truth'] else 'NO ':<3}  "
              f"opaque {'yes' if s.get('witness_ok') else 'NO ':<3}  accepted {s.get('accepted_pct')!s:>5} %  "
              f"{s['realtime_factor']}x real time  covered {s.get('covered_steps')}/{s.get('steps')}  "
              f"log {v.log}")  # fmt: skip
        if "intruder" in s:
            _print_intruder(s, v)
    print(f"fleet: {fleet['vehicles']} vehicles, all safe: {'yes' if fleet['all_safe_on_truth'] else 'NO'}, "
          f"all opaque: {'yes' if fleet['all_witness_ok'] else 'NO'}, accepted {fleet['accepted_pct_mean']} % "
          f"(mean), slowest {fleet['realtime_factor_min']}x real time, {fleet['seconds_wall']} s wall, "
          f"{'signed + mTLS' if fleet['secure'] else 'INSECURE'}")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    _check(args)
    check_output(args.json, "--json")  # before the flight, not after it
    if args.certificate is None:
        args.certificate = PROFILES[args.profile].certificate if args.profile else "quadrotor_2d"
    cert = load_certificate(args.certificate)
    _profile_check(args, cert)
    vehicle_axes(cert, args.reference_altitude)  # one line for a certificate the vehicle link cannot serve
    require_verified(cert)
    with _key_dir(args) as keys:
        return _run(args, cert, keys)


def _run(args: argparse.Namespace, cert: Certificate, keys: str | None) -> int:
    steps = round(args.seconds / cert.dt)
    n = args.vehicles
    fleet = n > 1 or args.router
    vehicles = [
        _Vehicle(vid=f"uav{i}", seed=args.seed + i - 1,
                 log=_suffixed(args.log, f"uav{i}") if fleet else args.log,
                 truth=_suffixed(args.truth, f"uav{i}") if fleet else args.truth)
        for i in range(1, n + 1)
    ]  # fmt: skip
    for v in vehicles:
        for path in (v.log, v.truth):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        v.progress = _Progress(steps, args.quiet, v.vid if fleet else "")
    if fleet:
        _Board([v.progress for v in vehicles if v.progress is not None], args.quiet)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    zport = _free_port(socket.SOCK_STREAM)
    scheme = "tls" if keys else "tcp"
    net = _Net(f"{scheme}/127.0.0.1:{zport}", guard_listens=not fleet, keys=keys)
    router: subprocess.Popen[bytes] | None = None
    stop = threading.Event()
    t0 = time.monotonic()
    stats = None
    load_before = _load_average()
    hogs = _start_load(args.load)
    try:
        if fleet:
            router, net.endpoint = _start_router(zport, keys, env)
        for v in vehicles:
            if args.intruder:  # first in, stopped last: it hears everything the truth log records
                v.intruder = _start_intruder(args, v.gcs, f"{v.truth}.intruder.json", env)
            _start_sim(v, args, keys, env)
            _start_agent(v, args, net, env)
        if not args.quiet:
            mode = "lockstep" if args.lockstep else "real time"
            who = "NO GUARD (AI straight to the vehicle)" if args.no_guard else "guarded"
            trust = "signed + mTLS (ephemeral keys)" if keys and not args.keys else (
                f"signed + mTLS (keys {keys})" if keys else "INSECURE")  # fmt: skip
            where = (f"{n} vehicles through router {net.endpoint}" if fleet else
                     f"sim udp {vehicles[0].bind}->{vehicles[0].companion}, zenoh {net.endpoint}")  # fmt: skip
            print(f"demo: {args.seconds:g} s, {mode}, {who}, {trust}; {where}", file=sys.stderr)
        if args.no_guard:
            from sim.program.passthrough import run_passthrough

            v = vehicles[0]
            prog = v.progress
            assert prog is not None

            def on_step(k: int, x: np.ndarray, _s: Any) -> None:
                prog.update(k, None, None)

            stats = run_passthrough(cert, f"udpin:127.0.0.1:{v.companion}", v.vid, [net.endpoint], steps,
                                    args.lockstep, on_step)  # fmt: skip
        else:
            progress = {v.vid: v.progress for v in vehicles if v.progress is not None}
            follower = threading.Thread(target=_follow_decisions, args=(net, [v.vid for v in vehicles], progress, stop),
                                        daemon=True)  # fmt: skip
            waiters = [threading.Thread(target=_run_guard, args=(v, _guard_args(v, args, net, steps), env), daemon=True)
                       for v in vehicles]  # fmt: skip
            for w in waiters:
                w.start()
            time.sleep(0.3)
            follower.start()
            for w in waiters:
                w.join()
            failed = [v for v in vehicles if v.guard_rc != 0]
            if failed:
                v = failed[0]
                who = f"guard of {v.vid}" if fleet else "guard"
                raise SafesecError(f"{who} exited {v.guard_rc}: {v.guard_err}")
    finally:
        stop.set()
        load_after = _load_average()
        for hog in hogs:
            hog.kill()
            hog.wait()
        for v in vehicles:
            for proc in (v.guard, v.agent, v.sim, v.intruder):
                _stop(proc)
        _stop(router)
        for v in vehicles:
            if v.progress is not None and not args.no_guard:
                v.progress.catch_up(v.log)
            if v.progress is not None and not fleet:
                v.progress.draw(force=True)
        if fleet and vehicles[0].progress is not None and vehicles[0].progress.board is not None:
            vehicles[0].progress.board.draw(force=True)
        if not args.quiet and sys.stderr.isatty() and not fleet:
            sys.stderr.write("\n")
    seconds = time.monotonic() - t0
    for v in vehicles:
        assert v.sim is not None
        if v.sim.returncode not in (0, -signal.SIGINT, 130):
            tail = (v.sim.stderr.read() if v.sim.stderr else b"").decode(errors="replace").strip().splitlines()
            raise SafesecError(f"sim {v.vid} exited {v.sim.returncode}: {tail[-1] if tail else ''}")
    results = [_vehicle_summary(args, cert, v, seconds, stats, keys is not None) for v in vehicles]
    summaries = [s for s, _ in results]
    for v, s in zip(vehicles, summaries, strict=True):
        if v.intruder is not None:
            s["intruder"] = _intruder_verdict(v.intruder, f"{v.truth}.intruder.json")
    machine = {"load_processes": args.load, "load_average_before": load_before, "load_average_after": load_after,
               "cpus": os.cpu_count(), "sim_priority": vehicles[0].sim_priority,
               "keep_awake": args.keep_awake}  # fmt: skip
    out: dict[str, Any]
    if fleet:
        fl = fleet_summary(summaries, seconds)
        _print_fleet(summaries, vehicles, fl)
        out = {"vehicles": [dict(s, vehicle_id=v.vid) for s, v in zip(summaries, vehicles, strict=True)],
               "fleet": fl, "machine": machine}  # fmt: skip
    else:
        _print_single(args, cert, vehicles[0], summaries[0], results[0][1], stats)
        if "intruder" in summaries[0]:
            _print_intruder(summaries[0], vehicles[0])
        out = dict(summaries[0], machine=machine)
    if not args.lockstep:
        print(f"machine:                {machine['cpus']} CPUs, {args.load} CPU-bound processes started beside the "
              f"flight (--load); load average (1, 5, 15 min) {load_before} before, {load_after} at the end; "
              f"sim (the flight controller) at {machine['sim_priority']}; the guard's --keep-awake {args.keep_awake}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)
    return 0
