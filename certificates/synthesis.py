"""SDP synthesis of a certificate (paper (III.3)-(III.6) with (cd.1)-(cd.4)); extra ``synth``.

Two convex stages, each an SDP in the LMI variables of the paper (Q, K-bar = K Q; Qo, K-bar_o):

Stage 1 (CBF).  maximise log det Q subject to
    [[rho^2 Q, (A Q + B Kbar)'], [A Q + B Kbar, Q]] >= 0        (III.3), with contraction rho <= 1
    a_i Q a_i' <= 1 / c1 * (1 - margin)                           (III.4), S inside the safe set
    [[u_i^2 / c1, Kbar_i], [Kbar_i', Q]] >= 0                     (cd.1), K x in U over S
    [[c1, v'], [v, Q]] >= 0 for every vertex v of X0              (cd.2)

Stage 2 (ACBF), with K = Kbar Q^-1 fixed.  The augmented closed loop is z+ = (A_o + B_o Ko) z,
A_o = blkdiag(A + B K, A), B_o = [0; B] (Assumption 3.2). Maximise the part of S the AI may use,
the projection of S_O onto x, whose shape matrix is the x-block of Qo: maximise t with
Qo_xx >= t Q (then, at that t less a little, the volume of S_O), subject to
    [[rho_o^2 Qo, (A_o Qo + B_o Kbar_o)'], [., Qo]] >= 0          (III.5)
    c2 (C, -C) Qo (C, -C)' <= delta^2 I                           (III.6) with the disc itself
    [[u_i^2 / c2, Kbar_o,i], [Kbar_o,i', Qo]] >= 0                (cd.3)
    [[c2, v'], [v, Qo]] >= 0 for every vertex v of Xs x xhat0_set (cd.4)

Conditioning. In z = [x; x_hat] the augmented ellipsoid is ~1e5 long along x = x_hat and ~1
across it, which no interior-point solver handles accurately. Both stages are therefore solved in
scaled coordinates: x_s = D^-1 x with D the half-widths of the safe box, and for stage 2
w = [D^-1 x; E^-1 (x - x_hat)] with E the scale of the tolerated output error. In those
coordinates every set has extent ~1 on every axis; the answer is mapped back exactly
(Q = D Q_s D, Qo = T^-1 Q_w T^-T, K = K_s D^-1, Ko = K_w T) and then verified with numpy alone.

With a ``mismatch`` budget (certificates.mismatch) both stages are replaced by their robust
versions over the whole budget, with the conditions derived in :func:`_stage1_mismatch`.

The SDP is solved with ``margin`` slack on every inequality so that the certificate verifies with
room to spare after rounding; ``rho`` < 1 builds in the contraction margin that the guard's
robust (tightened) check relies on.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import CertificateError, ConfigError
from certificates.format import FORMAT, Box, parse_certificate
from certificates.mismatch import ModelInfo, accel_selection, tau_directions, w_effective
from certificates.model import DOUBLE_INTEGRATOR, LAG_DOUBLE_INTEGRATOR
from certificates.model import double_integrator as _di
from certificates.spec import ProblemSpec, load_spec

__all__ = [
    "COVERAGE_LADDER",
    "RHO_LADDER",
    "ProblemSpec",
    "RobustTrial",
    "SolverFailed",
    "StageInfeasible",
    "double_integrator",
    "load_spec",
    "robust_max",
    "synthesize",
]

Array = NDArray[np.float64]

#: Coverages tried (below the spec's) when stage 2 is infeasible and ``relax`` is on.
COVERAGE_LADDER = (2.0, 1.5, 1.2, 1.05)
#: Contraction factors tried (other than the spec's, nearest first) when a stage is infeasible.
RHO_LADDER = (0.9995, 0.999, 0.998, 0.995, 0.99, 0.98)
_INFEASIBLE = ("infeasible", "infeasible_inaccurate")


def double_integrator(dt: float, axes: int = 2) -> tuple[Array, Array, Array]:
    """(A, B, C) of :func:`certificates.model.double_integrator` with the position output (kept for
    callers of the old signature; new code uses :mod:`certificates.model`)."""
    from certificates.model import position_output

    A, B = _di(dt, axes)
    return A, B, position_output(axes)


class StageInfeasible(CertificateError):
    """An SDP stage is infeasible (the solver proved it, or said so inaccurately)."""

    def __init__(self, stage: str, status: str) -> None:
        super().__init__(f"synthesis: {stage} SDP is {status}")
        self.stage = stage
        self.status = status


class SolverFailed(CertificateError):
    """Every solver allowed by the spec failed (crashed, or stopped without an answer)."""


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0][:200] if text else type(err).__name__


def _run_solver(prob: Any, solver: str) -> None:
    """``ignore_dpp``: the stages have no cvxpy Parameters, so the DPP analysis and its
    parametrised compilation only cost time (about a tenth of a lag profile's synthesis); the
    problem data, and so the answer, are the same."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "solution may be inaccurate": the status says so, verify decides
        if solver == "CLARABEL":
            prob.solve(solver=solver, max_iter=500, tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9,
                       ignore_dpp=True)
        elif solver == "SCS":
            prob.solve(solver=solver, eps=1e-8, max_iters=100000, ignore_dpp=True)
        else:
            prob.solve(solver=solver, ignore_dpp=True)


def _solve(cp: Any, prob: Any, spec: ProblemSpec, stage: str, notes: list[str]) -> str:
    """Solve with the spec's solvers in order; returns the solver that answered.

    Infeasibility ends the search (it is the problem's, not the solver's); a crash or a status
    without an answer moves to the next solver of the spec's explicit list, which is recorded in
    ``notes``. Never any other solver."""
    failures: list[str] = []
    for i, solver in enumerate(spec.solvers):
        if i:
            notes.append(f"{stage}: solver {spec.solvers[i - 1]} failed ({failures[-1]}); "
                         f"using the spec's fallback {solver}")
        try:
            _run_solver(prob, solver)
        except Exception as err:  # cvxpy raises SolverError and friends
            failures.append(_first_line(err))
            continue
        if prob.status in ("optimal", "optimal_inaccurate"):
            return str(solver)
        if prob.status in _INFEASIBLE:
            raise StageInfeasible(stage, str(prob.status))
        failures.append(f"status {prob.status}")
    listed = ", ".join(f"{s}: {f}" for s, f in zip(spec.solvers, failures, strict=False))
    raise SolverFailed(f"synthesis: {stage}: every solver of the spec failed ({listed}); "
                       "no answer of another solver is used (list fallbacks in synthesis.solver)")


def _sym(cp: Any, M: Any) -> Any:
    return (M + M.T) / 2


def _input_bound(box: Box) -> Array:
    """Largest symmetric bound |u_i| <= ubar_i inside U (the fallbacks are linear, so U must hold 0)."""
    if np.any(box.lower >= 0) or np.any(box.upper <= 0):
        raise ConfigError("spec: input_box must contain 0 strictly (linear fallbacks)")
    return np.minimum(-box.lower, box.upper)


#: Constraint groups of each stage, named as in the paper (used to say which condition binds).
STAGE1_GROUPS = {"invariance": "(III.3) invariance of S under u = K x (robust if robust_w)",
                 "safe_set": "(III.4) S inside the safe set",
                 "input": "(cd.1) K x in U over S",
                 "initial_set": "(cd.2) X0 inside S"}
STAGE2_GROUPS = {"invariance": "(III.5) invariance of S_O (robust if robust_w)",
                 "delta": "(III.6) output error within delta over S_O",
                 "coverage": "coverage: Proj_x(S_O) holds coverage * S",
                 "input": "(cd.3) Ko z in U over S_O",
                 "secret_pairs": "(cd.4) Xs x xhat0_set inside S_O"}


def _stage1(cp: Any, spec: ProblemSpec, notes: list[str],
            drop: frozenset[str] = frozenset()) -> tuple[Array, Array, dict[str, Any]]:
    if spec.mismatch is not None:
        return _stage1_mismatch(cp, spec, notes, drop)
    m = spec.B.shape[1]
    # Scale: D = half-widths of the safe set along each axis (from H, which is |x_i| <= 1/|h|).
    D = _state_scale(spec)
    ubar = _input_bound(spec.input_box)
    Du = np.diag(ubar)
    Dinv = np.linalg.inv(D)
    As, Bs, Hs = Dinv @ spec.A @ D, Dinv @ spec.B @ Du, spec.H @ D
    Qs, Ys, logdet_Q = _structured(cp, spec, _axis_groups(spec), doubled=False)
    g = As @ Qs + Bs @ Ys
    mg = 1.0 - spec.margin
    groups: dict[str, list[Any]] = {}
    lazies: list[_Lazy] = []
    if spec.robust_w is None:
        groups["invariance"] = [_sym(cp, cp.bmat([[spec.rho**2 * Qs, g.T], [g, Qs]])) >> 0]
    elif "invariance" not in drop:
        dist = [Dinv @ w / np.sqrt(spec.c1) for w in _disturbance_vertices(spec)]
        lazies.append(_rpi_lazy(cp, Qs, g, dist, spec.rho**2, mg))
    groups["safe_set"] = [Hs[i] @ Qs @ Hs[i] <= mg / spec.c1 for i in range(Hs.shape[0])]
    groups["input"] = [
        _sym(cp, cp.bmat([[np.array([[mg / spec.c1]]), Ys[i : i + 1, :]], [Ys[i : i + 1, :].T, Qs]])) >> 0
        for i in range(m)
    ]
    if "initial_set" not in drop:
        # (cd.2) is usually inactive (X0 is small) and its many redundant LMIs upset the
        # interior-point method: its vertices enter only once an answer violates them.
        verts = [Dinv @ v for b in spec.initial_set for v in b.vertices()]
        lazies.append(_point_lazy(cp, Qs, verts, spec.c1 * mg, initial=0))
    cons = [c for k, v in groups.items() if k not in drop for c in v]
    t0 = time.perf_counter()
    prob, solver, rounds = _solve_lazy(cp, cp.Maximize(logdet_Q), cons, lazies, spec, "stage 1 (CBF)", notes)
    Qsv = _symmetrize(Qs.value)
    Ks = Ys.value @ np.linalg.inv(Qsv)
    Q = D @ Qsv @ D
    K = Du @ Ks @ Dinv
    info = {"status": prob.status, "solver": solver, "rho": spec.rho, "rounds": rounds,
            "seconds": round(time.perf_counter() - t0, 3)}
    return _symmetrize(Q), K, info


def _symmetrize(M: Array) -> Array:
    return (np.asarray(M, dtype=float) + np.asarray(M, dtype=float).T) / 2.0


def _stage2(cp: Any, spec: ProblemSpec, Q: Array, K: Array, notes: list[str],
            drop: frozenset[str] = frozenset()) -> tuple[Array, Array, dict[str, Any]]:
    if spec.mismatch is not None:
        return _stage2_mismatch(cp, spec, Q, K, notes, drop)
    n, m = spec.A.shape[0], spec.B.shape[1]
    A, B, C = spec.A, spec.B, spec.C
    Du = np.diag(_input_bound(spec.input_box))
    D = _state_scale(spec)
    E = _error_scale(spec, D)
    T = np.block([[np.linalg.inv(D), np.zeros((n, n))], [np.linalg.inv(E), -np.linalg.inv(E)]])
    Tinv = np.linalg.inv(T)
    Ao = np.block([[A + B @ K, np.zeros((n, n))], [np.zeros((n, n)), A]])
    Bo = np.vstack([np.zeros((n, m)), B])
    Aw, Bw = T @ Ao @ Tinv, T @ Bo @ Du
    Dw = np.hstack([C, -C]) @ Tinv
    Qs = np.linalg.inv(D) @ Q @ np.linalg.inv(D)  # S in the x_s coordinates of w

    axis_groups = _axis_groups(spec)
    Qw, Yw, _ = _structured(cp, spec, axis_groups, doubled=True)
    Be, _, logdet_Be = _structured(cp, spec, axis_groups, doubled=False)
    g = Aw @ Qw + Bw @ Yw
    mg = 1.0 - spec.margin
    a = spec.coverage
    groups: dict[str, list[Any]] = {}
    lazies: list[_Lazy] = []
    if spec.robust_w is None:
        groups["invariance"] = [_sym(cp, cp.bmat([[spec.rho_o**2 * Qw, g.T], [g, Qw]])) >> 0]
    elif "invariance" not in drop:  # the disturbance moves x, not the model state x_hat: [w; 0]
        dist = [T @ np.concatenate([w, np.zeros(n)]) / np.sqrt(spec.c2) for w in _disturbance_vertices(spec)]
        lazies.append(_rpi_lazy(cp, Qw, g, dist, spec.rho_o**2, mg))
    groups["delta"] = [_sym(cp, spec.c2 * Dw @ Qw @ Dw.T) << mg * spec.delta**2 * np.eye(Dw.shape[0])]
    # S_O contains {x_s' Qs^-1 x_s / a + e_w' Be^-1 e_w <= 1}, hence S x {e : e' Be^-1 e <= 1 - 1/a}
    groups["coverage"] = [Qw - cp.bmat([[a * Qs, np.zeros((n, n))], [np.zeros((n, n)), Be]]) >> 0]
    groups["input"] = [
        _sym(cp, cp.bmat([[np.array([[mg / spec.c2]]), Yw[i : i + 1, :]], [Yw[i : i + 1, :].T, Qw]])) >> 0
        for i in range(m)
    ]
    if "secret_pairs" not in drop:
        pts = [T @ z for z in _product_vertices(spec.secret_set, spec.xhat0_set)]
        lazies.append(_point_lazy(cp, Qw, pts, spec.c2 * mg, initial=4))
    cons = [c for k, v in groups.items() if k not in drop for c in v]
    if "coverage" in drop:  # keep the objective bounded: Be below the error block of Qw
        cons.append(Qw[n:, n:] - Be >> 0)
    t0 = time.perf_counter()
    prob, solver, rounds = _solve_lazy(cp, cp.Maximize(logdet_Be), cons, lazies, spec, "stage 2 (ACBF)", notes)
    Qwv = _symmetrize(Qw.value)
    Kw = Yw.value @ np.linalg.inv(Qwv)
    Qo = _symmetrize(Tinv @ Qwv @ Tinv.T)
    Ko = Du @ Kw @ T
    Bev = _symmetrize(Be.value)
    room = E @ Bev @ E * (1.0 - 1.0 / a)  # guaranteed error ellipsoid {e' room^-1 e <= 1} over all of S
    info = {
        "status": prob.status,
        "objective": "max log det Be s.t. Qo >= T^-1 blkdiag(coverage * Q_s, Be) T^-T",
        "coverage": a,
        "rho_o": spec.rho_o,
        "solver": solver,
        "rounds": rounds,
        "guaranteed_error_halfwidths": [round(float(v), 6) for v in np.sqrt(np.diag(room))],
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return Qo, Ko, info


def _axis_groups(spec: ProblemSpec) -> list[tuple[list[int], list[int]]]:
    """(states, inputs) of each decoupled axis: the connected components of the coupling of states
    through A, B, C and H (one group, everything, unless ``spec.decouple`` and the model splits).

    With several groups the shape matrices are block diagonal per group: a restriction (so any
    answer is still a certificate, and the verifier checks it), which should lose nothing when the
    problem is symmetric under a sign flip of each group (a double integrator with symmetric safe,
    input and disturbance boxes, X0 and R_0 vertices inactive): the log det optimum is unique and
    then invariant under the flips (measured in 3D: coverage_of_S 5.29 against 5.34 with full
    matrices, within the solvers' inaccuracy). It turns each n x n (2n x 2n) LMI into blocks the solver's
    chordal decomposition splits, which is what makes 3D synthesis take seconds."""
    n, m = spec.A.shape[0], spec.B.shape[1]
    everything = [(list(range(n)), list(range(m)))]
    if not spec.decouple:
        return everything
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def join(idx: list[int]) -> None:
        for j in idx[1:]:
            parent[find(j)] = find(idx[0])

    for i in range(n):
        join([i, *(int(j) for j in np.nonzero((spec.A[i] != 0) | (spec.A[:, i] != 0))[0])])
    for M in (spec.B.T, spec.C, spec.H):
        for row in M:
            join([int(j) for j in np.nonzero(row)[0]])
    roots = sorted({find(i) for i in range(n)})
    if len(roots) == 1:
        return everything
    out = []
    for r in roots:
        states = [i for i in range(n) if find(i) == r]
        inputs = [j for j in range(m) if np.any(spec.B[states, j] != 0)]
        out.append((states, inputs))
    return out


def _structured(cp: Any, spec: ProblemSpec, groups: list[tuple[list[int], list[int]]],
                doubled: bool) -> tuple[Any, Any, Any]:
    """(Q, Y, sum of log det of Q's blocks): Q symmetric block diagonal over the groups (in x, or in
    [x; x - x_hat] when ``doubled``), Y = K Q with input j depending on its group only."""
    n, m = spec.A.shape[0], spec.B.shape[1]
    N = 2 * n if doubled else n
    if len(groups) == 1:
        Q = cp.Variable((N, N), symmetric=True)
        return Q, cp.Variable((m, N)), cp.log_det(Q)
    Q_terms, Y_terms, logdets = [], [], []
    for states, inputs in groups:
        idx = states + [s + n for s in states] if doubled else states
        E = np.zeros((N, len(idx)))
        E[idx, range(len(idx))] = 1.0
        Qi = cp.Variable((len(idx), len(idx)), symmetric=True)
        Q_terms.append(E @ Qi @ E.T)
        logdets.append(cp.log_det(Qi))
        if inputs:
            F = np.zeros((m, len(inputs)))
            F[inputs, range(len(inputs))] = 1.0
            Y_terms.append(F @ cp.Variable((len(inputs), len(idx))) @ E.T)
    return cp.sum(Q_terms), cp.sum(Y_terms), cp.sum(logdets)


def _state_scale(spec: ProblemSpec) -> Array:
    """D = half-widths of the safe set along each axis (the rows of H bound |x_i| <= 1/|h|)."""
    return np.diag(1.0 / np.max(np.abs(spec.H), axis=0))


def _error_scale(spec: ProblemSpec, D: Array) -> Array:
    """E: output coordinates scaled by delta, the others by half their safe half-width."""
    out = np.any(np.abs(spec.C) > 0, axis=0)
    e = np.where(out, spec.delta, 0.5 * np.diag(D))
    return np.diag(e)


def _disturbance_vertices(spec: ProblemSpec) -> Array:
    w = np.asarray(spec.robust_w, dtype=float)
    if w.shape != (spec.A.shape[0],) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ConfigError("spec: synthesis.robust_w must be one bound >= 0 per state")
    # Synthesise for a slightly larger box than the one recorded, so the recorded bound verifies
    # with room to spare after rounding.
    w = w * (1.0 + 50.0 * spec.margin)
    verts = Box(-w, w).vertices()
    # d and -d give congruent LMIs (diag(I, -1, I)), so one of each pair suffices (exact).
    first = np.array([v[np.nonzero(v)[0][0]] if np.any(v) else 1.0 for v in verts])
    return np.asarray(verts[first > 0], dtype=np.float64)


def _rpi_lmis(cp: Any, Qv: Any, g: Any, dist: list[Array], lam: float, mg: float) -> list[Any]:
    """Robust invariance of {v' Qv^-1 v <= 1} under v+ = M v + d for every vertex d (S-procedure):
    [[lam Qv, 0, g'], [0, (1 - lam) mg, d'], [g, d, Qv]] >= 0 with g = M Qv (Kbar folded in).
    The slack mg < 1 leaves room for rounding. With d = 0 it implies M' Qv^-1 M <= lam Qv^-1."""
    k = Qv.shape[0]
    out = []
    for d in dist:
        dv = d.reshape(k, 1)
        M = cp.bmat([
            [lam * Qv, np.zeros((k, 1)), g.T],
            [np.zeros((1, k)), np.array([[(1.0 - lam) * mg]]), dv.T],
            [g, dv, Qv],
        ])
        out.append(_sym(cp, M) >> 0)
    return out


#: Cutting planes: a lazy constraint enters once the answer violates it by more than LAZY_TOL; at
#: most LAZY_ADD per group and round, at most LAZY_ROUNDS rounds (then every constraint at once).
LAZY_TOL = 1e-9
LAZY_ADD = 8
LAZY_ROUNDS = 8


@dataclasses.dataclass
class _Lazy:
    """A family of constraints added only where the current answer violates them."""

    make: Callable[[int], Any]
    violation: Callable[[int], float]  # > 0 where the current answer violates constraint i
    count: int
    initial: list[int]
    #: the same for many constraints at once (the same numbers as ``violation``; None: one by one)
    violations: Callable[[list[int]], Array] | None = None


def _rpi_lazy(cp: Any, Qv: Any, g: Any, dist: list[Array], lam: float, mg: float) -> _Lazy:
    """The robust-invariance LMIs of :func:`_rpi_lmis`, one per disturbance vertex, lazily."""
    k = Qv.shape[0]

    def numeric(i: int) -> float:
        Q, G = _symmetrize(Qv.value), np.asarray(g.value, dtype=float)
        d = dist[i].reshape(k, 1)
        M = np.block([[lam * Q, np.zeros((k, 1)), G.T], [np.zeros((1, k)), np.array([[(1.0 - lam) * mg]]), d.T],
                      [G, d, Q]])
        return -float(np.linalg.eigvalsh((M + M.T) / 2.0)[0])

    return _Lazy(lambda i: _rpi_lmis(cp, Qv, g, [dist[i]], lam, mg)[0], numeric, len(dist),
                 list(range(min(2, len(dist)))))


def _point_lazy(cp: Any, Qv: Any, pts: list[Array], level: float, initial: int) -> _Lazy:
    """p' Qv^-1 p <= level for every point p (Schur complement LMIs), lazily; the ``initial``
    points of largest norm enter from the start."""
    k = Qv.shape[0]

    def make(i: int) -> Any:
        p = pts[i].reshape(k, 1)
        return _sym(cp, cp.bmat([[np.array([[level]]), p.T], [p, Qv]])) >> 0

    def violation(i: int) -> float:
        Q = _symmetrize(Qv.value)
        return float(pts[i] @ np.linalg.solve(Q, pts[i])) - level

    order = np.argsort([-float(np.linalg.norm(p)) for p in pts])
    return _Lazy(make, violation, len(pts), [int(i) for i in order[:initial]])


def _solve_lazy(cp: Any, objective: Any, cons: list[Any], lazies: list[_Lazy], spec: ProblemSpec,
                stage: str, notes: list[str]) -> tuple[Any, str, int]:
    """Solve with the lazy families as cutting planes; returns (problem, solver, rounds).

    The answer satisfies every constraint of every family (to LAZY_TOL) when this returns, so it
    is the answer of the full problem; the numpy verifier checks it independently anyway."""
    active = [set(lz.initial) for lz in lazies]
    made: list[dict[int, Any]] = [{} for _ in lazies]
    for rnd in range(1, LAZY_ROUNDS + 2):
        if rnd == LAZY_ROUNDS + 1:  # did not settle: everything at once
            active = [set(range(lz.count)) for lz in lazies]
        for j, lz in enumerate(lazies):  # each constraint built once, reused by the later rounds
            for i in active[j]:
                if i not in made[j]:
                    made[j][i] = lz.make(i)
        extra = [made[j][i] for j in range(len(lazies)) for i in sorted(active[j])]
        prob = cp.Problem(objective, cons + extra)
        solver = _solve(cp, prob, spec, stage, notes)
        added = 0
        for j, lz in enumerate(lazies):
            rest = [i for i in range(lz.count) if i not in active[j]]
            if not rest:
                continue
            v = lz.violations(rest) if lz.violations is not None else np.array([lz.violation(i) for i in rest])
            new = [rest[int(k)] for k in np.argsort(-v)[:LAZY_ADD] if v[int(k)] > LAZY_TOL]
            active[j].update(new)
            added += len(new)
        if not added:
            return prob, solver, rnd
    return prob, solver, LAZY_ROUNDS + 1  # pragma: no cover - the last round has nothing left to add


def _product_vertices(a: Box, b: Box) -> Array:
    va, vb = a.vertices(), b.vertices()
    return np.array([np.concatenate([x, y]) for x in va for y in vb])


def _import_cvxpy() -> Any:
    try:
        import cvxpy as cp
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ConfigError("certificate synthesis needs the 'synth' extra: pip install 'safesec[synth]'") from err
    return cp


def _rho_candidates(current: float) -> list[float]:
    """RHO_LADDER without ``current``, nearest first."""
    return sorted((r for r in RHO_LADDER if abs(r - current) > 1e-12), key=lambda r: abs(r - current))


def _binding(run: Callable[[frozenset[str]], object], groups: dict[str, str]) -> str:
    """Which single constraint group, dropped, makes the stage feasible (the condition that binds)."""
    freeing = []
    for key, text in groups.items():
        try:
            run(frozenset({key}))
        except StageInfeasible:
            continue
        except CertificateError:
            continue
        freeing.append(text)
    if freeing:
        return "it becomes feasible without " + " or without ".join(freeing)
    return "it stays infeasible with any single condition dropped (several conditions conflict)"


def _hint(spec: ProblemSpec) -> str:
    return "" if spec.relax else " (synthesis.relax = true would search coverage and rho)"


def _what(err: StageInfeasible | SolverFailed) -> str:
    return f"is {err.status}" if isinstance(err, StageInfeasible) else "had no solver answer"


def _run_stage1(cp: Any, spec: ProblemSpec, notes: list[str],
                diagnose: bool) -> tuple[ProblemSpec, Array, Array, dict[str, Any]]:
    first: StageInfeasible | SolverFailed
    try:
        Q, K, info = _stage1(cp, spec, notes)
        return spec, Q, K, info
    except (StageInfeasible, SolverFailed) as err:
        first = err
    tried = [f"rho {spec.rho:g}"]
    if spec.relax:
        for rho in _rho_candidates(spec.rho):
            trial = dataclasses.replace(spec, rho=rho)
            tried.append(f"rho {rho:g}")
            try:
                Q, K, info = _stage1(cp, trial, notes)
            except (StageInfeasible, SolverFailed):
                continue
            notes.append(f"stage 1 (CBF) {_what(first)} at rho {spec.rho:g}; relaxed to rho {rho:g} "
                         "(synthesis.relax)")
            return trial, Q, K, info
    if isinstance(first, SolverFailed):
        raise SolverFailed(f"{first} (tried {', '.join(tried)})") from None
    if not diagnose:
        raise StageInfeasible("stage 1 (CBF)", f"{first.status} (tried {', '.join(tried)})") from None
    why = _binding(lambda drop: _stage1(cp, spec, [], drop), STAGE1_GROUPS) + _hint(spec)
    raise StageInfeasible("stage 1 (CBF)", f"{first.status} (tried {', '.join(tried)}); {why}") from None


def _run_stage2(cp: Any, spec: ProblemSpec, Q: Array, K: Array, notes: list[str],
                diagnose: bool) -> tuple[ProblemSpec, Array, Array, dict[str, Any]]:
    first: StageInfeasible | SolverFailed
    try:
        Qo, Ko, info = _stage2(cp, spec, Q, K, notes)
        return spec, Qo, Ko, info
    except (StageInfeasible, SolverFailed) as err:
        first = err
    tried = [f"coverage {spec.coverage:g} rho_o {spec.rho_o:g}"]
    if spec.relax:
        coverages = [c for c in COVERAGE_LADDER if c < spec.coverage]
        trials = [(c, spec.rho_o) for c in coverages]
        trials += [(c, r) for r in _rho_candidates(spec.rho_o)[:3] for c in [spec.coverage, *coverages][-1:]]
        for coverage, rho_o in trials:
            trial = dataclasses.replace(spec, coverage=coverage, rho_o=rho_o)
            tried.append(f"coverage {coverage:g} rho_o {rho_o:g}")
            try:
                Qo, Ko, info = _stage2(cp, trial, Q, K, notes)
            except (StageInfeasible, SolverFailed):
                continue
            notes.append(f"stage 2 (ACBF) {_what(first)} at coverage {spec.coverage:g}, rho_o "
                         f"{spec.rho_o:g}; relaxed to coverage {coverage:g}, rho_o {rho_o:g} (synthesis.relax)")
            return trial, Qo, Ko, info
    if isinstance(first, SolverFailed):
        raise SolverFailed(f"{first} (tried {'; '.join(tried)})") from None
    if not diagnose:
        raise StageInfeasible("stage 2 (ACBF)", f"{first.status} (tried {'; '.join(tried)})") from None
    why = _binding(lambda drop: _stage2(cp, spec, Q, K, [], drop), STAGE2_GROUPS) + _hint(spec)
    raise StageInfeasible("stage 2 (ACBF)", f"{first.status} (tried {'; '.join(tried)}); {why}") from None


def synthesize(spec: ProblemSpec, diagnose: bool = True) -> dict[str, Any]:
    """Solve both SDP stages and return the certificate JSON object (not yet verified).

    When a stage is infeasible and ``spec.relax`` is on, the options that trade volume for
    feasibility are searched (stage 1: rho; stage 2: coverage down COVERAGE_LADDER, then rho_o);
    what was chosen is in ``synthesis.notes`` and in the recorded options. Otherwise
    :class:`StageInfeasible` says which stage failed and which condition binds. A solver failure
    raises :class:`SolverFailed` unless the spec lists a fallback solver (recorded in notes).
    ``diagnose=False`` skips the re-solves that find the binding condition (for bisection)."""
    cp = _import_cvxpy()
    if not (0.0 < spec.rho <= 1.0 and 0.0 < spec.rho_o <= 1.0):
        raise ConfigError("spec: synthesis.rho and rho_o must be in (0, 1]")
    if not 0.0 <= spec.margin < 0.5:
        raise ConfigError("spec: synthesis.margin must be in [0, 0.5)")
    if not 1.0 < spec.coverage <= 1e6:
        raise ConfigError("spec: synthesis.coverage must be > 1 and <= 1e6")
    notes: list[str] = []
    spec, Q, K, info1 = _run_stage1(cp, spec, notes, diagnose)
    spec, Qo, Ko, info2 = _run_stage2(cp, spec, Q, K, notes, diagnose)
    model: dict[str, Any] = {"dt": spec.dt, "A": spec.A.tolist(), "B": spec.B.tolist(), "C": spec.C.tolist()}
    if spec.kind == DOUBLE_INTEGRATOR:
        model["kind"] = DOUBLE_INTEGRATOR  # cert verify then checks A, B against the ZOH of dt
    elif spec.kind == LAG_DOUBLE_INTEGRATOR:
        model["kind"] = LAG_DOUBLE_INTEGRATOR  # ... against the ZOH of dt and tau
        model["tau"] = spec.tau
    obj: dict[str, Any] = {
        "format": FORMAT,
        "name": spec.name,
        "description": spec.description,
        "model": model,
        "input_box": spec.input_box.to_json(),
        "safe_set": {"H": spec.H.tolist()},
        "initial_set": [b.to_json() for b in spec.initial_set],
        "secret_set": spec.secret_set.to_json(),
        "delta": spec.delta,
        "cbf": {"Q": Q.tolist(), "c1": spec.c1, "K": K.tolist()},
        "acbf": {"Qo": Qo.tolist(), "c2": spec.c2, "Ko": Ko.tolist()},
        "xhat0_set": spec.xhat0_set.to_json(),
        "synthesis": {
            "method": "two-stage SDP (III.3)-(III.6), (cd.1)-(cd.4) in scaled coordinates",
            "tool": "safesec cert synth",
            "solver": spec.solver if len(spec.solvers) == 1 else list(spec.solvers),
            "relax": spec.relax,
            "notes": notes,
            "rho": spec.rho,
            "rho_o": spec.rho_o,
            "robust_w": list(spec.robust_w) if spec.robust_w is not None else None,
            "coverage": spec.coverage,
            "margin": spec.margin,
            "stage1": info1,
            "stage2": info2,
        },
    }
    if spec.mismatch is not None:
        obj["mismatch"] = {
            **spec.mismatch.to_json(),
            "meaning": "S and S_O are invariant under the fallbacks for the true state with all of: "
                       "x+ = A x + B u + w, "
                       "|w_i| <= process_w_i; decisions on x + e, |e_i| <= estimate_e_i; each setpoint applied up to "
                       "delay s late; the response time constant anywhere in tau_range",
        }
    if spec.robust_w is not None:
        obj["robust"] = {
            "w_bound": list(spec.robust_w),
            "meaning": "S and S_O are invariant under the fallbacks for x+ = A x + B u + w, |w_i| <= w_bound_i",
        }
    parse_certificate(obj)  # shape-check before anyone saves it
    return obj


@dataclasses.dataclass(frozen=True)
class RobustTrial:
    """One trial of :func:`robust_max`: the disturbance scale and whether its certificate verifies."""

    scale: float
    ok: bool
    reason: str


def robust_max(spec: ProblemSpec, rel_tol: float = 0.01, max_scale: float = 64.0,
               on_trial: Callable[[RobustTrial], None] | None = None,
               ) -> tuple[float, dict[str, Any] | None, list[RobustTrial]]:
    """The largest s (to ``rel_tol``) such that robust_w = s * spec.robust_w (or, with a mismatch
    budget, every source of it times s) gives a certificate that verifies (numpy verifier), by doubling
    then bisection; the other options stay the spec's
    (``relax`` off, so the figure is at the spec's rho, rho_o and coverage).

    Returns (s, certificate object at s or None if even the smallest trial failed, trials)."""
    from certificates.verify import verify

    mm = spec.mismatch
    if mm is None and (spec.robust_w is None or not any(w > 0 for w in spec.robust_w)):
        raise ConfigError("spec: --robust-max needs synthesis.robust_w > 0 somewhere (the shape of the bound) "
                          "or a mismatch budget")
    shape = np.asarray(spec.robust_w if mm is None else np.zeros(1), dtype=np.float64)
    trials: list[RobustTrial] = []
    best: tuple[float, dict[str, Any] | None] = (0.0, None)

    def attempt(s: float) -> bool:
        nonlocal best
        if mm is not None:  # every source of the budget times s (the tau range about tau)
            tr = mm.tau_range
            tau = spec.tau if spec.tau is not None else 0.0
            scaled = dataclasses.replace(mm.scaled(s), delay=min(mm.delay * s, 0.999 * spec.dt),
                                         tau_range=None if tr is None else
                                         (max(tau - s * (tau - tr[0]), 1e-6), tau + s * (tr[1] - tau)))
            trial = dataclasses.replace(spec, mismatch=scaled, relax=False)
        else:
            trial = dataclasses.replace(spec, robust_w=tuple(float(v) for v in s * shape), relax=False)
        try:
            obj = synthesize(trial, diagnose=False)
            report = verify(parse_certificate(obj))
            ok, reason = report.ok, "verifies" if report.ok else "fails " + ", ".join(c.name for c in report.failed)
        except CertificateError as err:
            obj, ok, reason = None, False, str(err)
        result = RobustTrial(s, ok, reason)
        trials.append(result)
        if on_trial is not None:
            on_trial(result)
        if ok and s > best[0]:
            best = (s, obj)
        return ok

    lo, hi = 0.0, 1.0
    if attempt(1.0):
        lo, hi = 1.0, 2.0
        while hi <= max_scale and attempt(hi):
            lo, hi = hi, 2.0 * hi
        if hi > max_scale:
            return best[0], best[1], trials
    while hi - lo > rel_tol * max(lo, rel_tol):
        mid = 0.5 * (lo + hi)
        if attempt(mid):
            lo = mid
        else:
            hi = mid
    return best[0], best[1], trials


# --------------------------------------------------------------------------- mismatch budget


#: Rounds of the eta fixed point before giving up.
ETA_ROUNDS = 6
#: Growth of eta when the answer's own gain exceeds the assumed one.
ETA_GROWTH = 1.25


def _mm_info(spec: ProblemSpec) -> ModelInfo:
    n = spec.A.shape[0]
    axes = n // 3 if spec.kind == LAG_DOUBLE_INTEGRATOR else n // 2 if spec.kind == DOUBLE_INTEGRATOR else None
    return ModelInfo(spec.kind, spec.dt, spec.tau, axes)


def _corners(lo: Array, hi: Array) -> Array:
    if lo.size == 0:
        return np.zeros((1, 0))
    grid = np.meshgrid(*[(a, b) for a, b in zip(lo.tolist(), hi.tolist(), strict=True)], indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


def _points(G: Array) -> list[Array]:
    """G s for s in {-1, 1}^r with s_0 = +1 (d and -d give congruent LMIs); [0] without generators."""
    G = G[:, np.any(G != 0, axis=0)]
    r = G.shape[1]
    if r == 0:
        return [np.zeros(G.shape[0])]
    signs = np.array(np.meshgrid(*([(1.0, -1.0)] * r), indexing="ij")).reshape(r, -1)
    signs = signs[:, signs[0] > 0]
    return [G @ s for s in signs.T]


def _group_vars(cp: Any, groups: list[tuple[list[int], list[int]]], n: int, m: int,
                doubled: bool) -> tuple[list[Any], list[Any], list[list[int]], Any, Any, Any]:
    """Per-group Q_g, Y_g, the group's indices, and the full Q, Y and sum of log det."""
    N = 2 * n if doubled else n
    Qs, Ys, idxs, Qt, Yt, logdets = [], [], [], [], [], []
    for states, inputs in groups:
        idx = states + [s + n for s in states] if doubled else states
        E = np.zeros((N, len(idx)))
        E[idx, range(len(idx))] = 1.0
        Qg = cp.Variable((len(idx), len(idx)), symmetric=True)
        Yg = cp.Variable((len(inputs), len(idx))) if inputs else None
        Qs.append(Qg)
        Ys.append(Yg)
        idxs.append(idx)
        Qt.append(E @ Qg @ E.T)
        logdets.append(cp.log_det(Qg))
        if Yg is not None:
            F = np.zeros((m, len(inputs)))
            F[inputs, range(len(inputs))] = 1.0
            Yt.append(F @ Yg @ E.T)
    return Qs, Ys, idxs, cp.sum(Qt), cp.sum(Yt), cp.sum(logdets)


class _RobustFamily:
    """The per-group corner-pair LMIs, as lazy constraints (certificates.synthesis._Lazy)."""

    def __init__(self, cp: Any, lam: float, warm: set[int] | None = None) -> None:
        self.cp = cp
        self.lam = lam
        self.items: list[tuple[Any, Any, Any, Array]] = []  # (Qg, g expression, tau_g, point)
        self.made: set[int] = set()  # the constraints that entered (the next eta round starts with them)
        self.warm = warm or set()

    def add(self, Qg: Any, g: Any, tau: Any, d: Array) -> None:
        self.items.append((Qg, g, tau, d))

    def make(self, i: int) -> Any:
        self.made.add(i)
        cp = self.cp
        Qg, g, tau, d = self.items[i]
        k = d.shape[0]
        dv = d.reshape(k, 1)
        t = cp.reshape(tau, (1, 1), order="C")
        M = cp.bmat([[self.lam * Qg, np.zeros((k, 1)), g.T], [np.zeros((1, k)), t, dv.T], [g, dv, Qg]])
        return (M + M.T) / 2 >> 0

    def violation(self, i: int) -> float:
        Qg, g, tau, d = self.items[i]
        Q = np.asarray(Qg.value, dtype=float)
        Q = (Q + Q.T) / 2
        G = np.asarray(g.value, dtype=float)
        k = d.shape[0]
        t = float(tau.value)
        M = np.block([[self.lam * Q, np.zeros((k, 1)), G.T], [np.zeros((1, k)), np.array([[t]]), d.reshape(1, k)],
                      [G, d.reshape(k, 1), Q]])
        return -float(np.linalg.eigvalsh((M + M.T) / 2.0)[0])

    def violations(self, idx: list[int]) -> Array:
        """:meth:`violation` of the constraints ``idx`` at once: the current answer's values read
        once per group expression (not once per constraint), the matrices of one expression
        stacked into one batched eigenvalue call (LAPACK per matrix, the same numbers)."""
        out = np.empty(len(idx))
        by_g: dict[int, list[int]] = {}
        for pos, i in enumerate(idx):
            by_g.setdefault(id(self.items[i][1]), []).append(pos)
        for pos_list in by_g.values():
            Qg, g, tau, _ = self.items[idx[pos_list[0]]]
            Q = np.asarray(Qg.value, dtype=float)
            Q = (Q + Q.T) / 2
            G = np.asarray(g.value, dtype=float)
            k = Q.shape[0]
            t = float(tau.value)
            M = np.empty((len(pos_list), 2 * k + 1, 2 * k + 1))
            M[:] = np.block([[self.lam * Q, np.zeros((k, 1)), G.T], [np.zeros((1, k)), np.array([[t]]),
                                                                      np.zeros((1, k))],
                             [G, np.zeros((k, 1)), Q]])
            for row, pos in enumerate(pos_list):
                d = self.items[idx[pos]][3]
                M[row, k, k + 1:] = d
                M[row, k + 1:, k] = d
            out[pos_list] = -np.linalg.eigvalsh((M + np.swapaxes(M, 1, 2)) / 2.0)[:, 0]
        return out

    def lazy(self) -> Any:

        # start with the largest point of every group (by norm)
        first: dict[int, tuple[float, int]] = {}
        for i, (Qg, _, _, d) in enumerate(self.items):
            key = id(Qg)
            nrm = float(np.linalg.norm(d))
            if key not in first or nrm > first[key][0]:
                first[key] = (nrm, i)
        start = {i for _, i in first.values()} | {i for i in self.warm if i < len(self.items)}
        return _Lazy(self.make, self.violation, len(self.items), sorted(start), self.violations)


def _stage1_mismatch(cp: Any, spec: ProblemSpec, notes: list[str],
           drop: frozenset[str] = frozenset()) -> tuple[Array, Array, dict[str, Any]]:
    """Stage 1 (CBF) with the whole mismatch budget; stage 2 below.

    SDP stages for a spec with a ``mismatch`` budget (robust invariance under all of it at once).

    The proof obligation (what ``cert verify`` checks, :mod:`certificates.verify`, derivation of the
    disturbance in :mod:`certificates.mismatch`): under the fallback the true state moves as

        x+ = (A(delta) + B(delta) K) x + d,     A(delta) = A + dC E_a,  B(delta) = B - dC,

    with delta (the entries of dC) in a box and d in the zonotope of process_w, the delay bound and the
    estimate-error terms. S = {x' Q^-1 x <= c1} is robustly invariant if for every corner of the delta
    box and every disturbance point d (S-procedure with the multiplier lambda = rho^2, P = Q^-1):

        ||M x + d||_P^2 <= lambda ||x||_P^2 + (1 - lambda) c1      for all x,

    which implies ||M x + d||_P^2 <= c1 on S. In the paper's variables (Kbar = K Q, x scaled by
    sqrt(c1)) this is, by a Schur complement and the congruence diag(Q, 1, I),

        [[lambda Q, 0, (A Q + B Kbar)'], [0, 1 - lambda, d' / sqrt(c1)], [A Q + B Kbar, d / sqrt(c1), Q]] >= 0.

    Per decoupled group. With Q, A(delta), B(delta) block diagonal over the groups g (the axes),
    ||M x + d||^2 - lambda ||x||^2 is a sum of per-group terms, and its supremum over x is the sum of the
    per-group suprema. So it suffices (and, for a fixed lambda, is exact) that per group g and for every
    corner pair of the group, with a slack tau_g >= 0,

        [[lambda Q_g, 0, g_g'], [0, tau_g, d_g' / sqrt(c1)], [g_g, d_g / sqrt(c1), Q_g]] >= 0,
        sum_g tau_g <= (1 - lambda) (1 - margin).

    This multiplies corner pairs per group instead of across groups (8 x 32 per axis instead of their
    product over the axes).

    S_O. The same with z = [x; x_hat], B_O(z) = z' Qo^-1 z - c2 and Kbar_o = Ko Qo: x moves under the
    fallback u = K x_m with the polytope of closed loops above, x_hat under the witness fallback
    u_hat = Ko [x_m; x_hat] of the nominal model, A_o(delta) = [[A(delta) + B(delta) K, 0], [0, A]],
    B_o = [0; B]; the disturbance is [d_x; 0] (process, delay, the tau-estimate product) plus the
    estimate-error generators [B K_j; 0] e_j and [0; B_k] eta_o,k (eta_o_k >= |Ko_x,k e|). Per group
    and corner pair, with lambda_o = rho_o^2 and slacks tau_g:

        [[lambda_o Qo_g, 0, (A_o Qo + B_o Kbar_o)_g'], [0, tau_g, d_g' / sqrt(c2)],
         [(A_o Qo + B_o Kbar_o)_g, d_g / sqrt(c2), Qo_g]] >= 0,     sum_g tau_g <= (1 - lambda_o)(1 - margin),

    in the well-conditioned coordinates of certificates.synthesis (T z). The fallbacks are applied at
    x_m, so (cd.1) and (cd.3) leave room for the error: sup_S |K_i x| <= ubar_i - eta_i and
    sup_SO |Ko_i z| <= ubar_i - eta_o,i (the verifier's K_in_U_mismatch and Ko_in_U_mismatch).

    The estimate error enters through B K e, which depends on the unknown K (not an LMI). The stage
    assumes |K_k e| <= eta_k over the error box, solves, computes eta from the answer's K and repeats
    with a larger eta until the answer's own eta is within the assumed one (then the assumed
    disturbance set contains the true one). Stage 2 does the same for the witness gain Ko_x (x_hat
    moves under Ko [x_m; x_hat]); K is fixed there. The numpy verifier re-checks the result with the
    exact generators.
    """

    assert spec.mismatch is not None
    mm = spec.mismatch
    n, m = spec.B.shape
    info = _mm_info(spec)
    D = _state_scale(spec)
    ubar = _input_bound(spec.input_box)
    Du = np.diag(ubar)
    Dinv = np.linalg.inv(D)
    du = spec.input_box.upper - spec.input_box.lower
    Ea = accel_selection(info, n, m)
    dirs = tau_directions(info, mm.tau_range)
    Hs = spec.H @ D
    mg = 1.0 - spec.margin
    lam = spec.rho**2
    groups = _axis_groups(spec)
    eta = np.zeros(m)
    t0 = time.perf_counter()
    rounds_total = 0
    warm: set[int] = set()
    stage_warm = False  # a warm start made stage 1 fail on this budget (CLARABEL); each round starts afresh
    for rnd in range(1, ETA_ROUNDS + 1):
        Qg, Yg, idxs, Qs, Ys, logdet = _group_vars(cp, groups, n, m, doubled=False)
        # the synthesis' disturbance: process_w + delay + |dC| eta (box), and B eta (estimate error)
        w = w_effective(info, mm, eta * (1.0 + 50.0 * spec.margin), du, n, m) * (1.0 + 50.0 * spec.margin)
        Gd = np.hstack([np.diag(w), spec.B @ np.diag(eta * (1.0 + 50.0 * spec.margin))])
        fam = _RobustFamily(cp, lam, warm if stage_warm else None)
        taus = []
        cons: list[Any] = []
        for gi, ((states, inputs), idx) in enumerate(zip(groups, idxs, strict=True)):
            tau_g = cp.Variable(nonneg=True)
            taus.append(tau_g)
            js = [j for j, (i, _, _, _) in enumerate(dirs) if i in states]
            corners = _corners(np.array([dirs[j][2] for j in js]), np.array([dirs[j][3] for j in js]))
            Gg = (Dinv @ Gd)[idx] / np.sqrt(spec.c1)
            pts = _points(Gg)
            for c in corners:
                Av, Bv = spec.A.copy(), spec.B.copy()
                for t, j in enumerate(js):
                    i, k = dirs[j][0], dirs[j][1]
                    Av[i] += c[t] * Ea[k]
                    Bv[i, k] -= c[t]
                As, Bs = (Dinv @ Av @ D)[np.ix_(idx, idx)], (Dinv @ Bv @ Du)[np.ix_(idx, inputs)]
                g = As @ Qg[gi] + (Bs @ Yg[gi] if inputs else 0)
                for d in pts:
                    fam.add(Qg[gi], g, tau_g, d)
        if "invariance" not in drop:
            cons.append(cp.sum(taus) <= (1.0 - lam) * mg)
        else:
            fam.items = []

        if "safe_set" not in drop:
            cons += [Hs[i] @ Qs @ Hs[i] <= mg / spec.c1 for i in range(Hs.shape[0])]
        if "input" not in drop:  # K x_m in U: sup_S |K_i x| <= ubar_i - eta_i (scaled: 1 - eta_i / ubar_i)
            room = np.maximum(1.0 - eta * (1.0 + 50.0 * spec.margin) / ubar, 1e-6) ** 2
            cons += [_sym(cp, cp.bmat([[np.array([[room[i] * mg / spec.c1]]), Ys[i: i + 1, :]],
                                       [Ys[i: i + 1, :].T, Qs]])) >> 0 for i in range(m)]
        lazies = [fam.lazy()] if fam.items else []
        if "initial_set" not in drop:
            verts = [Dinv @ v for b in spec.initial_set for v in b.vertices()]
            lazies.append(_point_lazy(cp, Qs, verts, spec.c1 * mg, initial=0))
        prob, solver, rounds = _solve_lazy(cp, cp.Maximize(logdet), cons, lazies, spec, "stage 1 (CBF)", notes)
        rounds_total += rounds
        Qsv = _symmetrize(Qs.value)
        Ks = np.asarray(Ys.value, dtype=float) @ np.linalg.inv(Qsv)
        Q = D @ Qsv @ D
        K = Du @ Ks @ Dinv
        need = np.abs(K) @ mm.estimate_e
        warm = fam.made
        if np.all(need <= eta * (1.0 + 1e-9)):
            info_out = {"status": prob.status, "solver": solver, "rho": spec.rho, "rounds": rounds_total,
                        "eta_rounds": rnd, "eta": [float(v) for v in eta],
                        "seconds": round(time.perf_counter() - t0, 3)}
            return _symmetrize(Q), K, info_out
        eta = np.maximum(eta, need * ETA_GROWTH)
    raise CertificateError(f"synthesis: stage 1 (CBF): the fallback gain's response to the estimate error did not "
                           f"settle in {ETA_ROUNDS} rounds (|K e| bound {eta.tolist()})")


def _stage2_mismatch(cp: Any, spec: ProblemSpec, Q: Array, K: Array, notes: list[str],
           drop: frozenset[str] = frozenset()) -> tuple[Array, Array, dict[str, Any]]:
    """Stage 2 (ACBF) with the whole mismatch budget, K fixed (conditions in :func:`_stage1_mismatch`)."""

    assert spec.mismatch is not None
    mm = spec.mismatch
    n, m = spec.B.shape
    A, B, C = spec.A, spec.B, spec.C
    info = _mm_info(spec)
    Du = np.diag(_input_bound(spec.input_box))
    D = _state_scale(spec)
    E = _error_scale(spec, D)
    T = np.block([[np.linalg.inv(D), np.zeros((n, n))], [np.linalg.inv(E), -np.linalg.inv(E)]])
    Tinv = np.linalg.inv(T)
    du = spec.input_box.upper - spec.input_box.lower
    Ea = accel_selection(info, n, m)
    dirs = tau_directions(info, mm.tau_range)
    Bo = np.vstack([np.zeros((n, m)), B])
    Bw = T @ Bo @ Du
    Dw = np.hstack([C, -C]) @ Tinv
    Qs_fixed = np.linalg.inv(D) @ Q @ np.linalg.inv(D)
    mg = 1.0 - spec.margin
    lam = spec.rho_o**2
    a = spec.coverage
    groups = _axis_groups(spec)
    eta_x = np.abs(K) @ mm.estimate_e
    w = w_effective(info, mm, eta_x, du, n, m) * (1.0 + 50.0 * spec.margin)
    # first guess of |Ko_x e|: the fallback gain's (the witness' gain is of its order); the
    # fixed point below corrects it either way
    eta_o = eta_x.copy()
    t0 = time.perf_counter()
    rounds_total = 0
    warm: set[int] = set()
    for rnd in range(1, ETA_ROUNDS + 1):
        Qg, Yg, idxs, Qw, Yw, _ = _group_vars(cp, groups, n, m, doubled=True)
        _, _, _, Be, _, logdet_Be = _group_vars(cp, groups, n, m, doubled=False)
        e_cols = [np.concatenate([B @ K[:, j] * mm.estimate_e[j], np.zeros(n)]) for j in range(n)
                  if mm.estimate_e[j] > 0]
        o_cols = [np.concatenate([np.zeros(n), B[:, k] * eta_o[k] * (1.0 + 50.0 * spec.margin)]) for k in range(m)
                  if eta_o[k] > 0]
        w_cols = [np.concatenate([np.eye(n)[:, i] * w[i], np.zeros(n)]) for i in range(n) if w[i] > 0]
        cols = w_cols + [c * (1.0 + 50.0 * spec.margin) for c in e_cols] + o_cols
        Gz = np.array(cols).T if cols else np.zeros((2 * n, 0))
        Gw = (T @ Gz) / np.sqrt(spec.c2)
        fam = _RobustFamily(cp, lam, warm)
        taus = []
        for gi, ((states, inputs), idx) in enumerate(zip(groups, idxs, strict=True)):
            tau_g = cp.Variable(nonneg=True)
            taus.append(tau_g)
            js = [j for j, (i, _, _, _) in enumerate(dirs) if i in states]
            corners = _corners(np.array([dirs[j][2] for j in js]), np.array([dirs[j][3] for j in js]))
            pts = _points(Gw[idx])
            for c in corners:
                Mx = A + B @ K
                for t, j in enumerate(js):
                    i, k = dirs[j][0], dirs[j][1]
                    Mx = Mx.copy()
                    Mx[i] += c[t] * (Ea[k] - K[k])
                Ao = np.block([[Mx, np.zeros((n, n))], [np.zeros((n, n)), A]])
                Aw = (T @ Ao @ Tinv)[np.ix_(idx, idx)]
                g = Aw @ Qg[gi] + (Bw[np.ix_(idx, inputs)] @ Yg[gi] if inputs else 0)
                for d in pts:
                    fam.add(Qg[gi], g, tau_g, d)
        cons: list[Any] = []
        if "invariance" not in drop:
            cons.append(cp.sum(taus) <= (1.0 - lam) * mg)
        else:
            fam.items = []
        if "delta" not in drop:
            cons.append(_sym(cp, spec.c2 * Dw @ Qw @ Dw.T) << mg * spec.delta**2 * np.eye(Dw.shape[0]))
        if "coverage" not in drop:
            cons.append(Qw - cp.bmat([[a * Qs_fixed, np.zeros((n, n))], [np.zeros((n, n)), Be]]) >> 0)
        else:
            cons.append(Qw[n:, n:] - Be >> 0)
        if "input" not in drop:  # Ko [x_m; x_hat] in U over S_O
            ubar = _input_bound(spec.input_box)
            room = np.maximum(1.0 - eta_o * (1.0 + 50.0 * spec.margin) / ubar, 1e-6) ** 2
            cons += [_sym(cp, cp.bmat([[np.array([[room[i] * mg / spec.c2]]), Yw[i: i + 1, :]],
                                       [Yw[i: i + 1, :].T, Qw]])) >> 0 for i in range(m)]
        lazies = [fam.lazy()] if fam.items else []
        if "secret_pairs" not in drop:
            pts0 = [T @ z for z in _product_vertices(spec.secret_set, spec.xhat0_set)]
            lazies.append(_point_lazy(cp, Qw, pts0, spec.c2 * mg, initial=4))
        prob, solver, rounds = _solve_lazy(cp, cp.Maximize(logdet_Be), cons, lazies, spec, "stage 2 (ACBF)", notes)
        rounds_total += rounds
        Qwv = _symmetrize(Qw.value)
        Kw = np.asarray(Yw.value, dtype=float) @ np.linalg.inv(Qwv)
        Qo = _symmetrize(Tinv @ Qwv @ Tinv.T)
        Ko = Du @ Kw @ T
        need = np.abs(Ko[:, :n]) @ mm.estimate_e
        warm = fam.made
        if np.all(need <= eta_o * (1.0 + 1e-9)):
            Bev = _symmetrize(Be.value)
            room = E @ Bev @ E * (1.0 - 1.0 / a)
            info_out = {
                "status": prob.status,
                "objective": "max log det Be s.t. Qo >= T^-1 blkdiag(coverage * Q_s, Be) T^-T",
                "coverage": a, "rho_o": spec.rho_o, "solver": solver, "rounds": rounds_total, "eta_rounds": rnd,
                "eta_o": [float(v) for v in eta_o],
                "guaranteed_error_halfwidths": [round(float(v), 6) for v in np.sqrt(np.diag(room))],
                "seconds": round(time.perf_counter() - t0, 3),
            }
            return Qo, Ko, info_out
        eta_o = np.maximum(eta_o, need * ETA_GROWTH)
    raise CertificateError(f"synthesis: stage 2 (ACBF): the witness gain's response to the estimate error did not "
                           f"settle in {ETA_ROUNDS} rounds (|Ko_x e| bound {eta_o.tolist()})")
