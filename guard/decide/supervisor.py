"""The Safe-Sec-visor supervisor: Algorithm 1 of the paper, as a pure function of (x, u_ai).

The listing of Algorithm 1, and where each line lives (``# Alg. 1, line N`` marks it in the code):

    1-4   x(0) in X0; choose x_hat(0) with (x(0), x_hat(0)) in R_0 (cd.4)         reset()
    6     at step k the AI proposes u_ai(k)                                     step(x, u_ai)
    8     safety monitor: B(f(x, u_ai)) <= 0, B(x) = x' Q^-1 x - c1 (III.7)          step()
    11    security monitor: the OP (guard/op.py)
              min_{u_hat in U} ||h(f(x, u_ai)) - h(f(x_hat, u_hat))||
              s.t. B_O(f(x, u_ai), f(x_hat, u_hat)) <= 0
    12-14 OP feasible: u = u_ai, u_hat = the OP's answer                             step()
    15-20 otherwise the safety-security advisor: u = K x, u_hat = Ko [x; x_hat]      fallback()
    21    x_hat(k+1) = A x_hat + B u_hat; the vehicle applies u                   step() / caller

Every step starts from the fallback, and u_ai is applied only after the exact numpy evaluation of
B(f(x, u_ai)), of u_ai in U, of u_hat in U and of B_O of the next pair has passed (:data:`EPS_B`
guard band). A solver's status is never used for a decision: the OP (OSQP and the closed-form
projections of :mod:`guard.decide.op`) only *proposes* a u_hat, which is then evaluated like any other.

The fallback is clipped into U: over S (resp. S_O) the certificate proves K x (Ko z) in U, so the
clip changes nothing there, and outside (streaming before engagement, holding) the vehicle is never
sent an input outside U. It is the one fallback of the guard (:meth:`Supervisor.fallback`).

Robustness: ``c1_check`` / ``c2_check`` < c1 / c2 tighten the levels at which u_ai is accepted, so
that a bounded model mismatch cannot carry the real state out of S or the pair out of S_O (see
:mod:`guard.decide.robust`, which builds supervisors with such levels); the fallback still uses the full
certified sets.

Dead-man safety (:mod:`guard.decide.deadman`): with ``deadman=``, u_ai is accepted only if it is
also dead-man safe at x (the state it will be applied at): holding it for COM_OF_LOSS_T, then the
vehicle's Hold braking, stays in the safe box. A failure is verdict ``rejected_safety`` with reason
``"dead-man: ..."`` (checked after line 8, before the OP of line 11). The fallback is checked the
same way; a step whose certified fallback is not dead-man safe is counted
(:attr:`Supervisor.deadman_fallback_unsafe`), never hidden.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from certificates.format import Box, Certificate
from certificates.verify import augmented_transform
from guard.decide.deadman import DeadmanCheck
from guard.decide.op import SecurityOP

__all__ = ["EPS_B", "VERDICTS", "Decision", "SafetyCheck", "Supervisor", "WitnessPolicy"]

Array = NDArray[np.float64]
WitnessPolicy = Literal["paper", "central"]
#: Every verdict a step can have (the one list: schemas, counters and campaigns use it).
VERDICTS = ("accepted", "rejected_safety", "rejected_security", "rejected_invalid", "no_proposal")

#: A further safety test of a valid proposal (:meth:`Supervisor.step`): (ly, q, u, x) -> None to go
#: on, or (reason, barrier) to reject it as rejected_safety.
SafetyCheck = Callable[[Array, float, Array, Array], tuple[str, float] | None]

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
        deadman: DeadmanCheck | None = None,
        estimate_e: Sequence[float] | None = None,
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
        #: Bound on |x_measured - x_true| per state the start check covers (None: the state is exact).
        self._est: Array | None = None
        if estimate_e is not None:
            est = np.asarray(estimate_e, dtype=np.float64).reshape(-1)
            if est.shape != (n,) or not np.all(np.isfinite(est)) or np.any(est < 0):
                raise ValueError(f"estimate_e must be {n} finite numbers >= 0, got {estimate_e!r}")
            self._est = _ro(est) if np.any(est > 0) else None
        A, B, C = cert.A, cert.B, cert.C
        self._A, self._B = A, B
        self._lo, self._hi = cert.input_box.lower, cert.input_box.upper
        self._lo_l, self._hi_l = self._lo.tolist(), self._hi.tolist()

        # B(x) = ||L^-1 x||^2 - c1 with Q = L L'.
        L = np.linalg.cholesky(cert.Q)
        self._Linv = _ro(np.linalg.inv(L))
        # B_O(z) = ||Lw^-1 T z||^2 - c2 with T Qo T' = Lw Lw' (well conditioned, see verify).
        T = augmented_transform(n)
        W = T @ cert.Qo @ T.T
        Lw = np.linalg.cholesky((W + W.T) / 2.0)
        self._MwT = _ro(np.linalg.inv(Lw) @ T)  # z -> Lw^-1 T z

        # One stacked linear map from s = [x; u_ai; x_hat] to everything a step needs.
        Z = np.zeros
        ABx = np.hstack([A, B, Z((n, n))])  # x+ = A x + B u
        Ahat = np.hstack([Z((n, n + m)), A])  # A x_hat
        CB = C @ B
        self._G = _ro(
            np.vstack(
                [
                    self._Linv @ ABx,  # [0:n]      L^-1 x+                     (line 8)
                    self._MwT @ np.vstack([ABx, Ahat]),  # [n:3n] r of the OP   (line 11)
                    np.linalg.pinv(CB) @ (C @ ABx - C @ Ahat),  # [3n:3n+m] u_t (line 11)
                    cert.K @ np.hstack([np.eye(n), Z((n, m + n))]),  # u_s = K x (line 19)
                    cert.Ko @ np.block([[np.eye(n), Z((n, m + n))], [Z((n, n + m)), np.eye(n)]]),  # Ko z (line 20)
                ]
            )
        )
        self._sl = (n, 3 * n, 3 * n + m, 3 * n + 2 * m)
        # Re-check map from [x; u_ai; x_hat; u_hat] to [L^-1 x+; Lw^-1 T z+; x_hat+].
        nxt = np.block([[A, B, Z((n, n)), Z((n, m))], [Z((n, n)), Z((n, m)), A, B]])  # z+
        self._R = _ro(np.vstack([self._Linv @ nxt[:n], self._MwT @ nxt, nxt[n:]]))
        # The OP of line 11: V(u_hat) = ||r - F u_hat||^2, objective metric (CB)'(CB).
        F = _ro(-(self._MwT @ np.vstack([Z((n, m)), B])))
        self._op = SecurityOP(F, CB.T @ CB, self._lo, self._hi)
        self._xhat: Array = np.zeros(n)
        self.secret_start = False
        if deadman is not None and deadman.cert.sha256 != cert.sha256:
            raise ValueError("deadman check was built for another certificate")
        self.deadman = deadman
        #: steps whose applied fallback was not dead-man safe at x, and u_ai refused for it
        self.deadman_fallback_unsafe = 0
        self.deadman_rejected = 0
        self._x_step: list[float] = []
        #: The fallback's dead-man check only counts (nothing is decided on it): with ``deadman_defer``
        #: it is left for :meth:`settle_deadman` (the guard calls it once the setpoint is sent), and
        #: done at the latest at the next step or reset, so it is never lost.
        self.deadman_defer = False
        self._fallback_pending: tuple[list[float], list[float]] | None = None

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

    def fallback(self, x: Array) -> Array:
        """The certified fallback u_s = K x (Alg. 1, line 19), clipped into U (a no-op over S)."""
        return self._clip(self.cert.K @ np.asarray(x, dtype=np.float64))

    @property
    def xhat(self) -> Array:
        """The witness state: x_hat(k) before a step, x_hat(k+1) after it."""
        return self._xhat.copy()

    # ------------------------------------------------------------------ Alg. 1, lines 1-4

    def reset(self, x0: Sequence[float] | Array) -> Array:
        """Start a run at x0 and choose x_hat(0) with (x0, x_hat(0)) in R_0 (cd.4). Returns x_hat(0).

        Float32 telemetry. LOCAL_POSITION_NED carries float32, so a state on the boundary of X0
        (v = 0 exactly, p_n = 0.5) may arrive one float32 ulp outside it. ``x0`` is accepted if it
        lies within one float32 ulp (per component) of X0, and it is classified *secret* if it lies
        within one ulp of Xs (a start that may truly be secret is treated as secret). Nothing is
        snapped: the guarantee is re-established on the measured x0 itself, by the exact checks
        B(x0) <= -EPS_B and B_O(x0, x_hat(0)) <= -EPS_B, which the certificate's margins
        (X0_in_S, R0_in_SO) leave ample room for. Raises ValueError otherwise.

        With an estimate error bound e (``estimate_e``, from the certificate's mismatch budget) the
        true x0 is anywhere in the box x0 +- e: x0 is accepted if that box meets X0 (tolerance e),
        treated as secret if it meets Xs, and B and B_O must hold at every vertex of the box (both
        are convex, so then on all of it): the guarantee holds for the true start.
        """
        self.settle_deadman()
        cert = self.cert
        x = np.asarray(x0, dtype=np.float64).reshape(-1)
        if x.shape != (self.n,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x0 must be {self.n} finite numbers, got {x0!r}")
        tol = _float32_tolerance(x)
        if self._est is not None:
            tol = tol + self._est
        if not cert.in_initial_set(x, tol):  # Alg. 1, line 1: x(0) in X0
            raise ValueError(f"x0 = {x.tolist()} is not in the initial set X0")
        secret = cert.secret_set.contains(x, tol)
        own = None if secret else self._nonsecret_witness_start(x, tol)
        if own is None:  # a secret start, or clipping landed on Xs: treat as secret (conservative)
            secret = True
            xhat0 = self._best_witness_start(x)  # Alg. 1, lines 2-3: x_hat(0) in X0 \ Xs
        else:
            xhat0 = own
        ball = [x] if self._est is None else list(Box(x - self._est, x + self._est).vertices())
        if max(self.barrier(v) for v in ball) > -EPS_B:
            raise ValueError(f"x0 = {x.tolist()} is not strictly inside S (certificate does not cover it"
                             + (" with the estimate error)" if self._est is not None else ")"))
        if max(self.barrier_o(v, xhat0) for v in ball) > -EPS_B:  # Alg. 1, line 4: (x(0), x_hat(0)) in S_O
            raise ValueError(f"no witness start in xhat0_set pairs with x0 = {x.tolist()} inside S_O")
        self._xhat = xhat0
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

    # ------------------------------------------------------------------ Alg. 1, lines 6-21

    def step(self, x: Sequence[float] | Array, u_ai: object, check: SafetyCheck | None = None) -> Decision:
        """One step of Algorithm 1 at state x with the AI's proposal u_ai (anything; never raises on it).

        ``check``: a further safety test of a valid u_ai that passed line 8, run before the dead-man
        gate and the OP: ``check(ly, q, u, x)`` with ly = L^-1 f(x, u) (read only), q = ||ly||^2,
        u the proposal as an array and x the state; it returns None to go on, or (reason, barrier)
        to reject u_ai as ``rejected_safety`` (the fallback flies, as on any rejection; so does a
        check that raises: a proposal not fully checked is never applied). The guard's
        per-step mismatch and timing checks (:func:`guard.decide.step.supervise`) come in this way,
        on the step's own products.

        Raises ValueError only for a malformed *state* x (the caller's measurement).
        """
        if self._fallback_pending is not None:
            self.settle_deadman()
        t0 = time.perf_counter()
        n, m, cert = self.n, self.m, self.cert
        xv = np.asarray(x, dtype=np.float64).reshape(-1)
        if xv.shape != (n,) or not all(map(math.isfinite, xv.tolist())):
            raise ValueError(f"state must be {n} finite numbers, got {x!r}")
        # Alg. 1, line 6: the proposal, checked to be m finite numbers in U before anything else.
        vals, why = self._validate(u_ai)
        s = np.concatenate([xv, vals if vals is not None else [0.0] * m, self._xhat])
        y = self._G @ s  # every linear quantity of the step in one product
        a, b, c, d = self._sl
        u_s, uh_s = y[c:d], y[d : d + m]
        if vals is None:
            if self.deadman is not None:
                self._x_step = xv.tolist()
            verdict = "no_proposal" if u_ai is None else "rejected_invalid"
            return self._fallback(verdict, why, u_s, uh_s, None, None, None, t0)
        u_arr = np.array(vals)
        dm = self.deadman
        if dm is not None:
            self._x_step = xv.tolist()

        # Alg. 1, line 8: safety monitor, B(f(x, u_ai)) <= 0 (at the tightened level c1').
        bar = float(y[:a] @ y[:a])
        if bar - self.c1_check > -EPS_B:
            return self._fallback("rejected_safety", "B(f(x,u_ai)) > 0", u_s, uh_s, bar - cert.c1, None, u_arr, t0)
        if check is not None:
            refusal: tuple[str, float] | None
            try:
                res = check(y[:a], bar, u_arr, xv)
                refusal = None if res is None else (str(res[0]), float(res[1]))
            except Exception as err:  # fail closed: a proposal whose check did not finish is refused
                refusal = (f"safety check failed ({type(err).__name__}): not applied", math.nan)
            if refusal is not None:
                return self._fallback("rejected_safety", refusal[0], u_s, uh_s, refusal[1], None, u_arr, t0)
        # Dead-man gate: u_ai flown for the loss timeout, then Hold, must stay in the box.
        if dm is not None:
            dmm = dm.margin(self._x_step, vals)
            if not dmm > dm.eps:
                self.deadman_rejected += 1
                why = f"dead-man: margin {dmm:.3g} (u_ai for {dm.loss_timeout:g} s then Hold leaves the box)"
                return self._fallback("rejected_safety", why, u_s, uh_s, bar - cert.c1, None, u_arr, t0)

        # Alg. 1, line 11: security monitor, the OP (a proposal of u_hat; nothing trusted yet).
        op = self._op.solve(y[a:b], y[b:c], self.c2_check - EPS_B, self.witness_policy)
        if op.uhat is None:  # Alg. 1, line 15: OP infeasible
            return self._fallback(
                "rejected_security", "OP infeasible", u_s, uh_s, bar - cert.c1, op.vmin - cert.c2, u_arr, t0
            )
        uhat = op.uhat
        # Alg. 1, line 12, exactly: the next pair computed afresh from (x, u_ai, x_hat, u_hat),
        # whatever produced u_hat: [L^-1 x+; Lw^-1 T z+; x_hat+] in one product.
        y2 = self._R @ np.concatenate((xv, u_arr, self._xhat, uhat))
        lx2, wz, xhplus = y2[:n], y2[n : 3 * n], y2[3 * n :]
        bar_x = float(lx2 @ lx2) - cert.c1
        bar_o = float(wz @ wz) - cert.c2
        if not (
            self._op.in_box(uhat)
            and bar_x <= self.c1_check - cert.c1 - EPS_B
            and bar_o <= self.c2_check - cert.c2 - EPS_B
        ):
            return self._fallback("rejected_security", "exact re-check failed", u_s, uh_s, bar_x, bar_o, u_arr, t0)
        # Alg. 1, lines 13-14 and 21: u = u_ai, x_hat(k+1) = A x_hat + B u_hat.
        self._xhat = xhplus
        return Decision("accepted", u_arr, uhat, bar_x, bar_o, "", (time.perf_counter() - t0) * 1e6, u_arr)

    def validate(self, u_ai: object) -> tuple[list[float] | None, str]:
        """u_ai as m floats inside U, or None and why (never raises): what :meth:`step` accepts."""
        return self._validate(u_ai)

    def _validate(self, u_ai: object) -> tuple[list[float] | None, str]:
        """u_ai as m floats inside U, or None and why (never raises)."""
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

    def _fallback(
        self,
        verdict: str,
        reason: str,
        u_s: Array,
        uh_s: Array,
        bar: float | None,
        bar_o: float | None,
        u_ai: Array | None,
        t0: float,
    ) -> Decision:
        """Alg. 1, lines 19-21: u = K x, u_hat = Ko z (clipped into U: no-ops over S, S_O);
        x_hat advances under the witness fallback."""
        u, uhat = self._clip(u_s), self._clip(uh_s)
        self._xhat = self._A @ self._xhat + self._B @ uhat
        if self.deadman is not None:
            self._fallback_pending = (self._x_step, u.tolist())
            if not self.deadman_defer:
                self.settle_deadman()
        return Decision(verdict, u, uhat, bar, bar_o, reason, (time.perf_counter() - t0) * 1e6, u_ai)

    def settle_deadman(self) -> None:
        """The fallback's dead-man check of the last step, if still pending: counted in
        :attr:`deadman_fallback_unsafe` (``deadman_defer``)."""
        pending, self._fallback_pending = self._fallback_pending, None
        if pending is not None and self.deadman is not None and not self.deadman.safe(*pending):
            self.deadman_fallback_unsafe += 1

    def _clip(self, u: Array) -> Array:
        """u clipped into U (a copy). Over S the fallback is already in U: checked in plain floats
        first, since this runs on every rejected step."""
        u = np.asarray(u, dtype=np.float64)
        if all(lo <= v <= hi for v, lo, hi in zip(u.tolist(), self._lo_l, self._hi_l, strict=True)):
            return u.copy()
        return np.minimum(np.maximum(u, self._lo), self._hi)
