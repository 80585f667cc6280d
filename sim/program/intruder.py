"""``safesec intruder --listen URL``: a passive eavesdropper on the GCS telemetry (Theorem 3.6 live).

The intruder of the paper (Definition 2.4) sees the vehicle's outputs y = C x, the positions, and
wants to tell whether the flight started in the secret set Xs. This program is that intruder on a
real link: it binds a UDP socket where a ground station listens (the sim's ``--gcs`` port), reads
the MAVLink the vehicle sends there and **never sends a byte** (its socket is wrapped in
:class:`_ReceiveOnly`, which has no send method). At each control step it runs the Theorem 3.6
test (:class:`guard.decide.opacity.ReachableOutputs`, the same sets ``safesec audit`` uses) with the
certificate's sets and delta, and prints whether the outputs so far are consistent with a
non-secret start; the first time they are not, ``secret revealed at k = ...``.

What it reads (and nothing else)
    HEARTBEAT            armed flag and PX4 custom mode of the vehicle (the first system whose
                         HEARTBEAT names a real autopilot); only that system's messages are used.
    STATUSTEXT "Armed..." the arming announcement (PX4: "Armed by external command"): a vehicle
                         armed while already in OFFBOARD (``safesec guard --arm`` does so) gets
                         no HEARTBEAT at that instant, only this.
    LOCAL_POSITION_NED   x, y (p_n, p_e: float32, m), z (NED, m: three-axis certificates only)
                         and time_boot_ms. Velocities are ignored: the intruder of the paper
                         observes positions only (y = C x; a certificate whose C weighs
                         velocities is refused).
    Everything else (GLOBAL_POSITION_INT: the same positions quantised to 1e-7 deg; ATTITUDE ...)
    is ignored.

Dimensions
    A planar certificate (n = 4, y from (p_n, p_e)) or a three-axis one (n = 6, state
    [p_n, v_n, p_e, v_e, p_d, v_d], y from (p_n, p_e, p_d)). p_d is measured from the reference
    altitude: p_d = z - z_ref, z_ref = -(reference altitude above home), ``--reference-altitude M``
    (default 10, :data:`guard.decide.opacity.DEFAULT_REFERENCE_ALTITUDE_M`; the guard states its value as
    ``reference_altitude_m`` in its log, which the intruder does not see). A wrong reference
    altitude shifts every p_d: the intruder must know it as it knows the certificate.

Engagement (k = 0), as ``safesec audit`` does for an unguarded truth log
    audit starts a truth log at the switch to armed OFFBOARD. The sim announces a mode change
    with a HEARTBEAT, and an arming with a STATUSTEXT, at the instant it happens, after the samples
    taken before it, so the intruder takes k = 0 at the newest LOCAL_POSITION_NED received before
    the announcement that makes the vehicle "armed, OFFBOARD" (the HEARTBEAT saying both, or the
    arming STATUSTEXT after a HEARTBEAT saying OFFBOARD): the state in which it engaged. audit's
    k = 0 is the same state (the truth record at the switch instant), so in lockstep, where every
    control period ends with a LOCAL_POSITION_NED, both test the same instants and agree on the
    step. In real time positions come at 30 Hz: the newest one before the switch may be up to
    three physics steps (30 ms) older than the switch, so the first revealing step can differ by
    a step or two from audit's. Step k is the sample stamped t0 + k dt (time_boot_ms, within
    0.5 ms); the 30 Hz stream repeats its phase every 0.1 s, so every grid instant has a sample
    while the stream keeps its rate.

The test at step k (Theorem 3.6)
    revealed iff dist(y_k, C P(k)) > delta + TOL + e_k, where e_k bounds the float32 rounding of
    the received position (half a unit in the last place of each received component x, y[, z],
    through C; z's rounding is p_d's, the reference altitude being exact): a reveal is
    claimed only if the *true* position, not just its rounded report, is farther than delta from
    every output a non-secret run could produce at step k.

Gaps, duplicates, bad data: fail closed
    * A step whose sample never comes (a later-stamped sample arrives first: lost, reordered or the
      stream's phase moved) is **missing**: nothing is concluded about it, it is listed in
      ``missing`` and the flight is not ``complete``. A reveal at a later step still stands (each
      step's test is on its own), but ``revealed_k`` is then the first *observed* revealing step
      (``revealed_k_exact`` false if a step before it is missing). "Not revealed" with a gap means
      only "not revealed by the steps seen", so the exit code is 3 (inconclusive), never 0.
    * A duplicate (same time_boot_ms, same position: the lockstep beacon) is ignored and counted;
      a *conflicting* duplicate (same stamp, another position) is counted and makes the flight
      not ``complete``; the first sample's verdict stands.
    * Non-finite positions count as invalid (the step is then missing). Datagrams lost on the link
      are counted from the MAVLink sequence numbers; a loss before the engaging HEARTBEAT, or an
      arming without its own announcement (mode OFFBOARD seen disarmed first), makes the engagement
      instant uncertain (``engagement_exact`` false, not ``complete``).

Output: one line per step on stdout (``-q``: only engagement, reveal and the final verdict);
``--json FILE`` at exit: ``{"revealed", "revealed_k", "steps", "tested", "missing", "complete",
...}``. Runs until SIGINT/SIGTERM or ``--seconds`` (wall clock). Exit: 1 revealed, 0 not revealed
with every step seen, 3 not revealed but inconclusive (gaps, no engagement), 2 bad usage.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate, load_certificate
from certificates.errors import ConfigError, LinkError
from guard.decide.axes import DEFAULT_REFERENCE_ALTITUDE_M
from guard.decide.opacity import TOL, ReachableOutputs, is_lag

__all__ = ["IntruderView", "StepReport", "configure", "parse_listen", "run"]

Array = NDArray[np.float64]

EXIT_REVEALED = 1
EXIT_INCONCLUSIVE = 3
#: State indices of p_n and p_e in the planar state [p_n, v_n, p_e, v_e] (DESIGN.md).
POSITION_INDEX = (0, 2)
#: ... and of p_n, p_e, p_d in the three-axis state [p_n, v_n, p_e, v_e, p_d, v_d].
POSITION_INDEX_3D = (0, 2, 4)
#: A sample belongs to grid instant t0 + k dt when its time_boot_ms is within this of it.
STAMP_TOL_MS = 0.5
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
PX4_MAIN_OFFBOARD = 6
MAX_LISTED = 1000  #: missing steps listed in the JSON (all are counted)


@dataclass(frozen=True)
class StepReport:
    """The verdict on one control step k (``status``: consistent | revealed | inconsistent | missing)."""

    k: int
    t_ms: float
    status: str
    distance: float | None = None
    y: tuple[float, ...] | None = None

    def line(self, delta: float, revealed_k: int | None) -> str:
        head = f"k={self.k:>5}  t={self.t_ms / 1000.0:9.3f} s  "
        if self.status == "missing":
            return head + "no sample at this instant: step not tested (missing)"
        y = ", ".join(f"{v:8.3f}" for v in (self.y or ()))
        d = f"dist to C P(k) {self.distance:7.3f} m"
        if self.status == "consistent":
            return head + f"y=({y})  {d} <= delta {delta:g}: consistent with a non-secret start"
        if self.status == "revealed":
            return head + f"y=({y})  {d} > delta {delta:g}: secret revealed at k = {self.k}"
        return head + f"y=({y})  {d}: not consistent (secret revealed at k = {revealed_k})"


@dataclass
class IntruderView:
    """The intruder's reasoning, pure (time is the vehicle's time_boot_ms, passed in).

    Feed it ``heartbeat(armed, offboard, lost_before)`` and ``position(stamp_ms, p_n, p_e, z)``
    in arrival order; each returns the :class:`StepReport` of the steps it decided.
    ``reference_alt``: a three-axis certificate's reference altitude above home (p_d = z + it).
    """

    cert: Certificate
    reference_alt: float = DEFAULT_REFERENCE_ALTITUDE_M
    reach: ReachableOutputs = field(init=False)
    t0_ms: float | None = None
    next_k: int = 0
    revealed_k: int | None = None
    revealed_k_exact: bool = True
    missing: list[int] = field(default_factory=list)
    missing_count: int = 0
    tested: int = 0
    duplicates: int = 0
    conflicts: int = 0
    invalid: int = 0
    lost_datagrams: int = 0
    off_grid: int = 0
    engagement_exact: bool = True
    max_distance: float = 0.0
    _last: tuple[float, tuple[float, ...]] | None = None  # newest sample: (stamp, (p_n, p_e[, z]))
    _offboard_disarmed_seen: bool = False
    _offboard: bool = False

    def __post_init__(self) -> None:
        C = self.cert.C
        pos = {4: POSITION_INDEX, 6: POSITION_INDEX_3D}.get(self.cert.n)
        if is_lag(self.cert):  # [p, v, a] per axis: the positions are every third component
            pos = {6: (0, 3), 9: (0, 3, 6)}.get(self.cert.n)
        others = [i for i in range(self.cert.n) if pos is None or i not in pos]
        if pos is None or np.any(C[:, others] != 0):
            raise ConfigError(
                f"certificate {self.cert.name}: the intruder reads positions only, so it needs the "
                "state [p_n, v_n, p_e, v_e] or [p_n, v_n, p_e, v_e, p_d, v_d] (or [p, v, a] per axis) and an "
                "output y = C x "
                "that ignores velocities")
        if not math.isfinite(self.reference_alt):
            raise ConfigError(f"--reference-altitude {self.reference_alt}: not a finite number")
        self._three = len(pos) == 3
        self._Cp = C[:, list(pos)]
        self.reach = ReachableOutputs(self.cert)
        self.dt_ms = self.cert.dt * 1000.0

    # ---------------------------------------------------------------- inputs
    @property
    def engaged(self) -> bool:
        return self.t0_ms is not None

    def heartbeat(self, armed: bool, offboard: bool, lost_before: bool = False) -> list[StepReport]:
        """A HEARTBEAT of the vehicle; ``lost_before``: datagrams were lost since the previous
        HEARTBEAT or the last position sample."""
        if self.engaged:
            return []
        self._offboard = offboard
        if offboard and not armed:
            self._offboard_disarmed_seen = True
        if not (armed and offboard):
            return []
        # The mode change's own announcement (armed before), unless the arming in OFFBOARD was not
        # announced or datagrams were lost: then this may be a periodic HEARTBEAT, later than the switch.
        return self._engage(not (lost_before or self._offboard_disarmed_seen))

    def armed(self, lost_before: bool = False) -> list[StepReport]:
        """The vehicle's arming announcement (STATUSTEXT "Armed...", sent at the instant it arms, as
        PX4's "Armed by external command"); engages if the last HEARTBEAT said OFFBOARD.
        ``lost_before``: datagrams were lost since the last position sample."""
        if self.engaged or not self._offboard:
            return []
        return self._engage(not lost_before)

    def _engage(self, exact: bool) -> list[StepReport]:
        if not exact:
            self.engagement_exact = False
        if self._last is None:
            self.engagement_exact = False
            self.t0_ms = math.nan  # k = 0 is the next sample
            return []
        stamp, p = self._last
        self.t0_ms = stamp
        return self._decide(stamp, p)

    def position(self, stamp_ms: float, p_n: float, p_e: float, z: float = math.nan) -> list[StepReport]:
        """A LOCAL_POSITION_NED sample (x, y, z in NED, float32 as received); z is used only by a
        three-axis certificate (non-finite there: the sample is invalid)."""
        if not (math.isfinite(p_n) and math.isfinite(p_e) and math.isfinite(stamp_ms)) or (
                self._three and not math.isfinite(z)):
            self.invalid += 1
            return []
        p = (float(p_n), float(p_e), float(z)) if self._three else (float(p_n), float(p_e))
        last = self._last
        if last is not None and stamp_ms == last[0]:
            if p == last[1]:
                self.duplicates += 1
            else:
                self.conflicts += 1
            return []
        if last is not None and stamp_ms < last[0]:
            self.off_grid += 1  # older than what we have: its step is already decided (missing)
            return []
        self._last = (stamp_ms, p)
        if self.t0_ms is None:
            return []
        if math.isnan(self.t0_ms):
            self.t0_ms = stamp_ms
        return self._decide(stamp_ms, p)

    # ---------------------------------------------------------------- test
    def _grid(self, k: int) -> float:
        assert self.t0_ms is not None
        return self.t0_ms + k * self.dt_ms

    def _decide(self, stamp: float, p: tuple[float, ...]) -> list[StepReport]:
        out: list[StepReport] = []
        while self._grid(self.next_k) < stamp - STAMP_TOL_MS:  # its sample did not come
            out.append(StepReport(self.next_k, self._grid(self.next_k), "missing"))
            if len(self.missing) < MAX_LISTED:
                self.missing.append(self.next_k)
            self.missing_count += 1
            self._advance()
        if abs(self._grid(self.next_k) - stamp) > STAMP_TOL_MS:
            self.off_grid += 1  # between grid instants (real-time stream): not a step's sample
            return out
        out.append(self._test(stamp, p))
        self._advance()
        return out

    def _advance(self) -> None:
        self.next_k += 1
        self.reach.advance()

    def _test(self, stamp: float, p: tuple[float, ...]) -> StepReport:
        """Theorem 3.6 at k = next_k on the received (float32) position."""
        k = self.next_k
        got = np.array(p, dtype=np.float64)  # as received: x, y[, z]
        pos = got.copy()
        if self._three:
            pos[2] = got[2] + self.reference_alt  # p_d = z - z_ref, z_ref = -reference altitude
        y = self._Cp @ pos
        # |reported - true| <= half an ulp of float32 per received component, mapped through C.
        ulp = np.spacing(np.abs(got).astype(np.float32)).astype(np.float64) / 2.0
        e = float(np.linalg.norm(np.abs(self._Cp) @ ulp))
        d = float(self.reach.distance(y[None])[0])
        self.tested += 1
        self.max_distance = max(self.max_distance, d)
        if d > self.cert.delta + TOL + e:
            if self.revealed_k is None:
                self.revealed_k = k
                self.revealed_k_exact = self.missing_count == 0
                status = "revealed"
            else:
                status = "inconsistent"
        else:
            status = "inconsistent" if self.revealed_k is not None else "consistent"
        return StepReport(k, stamp, status, d, tuple(float(v) for v in y))

    # ---------------------------------------------------------------- result
    @property
    def complete(self) -> bool:
        return (self.engaged and self.missing_count == 0 and self.conflicts == 0
                and self.engagement_exact)

    def summary(self) -> dict[str, Any]:
        return {
            "revealed": self.revealed_k is not None,
            "revealed_k": self.revealed_k,
            "revealed_k_exact": self.revealed_k_exact if self.revealed_k is not None else None,
            "steps": self.next_k,
            "tested": self.tested,
            "missing": self.missing,
            "missing_count": self.missing_count,
            "complete": self.complete,
            "engaged": self.engaged,
            "engagement_exact": self.engagement_exact,
            "t0_ms": self.t0_ms if self.t0_ms is not None and math.isfinite(self.t0_ms) else None,
            "duplicates": self.duplicates,
            "conflicting_duplicates": self.conflicts,
            "invalid": self.invalid,
            "off_grid_samples": self.off_grid,
            "lost_datagrams": self.lost_datagrams,
            "max_distance_to_reachable": round(self.max_distance, 6),
            "delta": self.cert.delta,
            "certificate_sha256": self.cert.sha256,
            **({"n": self.cert.n, "reference_altitude_m": self.reference_alt} if self._three else {}),
        }

    def verdict_line(self) -> str:
        if self.revealed_k is not None:
            first = "" if self.revealed_k_exact else " (the first observed; earlier steps missing)"
            return f"intruder: secret revealed at k = {self.revealed_k}{first}"
        if not self.engaged:
            return "intruder: the vehicle never engaged (no armed OFFBOARD HEARTBEAT): nothing tested"
        if self.complete:
            return f"intruder: secret not revealed in {self.tested} steps (every step seen)"
        return (f"intruder: secret not revealed in the {self.tested} steps seen; INCONCLUSIVE "
                f"({self.missing_count} missing, {self.conflicts} conflicting, engagement "
                f"{'exact' if self.engagement_exact else 'uncertain'})")


# ====================================================================== IO edge
class _ReceiveOnly:
    """A bound UDP socket that can only receive: the intruder has no way to send."""

    def __init__(self, host: str, port: int) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as err:
            self._sock.close()
            raise LinkError(f"--listen {host}:{port}: cannot bind ({err.strerror or err})") from err
        self.address = self._sock.getsockname()

    def receive(self, timeout: float) -> bytes | None:
        self._sock.settimeout(timeout)
        try:
            data, _ = self._sock.recvfrom(65535)
        except (TimeoutError, BlockingIOError, InterruptedError):
            return None
        return data

    def close(self) -> None:
        self._sock.close()


def parse_listen(url: str) -> tuple[str, int]:
    """``udpin:HOST:PORT`` (as the guard's ``--vehicle``) or ``HOST:PORT``."""
    rest = url[len("udpin:"):] if url.startswith("udpin:") else url
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"--listen {url!r}: expected udpin:HOST:PORT")
    try:
        value = int(port)
    except ValueError as err:
        raise ConfigError(f"--listen {url!r}: bad port") from err
    if not 0 < value < 65536:
        raise ConfigError(f"--listen {url!r}: port out of range")
    return host, value


class _Decoder:
    """MAVLink datagrams -> IntruderView calls, for one vehicle (the first real autopilot heard)."""

    def __init__(self, view: IntruderView) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.view = view
        self._mavlink2 = mavlink2
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True
        self.source: tuple[int, int] | None = None
        self._seq: int | None = None
        self._lost_since_heartbeat = False
        self._lost_since_position = False
        self.ignored = 0

    def datagram(self, data: bytes) -> list[StepReport]:
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = self._mavlink2.HEADER_LEN_V1 + 2
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:  # hostile bytes: drop the datagram
            self.ignored += 1
            return []
        out: list[StepReport] = []
        for m in msgs:
            try:
                out.extend(self._message(m))
            except (AttributeError, TypeError, ValueError):
                self.ignored += 1
        return out

    def _message(self, m: Any) -> list[StepReport]:
        kind = m.get_type()
        if kind == "BAD_DATA":
            self.ignored += 1
            return []
        hdr = m.get_header()
        src = (int(hdr.srcSystem), int(hdr.srcComponent))
        if self.source is None:
            if kind != "HEARTBEAT" or m.autopilot == MAV_AUTOPILOT_INVALID or m.type == MAV_TYPE_GCS:
                return []
            self.source = src
        if src != self.source:
            self.ignored += 1
            return []
        self._count_loss(int(hdr.seq))
        if kind == "HEARTBEAT":
            armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            custom = bool(m.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            offboard = custom and (int(m.custom_mode) >> 16) & 0xFF == PX4_MAIN_OFFBOARD
            lost = self._lost_since_heartbeat or self._lost_since_position
            self._lost_since_heartbeat = False
            return self.view.heartbeat(armed, offboard, lost)
        if kind == "STATUSTEXT" and str(m.text).startswith("Armed"):
            return self.view.armed(self._lost_since_position)
        if kind == "LOCAL_POSITION_NED":
            self._lost_since_position = False
            return self.view.position(float(m.time_boot_ms), float(m.x), float(m.y), float(m.z))
        return []

    def _count_loss(self, seq: int) -> None:
        if self._seq is not None:
            gap = (seq - self._seq - 1) % 256
            if gap != 255:  # 255: the same sequence number again, a duplicated datagram
                self.view.lost_datagrams += gap
                self._lost_since_heartbeat |= gap > 0
                self._lost_since_position |= gap > 0
        self._seq = seq


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", required=True, metavar="URL",
                        help="where the GCS telemetry arrives: udpin:HOST:PORT (the sim's --gcs)")
    parser.add_argument("--certificate", default="quadrotor_2d", help="certificate (sets, delta)")
    parser.add_argument("--reference-altitude", type=float, default=DEFAULT_REFERENCE_ALTITUDE_M, metavar="M",
                        help="three-axis certificates: the altitude above home p_d is measured from "
                        f"(p_d = z + M; default {DEFAULT_REFERENCE_ALTITUDE_M:g})")
    parser.add_argument("--json", metavar="FILE", help="write the verdict as JSON at exit")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this wall-clock time")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="print only the engagement, the reveal and the final verdict")


def _write_json(path: str, obj: dict[str, Any]) -> None:
    try:
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1)
    except OSError as err:
        raise ConfigError(f"--json {path}: cannot write ({err.strerror or err})") from err


def run(args: argparse.Namespace) -> int:
    if args.seconds is not None and not (0 < args.seconds <= 7 * 24 * 3600):
        raise ConfigError("--seconds must be in (0, 604800]")
    cert = load_certificate(args.certificate)
    view = IntruderView(cert, reference_alt=float(args.reference_altitude))
    host, port = parse_listen(args.listen)
    sock = _ReceiveOnly(host, port)
    decoder = _Decoder(view)
    stop = False

    def on_signal(_sig: int, _frame: Any) -> None:
        nonlocal stop
        stop = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = sys.stdout.isatty()
    clear = "\r\x1b[K" if tty else ""

    def say(text: str) -> None:
        sys.stdout.write(clear + text + "\n")
        sys.stdout.flush()

    print(f"intruder: listening on udp {sock.address[0]}:{sock.address[1]} (receive only), "
          f"certificate {cert.name}, delta {cert.delta:g} m"
          + (f", p_d from {view.reference_alt:g} m above home" if cert.m == 3 else ""),
          file=sys.stderr, flush=True)
    end = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        while not stop and (end is None or time.monotonic() < end):
            data = sock.receive(0.2 if end is None else max(1e-3, min(0.2, end - time.monotonic())))
            if data is None:
                continue
            was_engaged = view.engaged
            reports = decoder.datagram(data)
            if view.engaged and not was_engaged:
                t0 = view.t0_ms
                at = "the next sample" if t0 is None or math.isnan(t0) else f"time_boot_ms {t0:.0f}"
                say(f"intruder: vehicle engaged (armed, OFFBOARD): k = 0 at {at}")
            for rep in reports:
                if not args.quiet or rep.status == "revealed":
                    say(rep.line(cert.delta, view.revealed_k))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        sock.close()
    say(view.verdict_line())
    if args.json:
        _write_json(args.json, view.summary())
    if view.revealed_k is not None:
        return EXIT_REVEALED
    return 0 if view.complete else EXIT_INCONCLUSIVE
