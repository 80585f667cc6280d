"""Campaign work in chunks of runs: what one chunk computes, and how chunks add up.

A campaign is a :class:`CampaignSpec` (certificate, agent, steps, seed, arms). Its runs are split
into chunks [start, stop); :func:`run_chunk` computes the runs of one chunk from the spec alone:

* run i's initial state is the i-th draw of the campaign's X0 stream (the PCG64 generator of
  ``seed`` advanced to run i, so a chunk draws only its own states) and its agent seed is entry i
  of the campaign's seed list; nothing depends on which other runs share the chunk;
* every arm steps all runs of the chunk at once: the unguarded arm, and each guarded arm through
  :class:`sim.program.batch.BatchSupervisor` (the scalar Supervisor's decisions, bit for bit);
* the result holds per-run numbers only (verdict counts, safe, opaque / revealed, max barrier,
  max H x, dead-man counters), so adding chunks up (:class:`ArmTotals`) gives the same totals in
  any order: the campaign JSON is identical whatever the executor, worker count or chunk size.

Fault injection for tests: if ``SAFESEC_CAMPAIGN_DIE_ONCE`` names an existing file, the first chunk
that manages to delete it kills its own process (``os._exit``), as a crashed worker would.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate
from certificates.errors import ConfigError
from certificates.model import pv_indices
from guard.decide.deadman import DeadmanCheck, HoldModel
from guard.decide.opacity import TOL, RevelationAudit, witness_check
from guard.decide.supervisor import VERDICTS
from guard.vehicle.deadman_setup import DEADMAN_EPS
from sim.program.batch import LIN_LONG_ROWS, BatchSupervisor, StepStats, lin, seq_dot
from sim.program.scalar import guarded_chunk
from sim.program.supervisors import cached_certificate

__all__ = ["ArmSpec", "ArmTotals", "CampaignSpec", "ChunkResult", "campaign_seeds", "chunk_starts", "deadman_hold",
           "run_chunk"]

Array = NDArray[np.float64]
DIE_ONCE_ENV = "SAFESEC_CAMPAIGN_DIE_ONCE"


@dataclass(frozen=True)
class ArmSpec:
    """One guarded arm: witness policy, disturbance bound (None: none), dead-man loss timeout, or the
    certificate's mismatch budget."""

    name: str
    policy: str = "paper"
    w_bound: tuple[float, ...] | None = None
    loss_timeout: float | None = None
    budget: bool = False  # the certificate's mismatch budget (stepped by the scalar campaign)
    #: the dead-man check's Hold model: "sim" (the sim's PD law) or "px4" (PX4's braking, deadman.py)
    hold_model: str = "sim"


@dataclass(frozen=True)
class CampaignSpec:
    """Everything a chunk needs (picklable: sent to worker processes and Dask workers)."""

    certificate: str
    agent: str
    runs: int
    steps: int
    seed: int
    arms: tuple[ArmSpec, ...]
    unguarded: bool = True
    keep: int = 0  # trajectories kept for the first ``keep`` runs (plots)


def campaign_seeds(runs: int, seed: int) -> NDArray[np.int64]:
    """The agents' per-run seeds (the campaign's historical stream: one draw per run)."""
    return np.random.default_rng([seed, 1]).integers(0, 2**31 - 1, size=runs)


def chunk_starts(cert: Certificate, seed: int, start: int, stop: int) -> Array:
    """Runs start..stop-1 of the X0 stream: uniform in X0 cap Xs, as ``secret_starts`` draws them
    (each double is one PCG64 output, so run i's states are outputs n i .. n i + n - 1)."""
    bits = np.random.PCG64(seed)  # what default_rng(seed) uses
    bits.advance(start * cert.n)
    rng = np.random.Generator(bits)
    s = cert.secret_set
    X0 = rng.uniform(s.lower, s.upper, size=(stop - start, cert.n))
    ins = np.zeros(X0.shape[0], dtype=bool)
    for b in cert.initial_set:  # Certificate.in_initial_set over rows
        ins |= np.all((b.lower <= X0) & (b.upper >= X0), axis=1)
    if not ins.all():
        raise ConfigError("secret set is not inside X0: cannot draw X0 cap Xs uniformly")
    return X0


def _cert(name: str) -> Certificate:
    return cached_certificate(name)


@lru_cache(maxsize=4)
def _audit(name: str, steps: int) -> RevelationAudit:
    return RevelationAudit(_cert(name), steps)


@lru_cache(maxsize=8)
def _deadman(name: str, loss: float, hold_model: str = "sim") -> DeadmanCheck:
    return DeadmanCheck(_cert(name), loss, deadman_hold(hold_model), eps=DEADMAN_EPS)


def deadman_hold(kind: str) -> HoldModel:
    """The Hold model a campaign's dead-man arm assumes: the sim's PD law ("sim"), or PX4's own
    braking ("px4": navigator's loiter point, jerk-limited approach, the commander's 10 Hz loss
    check), both with the sim's MPC_ACC_HOR, so the two differ in the braking law only."""
    return HoldModel.from_params({}, kind=kind)


@dataclass
class RunArrays:
    """Per-run results of one arm over one chunk."""

    counts: NDArray[np.int64]  # (R, len(VERDICTS)); zeros for the unguarded arm
    safe: NDArray[np.bool_]
    opaque: NDArray[np.bool_]
    revealed: NDArray[np.bool_] | None  # unguarded arm: the Theorem 3.6 audit
    first_reveal: NDArray[np.int64] | None
    max_barrier: Array
    max_hx: Array
    deadman_rejected: NDArray[np.int64]
    fallback_unsafe: NDArray[np.int64]
    traj: Array | None = None  # (keep, T+1, n)


@dataclass
class ChunkResult:
    start: int
    stop: int
    seeds: NDArray[np.int64]
    arms: dict[str, RunArrays]
    stats: dict[str, StepStats] = field(default_factory=dict)


_STATS_VALUES = 1 << 16  # state values per block of runs in _state_stats and witness_ok (512 KB)


_SCRATCH = threading.local()


def scratch(name: str, shape: tuple[int, ...]) -> Array:
    """A buffer of this shape, kept for the next chunk of the same shape in this thread: the runs'
    states (R, T+1, n), a chunk's largest array, written by every arm in turn (one arm at a time,
    and nothing an arm returns is a view of it). A fresh array's first touch costs a page fault per
    4 KB page (a 1000-run chunk's states are 19 MB, about 4,700 pages; a fault took up to 15 us on
    the 2-core VM the figures come from). Kept for this one array only, it costs no memory beyond
    the chunk's peak (1000 runs, both arms: 57.6 MB made afresh, 19.2 + 39.2 MB with it kept);
    the verdicts, u_hat and the witness kept as well raised a process's footprint by 30 MB. Its contents are
    undefined: every element is written before it is read. One per name and thread (a Dask worker
    runs chunks on several threads), so chunks never share one; :func:`clear_scratch` drops them."""
    bufs: dict[str, Array] | None = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    buf = bufs.get(name)
    if buf is None or buf.shape != shape:
        bufs.pop(name, None)  # the old one freed before the new one is made
        buf = bufs[name] = np.empty(shape)
    return buf


def clear_scratch() -> None:
    """Drop this thread's chunk buffers (``safesec bench`` does before it measures a chunk's peak)."""
    _SCRATCH.bufs = {}


def _run_blocks(R: int, T1: int, n: int) -> list[tuple[int, int]]:
    """Blocks [a, b) of runs of about _STATS_VALUES values each, for per-run statistics over the
    runs' states (R, T1, n), whose arrays stay in cache. Each block's rows take the same branch of
    :func:`lin` as the whole chunk's would (at least LIN_LONG_ROWS, unless the whole is shorter:
    a sum of squares of a transposed result may round differently), so the same numbers."""
    per = max(1, _STATS_VALUES // max(1, T1 * n), -(-LIN_LONG_ROWS // max(1, T1)))
    starts = list(range(0, R, per))
    if len(starts) > 1 and (R - starts[-1]) * T1 < LIN_LONG_ROWS:
        starts.pop()  # a short last block joins the one before it
    return list(zip(starts, [*starts[1:], R], strict=True))


def _state_stats(cert: Certificate, X: Array) -> tuple[NDArray[np.bool_], Array, Array]:
    """(safe, max B(x), max H x) per run of X (R, T+1, n), B(x) = x'Q^-1 x - c1. Safe is the test of
    ``campaign._safe`` (every H x <= 1 + 1e-12); a run with an H x within rounding of the bound is
    decided by that test itself on the run's states."""
    R, T1, n = X.shape
    Linv = np.linalg.inv(np.linalg.cholesky(cert.Q))
    thr = 1.0 + 1e-12
    # of the whole chunk, as before: max |x| as the larger of max x and -min x (no array of |X|)
    tol = 1e-12 * (1.0 + max(float(X.max()), -float(X.min()))) if X.size else 0.0
    safe = np.empty(R, dtype=bool)
    near = np.empty(R, dtype=bool)
    max_bar = np.empty(R)
    max_hx = np.empty(R)
    for a, b in _run_blocks(R, T1, n):  # every run's numbers are its own rows': the same in blocks
        flat = X[a:b].reshape(-1, n)
        with np.errstate(invalid="ignore"):  # an infinite state times a 0 of H: NaN, an unsafe run
            Hx = lin(cert.H, flat).reshape(b - a, T1, -1)
            v = lin(Linv, flat)
        max_bar[a:b] = (seq_dot(v) - cert.c1).reshape(b - a, T1).max(axis=1)
        mh = Hx.max(axis=(1, 2))  # NaN where any H x is NaN
        max_hx[a:b] = mh
        safe[a:b] = mh <= thr  # every H x <= thr (a NaN is not)
        # an H x within tol of thr: only in a run whose largest is not below thr - tol
        cand = np.flatnonzero(~(mh < thr - tol))
        nb = np.zeros(b - a, dtype=bool)
        if cand.size:
            nb[cand] = np.any(np.abs(Hx[cand] - thr) <= tol, axis=(1, 2))
        near[a:b] = nb
    for r in np.flatnonzero(near).tolist():
        safe[r] = bool(np.all(np.einsum("kn,in->ki", X[r], cert.H) <= thr))
    return safe, max_bar, max_hx


def _x0_minus_xs(cert: Certificate, X: Array) -> NDArray[np.bool_]:
    """Rows of X (R, n) in X0 \\ Xs: the test of :func:`guard.decide.opacity._in_x0_minus_xs` (a
    union of closed boxes, less the closed secret box) over rows."""
    in_x0 = np.zeros(X.shape[0], dtype=bool)
    for b in cert.initial_set:
        in_x0 |= np.all((b.lower <= X) & (b.upper >= X), axis=1)
    s = cert.secret_set
    return np.asarray(in_x0 & ~np.all((s.lower <= X) & (s.upper >= X), axis=1))


def witness_ok(cert: Certificate, X: Array, XH0: Array, UH: Array) -> NDArray[np.bool_]:
    """:func:`guard.decide.opacity.witness_check` (.ok) of every run: X (R, T+1, n), XH0 (R, n),
    UH (R, T, m). The witness is re-simulated from x_hat(0) and u_hat; a run whose output gap comes
    within rounding of delta is judged by ``witness_check`` itself."""
    T1 = X.shape[1]
    lo, hi = cert.input_box.lower, cert.input_box.upper
    ok = np.all(np.isfinite(X), axis=(1, 2)) & np.all(np.isfinite(UH), axis=(1, 2)) & np.all(np.isfinite(XH0), axis=1)
    ok &= _x0_minus_xs(cert, XH0)
    for j in range(UH.shape[2] if UH.shape[1] else 0):  # u_hat in U: each input's least and largest
        ok &= ~((lo[j] > UH[:, :, j].min(axis=1)) | (hi[j] < UH[:, :, j].max(axis=1)))
    # The witness re-simulated step by step over runs, time-major (each step's rows contiguous),
    # the products as BLAS makes them for R rows: a few ulps from witness_check's own, so a gap is
    # judged here only where it is farther than the band below (1e-9) from delta, far beyond the
    # rounding of a flight's steps (about 1e-11 m over 600), which gives the same decision for any
    # chunk size; a gap within the band is judged by witness_check itself.
    R0, n0 = XH0.shape
    XWt = np.empty((T1, R0, n0))
    XWt[0] = XH0
    AT, BT = np.ascontiguousarray(cert.A.T), np.ascontiguousarray(cert.B.T)
    for k in range(T1 - 1):
        np.matmul(XWt[k], AT, out=XWt[k + 1])
        XWt[k + 1] += UH[:, k] @ BT
    XW = XWt.transpose(1, 0, 2)
    thr = cert.delta + TOL
    R, n = X.shape[0], X.shape[2]
    far = np.empty(R, dtype=bool)
    close = np.empty(R, dtype=bool)
    for a, b in _run_blocks(R, T1, n):
        D = (X[a:b] - XW[a:b]).reshape(-1, n)
        dist = np.sqrt(seq_dot(lin(cert.C, D))).reshape(b - a, T1)
        far[a:b] = np.any(dist > thr, axis=1)
        close[a:b] = np.any(np.abs(dist - thr) <= 1e-9 * (1.0 + thr), axis=1)
    out = ok & ~far
    near = ok & close
    for r in np.flatnonzero(near).tolist():
        out[r] = witness_check(cert, X[r], XH0[r], UH[r]).ok
    return out


def _polygon_distances(P: Array, V: Array) -> Array:
    """:func:`guard.decide.opacity._dist_to_polygon` for K steps at once: points P (K, R, 2), the
    steps' polygons V (K, N, 2) (one vertex count N). The same float operations element by element,
    written per vertex and per coordinate (a sum of 2 terms is the same in any order), so the same
    distances bit for bit."""
    N = V.shape[1]
    P0, P1 = P[..., 0], P[..., 1]
    if N == 1:
        d0, d1 = P0 - V[:, :1, 0], P1 - V[:, :1, 1]
        return np.asarray(np.sqrt(d0 * d0 + d1 * d1))
    if N == 2:
        V = np.concatenate([V, V[:, ::-1]], axis=1)
        N = 4
    E = np.roll(V, -1, axis=1) - V  # (K, N, 2)
    ee = E[..., 0] * E[..., 0] + E[..., 1] * E[..., 1]
    ee = np.where(ee > 0, ee, 1.0)
    inside = np.ones(P0.shape, dtype=bool)
    d = np.full(P0.shape, np.inf)
    for i in range(N):
        a0, a1 = V[:, i, 0:1], V[:, i, 1:2]  # (K, 1): broadcast over runs
        e0, e1 = E[:, i, 0:1], E[:, i, 1:2]
        ap0, ap1 = P0 - a0, P1 - a1
        inside &= e0 * ap1 - e1 * ap0 >= -1e-12
        t = np.clip((ap0 * e0 + ap1 * e1) / ee[:, i : i + 1], 0.0, 1.0)
        q0, q1 = P0 - (a0 + t * e0), P1 - (a1 + t * e1)
        np.minimum(d, np.sqrt(q0 * q0 + q1 * q1), out=d)
    return np.asarray(np.where(inside, 0.0, d))


def audit_runs(audit: RevelationAudit, X: Array) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """(revealed, first reveal step or -1) of :meth:`RevelationAudit.audit` for runs X (R, T+1, n):
    the same distances, computed for blocks of steps whose polygons have the same vertex count."""
    R, T1, _ = X.shape
    if audit._q != 2 or len(audit.polygons) < T1:
        revealed, first, _ = audit.audit(X)
        return revealed, first
    Y = X @ audit.cert.C.T  # as audit() computes it
    thr = audit.cert.delta + TOL
    first = np.full(R, -1, dtype=np.int64)
    k = 0
    while k < T1:
        N = audit.polygons[k].shape[0]
        per = max(1, (1 << 18) // max(1, R))  # steps per block: arrays of 2 MB
        j = k + 1
        while j < T1 and j - k < per and audit.polygons[j].shape[0] == N:
            j += 1
        V = np.stack(audit.polygons[k:j])
        D = _polygon_distances(np.ascontiguousarray(Y[:, k:j, :].transpose(1, 0, 2)), V)  # (j - k, R)
        out = thr < D
        hit = out.any(axis=0) & (first < 0)
        first[hit] = k + np.argmax(out[:, hit], axis=0)
        k = j
    return first >= 0, first


def _disturbances_loop(seeds: NDArray[np.int64], steps: int, n: int) -> Array:
    """The guarded disturbed arm's w(k) / w_bound per run: the draws of each run's own generator in
    order (uniform in the box, half of the steps at a vertex), as the scalar campaign draws them."""
    W = np.empty((seeds.shape[0], steps, n))
    for r, s in enumerate(seeds.tolist()):
        g = np.random.default_rng([s, 7])
        for k in range(steps):
            W[r, k] = g.uniform(-1.0, 1.0, n) if g.random() < 0.5 else g.choice([-1.0, 1.0], n)
    return W


_U53 = 1.0 / 9007199254740992.0  # 2^-53


class RawStreams:
    """Each run's own PCG64 generator (``default_rng([seed, 7])``) read as its raw 64-bit outputs and
    decoded in lockstep over runs, the way numpy's Generator consumes them: a double is one output
    (top 53 bits), ``choice`` of two values one 32-bit half (the low half first; the high half is
    kept for the next one, as PCG64's ``next_uint32`` does) and picks by its top bit (Lemire's
    bounded draw with range 2). Every run keeps its own stream, so chunking changes nothing;
    :func:`_disturbances` compares one run against the generator's own calls before it trusts this."""

    def __init__(self, seeds: NDArray[np.int64], outputs: int) -> None:
        R = seeds.shape[0]
        self._gens = [np.random.default_rng([s, 7]).bit_generator for s in seeds.tolist()]
        self.raw = np.empty((R, outputs), dtype=np.uint64)
        for r, g in enumerate(self._gens):
            self.raw[r] = g.random_raw(outputs)
        self.pos = np.zeros(R, dtype=np.int64)
        self.half = np.zeros(R, dtype=bool)  # a high 32-bit half is buffered
        self.buf = np.zeros(R, dtype=np.uint64)
        self.rows = np.arange(R)

    def ensure(self, need: int) -> None:
        """At least ``need`` unread outputs in every run's window (read on from its generator)."""
        W = self.raw.shape[1]
        if not self.pos.size or int(self.pos.max()) + need <= W:
            return
        width = max(W, need)
        out = np.empty((self.raw.shape[0], width), dtype=np.uint64)
        for r, g in enumerate(self._gens):
            left = self.raw[r, self.pos[r] :]
            out[r, : left.shape[0]] = left
            out[r, left.shape[0] :] = g.random_raw(width - left.shape[0])
        self.raw = out
        self.pos[:] = 0

    def doubles(self, rows: NDArray[np.intp], count: int) -> Array:
        """``count`` doubles in [0, 1) for each of ``rows`` (rows, count)."""
        p = self.pos[rows]
        v = self.raw[rows[:, None], p[:, None] + np.arange(count)]
        self.pos[rows] = p + count
        return (v >> np.uint64(11)).astype(np.float64) * _U53

    def pick2(self, rows: NDArray[np.intp], count: int) -> NDArray[np.bool_]:
        """``count`` choices between two values for each of ``rows``: True for the second."""
        out = np.empty((rows.shape[0], count), dtype=bool)
        for j in range(count):
            h = self.half[rows]
            p = self.pos[rows]
            word = self.raw[rows, np.minimum(p, self.raw.shape[1] - 1)]
            lo32 = word & np.uint64(0xFFFFFFFF)
            val = np.where(h, self.buf[rows], lo32)
            self.buf[rows] = np.where(h, self.buf[rows], word >> np.uint64(32))
            self.pos[rows] = np.where(h, p, p + 1)
            self.half[rows] = ~h
            out[:, j] = (val >> np.uint64(31)) != 0
        return out


def _box_draws(st: RawStreams, bound: Array) -> Array:
    """``scalar._draw(g, bound)`` of every run: a vertex of the box half of the time, else uniform."""
    R, n = st.rows.shape[0], bound.shape[0]
    S = np.empty((R, n))
    v = st.doubles(st.rows, 1)[:, 0] < 0.5
    rv, ru = st.rows[v], st.rows[~v]
    if rv.size:
        S[rv] = np.where(st.pick2(rv, n), 1.0, -1.0)  # choice([-1, 1], n)
    if ru.size:
        S[ru] = -1.0 + 2.0 * st.doubles(ru, n)  # uniform(-1, 1, n)
    return S * bound


def _pick_or_uniform(st: RawStreams, lo: float, hi: float) -> Array:
    """``g.choice([lo, hi]) if g.random() < 0.5 else g.uniform(lo, hi)`` of every run."""
    R = st.rows.shape[0]
    out = np.empty(R)
    v = st.doubles(st.rows, 1)[:, 0] < 0.5
    rv, ru = st.rows[v], st.rows[~v]
    if rv.size:
        out[rv] = np.where(st.pick2(rv, 1)[:, 0], hi, lo)
    if ru.size:
        out[ru] = lo + (hi - lo) * st.doubles(ru, 1)[:, 0]
    return out


def _disturbances(seeds: NDArray[np.int64], steps: int, n: int) -> Array:
    """:func:`_disturbances_loop` over runs at once (:class:`RawStreams`); if the decoding does not
    reproduce the first run's own draws (another numpy), the loop itself."""
    R = seeds.shape[0]
    if R == 0:
        return np.empty((0, steps, n))
    st = RawStreams(seeds, steps * (1 + n))
    W = np.empty((R, steps, n))
    rows = st.rows
    for k in range(steps):
        u = st.doubles(rows, 1)[:, 0] < 0.5
        ru, rc = rows[u], rows[~u]
        if ru.size:
            W[ru, k] = -1.0 + 2.0 * st.doubles(ru, n)  # uniform(-1, 1): low + (high - low) d
        if rc.size:
            W[rc, k] = np.where(st.pick2(rc, n), 1.0, -1.0)  # choice([-1, 1])
    if not np.array_equal(W[0], _disturbances_loop(seeds[:1], steps, n)[0]):
        return _disturbances_loop(seeds, steps, n)
    return W


def _view(cert: Certificate) -> list[int]:
    """The state components an agent sees: [p, v] per axis (``campaign._view``)."""
    model = cert.raw.get("model")
    return pv_indices(model.get("kind") if isinstance(model, dict) else None, cert.n)


def _seen(X: Array, view: list[int]) -> Array:
    """The states' components an agent sees (``X[:, view]``): X itself, read-only, where the view
    is every component in order (no copy a step)."""
    if view == list(range(X.shape[1])):
        out = X.view()
        out.flags.writeable = False
        return out
    return X[:, view]


def _make_agent(cert: Certificate, name: str, X0: Array, seeds: list[int]) -> Any:
    from sim.agents import make_agent

    agent = make_agent(name, input_box=(cert.input_box.lower, cert.input_box.upper))
    agent.reset_batch(X0[:, _view(cert)], seeds)
    return agent


def _unguarded(cert: Certificate, spec: CampaignSpec, X0: Array, seeds: list[int]) -> RunArrays:
    agent = _make_agent(cert, spec.agent, X0, seeds)
    R, T = X0.shape[0], spec.steps
    X = scratch("states", (R, T + 1, cert.n))  # the guarded arms' too: one arm at a time
    X[:, 0] = X0
    lo, hi = cert.input_box.lower, cert.input_box.upper
    AB = np.hstack([cert.A, cert.B])
    view = _view(cert)
    for k in range(T):
        U = np.asarray(agent.act_batch(k, _seen(X[:, k], view)), dtype=np.float64)
        U = np.clip(np.where(np.isfinite(U), U, 0.0), lo, hi)  # an autopilot saturates it
        X[:, k + 1] = lin(AB, np.concatenate([X[:, k], U], axis=1))
    revealed, first = audit_runs(_audit(spec.certificate, T), X)
    safe, mb, mh = _state_stats(cert, X)
    z = np.zeros(R, dtype=np.int64)
    return RunArrays(np.zeros((R, len(VERDICTS)), dtype=np.int64), safe, ~revealed, revealed, first, mb, mh, z,
                     z.copy(), X[: spec.keep].copy() if spec.keep else None)


def _budget_scalar(cert: Certificate, spec: CampaignSpec, arm: ArmSpec, X0: Array,
                   seeds: NDArray[np.int64]) -> tuple[RunArrays, StepStats]:
    """The mismatch-budget arm by the scalar campaign's chunk (one Supervisor per run on the measured
    states, the true states simulated run by run), its per-run results."""
    R, T = X0.shape[0], spec.steps
    res = guarded_chunk((spec.certificate, spec.agent, arm.policy, X0, seeds.tolist(), T, None, arm.loss_timeout,
                         True))
    X = res["X"]
    safe, mb, mh = _state_stats(cert, X)
    rej, fb = res["deadman_run"]
    out = RunArrays(res["counts_run"], safe, res["opaque"], None, None, mb, mh, rej, fb,
                    X[: spec.keep].copy() if spec.keep else None)
    return out, StepStats(scalar_uncertain=R * T)


def _lag_b(info: Any, t: float, tau: float | None) -> list[float]:
    """The per-axis column b of the model's B for a step of length t (``lag_closed_form`` /
    ``double_integrator``, the same float operations)."""
    if tau is None:
        return [t * t / 2.0, t]
    x = t / tau
    one_m_phi = -math.expm1(-x)
    pa = tau * tau * (x - one_m_phi)
    va = tau * one_m_phi
    return [t * t / 2.0 - pa, t - va, one_m_phi]


def _kron_rows(axes: int, b: Array) -> Array:
    """np.kron(eye(axes), b) of every row's column b (R, k): (R, axes k, axes), the same products."""
    eye = np.eye(axes)
    R, k = b.shape
    return (eye[None, :, None, :] * b[:, None, :, None]).reshape(R, axes * k, axes)


def _budget(cert: Certificate, spec: CampaignSpec, arm: ArmSpec, X0: Array,
            seeds: NDArray[np.int64]) -> tuple[RunArrays, StepStats]:
    """The mismatch-budget arm over runs at once: the vehicle at the extremes of the certificate's
    budget (``certificates.mismatch.true_step``: per run a time constant, per step a delay, a process
    disturbance and an estimate error, drawn from each run's own generator in the scalar campaign's
    order, :class:`RawStreams`), decided by :class:`BatchSupervisor` on the measured states. Run 0
    of the chunk is also run by the scalar campaign; if anything differs, the whole chunk is (so
    the engine never reports what the scalar campaign would not)."""
    from certificates.mismatch import LAG_DOUBLE_INTEGRATOR, model_info
    from certificates.verify import certified_mismatch

    mm = certified_mismatch(cert)
    info = model_info(dict(cert.raw["model"]), cert.n)
    if mm is None or not info.continuous or info.axes is None:
        return _budget_scalar(cert, spec, arm, X0, seeds)
    R, T, n, m = X0.shape[0], spec.steps, cert.n, cert.m
    lag = info.kind == LAG_DOUBLE_INTEGRATOR
    axes, dt = info.axes, info.dt
    st = RawStreams(seeds, 8 + 2 * n)
    taus: list[float | None] = [None] * R
    if mm.tau_range is not None:
        taus = _pick_or_uniform(st, float(mm.tau_range[0]), float(mm.tau_range[1])).tolist()
    elif lag:
        taus = [info.tau] * R
    est = np.asarray(mm.estimate_e, dtype=np.float64)
    pw = np.asarray(mm.process_w, dtype=np.float64)
    XM = X0 + _box_draws(st, est)
    # the per-run model (A, B) at dt, as true_step builds it
    Bfull = _kron_rows(axes, np.array([_lag_b(info, dt, t) for t in taus]))
    a_rows = []
    for t in taus:
        if t is None:
            a = np.array([[1.0, dt], [0.0, 1.0]])
        else:
            xt = dt / t
            omp = -math.expm1(-xt)
            a = np.array([[1.0, dt, t * t * (xt - omp)], [0.0, 1.0, t * omp], [0.0, 0.0, 1.0 - omp]])
        a_rows.append(np.kron(np.eye(axes), a))
    Afull = np.stack(a_rows)
    agent = _make_agent(cert, spec.agent, XM, seeds.tolist())
    view = _view(cert)
    dm = None if arm.loss_timeout is None else _deadman(spec.certificate, arm.loss_timeout)
    bs = BatchSupervisor(cert, arm.policy, "auto", dm)
    X = np.empty((R, T + 1, n))
    UH = np.empty((R, T, m))
    X[:, 0] = X0
    XH0 = bs.reset(XM)
    counts = np.zeros((R, len(VERDICTS)), dtype=np.int64)
    rows = np.arange(R)
    U_prev = np.zeros((R, m))
    delay = float(mm.delay)
    for k in range(T):
        U_ai = np.asarray(agent.act_batch(k, XM[:, view], bs.XH[:, view]), dtype=np.float64)
        codes, U, UH[:, k] = bs.step(XM, U_ai)
        counts[rows, codes] += 1
        st.ensure(8 + 2 * n)
        dl = _pick_or_uniform(st, 0.0, delay)
        w = _box_draws(st, pw)
        Bl = _kron_rows(axes, np.array([_lag_b(info, dt - d, t) for d, t in zip(dl.tolist(), taus, strict=True)]))
        x = X[:, k]
        # A @ x + B @ u + (B - Bl) @ (u_prev - u) + w, with each run's own matrices
        X[:, k + 1] = (np.matmul(Afull, x[:, :, None])[:, :, 0] + np.matmul(Bfull, U[:, :, None])[:, :, 0]
                       + np.matmul(Bfull - Bl, (U_prev - U)[:, :, None])[:, :, 0] + w)
        U_prev = U
        XM = X[:, k + 1] + _box_draws(st, est)
    safe, mb, mh = _state_stats(cert, X)
    opaque = witness_ok(cert, X, XH0, UH)
    res = RunArrays(counts, safe, opaque, None, None, mb, mh, bs.deadman_rejected.copy(),
                    bs.deadman_fallback_unsafe.copy(), X[: spec.keep].copy() if spec.keep else None)
    ref = guarded_chunk((spec.certificate, spec.agent, arm.policy, X0[:1], seeds[:1].tolist(), T, None,
                         arm.loss_timeout, True))
    if not (np.array_equal(ref["X"][0], X[0]) and np.array_equal(ref["counts_run"][0], counts[0])
            and bool(ref["opaque"][0]) == bool(opaque[0])):
        return _budget_scalar(cert, spec, arm, X0, seeds)
    return res, bs.stats


def _guarded(cert: Certificate, spec: CampaignSpec, arm: ArmSpec, X0: Array,
             seeds: NDArray[np.int64], timers: dict[str, float] | None = None) -> tuple[RunArrays, StepStats]:
    """The guarded arm over the chunk's runs. ``timers``: the seconds spent in each part are added
    to it (setup, agent, supervisor, model, loop, statistics: ``safesec bench --campaign``'s
    breakdown; four clock reads a step, well under a microsecond against the step's hundreds; the
    budget arm is not clocked)."""
    if arm.budget:
        return _budget(cert, spec, arm, X0, seeds)
    clock = time.perf_counter
    t0 = clock()
    agent = _make_agent(cert, spec.agent, X0, seeds.tolist())
    view = _view(cert)
    dm = None if arm.loss_timeout is None else _deadman(spec.certificate, arm.loss_timeout, arm.hold_model)
    bs = BatchSupervisor(cert, arm.policy, None if arm.w_bound is None else list(arm.w_bound), dm)
    R, T, n = X0.shape[0], spec.steps, cert.n
    W = None if arm.w_bound is None else _disturbances(seeds, T, n)
    wb = None if arm.w_bound is None else np.asarray(arm.w_bound, dtype=np.float64)
    X = scratch("states", (R, T + 1, n))
    UH = np.empty((R, T, cert.m))
    X[:, 0] = X0
    XH0 = bs.reset(X0)
    codes_k = np.empty((R, T), dtype=np.int8)  # every step's verdict index, counted at the end
    t_agent = t_step = t_model = 0.0
    t1 = clock()
    for k in range(T):
        a = clock()
        U_ai = np.asarray(agent.act_batch(k, _seen(X[:, k], view), _seen(bs.XH, view)), dtype=np.float64)
        b = clock()
        codes_k[:, k], U, UH[:, k] = bs.step(X[:, k], U_ai)
        c = clock()
        X[:, k + 1] = bs.predict(X[:, k], U)
        if W is not None and wb is not None:
            X[:, k + 1] += W[:, k] * wb
        d = clock()
        t_agent += b - a
        t_step += c - b
        t_model += d - c
    t2 = clock()
    counts = verdict_counts(codes_k)
    safe, mb, mh = _state_stats(cert, X)
    opaque = witness_ok(cert, X, XH0, UH)
    if timers is not None:
        for key, v in (("setup", t1 - t0), ("agent", t_agent), ("supervisor", t_step), ("model", t_model),
                       ("loop", t2 - t1 - t_agent - t_step - t_model), ("statistics", clock() - t2)):
            timers[key] = timers.get(key, 0.0) + v
    res = RunArrays(counts, safe, opaque, None, None, mb, mh, bs.deadman_rejected.copy(),
                    bs.deadman_fallback_unsafe.copy(), X[: spec.keep].copy() if spec.keep else None)
    return res, bs.stats


def verdict_counts(codes: NDArray[np.int8]) -> NDArray[np.int64]:
    """(R, len(VERDICTS)): how many of each run's steps got each verdict, from codes (R, T)."""
    return np.stack([np.count_nonzero(codes == v, axis=1) for v in range(len(VERDICTS))], axis=1).astype(np.int64)


def _die_once() -> None:
    path = os.environ.get(DIE_ONCE_ENV)
    if path:
        try:
            os.remove(path)
        except OSError:
            return
        os._exit(17)  # a crashed worker: no cleanup, no exception


def run_chunk(spec: CampaignSpec, start: int, stop: int, seeds: NDArray[np.int64],
              timers: dict[str, float] | None = None) -> ChunkResult:
    """Runs start..stop-1 of the campaign, every arm (module docstring); ``timers``: the guarded
    arms' time by part is added to it (:func:`_guarded`)."""
    _die_once()
    cert = _cert(spec.certificate)
    X0 = chunk_starts(cert, spec.seed, start, stop)
    keep = max(0, min(spec.keep - start, stop - start))
    sub = CampaignSpec(spec.certificate, spec.agent, spec.runs, spec.steps, spec.seed, spec.arms,
                       spec.unguarded, keep)
    out = ChunkResult(start, stop, seeds, {})
    if spec.unguarded:
        out.arms["unguarded"] = _unguarded(cert, sub, X0, seeds.tolist())
    for arm in spec.arms:
        out.arms[arm.name], out.stats[arm.name] = _guarded(cert, sub, arm, X0, seeds, timers)
    return out


# ---------------------------------------------------------------------------------------- totals


@dataclass
class ArmTotals:
    """Integer sums over runs (exact, so the same in any order) and the rates they give."""

    runs: int = 0
    steps: int = 0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(VERDICTS, 0))
    sq_counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(VERDICTS, 0))
    safe: int = 0
    opaque: int = 0
    revealed: int = 0
    first_hist: dict[int, int] = field(default_factory=dict)
    deadman_rejected: int = 0
    fallback_unsafe: int = 0
    stats: StepStats = field(default_factory=StepStats)
    traj: list[Array] = field(default_factory=list)

    def add(self, ra: RunArrays, steps: int, stats: StepStats | None) -> None:
        R = int(ra.safe.shape[0])
        self.runs += R
        self.steps += R * steps
        for i, v in enumerate(VERDICTS):
            col = ra.counts[:, i].astype(object)
            self.counts[v] += int(col.sum())
            self.sq_counts[v] += int((col * col).sum())
        self.safe += int(ra.safe.sum())
        self.opaque += int(ra.opaque.sum())
        if ra.revealed is not None and ra.first_reveal is not None:
            self.revealed += int(ra.revealed.sum())
            for k in ra.first_reveal[ra.revealed].tolist():
                self.first_hist[k] = self.first_hist.get(k, 0) + 1
        self.deadman_rejected += int(ra.deadman_rejected.sum())
        self.fallback_unsafe += int(ra.fallback_unsafe.sum())
        if stats is not None:
            self.stats.add(stats)
        if ra.traj is not None and ra.traj.shape[0]:
            self.traj.append(ra.traj)

    def first_reveal_median(self) -> int | None:
        """int(np.median(first_reveal[revealed])) from the histogram, exactly."""
        total = sum(self.first_hist.values())
        if not total:
            return None
        keys = sorted(self.first_hist)

        def kth(j: int) -> int:
            acc = 0
            for k in keys:
                acc += self.first_hist[k]
                if acc > j:
                    return k
            raise AssertionError  # pragma: no cover

        if total % 2:
            return kth(total // 2)
        return int((kth(total // 2 - 1) + kth(total // 2)) / 2)


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a proportion k / n, in percent."""
    if n <= 0:
        return (0.0, 100.0)
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (round(100.0 * max(0.0, mid - half), 2), round(100.0 * min(1.0, mid + half), 2))


def mean_ci(total: int, sq_total: int, runs: int, steps: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % interval of a per-step rate from the per-run rates (runs are independent, the steps of
    one run are not): mean +- z s / sqrt(R), s the sample deviation of the per-run rates, in percent."""
    if runs <= 1 or steps <= 0:
        return (0.0, 100.0)
    mean = total / (runs * steps)
    var = (sq_total / steps**2 - runs * mean * mean) / (runs - 1)
    half = z * math.sqrt(max(0.0, var) / runs)
    return (round(100.0 * max(0.0, mean - half), 2), round(100.0 * min(1.0, mean + half), 2))
