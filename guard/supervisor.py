"""The Safe-Sec-visor supervisor: Algorithm 1 of the paper, as a pure function of (x, u_ai).

Each call of :meth:`Supervisor.step` is one pass of lines 6-21 of Algorithm 1:

* line 8, safety monitor: accept u_ai only if B(f(x, u_ai)) <= 0, B(x) = x' Q^-1 x - c1 (III.7);
* line 11, security monitor: the OP
      min_{u_hat in U} ||h(f(x, u_ai)) - h(f(x_hat, u_hat))||
      s.t. B_O(f(x, u_ai), f(x_hat, u_hat)) <= 0;
  u_ai is accepted iff the OP is feasible (line 12);
* lines 15-20, safety-security advisor: on rejection u = K x and u_hat = Ko [x; x_hat].

Every step starts from the fallback, and u_ai is applied only after the exact numpy evaluation of
B(f(x, u_ai)), of u_ai in U, of u_hat in U and of B_O of the next pair has passed
(:data:`EPS_B` guard band). A solver's status is never used for a decision: OSQP and the
projection routines only *propose* a u_hat, which is then evaluated like any other.

How the OP is solved (DESIGN.md, design note). Write w = [x; x - x_hat] and W = T Qo T' (the
well-conditioned form of Qo, see :mod:`certificates.verify`), and L_w L_w' = W. For a fixed
x+ = f(x, u_ai) the constraint is V(u_hat) = ||r - F u_hat||^2 <= c2 with r = L_w^-1 [x+; x+ - A x_hat]
and F = L_w^-1 [0; B] constant, so:

1. the paper's objective is ||C B u_hat - y_r||, y_r = C x+ - C A x_hat. Its unconstrained minimiser
   u_t ("copy the AI so the outputs coincide") is checked first; if it is in U and V(u_t) <= c2 it
   is the exact optimum (objective zero when C B is invertible) and no solver runs;
2. otherwise feasibility is decided by min_{u_hat in U} V(u_hat), a box-constrained QP with the
   constant Hessian 2 F'F: OSQP, set up and factored once, only q updated per step
   (``witness_policy="central"`` uses this minimiser as the witness input);
3. with ``witness_policy="paper"`` the OP is then solved exactly as a projection of u_t onto
   U cap {V <= c2} in the metric (CB)'(CB): the optimum is the projection onto U (if it satisfies
   V), or the projection onto the ellipse (if it lies in U), or the best point on an edge of U
   inside the ellipse; every candidate is evaluated exactly and the closest feasible one wins.

Robustness (issue 4): ``c1_check`` / ``c2_check`` < c1 / c2 tighten the levels at which u_ai is
accepted, so that a bounded model mismatch cannot carry the real state out of S or the pair out of
S_O (see :mod:`guard.robust`); the fallback still uses the full certified sets.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from certificates.format import Certificate
from certificates.verify import augmented_transform

__all__ = ["EPS_B", "VERDICTS", "Decision", "Supervisor", "WitnessPolicy"]

Array = NDArray[np.float64]
WitnessPolicy = Literal["paper", "central"]
VERDICTS = ("accepted", "rejected_safety", "rejected_security", "rejected_invalid", "no_proposal")

#: Guard band on every barrier test: accept only if B <= -EPS_B (float64 evaluation error of the
#: quadratic forms here is < 1e-13; the certificate's margins are ~1e-3, so the band costs nothing).
EPS_B = 1e-9


@dataclass(frozen=True)
class Decision:
    """The outcome of one step (a value; the supervisor's state is advanced separately)."""

    verdict: str
    u: Array
    uhat: Array
    barrier: float | None
    barrier_o: float | None
    reason: str
    solve_us: float
    u_ai: Array | None = None

    @property
    def accepted(self) -> bool:
        return self.verdict == "accepted"


def _ro(a: Array) -> Array:
    a.setflags(write=False)
    return a


def _float32_tolerance(x: Array) -> Array:
    """One float32 ulp at |x|: the most a LOCAL_POSITION_NED round trip can move a value."""
    return np.spacing(np.abs(x).astype(np.float32)).astype(np.float64) + 1e-12


class Supervisor:
    """Algorithm 1 over a verified certificate. Not thread-safe; one per vehicle."""

    def __init__(
        self,
        cert: Certificate,
        witness_policy: WitnessPolicy = "paper",
        *,
        c1_check: float | None = None,
        c2_check: float | None = None,
    ) -> None:
        if witness_policy not in ("paper", "central"):
            raise ValueError(f"witness_policy must be 'paper' or 'central', got {witness_policy!r}")
        self.cert = cert
        self.witness_policy: WitnessPolicy = witness_policy
        self.c1_check = float(cert.c1 if c1_check is None else c1_check)
        self.c2_check = float(cert.c2 if c2_check is None else c2_check)
        if not (0.0 < self.c1_check <= cert.c1 and 0.0 < self.c2_check <= cert.c2):
            raise ValueError("c1_check and c2_check must lie in (0, c1] and (0, c2]")
        n, m = cert.n, cert.m
        self.n, self.m = n, m
        A, B, C = cert.A, cert.B, cert.C
        self._lo = cert.input_box.lower
        self._hi = cert.input_box.upper
        self._lo_l = self._lo.tolist()
        self._hi_l = self._hi.tolist()

        # B(x) = ||L^-1 x||^2 - c1 with Q = L L'.
        L = np.linalg.cholesky(cert.Q)
        self._Linv = _ro(np.linalg.inv(L))
        # B_O(z) = ||Lw^-1 T z||^2 - c2 with T Qo T' = Lw Lw' (well conditioned, see verify).
        T = augmented_transform(n)
        W = T @ cert.Qo @ T.T
        Lw = np.linalg.cholesky((W + W.T) / 2.0)
        self._MwT = _ro(np.linalg.inv(Lw) @ T)  # z -> Lw^-1 T z

        # One stacked linear map from s = [x; u_ai; x_hat] to everything the fast path needs.
        Z = np.zeros
        ABx = np.hstack([A, B, Z((n, n))])  # x+ = A x + B u
        Ahat = np.hstack([Z((n, n + m)), A])  # A x_hat
        xplus_rows = ABx
        zplus0 = np.vstack([ABx, Ahat])  # [x+; A x_hat] (witness input still to add)
        r_rows = self._MwT @ zplus0  # r - F u_hat = Mw T [x+; A x_hat + B u_hat]
        self._F = _ro(-(self._MwT @ np.vstack([Z((n, m)), B])))  # V(u_hat) = ||r - F u_hat||^2
        CB = C @ B
        self._CBpinv = np.linalg.pinv(CB)
        ut_rows = self._CBpinv @ (C @ ABx - C @ Ahat)  # u_t: copy target of the paper's objective
        self._Wt = _ro(CB.T @ CB)  # metric of the paper's objective on u_hat
        self._Wt_l = self._Wt.tolist()
        self._G = _ro(
            np.vstack(
                [
                    self._Linv @ xplus_rows,  # [0:n]      L^-1 x+
                    r_rows,  # [n:3n]     r
                    ut_rows,  # [3n:3n+m]  u_t
                    cert.K @ np.hstack([np.eye(n), Z((n, m + n))]),  # u_s = K x
                    cert.Ko @ np.block([[np.eye(n), Z((n, m + n))], [Z((n, n + m)), np.eye(n)]]),  # Ko z
                ]
            )
        )
        self._sl = (n, 3 * n, 3 * n + m, 3 * n + 2 * m)
        # Re-check map from [x; u_ai; x_hat; u_hat] to [L^-1 x+; Lw^-1 T z+; x_hat+].
        nxt = np.block([[A, B, Z((n, n)), Z((n, m))], [Z((n, n)), Z((n, m)), A, B]])  # z+
        self._R = _ro(np.vstack([self._Linv @ nxt[:n], self._MwT @ nxt, nxt[n:]]))
        self._A, self._B = A, B

        # OSQP for min_{u_hat in U} ||r - F u_hat||^2 (constant Hessian 2 F'F, factored once).
        FtF = self._F.T @ self._F
        self._FtF_l = FtF.tolist()
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            P=sp.csc_matrix(np.triu(2.0 * FtF)),
            q=np.zeros(m),
            A=sp.identity(m, format="csc"),
            l=self._lo.copy(),
            u=self._hi.copy(),
            verbose=False,
            polishing=False,  # OSQP prints when polishing; the answer is clipped and re-evaluated anyway
            eps_abs=1e-8,
            eps_rel=1e-8,
            max_iter=4000,
            warm_starting=True,
        )
        self._xhat: Array = np.zeros(n)
        self._k = 0
        self.secret_start = False
        self.osqp_solves = 0
        self._last_vmin = math.inf

    # ------------------------------------------------------------------ barrier functions (III.7)

    def barrier(self, x: Array) -> float:
        """B(x) = x' Q^-1 x - c1."""
        v = self._Linv @ np.asarray(x, dtype=np.float64)
        return float(v @ v) - self.cert.c1

    def barrier_o(self, x: Array, xhat: Array) -> float:
        """B_O([x; x_hat]) = z' Qo^-1 z - c2, evaluated in the well-conditioned coordinates."""
        v = self._MwT @ np.concatenate([np.asarray(x, float), np.asarray(xhat, float)])
        return float(v @ v) - self.cert.c2

    def predict(self, x: Array, u: Array) -> Array:
        """The model's next state f(x, u) = A x + B u (II.9)."""
        return np.asarray(self._A @ np.asarray(x, float) + self._B @ np.asarray(u, float))

    def in_safe_set(self, x: Array) -> bool:
        """x in S (B(x) <= 0): the certified region of the guarantee."""
        return self.barrier(x) <= 0.0

    @property
    def xhat(self) -> Array:
        """The witness state: x_hat(k) before a step, x_hat(k+1) after it."""
        return self._xhat.copy()

    @property
    def k(self) -> int:
        return self._k

    # ------------------------------------------------------------------ Algorithm 1, lines 1-4

    def reset(self, x0: Sequence[float] | Array) -> Array:
        """Start a run at x0 and choose x_hat(0) with (x0, x_hat(0)) in R_0 (cd.4). Returns x_hat(0).

        Float32 telemetry. LOCAL_POSITION_NED carries float32, so a state on the boundary of X0
        (v = 0 exactly, p_n = 0.5) may arrive one float32 ulp outside it. ``x0`` is accepted if it
        lies within one float32 ulp (per component) of X0, and it is classified *secret* if it lies
        within one ulp of Xs (a start that may truly be secret is treated as secret). Nothing is
        snapped: the guarantee is re-established on the measured x0 itself, by the exact checks
        B(x0) <= -EPS_B and B_O(x0, x_hat(0)) <= -EPS_B, which the certificate's margins
        (X0_in_S, R0_in_SO) leave ample room for. Raises ValueError otherwise.
        """
        cert = self.cert
        x = np.asarray(x0, dtype=np.float64).reshape(-1)
        if x.shape != (self.n,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x0 must be {self.n} finite numbers, got {x0!r}")
        tol = _float32_tolerance(x)
        if not cert.in_initial_set(x, tol):
            raise ValueError(f"x0 = {x.tolist()} is not in the initial set X0")
        secret = cert.secret_set.contains(x, tol)
        own = None if secret else self._nonsecret_witness_start(x, tol)
        if own is None:  # a secret start, or clipping landed on Xs: treat as secret (conservative)
            secret = True
            xhat0 = self._best_witness_start(x)
        else:
            xhat0 = own
        if self.barrier(x) > -EPS_B:
            raise ValueError(f"x0 = {x.tolist()} is not strictly inside S (certificate does not cover it)")
        if self.barrier_o(x, xhat0) > -EPS_B:
            raise ValueError(f"no witness start in xhat0_set pairs with x0 = {x.tolist()} inside S_O")
        self._xhat = xhat0
        self._k = 0
        self.secret_start = bool(secret)
        return xhat0.copy()

    def _best_witness_start(self, x: Array) -> Array:
        box = self.cert.xhat0_set
        cands = np.vstack([box.vertices(), box.center()[None, :], box.clip(x)[None, :]])
        vals = [self.barrier_o(x, c) for c in cands]
        return np.array(cands[int(np.argmin(vals))], dtype=np.float64)

    def _nonsecret_witness_start(self, x: Array, tol: Array) -> Array | None:
        """For a non-secret start the run is its own witness: x_hat(0) = x0 (clipped into X0)."""
        for box in self.cert.initial_set:
            if box.contains(x, tol) and not box.inside(self.cert.secret_set):
                xh = box.clip(x)
                if not self.cert.secret_set.contains(xh):
                    return xh
        return None

    # ------------------------------------------------------------------ Algorithm 1, lines 6-21

    def _validate(self, u_ai: object) -> tuple[list[float] | None, str]:
        if u_ai is None:
            return None, "no proposal"
        if isinstance(u_ai, str | bytes | dict) or not hasattr(u_ai, "__len__"):
            return None, f"not a sequence ({type(u_ai).__name__})"
        try:
            if len(u_ai) != self.m:
                return None, f"wrong length {len(u_ai)} (expected {self.m})"
            vals = []
            for v in u_ai:  # type: ignore[attr-defined]
                if isinstance(v, bool | str | bytes) or not isinstance(v, int | float | np.number):
                    return None, f"non-numeric element {type(v).__name__}"
                vals.append(float(v))
        except (TypeError, ValueError, OverflowError) as err:
            return None, f"unreadable proposal ({err.__class__.__name__})"
        for i, v in enumerate(vals):
            if not math.isfinite(v):
                return None, f"non-finite element {i}"
            if v < self._lo_l[i] or v > self._hi_l[i]:
                return None, f"element {i} = {v:.6g} outside U [{self._lo_l[i]}, {self._hi_l[i]}]"
        return vals, ""

    def step(self, x: Sequence[float] | Array, u_ai: object) -> Decision:
        """One step of Algorithm 1 at state x with the AI's proposal u_ai (anything; never raises on it).

        Raises ValueError only for a malformed *state* x (the caller's measurement).
        """
        t0 = time.perf_counter()
        n, m = self.n, self.m
        xv = np.asarray(x, dtype=np.float64).reshape(-1)
        if xv.shape != (n,) or not all(map(math.isfinite, xv.tolist())):
            raise ValueError(f"state must be {n} finite numbers, got {x!r}")
        vals, why = self._validate(u_ai)
        ua = vals if vals is not None else [0.0] * m
        s = np.concatenate([xv, ua, self._xhat])
        y = self._G @ s
        a, b, c, d = self._sl
        u_s, uh_s = y[c:d], y[d : d + m]

        if vals is None:
            verdict = "no_proposal" if u_ai is None else "rejected_invalid"
            return self._fallback(xv, verdict, why, u_s, uh_s, None, None, None, t0)
        u_arr = np.array(vals)
        lx = y[:a]
        bar = float(lx @ lx)
        if bar - self.c1_check > -EPS_B:
            return self._fallback(
                xv, "rejected_safety", "B(f(x,u_ai)) > 0", u_s, uh_s, bar - self.cert.c1, None, u_arr, t0
            )
        r = y[a:b]
        uhat = self._choose_witness(r, y[b:c])
        if uhat is None:
            vmin = self._last_vmin
            return self._fallback(
                xv, "rejected_security", "OP infeasible", u_s, uh_s, bar - self.cert.c1,
                vmin - self.cert.c2, u_arr, t0,
            )
        # Exact re-check of the next pair, computed afresh from (x, u_ai, x_hat, u_hat) whatever
        # produced u_hat: [L^-1 x+; Lw^-1 T z+; x_hat+] in one product.
        y2 = self._R @ np.concatenate((xv, u_arr, self._xhat, uhat))
        lx2, wz, xhplus = y2[:n], y2[n : 3 * n], y2[3 * n :]
        bar_x = float(lx2 @ lx2) - self.cert.c1
        bar_o = float(wz @ wz) - self.cert.c2
        in_u = self._in_box(uhat)
        if not (in_u and bar_x <= self.c1_check - self.cert.c1 - EPS_B
                and bar_o <= self.c2_check - self.cert.c2 - EPS_B):
            return self._fallback(
                xv, "rejected_security", "exact re-check failed", u_s, uh_s, bar_x, bar_o, u_arr, t0
            )
        self._xhat = xhplus
        self._k += 1
        return Decision(
            "accepted", u_arr, uhat, bar_x, bar_o, "", (time.perf_counter() - t0) * 1e6, u_arr
        )

    def _fallback(
        self,
        x: Array,
        verdict: str,
        reason: str,
        u_s: Array,
        uh_s: Array,
        bar: float | None,
        bar_o: float | None,
        u_ai: Array | None,
        t0: float,
    ) -> Decision:
        """Lines 19-20: u = K x, u_hat = Ko z; x_hat advances under the witness fallback."""
        u = np.array(u_s)
        uhat = np.array(uh_s)
        self._xhat = self._A @ self._xhat + self._B @ uhat
        self._k += 1
        return Decision(verdict, u, uhat, bar, bar_o, reason, (time.perf_counter() - t0) * 1e6, u_ai)

    # ------------------------------------------------------------------ the OP of line 11

    def _V(self, r: Array, uh: Array) -> float:
        res = r - self._F @ uh
        return float(res @ res)

    def _choose_witness(self, r: Array, u_t: Array) -> Array | None:
        """A u_hat in U with V(u_hat) <= c2_check - EPS_B (the policy's choice), or None if none is found."""
        limit = self.c2_check - EPS_B
        if self.witness_policy == "paper":
            if self._in_box(u_t) and self._V(r, u_t) <= limit:
                return np.array(u_t)  # objective 0: the exact optimum of the OP
            if self.m == 2:
                best = self._paper_op_2d(r, u_t, limit - 1e-12)
                if best is not None:
                    return best
        # Feasibility: min over U of V (OSQP, only q changes per step), then evaluated exactly.
        self._osqp.update(q=-2.0 * (self._F.T @ r))
        res = self._osqp.solve(raise_error=False)
        self.osqp_solves += 1
        x_sol = res.x
        if x_sol is None or not np.isfinite(x_sol).all():
            self._last_vmin = math.inf
            return None
        u_c = np.minimum(np.maximum(np.asarray(x_sol, dtype=np.float64), self._lo), self._hi)
        v_c = self._V(r, u_c)
        self._last_vmin = v_c
        return u_c if v_c <= limit else None

    def _in_box(self, u: Array) -> bool:
        return all(lo <= v <= hi for v, lo, hi in zip(u.tolist(), self._lo_l, self._hi_l, strict=True))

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
