"""SDP stages for a spec with a ``mismatch`` budget (robust invariance under all of it at once).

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

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import CertificateError
from certificates.mismatch import ModelInfo, accel_selection, tau_directions, w_effective
from certificates.model import DOUBLE_INTEGRATOR, LAG_DOUBLE_INTEGRATOR
from certificates.spec import ProblemSpec

Array = NDArray[np.float64]

#: Rounds of the eta fixed point before giving up.
ETA_ROUNDS = 6
#: Growth of eta when the answer's own gain exceeds the assumed one.
ETA_GROWTH = 1.25


def _info(spec: ProblemSpec) -> ModelInfo:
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

    def lazy(self) -> Any:
        from certificates.synthesis import _Lazy

        # start with the largest point of every group (by norm)
        first: dict[int, tuple[float, int]] = {}
        for i, (Qg, _, _, d) in enumerate(self.items):
            key = id(Qg)
            nrm = float(np.linalg.norm(d))
            if key not in first or nrm > first[key][0]:
                first[key] = (nrm, i)
        start = {i for _, i in first.values()} | {i for i in self.warm if i < len(self.items)}
        return _Lazy(self.make, self.violation, len(self.items), sorted(start))


def stage1(cp: Any, spec: ProblemSpec, notes: list[str],
           drop: frozenset[str] = frozenset()) -> tuple[Array, Array, dict[str, Any]]:
    """Stage 1 (CBF) with the whole mismatch budget (module docstring)."""
    from certificates.synthesis import _axis_groups, _input_bound, _point_lazy, _solve_lazy, _state_scale, _symmetrize

    assert spec.mismatch is not None
    mm = spec.mismatch
    n, m = spec.B.shape
    info = _info(spec)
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
        from certificates.synthesis import _sym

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


def stage2(cp: Any, spec: ProblemSpec, Q: Array, K: Array, notes: list[str],
           drop: frozenset[str] = frozenset()) -> tuple[Array, Array, dict[str, Any]]:
    """Stage 2 (ACBF) with the whole mismatch budget (module docstring), K fixed."""
    from certificates.synthesis import (
        _axis_groups,
        _error_scale,
        _input_bound,
        _point_lazy,
        _product_vertices,
        _solve_lazy,
        _state_scale,
        _sym,
        _symmetrize,
    )

    assert spec.mismatch is not None
    mm = spec.mismatch
    n, m = spec.B.shape
    A, B, C = spec.A, spec.B, spec.C
    info = _info(spec)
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
