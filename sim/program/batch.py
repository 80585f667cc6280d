"""Algorithm 1 over many runs at once: the batched engine of ``safesec campaign``.

:class:`BatchSupervisor` steps R runs of the same certificate, witness policy, acceptance levels
and dead-man gate with numpy arrays over runs, and makes the decisions of the scalar
:class:`guard.Supervisor` (one per run) on the same states and proposals:

* the same quantities in the same order: the proposal checked to be finite and inside U, the
  safety monitor B(f(x, u_ai)) <= c1' - EPS_B, the dead-man margin (the plain-float check of
  :class:`guard.decide.deadman.DeadmanCheck` written elementwise), the OP of line 11 (the paper's u_t if
  it is feasible; for m = 2 the closed-form projection of :meth:`guard.decide.op.SecurityOP._paper_op_2d`
  written elementwise; otherwise the exact active-set minimiser of
  :meth:`guard.decide.op.SecurityOP._box_min` as one product over runs), and the exact re-check of
  u_hat in U, B(x+) and B_O(z+) before u_ai is accepted. No solver status is read anywhere.
* every linear map is taken from the scalar Supervisor itself (its stacked step and re-check
  matrices), so the numbers differ from the scalar ones by float rounding only (a few ulps);
* a run-step is *certified* when every comparison it depends on clears its threshold by more
  than a rounding tolerance (:data:`REL_TOL` of the magnitudes involved), when no two OP candidates
  tie, and when its witness input does not come from an iteration whose stopping point is set by
  rounding (the Newton projection onto the ellipse of the 2-input OP). Any other run-step, and
  is decided by that run's own scalar :class:`guard.Supervisor` (created on first need and given the
  batched x_hat). On a run-step where the scalar Supervisor would call OSQP (the 2-input central
  witness, an infeasible 2-input paper OP, an ill-conditioned OP), the OP of that run's own scalar
  Supervisor is asked with the same r and u_t, so the run's OSQP keeps its warm-start history (every
  OSQP call of the run goes through it), and its answer is re-checked in the batch like any other.
  So the batched engine never decides a step the scalar one could decide differently.

Products are written as fixed-order elementwise sums (:func:`lin`), so a run's numbers do not depend
on how many runs share its batch: chunks of any size give identical results.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from certificates.format import Certificate
from guard.decide.deadman import DeadmanCheck
from guard.decide.supervisor import EPS_B, VERDICTS, Supervisor
from sim.program.supervisors import supervisor_maker

__all__ = ["LIN_LONG_ROWS", "REL_TOL", "BatchSupervisor", "StepStats", "deadman_margins", "dot",
           "elementwise_matches", "lin", "mv", "self_check", "seq_dot"]

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

#: A threshold test is left to the scalar Supervisor when its two sides are within REL_TOL
#: (1 + magnitudes) of each other. The batched products are the scalar ones bit for bit
#: (:func:`self_check`); the barriers B(f(x, u_ai)), B(x+) and B_O(z+) that are only compared with
#: their levels are sums of squares in another order (:func:`_sum_sq`, within 1e-14 relative), and
#: the dead-man check's plain-float hypot may differ from numpy's by an ulp (~1e-16 relative): the
#: band is wider than all of these by a factor of ten at least.
REL_TOL = 1e-13
#: At most this many rows of a step's 2-input paper OP whose clipped u_t is infeasible are solved by the
#: scalar OP's own code one by one (its plain-float candidates); more go through the row-wise arrays.
_FEW_ROWS = 16
_ACC, _SAFETY, _SECURITY, _INVALID = (VERDICTS.index(v) for v in
                                      ("accepted", "rejected_safety", "rejected_security", "rejected_invalid"))


def mv(M: Array, X: Array) -> Array:
    """Row i is ``M @ X[i]``, bit for bit: a stacked matmul makes the same BLAS matrix-vector call
    per row as the scalar code does for one vector (checked at start-up by :func:`self_check`), so
    a run's numbers depend neither on the scalar/batched choice nor on how many runs share a batch."""
    return np.matmul(M, np.ascontiguousarray(X)[:, :, None])[:, :, 0]


def dot(X: Array) -> Array:
    """Row i is ``X[i] @ X[i]`` (the scalar's BLAS dot), bit for bit."""
    X = np.ascontiguousarray(X)
    return np.matmul(X[:, None, :], X[:, :, None])[:, 0, 0]


#: :func:`lin` computes arrays of at least this many rows output by output (a transposed result)
LIN_LONG_ROWS = 4096


def lin(M: Array, X: Array) -> Array:
    """Row i is M @ X[i] as a fixed-order elementwise sum: not the BLAS rounding, but the same for
    any number of rows (for figures that are compared with a tolerance, never fed back)."""
    if X.shape[0] >= LIN_LONG_ROWS:  # long arrays: one contiguous pass per output, the same sums
        XT = np.ascontiguousarray(X.T)
        outT = np.empty((M.shape[0], X.shape[0]))
        for i in range(M.shape[0]):
            o = outT[i]
            np.multiply(XT[0], M[i, 0], out=o)
            for j in range(1, M.shape[1]):
                o += XT[j] * M[i, j]
        return outT.T
    MT = M.T
    out = X[:, :1] * MT[0]
    for j in range(1, MT.shape[0]):
        out += X[:, j : j + 1] * MT[j]
    return out


def seq_dot(X: Array) -> Array:
    """Row i is X[i] @ X[i] added in order, x0 x0 + x1 x1 + ..., elementwise over rows: no call
    per row. Used only where :func:`elementwise_matches` finds it equal to the BLAS dot."""
    out = X[:, 0] * X[:, 0]
    for j in range(1, X.shape[1]):
        out += X[:, j] * X[:, j]
    return out


_ELEMENTWISE: dict[tuple[bytes, tuple[int, ...]], bool] = {}


def elementwise_matches(M: Array | None, dim: int = 0, rows: int = 2048, seed: int = 1) -> bool:
    """True iff :func:`lin` (M given) or :func:`seq_dot` (length ``dim``) equals the scalar's own
    per-vector BLAS product (``M @ x``, ``x @ x``) bit for bit on random rows of mixed magnitudes:
    then the BLAS routine adds in order without fused multiply-adds for this shape (OpenBLAS does
    for short vectors) and the elementwise sum over rows gives its numbers without one call per
    row; otherwise the per-row BLAS calls are kept (:func:`mv`, :func:`dot`). Once per shape and
    matrix in a process."""
    key = (b"" if M is None else M.tobytes(), (dim,) if M is None else M.shape)
    hit = _ELEMENTWISE.get(key)
    if hit is None:
        rng = np.random.default_rng(seed)
        cols = dim if M is None else M.shape[1]
        X = rng.normal(size=(rows, cols)) * rng.choice([1e-3, 1.0, 1e2], size=(rows, cols))
        X[: rows // 8] = np.rint(X[: rows // 8])  # whole numbers and zeros too
        if cols == 0:
            hit = False
        elif M is None:
            hit = bool(np.array_equal(seq_dot(X), np.array([float(x @ x) for x in X])))
        else:
            hit = bool(np.array_equal(lin(M, X), np.array([M @ x for x in X])))
        _ELEMENTWISE[key] = hit
    return hit


_SELF_CHECKED: dict[tuple[bytes, tuple[int, ...], int, int], bool] = {}


def self_check(mats: Sequence[Array], rows: int = 256, seed: int = 0) -> bool:
    """True iff :func:`mv` and :func:`dot` equal the per-vector products bit for bit on random rows
    (once per matrix in a process: every chunk of a campaign builds its own BatchSupervisor)."""
    for M in mats:
        key = (M.tobytes(), M.shape, rows, seed)
        hit = _SELF_CHECKED.get(key)
        if hit is None:
            rng = np.random.default_rng(seed)
            X = rng.normal(size=(rows, M.shape[1])) * rng.choice([1e-3, 1.0, 1e2], size=(rows, M.shape[1]))
            hit = bool(np.array_equal(mv(M, X), np.array([M @ x for x in X])) and
                       np.array_equal(dot(X), np.array([float(x @ x) for x in X])))
            _SELF_CHECKED[key] = hit
        if not hit:
            return False
    return True


def _rows_all(M: Mask) -> Mask:
    """``M.all(axis=1)`` for a bool (R, w): for w of 2, 4 or 8 (C-contiguous), each row read as one
    unsigned integer of w bytes (a bool is one byte, 0 or 1), one comparison instead of a reduction;
    for another w up to 8 an and of its columns (a reduction over a few values is slower)."""
    w = M.shape[1]
    if w in _ROW_WORDS and M.flags.c_contiguous:
        dt, full = _ROW_WORDS[w]
        return np.asarray(M.view(dt)[:, 0] == full)
    if 1 <= w <= 8:
        out = M[:, 0].copy()
        for j in range(1, w):
            out &= M[:, j]
        return out
    return np.asarray(M.all(axis=1))


_ROW_WORDS = {2: (np.uint16, 0x0101), 4: (np.uint32, 0x01010101), 8: (np.uint64, 0x0101010101010101)}


def _sum_sq(X: Array) -> Array:
    """Row i's sum of squares X[i] @ X[i] in einsum's order (not the BLAS dot's, about 3x cheaper
    than either exact form), for a test against a threshold only, never fed back. The terms are
    squares, so every order of their sum is within (w - 1) ulps of the exact sum (w terms, no
    cancellation) and two orders within 2 w ulps (below 1e-14 relative for w < 30) of each other:
    a test decided here beyond :data:`REL_TOL` of the value (:func:`_near` with the value as
    scale) is the scalar's own decision, and a nearer one goes to the scalar Supervisor."""
    return np.einsum("ij,ij->i", X, X)


def _near(a: Array, b: float | Array, scale: float | Array = 0.0) -> Mask:
    return np.asarray(np.abs(a - b) <= REL_TOL * (1.0 + np.abs(b) + scale))


@dataclass
class StepStats:
    """How the run-steps of a batch were decided (for the record and the tests)."""

    batched: int = 0  # decided in the batch, no solver
    scalar_uncertain: int = 0  # decided by the run's scalar Supervisor (a threshold within rounding)
    scalar_osqp: int = 0  # decided in the batch from the run's own OSQP answer (one call per step)

    def add(self, other: StepStats) -> None:
        self.batched += other.batched
        self.scalar_uncertain += other.scalar_uncertain
        self.scalar_osqp += other.scalar_osqp


# ---------------------------------------------------------------------------------------- dead-man


def _fly_phase(p: Array, v: Array, u: Array, T0: float, T: float) -> tuple[Array, ...]:
    """:func:`guard.decide.deadman._fly_phase` elementwise (the same operations in the same order)."""
    pa = p + (v + 0.5 * u * T0) * T0
    pb = p + (v + 0.5 * u * T) * T
    va = v + u * T0
    vb = v + u * T
    ge = pa >= pb
    q_hi = np.where(ge, pa, pb)
    q_lo = np.where(ge, pb, pa)
    p_hi = np.where(q_hi > p, q_hi, p)
    p_lo = np.where(q_lo < p, q_lo, p)
    nz = u != 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        us = np.where(nz, u, 1.0)
        ts = -v / us
        pe_ = p - 0.5 * v * v / us
    inw = nz & (ts > 0.0) & (ts < T)
    p_hi = np.where(inw & (pe_ > p_hi), pe_, p_hi)
    p_lo = np.where(inw & (pe_ < p_lo), pe_, p_lo)
    inq = inw & (ts > T0)
    q_hi = np.where(inq & (pe_ > q_hi), pe_, q_hi)
    q_lo = np.where(inq & (pe_ < q_lo), pe_, q_lo)
    ge = va >= vb
    w_hi = np.where(ge, va, vb)
    w_lo = np.where(ge, vb, va)
    v_hi = np.where(w_hi > v, w_hi, v)
    v_lo = np.where(w_lo < v, w_lo, v)
    return q_hi, q_lo, p_hi, p_lo, w_hi, w_lo, v_hi, v_lo, va, vb


def _margin_planar(dm: DeadmanCheck, X: Array, U: Array) -> tuple[Array, Mask]:
    """:meth:`DeadmanCheck._margin_planar` over rows; returns (margin, near a discontinuity)."""
    pn, vn, pe, ve = (X[:, i] for i in range(4))
    un, ue = U[:, 0], U[:, 1]
    L = dm._L
    nrm = np.hypot(un, ue)
    sat = nrm > L
    with np.errstate(divide="ignore", invalid="ignore"):
        un = np.where(sat, un * L / nrm, un)
        ue = np.where(sat, ue * L / nrm, ue)
    T0, T = dm.fly_window
    hu0, hu1, hu2, hu3 = dm._hu
    hl0, hl1, hl2, hl3 = dm._hl
    qn_hi, qn_lo, p_hi, p_lo, wn_hi, wn_lo, v_hi, v_lo, van, vbn = _fly_phase(pn, vn, un, T0, T)
    mn = np.minimum(np.minimum(1.0 - hu0 * p_hi, 1.0 - hl0 * p_lo), np.minimum(1.0 - hu1 * v_hi, 1.0 - hl1 * v_lo))
    qe_hi, qe_lo, p_hi, p_lo, we_hi, we_lo, v_hi, v_lo, vae, vbe = _fly_phase(pe, ve, ue, T0, T)
    me = np.minimum(np.minimum(1.0 - hu2 * p_hi, 1.0 - hl2 * p_lo), np.minimum(1.0 - hu3 * v_hi, 1.0 - hl3 * v_lo))
    m = np.minimum(mn, me)
    s_hi = np.maximum(np.hypot(vbn, vbe), np.hypot(van, vae))
    dn, de = vbn - van, vbe - vae
    dd = dn * dn + de * de
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(dd > 0.0, -(van * dn + vae * de) / np.where(dd > 0.0, dd, 1.0), 0.0)
    lam = np.clip(lam, 0.0, 1.0)
    s_lo = np.hypot(van + lam * dn, vae + lam * de)
    k, last = dm._k, dm._last
    tab = _tables(dm)
    out_of_table = np.zeros(X.shape[0], dtype=bool)
    near = np.zeros(X.shape[0], dtype=bool)

    def interp(s: Array) -> tuple[Array, ...]:
        idx = s * k
        near[:] |= _near(idx, float(last + 1))
        out_of_table[:] |= idx > last + 1
        j = np.minimum(np.floor(idx), float(last))
        w = idx - j
        row = tab[np.clip(np.where(np.isfinite(j), j, 0.0), 0, last).astype(np.intp)]  # non-finite: -inf below
        return tuple(row[:, 2 * i] + w * row[:, 2 * i + 1] for i in range(4))

    gmax, gmin, vmx, vmn = interp(s_hi)
    lgmax, lgmin, lvmx, lvmn = interp(s_lo)
    gmax, gmin = np.maximum(gmax, lgmax), np.minimum(gmin, lgmin)
    vmx, vmn = np.maximum(vmx, lvmx), np.minimum(vmn, lvmn)
    for (w_hi, w_lo, q_hi, q_lo), (h0, l0, h1, l1), which in (
        ((wn_hi, wn_lo, qn_hi, qn_lo), (hu0, hl0, hu1, hl1), 0),
        ((we_hi, we_lo, qe_hi, qe_lo), (hu2, hl2, hu3, hl3), 1),
    ):
        c1, c2 = w_hi * gmax, w_lo * gmin
        c3, c4 = w_lo * gmax, w_hi * gmin
        d1, d2 = w_hi * vmx, w_lo * vmn
        d3, d4 = w_lo * vmx, w_hi * vmn
        r = np.minimum(
            np.minimum(1.0 - h0 * (q_hi + np.maximum(c1, c2)), 1.0 - l0 * (q_lo + np.minimum(c3, c4))),
            np.minimum(1.0 - h1 * np.maximum(d1, d2), 1.0 - l1 * np.minimum(d3, d4)),
        )
        if which == 0:
            mn = np.minimum(mn, r)
        else:
            me = np.minimum(me, r)
    res = np.minimum(mn, me)
    # entry speed beyond the table: the scalar returns m (if < 0) or -inf, i.e. unsafe either way
    res = np.where(out_of_table, np.where(m < 0.0, m, -np.inf), res)
    return res, near


def _tables(dm: DeadmanCheck) -> Array:
    tab = getattr(dm, "_batch_rows", None)
    if tab is None:
        tab = np.array(dm._rows, dtype=np.float64)  # (n_grid - 1, 8): (g+, dg+, g-, dg-, vn+, ...)
        dm._batch_rows = tab  # type: ignore[attr-defined]
    return tab


def _margin_vertical(dm: DeadmanCheck, pd: Array, vd: Array, ud: Array) -> tuple[Array, Mask]:
    assert dm._vz is not None
    lim = dm.hold.accel_z_limit
    ud = np.clip(ud, -lim, lim)
    T0, T = dm.fly_window
    hup, hlp, huv, hlv = dm._hz
    q_hi, q_lo, p_hi, p_lo, w_hi, w_lo, v_hi, v_lo, _, _ = _fly_phase(pd, vd, ud, T0, T)
    m = np.minimum(np.minimum(1.0 - hup * p_hi, 1.0 - hlp * p_lo), np.minimum(1.0 - huv * v_hi, 1.0 - hlv * v_lo))
    speed = np.maximum(w_hi, -w_lo)
    sat = speed > dm.vertical_linear_speed
    near = _near(speed, dm.vertical_linear_speed)
    gp, gm, vp, vm = dm._vz
    p_max = q_hi + np.maximum(w_hi * gp, w_lo * gm)
    p_min = q_lo + np.minimum(w_lo * gp, w_hi * gm)
    v_max = np.maximum(w_hi * vp, w_lo * vm)
    v_min = np.minimum(w_lo * vp, w_hi * vm)
    res = np.minimum(np.minimum(m, np.minimum(1.0 - hup * p_max, 1.0 - hlp * p_min)),
                     np.minimum(1.0 - huv * v_max, 1.0 - hlv * v_min))
    return np.where(sat, -np.inf, res), near


def deadman_margins(dm: DeadmanCheck, X: Array, U: Array) -> tuple[Array, Mask]:
    """:meth:`DeadmanCheck.margin` of every row (x, u), and where the value is within rounding of a
    branch of the scalar check that jumps (then only the scalar check may decide)."""
    finite = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(U), axis=1)
    with np.errstate(all="ignore"):
        mh, near = _margin_planar(dm, X[:, :4], U[:, :2])
        if dm._vz is not None:
            mv, near_v = _margin_vertical(dm, X[:, 4], X[:, 5], U[:, 2])
            mh = np.minimum(mh, mv)
            near = near | near_v
    return np.where(finite, mh, -np.inf), near


# ---------------------------------------------------------------------------------------- the engine


class BatchSupervisor:
    """R scalar Supervisors' decisions at once (module docstring). Not thread-safe."""

    def __init__(
        self,
        cert: Certificate,
        witness_policy: str = "paper",
        disturbance_bound: Sequence[float] | str | None = None,
        deadman: DeadmanCheck | None = None,
    ) -> None:
        self.cert = cert
        self.policy = witness_policy
        #: as make_supervisor takes it: None, per-state numbers, or "auto" (the certificate's budget)
        self._bound: list[float] | str | None = (disturbance_bound if isinstance(disturbance_bound, str) or
                                                 disturbance_bound is None else list(disturbance_bound))
        self.deadman = deadman
        self._make = supervisor_maker(cert, witness_policy, self._bound, deadman)
        tpl = self._make()
        self._tpl = tpl
        n, m = cert.n, cert.m
        self.n, self.m = n, m
        # The scalar Supervisor's own matrices, used with the same BLAS calls (mv, dot).
        self._G, self._Rm, self._sl = tpl._G, tpl._R, tpl._sl
        op = tpl._op
        self._F, self._FT = op._F, op._F.T
        ftf: list[list[float]] = op._FtF_l if m == 2 else [[0.0, 0.0], [0.0, 0.0]]
        wt: list[list[float]] = op._Wt_l if m == 2 else [[0.0, 0.0], [0.0, 0.0]]
        self._f00, self._f01, self._f11 = float(ftf[0][0]), float(ftf[0][1]), float(ftf[1][1])
        self._w00, self._w01, self._w11 = float(wt[0][0]), float(wt[0][1]), float(wt[1][1])
        self._enum = op._enum
        self._lo, self._hi = tpl._lo, tpl._hi
        self._A, self._B = tpl._A, tpl._B
        self.c1, self.c2 = float(cert.c1), float(cert.c2)
        self.c1_check, self.c2_check = tpl.c1_check, tpl.c2_check
        # the step's levels, each test as (value - level) against REL_TOL of its terms (_near's band)
        t1 = self.c1_check - self.c1 - EPS_B  # the scalar's bounds on B(x+) - c1 and B_O(z+) - c2
        t2 = self.c2_check - self.c2 - EPS_B
        self._lvl_b, self._band_b = self.c1_check - EPS_B, REL_TOL * (1.0 + EPS_B)
        self._lvl_x, self._band_x = self.c1 + t1, REL_TOL * (1.0 + abs(t1))
        self._lvl_o, self._band_o = self.c2 + t2, REL_TOL * (1.0 + abs(t2))
        self._box_finite = bool(np.all(np.isfinite(self._lo)) and np.all(np.isfinite(self._hi)))
        #: U a cube [lo, hi]^m: its bounds as two floats (a comparison with a scalar is cheaper)
        self._uniform: tuple[float, float] | None = (
            (float(self._lo[0]), float(self._hi[0])) if np.all(self._lo == self._lo[0]) and
            np.all(self._hi == self._hi[0]) else None)
        self._tiled: dict[int, tuple[Array, Array]] = {}
        #: clipping a value inside U returns it bit for bit (no bound is a zero, whose sign a
        #: maximum of two zeros may not keep)
        self._clip_keeps = bool(np.all(self._lo != 0.0) and np.all(self._hi != 0.0))
        self._box_sep = self._separable_box()
        #: the 2-input OP's metric is diagonal (the planar certificates): see _paper_op_2d_diag
        self._diag_w = self._w01 == 0.0 and self._w00 > 0.0 and self._w11 > 0.0
        #: max of u'F'F u over U and a rounding hair beyond it (the active-set candidates, whose
        #: objective's H is F'F), inf for an unbounded U: with r'r, the scale of V's terms
        umax2 = float(np.sum(np.maximum(self._lo * self._lo, self._hi * self._hi)))
        qmax = float(np.max(np.linalg.eigvalsh(self._FT @ self._F))) * umax2 * 1.03
        self._quad_max = qmax if np.isfinite(qmax) else np.inf  # (0 x inf: inf, every row to the scalar)
        #: max |u_i| over U and the hair (the candidates' g'u term)
        umax = float(np.max(np.maximum(np.abs(self._lo), np.abs(self._hi)))) * 1.01
        self._umax = umax if np.isfinite(umax) else np.inf
        mats = [self._G, self._Rm, self._F, self._FT, self._A, self._B]
        if self._enum is not None:
            mats.append(self._enum[0])
        #: False: the BLAS here does not reproduce the scalar products in a stack; every step is
        #: then decided by the scalar Supervisors (correct, slow).
        self.exact_products = self_check(mats)
        # short products whose BLAS routine adds in order: elementwise over runs (the same numbers)
        a, b = self._sl[0], self._sl[1]
        self._seq_dims = {k for k in {a, b - a, n, 2 * n} if elementwise_matches(None, k)}
        # the model's products: elementwise where that is the BLAS routine's sum and cheaper (one or
        # two columns: B; a wider A costs more as columns of products than as one call per row)
        self._a_lin = self._A.shape[1] <= 2 and elementwise_matches(self._A)
        self._b_lin = self._B.shape[1] <= 2 and elementwise_matches(self._B)
        self.R = 0
        self.XH: Array = np.zeros((0, n))
        self.secret_start: Mask = np.zeros(0, dtype=bool)
        self.deadman_rejected = np.zeros(0, dtype=np.int64)
        self.deadman_fallback_unsafe = np.zeros(0, dtype=np.int64)
        self.stats = StepStats()
        self._sups: dict[int, Supervisor] = {}
        self._S: Array = np.zeros((0, 2 * n + m))  # a step's [x, u_ai, x_hat] rows, reused

    # ------------------------------------------------------------------ Alg. 1, lines 1-4

    def reset(self, X0: Array) -> Array:
        """x_hat(0) of every run as :meth:`Supervisor.reset` chooses it. A start that is secret
        (within one float32 ulp of Xs, inside X0 likewise) takes the candidate of least B_O among the
        vertices, the centre and the clip of x0 into X0 \\ Xs's box, evaluated by the scalar's
        products (the first least, as ``argmin``); every other start, and any start the exact checks
        refuse, goes through the scalar reset itself (which raises for a bad one)."""
        X0 = np.asarray(X0, dtype=np.float64)
        self.R = R = X0.shape[0]
        cert, tpl = self.cert, self._tpl
        XH0 = np.empty_like(X0)
        sec = np.zeros(R, dtype=bool)
        tol = np.spacing(np.abs(X0).astype(np.float32)).astype(np.float64) + 1e-12  # _float32_tolerance
        ins = np.zeros(R, dtype=bool)
        for b in cert.initial_set:
            ins |= np.all((b.lower - tol <= X0) & (b.upper + tol >= X0), axis=1)
        s = cert.secret_set
        secret = np.all((s.lower - tol <= X0) & (s.upper + tol >= X0), axis=1)
        fast = np.all(np.isfinite(X0), axis=1) & ins & secret
        if getattr(tpl, "_est", None) is not None:  # an estimate error widens the start checks: scalar
            fast[:] = False
        box = cert.xhat0_set
        fixed = np.vstack([box.vertices(), box.center()[None, :]])  # (V, n), then clip(x) last
        idx = np.flatnonzero(fast)
        if idx.size:
            Xf = X0[idx]
            C = np.concatenate([np.broadcast_to(fixed, (idx.size, *fixed.shape)),
                                np.minimum(np.maximum(Xf, box.lower), box.upper)[:, None, :]], axis=1)
            K = C.shape[1]
            Z = np.concatenate([np.repeat(Xf, K, axis=0), C.reshape(-1, self.n)], axis=1)
            vals = (dot(mv(tpl._MwT, Z)) - cert.c2).reshape(idx.size, K)
            XH0[idx] = C[np.arange(idx.size), np.argmin(vals, axis=1)]
            bx = dot(mv(tpl._Linv, Xf)) - cert.c1
            bo = dot(mv(tpl._MwT, np.concatenate([Xf, XH0[idx]], axis=1))) - cert.c2
            ok = (bx <= -EPS_B) & (bo <= -EPS_B)
            sec[idx[ok]] = True
            fast[idx[~ok]] = False
        for r in np.flatnonzero(~fast).tolist():
            XH0[r] = tpl.reset(X0[r])
            sec[r] = tpl.secret_start
        self.XH = XH0.copy()
        self.secret_start = sec
        self.deadman_rejected = np.zeros(R, dtype=np.int64)
        self.deadman_fallback_unsafe = np.zeros(R, dtype=np.int64)
        self._sups = {}
        self.stats = StepStats()
        return XH0

    def _in_U(self, U: Array) -> Mask:
        """Rows of U inside the input box (a NaN fails both bounds; an infinity one of them if
        the box is finite, else the finiteness test)."""
        if self._uniform is not None:  # (a comparison with a NaN is False, without a warning)
            lo, hi = self._uniform
            inb = (lo <= U) & (hi >= U)
        else:
            inb = (self._lo <= U) & (self._hi >= U)
        if not self._box_finite:
            inb &= np.isfinite(U)
        return _rows_all(inb)

    def _clip(self, V: Array) -> Array:
        """Every m columns of V (R, k m) clipped into U: ``np.minimum(np.maximum(v, lo), hi)`` per
        element (np.clip's values, NaN included), with scalar bounds where U is a cube."""
        if self._uniform is not None:
            lo, hi = self._uniform
            return np.minimum(np.maximum(V, lo), hi)
        k = V.shape[1] // self.m
        lo_k, hi_k = self._tiled.get(k) or self._tiled.setdefault(k, (np.tile(self._lo, k), np.tile(self._hi, k)))
        return np.minimum(np.maximum(V, lo_k), hi_k)

    def scalar(self, r: int) -> Supervisor:
        """Run r's own scalar Supervisor (created on first use; its x_hat is set before each use)."""
        sup = self._sups.get(r)
        if sup is None:
            sup = self._make()
            self._sups[r] = sup
        return sup

    def predict(self, X: Array, U: Array) -> Array:
        """A x + B u per row, as the scalar campaign computes it (bit for bit)."""
        return ((lin(self._A, X) if self._a_lin else mv(self._A, X)) +
                (lin(self._B, U) if self._b_lin else mv(self._B, U)))

    def _dot(self, X: Array) -> Array:
        """:func:`dot`'s numbers: elementwise where they are the same for this length."""
        return seq_dot(X) if X.shape[1] in self._seq_dims else dot(X)

    # ------------------------------------------------------------------ Alg. 1, lines 6-21

    def step(self, X: Array, U_ai: Array) -> tuple[NDArray[np.int64], Array, Array]:
        """One step of every run: (verdict index into VERDICTS, applied u, u_hat); x_hat advances.

        Every quantity is computed for every row and the verdict picks among them (masks, not
        subsets): a row's numbers are its own whatever the others do, and a step costs fewer,
        wider array operations than gathering and scattering the rows of each branch."""
        n, m = self.n, self.m
        R = X.shape[0]
        Ua = np.asarray(U_ai, dtype=np.float64)
        if Ua.shape != (R, m) or X.shape != (R, n):
            raise ValueError(f"states and proposals must have shapes ({R}, {n}), ({R}, {m})")
        valid = self._in_U(Ua)  # a NaN or an infinity fails it
        all_valid = bool(valid.all())
        osqp = np.zeros(R, dtype=bool)  # u_hat from the run's own OSQP (as the scalar step would ask it)
        S = self._S if self._S.shape[0] == R else np.empty((R, 2 * n + m))  # [x, u_ai (0 if invalid), x_hat]
        self._S = S
        S[:, :n] = X
        S[:, n : n + m] = Ua if all_valid else np.where(valid[:, None], Ua, 0.0)
        S[:, n + m :] = self.XH
        Y = mv(self._G, S)
        a, b, c, d = self._sl
        USH = self._clip(Y[:, c : d + m])  # [u_s, u_hat_s] clipped into U: np.clip's values, NaN included
        US, UHS = USH[:, :m], USH[:, m:]
        # line 8: safety monitor (at the tightened level c1')
        bar = _sum_sq(Y[:, :a])  # a sum of squares: within 2 a ulps of the scalar's, see _sum_sq
        # the scalar's test bar - c1' > -EPS_B as bar - (c1' - EPS_B) > 0 (a NaN is not), decided
        # here beyond REL_TOL of its terms (_near's band)
        gap = bar - self._lvl_b
        near = np.abs(gap) <= bar * REL_TOL + self._band_b
        cand = ~(gap > 0.0)
        if not self.exact_products:
            unc = np.ones(R, dtype=bool)
        elif all_valid:
            unc = near
        else:
            unc = valid & near
        if not all_valid:
            cand &= valid
        # the dead-man gate: u_ai for the loss timeout, then Hold, stays in the box
        dm_rej = np.zeros(R, dtype=bool)
        opr = cand
        if self.deadman is not None and cand.any():
            idx = np.flatnonzero(cand)
            mg, near = deadman_margins(self.deadman, X[idx], Ua[idx])
            rej = ~(mg > self.deadman.eps)
            dm_rej[idx] = rej
            unc[idx] |= near | _near(mg, self.deadman.eps)
            opr = cand & ~dm_rej
        acc = np.zeros(R, dtype=bool)
        XHn = self.predict(self.XH, UHS)  # lines 20-21: x_hat under the witness fallback
        UH = UHS
        if opr.any():
            # line 11: the OP proposes u_hat for every row (nothing trusted yet; only opr's count)
            uh, ok, u_unc, u_osqp = self._op(Y[:, a:b], Y[:, b:c], opr)
            unc |= u_unc & opr
            # OSQP: the run's own scalar OP (its OSQP, warm-started from the run's previous solves)
            # proposes u_hat from the same r and u_t; the re-check below is the batch's
            limit = self.c2_check - EPS_B
            for r in (np.flatnonzero(u_osqp & opr & ~unc).tolist() if u_osqp.any() else ()):
                res = self.scalar(r)._op.solve(Y[r, a:b], Y[r, b:c], limit, self.policy)
                if res.uhat is not None:
                    uh[r] = res.uhat
                    ok[r] = True
                osqp[r] = True
            ok &= opr
            if ok.any():
                # line 12, exactly: [L^-1 x+; Lw^-1 T z+; x_hat+] afresh from (x, u_ai, x_hat, u_hat)
                Y2 = mv(self._Rm, np.concatenate([S, uh], axis=1))
                bx = _sum_sq(Y2[:, :n])
                bo = _sum_sq(Y2[:, n : 3 * n])
                # the scalar's tests bx - c1 <= c1' - c1 - EPS_B (and B_O's) as bx - level <= 0
                ex, eo = bx - self._lvl_x, bo - self._lvl_o
                acc = ok & self._in_U(uh) & (ex <= 0.0) & (eo <= 0.0)
                unc |= ok & ((np.abs(ex) <= bx * REL_TOL + self._band_x) | (np.abs(eo) <= bo * REL_TOL + self._band_o))
                acc1 = acc[:, None]
                UH = np.where(acc1, uh, UHS)
                XHn = np.where(acc1, Y2[:, 3 * n :], XHn)  # line 21 where u_ai is accepted
        U = np.where(acc[:, None], Ua, US)
        # verdicts: invalid, else rejected_safety (monitor or dead-man gate), else the OP's
        codes = np.where(acc, _ACC, np.where(opr, _SECURITY, np.where(valid, _SAFETY, _INVALID)))
        batch = ~unc
        if self.deadman is not None:
            self.deadman_rejected += dm_rej & batch
            fb = ~acc & batch
            if fb.any():
                idx = np.flatnonzero(fb)
                mg, near = deadman_margins(self.deadman, X[idx], US[idx])
                bad = ~(mg > self.deadman.eps)
                for j in np.flatnonzero(near | _near(mg, self.deadman.eps)).tolist():  # the scalar count
                    bad[j] = not self.deadman.safe(X[idx[j]].tolist(), US[idx[j]].tolist())
                self.deadman_fallback_unsafe[idx] += bad
        ns_unc = int(np.count_nonzero(unc))
        if ns_unc:
            # the run-steps the batch may not decide: each run's own scalar Supervisor does
            if UH is UHS:
                UH = UHS.copy()
            for r in np.flatnonzero(unc).tolist():
                sup = self.scalar(r)
                sup._xhat = self.XH[r].copy()
                r0, f0 = sup.deadman_rejected, sup.deadman_fallback_unsafe
                dec = sup.step(X[r], Ua[r])
                codes[r] = VERDICTS.index(dec.verdict)
                U[r] = dec.u
                UH[r] = dec.uhat
                XHn[r] = sup._xhat
                self.deadman_rejected[r] += sup.deadman_rejected - r0
                self.deadman_fallback_unsafe[r] += sup.deadman_fallback_unsafe - f0
        ns_osqp = int(np.count_nonzero(osqp & batch))  # decided in the batch from the run's own OSQP answer
        self.stats.scalar_uncertain += ns_unc
        self.stats.scalar_osqp += ns_osqp
        self.stats.batched += R - ns_unc - ns_osqp
        self.XH = XHn
        return codes, U, UH

    # ------------------------------------------------------------------ line 11: the OP

    def _op(self, r: Array, ut: Array, live: Mask) -> tuple[Array, Mask, Mask, Mask]:
        """:meth:`SecurityOP.solve` over rows: (u_hat, feasible, uncertain, needs OSQP). Only the
        ``live`` rows' answers are used: the closed forms are computed for every row (cheaper than
        gathering), the per-row work (an iteration, the active-set minimiser) only for live rows."""
        K = r.shape[0]
        m = self.m
        limit = self.c2_check - EPS_B
        uh = np.zeros((K, m))
        ok = np.zeros(K, dtype=bool)
        unc = np.zeros(K, dtype=bool)
        need = np.zeros(K, dtype=bool)
        todo = live.copy()
        if self.policy == "paper":
            rr = _sum_sq(r)
            # V(u_t) as a decision only: a value within the band of its level goes to the scalar
            # Supervisor (every value here is within 1e-15 of the band's scale of the scalar's)
            band = self._v_band(rr, limit)
            diag = m == 2 and self._diag_w
            pb: Array | None = None
            if diag and self._clip_keeps and self._box_finite:
                # u_t is inside the (finite) U exactly where its clip is u_t itself (a NaN is not);
                # there V at the clip is V at u_t, and elsewhere it is the next candidate's (_paper_op_2d_diag)
                pb = self._clip(ut)
                inb = _rows_all(pb == ut)
                V = _sum_sq(r - pb @ self._FT)
            else:
                inb = self._in_U(ut)
                V = _sum_sq(r - ut @ self._FT)  # F u_t by one product (the band covers its rounding)
            feas = inb & (limit >= V)  # objective 0: u_t itself, the exact optimum
            unc |= inb & (np.abs(V - limit) <= band)
            ok |= feas
            todo &= ~feas
            if m == 2 and todo.any():
                if diag:
                    p, found = self._paper_op_2d_diag(r, ut, band, limit - 1e-12, todo, unc, pb, V)
                else:
                    p, found = self._paper_op_2d(r, ut, limit - 1e-12, todo)
                found &= todo
                # diag: p is clip(u_t), so u_t itself bit for bit where feasible (inside U)
                uh = (p if diag and self._clip_keeps else
                      np.where(found[:, None], p, np.where(feas[:, None], ut, uh)))
                ok |= found
                todo &= ~found  # the rest: min V over U, as the scalar OP goes on
            else:
                uh = np.where(feas[:, None], ut, uh)
        if todo.any():
            idx = np.flatnonzero(todo)
            if self._enum is None:
                need[idx] = True  # OSQP decides (m = 2, or an ill-conditioned F'F)
            else:
                uc, found, tie = self._box_min(mv(self._FT, r[idx]))
                need[idx[~found]] = True
                unc[idx[tie]] = True
                fi = idx[found]
                if fi.size:
                    # V at the minimiser as a decision only, as V(u_t) above: u is in U, so V's
                    # terms are within r'r and quad_max, and F u by one product is within 1e-15 of
                    # that scale of the scalar's; a V within the band of the limit goes to the scalar
                    uf, rf = uc[found], r[fi]
                    V = _sum_sq(rf - uf @ self._FT)
                    uh[fi] = uf
                    ok[fi] = limit >= V
                    unc[fi] |= np.abs(V - limit) <= self._v_band(_sum_sq(rf), limit)
        return uh, ok & ~need, unc, need

    def _v_band(self, rr: Array, limit: float) -> Array:
        """The band of a test V <= limit decided on V by one product (V(u_t), V at the box
        minimiser): 1e-12 of the size of V's terms, r'r, the limit and u'F'F u over U."""
        return 1e-12 * (rr + (1.0 + abs(limit) + self._quad_max))

    def _box_band(self, g: Array) -> Array:
        """The band of the box QP's choice between two candidates: 1e-12 of the size of their
        objectives' terms, |u'Hu| <= quad_max and |g'u| <= |g|_1 max|u| over U."""
        return 1e-12 * (1.0 + self._quad_max + 2.0 * np.abs(g).sum(axis=1) * self._umax)

    def _separable_box(self) -> tuple[Array, Array, Array, Array] | None:
        """For a diagonal F'F the box QP separates by coordinate: (h, lo^2 h, hi^2 h, 1/h as the
        free candidate's M holds it) for
        :meth:`_box_min`'s per-coordinate choice, if every active-set candidate is as that implies
        (a free coordinate i is 1/h_i times g_i alone, in every candidate alike, plus a zero; a
        fixed one its bound alone); else None (the choice among all candidates)."""
        if self._enum is None or not self._box_finite:
            return None
        M, c, H, _, _ = self._enum
        m = self.m
        h = np.diag(H).copy()
        if not (np.all(np.diag(h) == H) and np.all(h > 0.0)):
            return None
        Mk, ck = M.reshape(-1, m, m), c.reshape(-1, m)
        for code in range(Mk.shape[0]):
            kind = [(code // 3**i) % 3 for i in range(m)]  # 0 free, 1 lower, 2 upper (as _active_sets)
            for i in range(m):
                row = Mk[code, i]
                if kind[i] == 0:
                    want = np.zeros(m)
                    want[i] = Mk[0, i, i]
                    ok = np.array_equal(row, want) and ck[code, i] == 0.0
                else:
                    ok = not row.any() and ck[code, i] == (self._lo[i] if kind[i] == 1 else self._hi[i])
                if not ok:
                    return None
        return h, self._lo * self._lo * h, self._hi * self._hi * h, np.diag(Mk[0]).copy()

    def _box_min(self, g: Array) -> tuple[Array, Mask, Mask]:
        """:meth:`SecurityOP._box_min` over rows: (minimiser in U, found, uncertain). The candidates
        are the scalar's (the same products); their objectives u'Hu - 2 g'u are computed by one
        matrix product over all candidates of all rows (not the scalar's per-row products, a few
        ulps from them), so the least is the scalar's choice where it is below every other inside
        candidate's by more than a band (1e-12 of the terms' largest size); a nearer second is
        uncertain (the scalar Supervisor decides)."""
        assert self._enum is not None
        if self._box_sep is not None:
            return self._box_min_separable(g)
        M, c, H, lo_t, hi_t = self._enum
        K, m = g.shape[0], self.m
        Uc = (mv(M, g) + c).reshape(K, -1, m)
        ins = (Uc >= lo_t) & (Uc <= hi_t)  # every coordinate of every candidate, then per candidate:
        inside = ins[:, :, 0].copy()  # an and over the m coordinates (a reduction over m is slower)
        for j in range(1, m):
            inside &= ins[:, :, j]
        P = (Uc.reshape(-1, m) @ H).reshape(Uc.shape)
        P -= 2.0 * g[:, None, :]
        obj = np.einsum("ijk,ijk->ij", P, Uc)
        obj[~inside] = np.inf
        rows = np.arange(K)
        i = np.argmin(obj, axis=1)
        found = inside[rows, i]
        if obj.shape[1] > 1:
            best = obj[rows, i]
            obj[rows, i] = np.inf
            second = obj.min(axis=1)
            if np.isfinite(self._umax) and np.isfinite(self._quad_max):
                tie = found & ~(second - best > self._box_band(g))
            else:  # an unbounded U: no size to scale a band by, the scalar Supervisor decides
                tie = found.copy()
        else:
            tie = np.zeros(K, dtype=bool)
        return np.minimum(np.maximum(Uc[rows, i], self._lo), self._hi), found, tie

    def _box_min_separable(self, g: Array) -> tuple[Array, Mask, Mask]:
        """:meth:`_box_min` for a diagonal F'F (:meth:`_separable_box`): a candidate's objective is
        the sum over coordinates of h_i u_i^2 - 2 g_i u_i, and the inside candidates are every
        choice per coordinate of its free value (where that is inside U's hair), its lower or its
        upper bound, so the least is the least choice per coordinate. Where every coordinate's least
        beats its second by more than _box_min's band, the least candidate beats every other by
        more than that too, so it is the scalar's choice (its objectives within rounding of these);
        a nearer second is uncertain.

        The answer is that candidate's own numbers, as ``M g + c`` gives them: a free coordinate's
        row of M is 1/h_i at i and zeros (its c a zero), so its value is the one rounding
        (1/h_i) g_i whatever the order or fused multiply-adds of the sum, unless that is a zero
        (whose sign the order of the zeros' sum may set); a fixed one's row is zeros and its c the
        bound, exactly the bound where the bound is not a zero. So the candidates' product over
        rows is made only for rows with a zero free value, and bounds of zero keep it for all."""
        assert self._box_sep is not None and self._enum is not None
        h, lo2h, hi2h, d = self._box_sep
        M, c, _, lo_t, hi_t = self._enum
        K, m = g.shape[0], self.m
        f = g * d  # each coordinate's free value, see above
        g2 = 2.0 * g
        p0 = np.where((f >= lo_t) & (f <= hi_t), (f * h - g2) * f, np.inf)
        p1 = lo2h - g2 * self._lo
        p2 = hi2h - g2 * self._hi
        # the least of the three per coordinate (argmin's first on a tie) and the second least
        lo01 = np.minimum(p0, p1)
        least = np.minimum(lo01, p2)
        second = np.maximum(lo01, np.minimum(np.maximum(p0, p1), p2))
        tie = ~_rows_all(second - least > self._box_band(g)[:, None])  # (a NaN: uncertain)
        low = p1 <= p2
        free = (p0 <= p1) & (p0 <= p2)
        u = np.where(low, self._lo, self._hi)
        np.copyto(u, f, where=free)
        # a zero free value, or a bound of zero: the chosen candidate's own numbers from M g + c
        exact = np.flatnonzero(~_rows_all(f != 0.0)) if self._clip_keeps else np.arange(K)
        if exact.size:
            code = np.where(free[exact], 0, np.where(low[exact], 1, 2)) @ (3 ** np.arange(m))
            u[exact] = (mv(M, g[exact]) + c).reshape(exact.size, -1, m)[np.arange(exact.size), code]
        found = _rows_all((u >= lo_t) & (u <= hi_t))
        return np.minimum(np.maximum(u, self._lo), self._hi), found, tie

    def _paper_op_2d(self, r: Array, ut: Array, limit: float, live: Mask) -> tuple[Array, Mask]:
        """:meth:`SecurityOP._paper_op_2d` for the ``live`` rows: every candidate in its order over
        arrays, the same float operations on the same inputs (g = F' r, r'r by the scalar's BLAS
        calls), so the same answer bit for bit: (u_hat, found)."""
        idx = np.flatnonzero(live)
        out, found = np.zeros_like(ut), np.zeros(ut.shape[0], dtype=bool)
        ri = r[idx]
        out[idx], found[idx] = self._paper_op_2d_rows(mv(self._FT, ri), self._dot(ri), ut[idx], limit)
        return out, found

    def _paper_op_2d_diag(self, r: Array, ut: Array, band: Array, limit: float, live: Mask,
                          unc: Mask, pb: Array | None = None, v: Array | None = None) -> tuple[Array, Mask]:
        """:meth:`SecurityOP._paper_op_2d` with a diagonal metric (w01 = 0: the planar certificates):
        (u_hat, found); ``unc`` is set where the batch may not decide.

        The clipped u_t is then the nearest point of U in floats too: every float operation of
        ``dist`` is monotone in |p_i - t_i|, and |fl(p_i - t_i)| >= |fl(clip(t_i) - t_i)| for every
        p in U. So where the clipped u_t is feasible (it is offered first) no later candidate, all
        of them in U, can be strictly nearer: it is the answer. Its test V <= limit is decided here
        from ||r - F p||^2 (F p by one product; the scalar evaluates its closed form r'r - 2 g'p +
        p'F'F p) beyond the ``band`` of :meth:`_op`, nearer by the scalar Supervisor. The
        other live rows' candidates (the ellipse projection is an iteration) are the scalar's own,
        from g and r'r by the scalar's BLAS calls: over arrays, or for a few rows by the scalar
        OP's code on each (the same answer without the arrays' per-call cost). ``pb``, ``v``: the
        clipped u_t and its ||r - F p||^2 where the caller has them already."""
        if pb is None or v is None:
            pb = self._clip(ut)
            v = _sum_sq(r - pb @ self._FT)
        found = v <= limit
        unc |= live & (np.abs(v - limit) <= band)
        rest = np.flatnonzero(live & ~found & ~unc)
        if rest.size > _FEW_ROWS:
            rs = r[rest]
            pr, fr = self._paper_op_2d_rows(mv(self._FT, rs), self._dot(rs), ut[rest], limit)
            pb[rest] = pr
            found[rest] = fr
        elif rest.size:
            op = self._tpl._op
            for j in rest.tolist():
                best = op._paper_op_2d(r[j], ut[j], limit)
                if best is not None:
                    pb[j] = best
                    found[j] = True
        return pb, found

    def _paper_op_2d_rows(self, g: Array, rr: Array, ut: Array, limit: float) -> tuple[Array, Mask]:
        """Every candidate of :meth:`SecurityOP._paper_op_2d`, in its order, for rows (g, r'r, u_t)."""
        f00, f01, f11 = self._f00, self._f01, self._f11
        w00, w01, w11 = self._w00, self._w01, self._w11
        lo0, lo1 = float(self._lo[0]), float(self._lo[1])
        hi0, hi1 = float(self._hi[0]), float(self._hi[1])
        g0, g1 = g[:, 0], g[:, 1]
        t0, t1 = ut[:, 0], ut[:, 1]
        K = g.shape[0]

        def V(p0: Array, p1: Array) -> Array:
            return rr - 2.0 * (g0 * p0 + g1 * p1) + f00 * p0 * p0 + 2.0 * f01 * p0 * p1 + f11 * p1 * p1

        def dist(p0: Array, p1: Array) -> Array:
            d0, d1 = p0 - t0, p1 - t1
            return w00 * d0 * d0 + 2.0 * w01 * d0 * d1 + w11 * d1 * d1

        best0, best1 = np.zeros(K), np.zeros(K)
        best_d = np.full(K, np.inf)
        found = np.zeros(K, dtype=bool)

        def offer(p0: Array, p1: Array, exists: Mask) -> None:
            with np.errstate(invalid="ignore"):
                take = exists & (p0 >= lo0) & (p0 <= hi0) & (p1 >= lo1) & (p1 <= hi1) & (V(p0, p1) <= limit)
                dd = dist(p0, p1)
                take &= dd < best_d
            best0[take], best1[take], best_d[take] = p0[take], p1[take], dd[take]
            found[take] = True

        allk = np.ones(K, dtype=bool)
        offer(np.minimum(np.maximum(t0, lo0), hi0), np.minimum(np.maximum(t1, lo1), hi1), allk)
        ell = ~found if (w01 == 0.0 and w00 > 0.0 and w11 > 0.0) else allk  # see _paper_op_2d
        pe0, pe1 = np.full(K, np.nan), np.full(K, np.nan)
        pe_ok = np.zeros(K, dtype=bool)
        ie = np.flatnonzero(ell)
        if ie.size:
            pe0[ie], pe1[ie], pe_ok[ie] = self._ellipse_projection(g0[ie], g1[ie], rr[ie], t0[ie], t1[ie], limit)
        offer(pe0, pe1, pe_ok)
        for fixed, vals, (slo, shi) in ((0, (lo0, hi0), (lo1, hi1)), (1, (lo1, hi1), (lo0, hi0))):
            if fixed == 0:
                a2, fx, gf, gx, fxx, wff, wfx, tf, tx = f11, f01, g1, g0, f00, w11, w01, t1, t0
            else:
                a2, fx, gf, gx, fxx, wff, wfx, tf, tx = f00, f01, g0, g1, f11, w00, w01, t0, t1
            if a2 <= 0.0:
                continue
            for val in vals:
                bq = fx * val - gf
                cq = rr - 2.0 * gx * val + fxx * val * val - limit
                disc = bq * bq - a2 * cq
                has = disc >= 0.0
                sq = np.sqrt(np.where(has, disc, 0.0))
                s_lo = np.maximum((-bq - sq) / a2, slo)
                s_hi = np.minimum((-bq + sq) / a2, shi)
                has &= ~(s_lo > s_hi)
                s_star = tf - wfx * (val - tx) / wff if wff > 0.0 else s_lo
                sv = np.minimum(np.maximum(s_star, s_lo), s_hi)
                vv = np.full(K, val)
                if fixed == 0:
                    offer(vv, sv, has)
                else:
                    offer(sv, vv, has)
        return np.stack([best0, best1], axis=1), found

    def _ellipse_projection(
        self, g0: Array, g1: Array, rr: Array, t0: Array, t1: Array, limit: float
    ) -> tuple[Array, Array, Mask]:
        """:meth:`SecurityOP._ellipse_projection` over rows, the same Newton steps: (p0, p1, found)."""
        f00, f01, f11 = self._f00, self._f01, self._f11
        w00, w01, w11 = self._w00, self._w01, self._w11
        K = g0.shape[0]
        wu0_all, wu1_all = w00 * t0 + w01 * t1, w01 * t0 + w11 * t1
        found = np.zeros(K, dtype=bool)
        p0o, p1o = np.full(K, np.nan), np.full(K, np.nan)
        idx = np.arange(K)  # the rows still iterating (each row's own Newton sequence)
        mu = np.zeros(K)
        wu0, wu1, G0, G1, RR = wu0_all, wu1_all, g0, g1, rr
        with np.errstate(all="ignore"):
            for _ in range(50):
                if not idx.size:
                    break
                a00, a01, a11 = w00 + mu * f00, w01 + mu * f01, w11 + mu * f11
                det = a00 * a11 - a01 * a01
                b0, b1 = wu0 + mu * G0, wu1 + mu * G1
                p0, p1 = (a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det
                f = RR - 2.0 * (G0 * p0 + G1 * p1) + f00 * p0 * p0 + 2.0 * f01 * p0 * p1 + f11 * p1 * p1 - limit
                live = det != 0.0  # the scalar's ZeroDivisionError: no multiplier
                done = live & (f <= 0.0)
                if done.any():
                    p0o[idx[done]], p1o[idx[done]] = p0[done], p1[done]
                    found[idx[done]] = True
                c0 = G0 - (f00 * p0 + f01 * p1)
                c1 = G1 - (f01 * p0 + f11 * p1)
                d0, d1 = (a11 * c0 - a01 * c1) / det, (a00 * c1 - a01 * c0) / det
                df = -2.0 * (c0 * d0 + c1 * d1)
                step = -f / df
                mu = mu + step
                mu = np.where(step <= 1e-15 * mu, mu * (1.0 + 1e-9), mu)
                keep = live & ~done & ~(df >= 0.0)
                idx, mu = idx[keep], mu[keep]
                wu0, wu1, G0, G1, RR = wu0[keep], wu1[keep], G0[keep], G1[keep], RR[keep]
        return p0o, p1o, found
