"""The optimisation problem of Algorithm 1, line 11 (the security monitor), for a fixed u_ai.

    min_{u_hat in U} ||h(f(x, u_ai)) - h(f(x_hat, u_hat))||   s.t.  B_O(f(x, u_ai), f(x_hat, u_hat)) <= 0

Coordinates (DESIGN.md, design note). Write w = [x; x - x_hat] and W = T Qo T' (the well-conditioned
form of Qo, :func:`certificates.verify.augmented_transform`), L_w L_w' = W. For a fixed
x+ = f(x, u_ai) the constraint is V(u_hat) = ||r - F u_hat||^2 <= c2 with
r = L_w^-1 T [x+; A x_hat] and F = -L_w^-1 T [0; B] constant; the paper's objective is
||C B u_hat - y_r|| with its unconstrained minimiser u_t ("copy the AI so the outputs coincide").
The :class:`~guard.decide.supervisor.Supervisor` computes r and u_t in one product per step and asks
:meth:`SecurityOP.solve` for a witness input:

1. ``policy="paper"``: u_t itself if it is in U and V(u_t) <= limit (objective zero: the exact
   optimum, no solver); for m = 2 the exact projection of u_t onto U cap {V <= limit} in the metric
   (CB)'(CB) (:meth:`SecurityOP._paper_op_2d`);
2. otherwise feasibility is decided by min_{u_hat in U} V(u_hat), a box-constrained QP with the
   constant Hessian 2 F'F; ``policy="central"`` uses this minimiser as the witness input. For
   m <= 4 it is solved exactly by its active sets (:meth:`SecurityOP._box_min`: 3^m candidates, all
   affine in g = F'r, precomputed once, so one matrix product per step); for m > 4, if F'F is
   ill-conditioned, or if rounding leaves no candidate inside U, by OSQP, set up and factored once,
   only q updated per step (STYLE.md, 4). (Table I's figures were first measured with OSQP answering
   for m = 2 as well; its answers lie within OSQP's tolerance, up to ~2e-6, of the exact minimiser,
   and the Table I campaign gives the same figures with either.)
   For m = 3 (3D) this minimiser is also the paper policy's witness when u_t is infeasible: the
   closed-form projection of u_t exists for m = 2 only, so in 3D the paper's objective is not
   minimised then (any u_hat in U with V <= limit keeps Theorem 3.6's argument; see the README).

Nothing here is trusted: every u_hat returned is re-evaluated exactly by the Supervisor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["EXACT_MAX_M", "OpResult", "SecurityOP"]

Array = NDArray[np.float64]

#: Inputs up to this many: min V over U by its 3^m active sets (exact); beyond it, OSQP.
EXACT_MAX_M = 4


@dataclass(frozen=True)
class OpResult:
    """A proposed witness input (None: no feasible one found) and min V seen (for the record)."""

    uhat: Array | None
    vmin: float


class SecurityOP:
    """The OP of line 11 over the box U, with the constant matrices factored once."""

    def __init__(self, F: Array, Wt: Array, lower: Array, upper: Array) -> None:
        self.m = int(F.shape[1])
        self._F = F
        self._lo, self._hi = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        self._lo_l, self._hi_l = self._lo.tolist(), self._hi.tolist()
        FtF = F.T @ F
        self._FtF_l = FtF.tolist()
        self._Wt_l = np.asarray(Wt, np.float64).tolist()
        # OSQP for min_{u_hat in U} ||r - F u_hat||^2 (constant Hessian 2 F'F, factored once).
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            P=sp.csc_matrix(np.triu(2.0 * FtF)),
            q=np.zeros(self.m),
            A=sp.identity(self.m, format="csc"),
            l=self._lo.copy(),
            u=self._hi.copy(),
            verbose=False,
            polishing=False,  # OSQP prints when polishing; the answer is clipped and re-evaluated anyway
            eps_abs=1e-8,
            eps_rel=1e-8,
            max_iter=4000,
            warm_starting=True,
        )
        # m <= 4: the exact minimum over U by active sets (OSQP only where that is not available).
        exact = self.m <= EXACT_MAX_M and np.linalg.cond(FtF) < 1e10
        self._enum = self._active_sets(FtF) if exact else None

    def in_box(self, u: Array) -> bool:
        return all(lo <= v <= hi for v, lo, hi in zip(u.tolist(), self._lo_l, self._hi_l, strict=True))

    def V(self, r: Array, uh: Array) -> float:
        """V(u_hat) = ||r - F u_hat||^2 = B_O of the next pair + c2."""
        res = r - self._F @ uh
        return float(res @ res)

    def solve(self, r: Array, u_t: Array, limit: float, policy: str) -> OpResult:
        """A u_hat in U with V(u_hat) <= limit, chosen by ``policy``; uhat None if none is found."""
        if policy == "paper":
            if self.in_box(u_t) and self.V(r, u_t) <= limit:
                return OpResult(np.array(u_t), math.nan)  # objective 0: the exact optimum of the OP
            if self.m == 2:
                best = self._paper_op_2d(r, u_t, limit - 1e-12)
                if best is not None:
                    return OpResult(best, math.nan)
        # Feasibility: min over U of V (exact active sets, or OSQP), then evaluated exactly.
        u_c = None if self._enum is None else self._box_min(self._F.T @ r)
        if u_c is not None:
            v_c = self.V(r, u_c)
            return OpResult(u_c if v_c <= limit else None, v_c)
        self._osqp.update(q=-2.0 * (self._F.T @ r))
        res = self._osqp.solve(raise_error=False)
        x_sol = res.x
        if x_sol is None or not np.isfinite(x_sol).all():
            return OpResult(None, math.inf)
        u_c = np.minimum(np.maximum(np.asarray(x_sol, dtype=np.float64), self._lo), self._hi)
        v_c = self.V(r, u_c)
        return OpResult(u_c if v_c <= limit else None, v_c)

    # ------------------------------------------------------------------ min V over U, exactly

    def _active_sets(self, H: Array) -> tuple[Array, Array, Array, Array, Array]:
        """Every active set of min_{lo <= u <= hi} u'Hu - 2 g'u (H = F'F positive definite) as an
        affine map of g: each coordinate free, at its lower bound or at its upper bound (3^m sets).
        With the fixed coordinates X at their bounds b_X, the free ones R solve the stationarity
        H_RR u_R = g_R - H_RX b_X. Returns (M, c, H, lo_t, hi_t): the candidates are
        u = (M g + c).reshape(3^m, m), and lo_t, hi_t the bounds of U widened by a rounding hair.
        """
        m = self.m
        rows_M, rows_c = [], []
        for code in range(3**m):
            kind = [(code // 3**i) % 3 for i in range(m)]  # 0 free, 1 lower, 2 upper
            free = [i for i in range(m) if kind[i] == 0]
            fixed = [i for i in range(m) if kind[i] != 0]
            b = np.array([self._lo[i] if kind[i] == 1 else self._hi[i] for i in fixed])
            Mk, ck = np.zeros((m, m)), np.zeros(m)
            if fixed:
                ck[fixed] = b
            if free:
                Hinv = np.linalg.inv(H[np.ix_(free, free)])
                Mk[np.ix_(free, free)] = Hinv
                if fixed:
                    ck[free] = -Hinv @ (H[np.ix_(free, fixed)] @ b)
            rows_M.append(Mk)
            rows_c.append(ck)
        # candidates within a rounding hair of U count as inside (then clipped)
        lo_t = self._lo - 1e-12 * (1.0 + np.abs(self._lo))
        hi_t = self._hi + 1e-12 * (1.0 + np.abs(self._hi))
        return np.concatenate(rows_M), np.concatenate(rows_c), H, lo_t, hi_t

    def _box_min(self, g: Array) -> Array | None:
        """argmin over U of u'Hu - 2 g'u: the candidate of least objective among the active-set
        candidates inside U. The optimum's own active set yields it (KKT), and every candidate in U
        is feasible, so the least of them is the minimum; a rounding hair outside U is clipped.
        None if rounding left no candidate inside (then OSQP decides)."""
        assert self._enum is not None
        M, c, H, lo_t, hi_t = self._enum
        Uc = (M @ g + c).reshape(-1, self.m)
        inside: NDArray[np.bool_] = np.all((Uc >= lo_t) & (Uc <= hi_t), axis=1)
        obj = ((Uc @ H - 2.0 * g) * Uc).sum(axis=1)
        obj[~inside] = math.inf
        i = int(obj.argmin())
        if not inside[i]:
            return None
        return np.minimum(np.maximum(Uc[i], self._lo), self._hi)

    # ------------------------------------------------------------------ the paper's OP, m = 2

    def _paper_op_2d(self, r: Array, u_t: Array, limit: float) -> Array | None:
        """The paper's OP for m = 2, exactly: argmin (u-u_t)'Wt(u-u_t) over U cap {V(u) <= limit}.

        With u_t infeasible the optimum lies on the boundary of the feasible set, so it is one of:
        the projection of u_t onto U (if it satisfies V); the projection onto the ellipse
        {V <= limit} (if it lies in U); or, on one of the four edges of U, the point of the edge
        segment inside the ellipse that is nearest u_t. All candidates are computed in closed form
        (the ellipse projection by Newton on its multiplier) in plain floats; the closest feasible one
        is returned, or None if none is feasible (then OSQP decides). The caller re-checks exactly.
        """
        (f00, f01), (_, f11) = self._FtF_l
        (w00, w01), (_, w11) = self._Wt_l
        lo0, lo1 = self._lo_l
        hi0, hi1 = self._hi_l
        g0, g1 = (self._F.T @ r).tolist()
        rr = float(r @ r)
        t0, t1 = u_t.tolist()

        def V(p0: float, p1: float) -> float:
            return rr - 2.0 * (g0 * p0 + g1 * p1) + f00 * p0 * p0 + 2.0 * f01 * p0 * p1 + f11 * p1 * p1

        def dist(p0: float, p1: float) -> float:
            d0, d1 = p0 - t0, p1 - t1
            return w00 * d0 * d0 + 2.0 * w01 * d0 * d1 + w11 * d1 * d1

        best: tuple[float, float] | None = None
        best_d = math.inf

        def offer(p0: float, p1: float) -> None:
            nonlocal best, best_d
            if lo0 <= p0 <= hi0 and lo1 <= p1 <= hi1 and V(p0, p1) <= limit:
                dd = dist(p0, p1)
                if dd < best_d:
                    best, best_d = (p0, p1), dd

        offer(min(max(t0, lo0), hi0), min(max(t1, lo1), hi1))
        pe = self._ellipse_projection(g0, g1, rr, t0, t1, limit)
        if pe is not None:
            offer(*pe)
        # Edges: p_fixed = val; V along the edge is a quadratic in the free coordinate s.
        for fixed, vals, (slo, shi) in ((0, (lo0, hi0), (lo1, hi1)), (1, (lo1, hi1), (lo0, hi0))):
            if fixed == 0:
                a2, fx, gf, gx, fxx, wff, wfx, tf, tx = f11, f01, g1, g0, f00, w11, w01, t1, t0
            else:
                a2, fx, gf, gx, fxx, wff, wfx, tf, tx = f00, f01, g0, g1, f11, w00, w01, t0, t1
            if a2 <= 0.0:
                continue
            for val in vals:
                # V(s) = a2 s^2 + 2 b s + c
                b = fx * val - gf
                c = rr - 2.0 * gx * val + fxx * val * val - limit
                disc = b * b - a2 * c
                if disc < 0.0:
                    continue
                sq = math.sqrt(disc)
                s_lo = max((-b - sq) / a2, slo)
                s_hi = min((-b + sq) / a2, shi)
                if s_lo > s_hi:
                    continue
                s_star = tf - wfx * (val - tx) / wff if wff > 0.0 else s_lo
                sv = min(max(s_star, s_lo), s_hi)
                if fixed == 0:
                    offer(val, sv)
                else:
                    offer(sv, val)
        if best is None:
            return None
        return np.array(best)

    def _ellipse_projection(
        self, g0: float, g1: float, rr: float, t0: float, t1: float, limit: float
    ) -> tuple[float, float] | None:
        """argmin (u-u_t)'Wt(u-u_t) s.t. V(u) <= limit, V(u) = rr - 2 g.u + u'F'F u (m = 2).

        u(mu) = (Wt + mu F'F)^-1 (Wt u_t + mu g); phi(mu) = V(u(mu)) - limit is convex and decreasing,
        so Newton from mu = 0 converges monotonically from the infeasible side; the last iterate is
        nudged to the feasible side. None if no multiplier is found.
        """
        (f00, f01), (_, f11) = self._FtF_l
        (w00, w01), (_, w11) = self._Wt_l
        wu0, wu1 = w00 * t0 + w01 * t1, w01 * t0 + w11 * t1

        def u_of(mu: float) -> tuple[float, float, float, float, float]:
            a00, a01, a11 = w00 + mu * f00, w01 + mu * f01, w11 + mu * f11
            det = a00 * a11 - a01 * a01
            b0, b1 = wu0 + mu * g0, wu1 + mu * g1
            return (a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det, a00, a01, a11

        def phi(p0: float, p1: float) -> float:
            return rr - 2.0 * (g0 * p0 + g1 * p1) + f00 * p0 * p0 + 2.0 * f01 * p0 * p1 + f11 * p1 * p1 - limit

        try:
            mu = 0.0
            for _ in range(50):
                p0, p1, a00, a01, a11 = u_of(mu)
                f = phi(p0, p1)
                if f <= 0.0:
                    return p0, p1
                # dphi/dmu = -2 c' (Wt + mu F'F)^-1 c with c = g - F'F u
                c0 = g0 - (f00 * p0 + f01 * p1)
                c1 = g1 - (f01 * p0 + f11 * p1)
                det = a00 * a11 - a01 * a01
                d0, d1 = (a11 * c0 - a01 * c1) / det, (a00 * c1 - a01 * c0) / det
                df = -2.0 * (c0 * d0 + c1 * d1)
                if df >= 0.0:
                    return None
                step = -f / df
                mu += step
                if step <= 1e-15 * mu:
                    mu *= 1.0 + 1e-9  # converged on the infeasible side: nudge across
            return None
        except ZeroDivisionError:
            return None
