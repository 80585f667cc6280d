"""Tightened level sets for a vehicle that does not follow the model exactly.

Model mismatch enters as x(k+1) = A x(k) + B u(k) + w(k) with w in a box W = [-w_bound, w_bound]
(per state component: position and velocity error accumulated over one control period: telemetry
jitter and age, float32 rounding, setpoint timing, wind). The true state is what must stay safe.

Let ||v||_P = sqrt(v' Q^-1 v) and rho_S = ||Q^-1/2 (A + B K) Q^1/2|| < 1 (the certificate's
contraction margin, reported by ``cert verify``). With w_S = max_{w in W} ||w||_P (attained at a
vertex of W):

* fallback from anywhere in S = {||x||_P^2 <= c1}:  ||x+||_P <= rho_S sqrt(c1) + w_S <= sqrt(c1)
  as long as w_S <= (1 - rho_S) sqrt(c1): S stays invariant under the fallback despite w;
* accepting u_ai only if the *nominal* next state is in S' = {||x||_P^2 <= c1'} with
  sqrt(c1') = sqrt(c1) - w_S keeps the true next state in S.

The same holds for S_O with ||.||_{Po} in the well-conditioned coordinates (the disturbance moves x
but not the model state x_hat, so it enters the pair as [w; 0]) and rho_SO. The tightened levels
c1' < c1 and c2' < c2 are passed to :class:`guard.Supervisor` as ``c1_check`` / ``c2_check``.
A measured residual x(k+1) - (A x(k) + B u(k)) outside W is a disturbance beyond the bound: the
guard reports it and stops claiming the guarantee (:meth:`RobustLevels.exceeds`).

A certificate with a verified ``mismatch`` budget (:mod:`certificates.mismatch`) needs no such
argument for the fallback (the verifier proved S and S_O robustly invariant for the whole budget);
only the acceptance of u_ai is tightened (:func:`mismatch_levels`). The guard decides on the
measured x_m = x + e and predicts f(x_m, u_ai) = A x_m + B u_ai; the true next state is

    x+ = A(tau') x + B(tau') u_ai + w + Gamma(d) (u(k-1) - u_ai)
       = f(x_m, u_ai) - A e + dC (E_a x - u_ai) + w + Gamma(d) (u(k-1) - u_ai),

so per state |x+ - f(x_m, u_ai)| <= W_ai = |A| e + |dC|max (a_max + ubar) + process_w + delay bound,
with a_max = sup_S |a| = sqrt(c1 Q_aa) per axis (the true state is in S) and ubar the input bound.
Accepting only if f(x_m, u_ai) is in S' (c1' from w_S = max over W_ai of ||w||_P, as above) keeps the
true x+ in S; the same for the pair, [W_ai; 0] (x_hat is the guard's own, exact). The measured
residual x_m(k+1) - f(x_m(k), u(k)) is then within W_ai + e (the next estimate error): beyond it the
budget was exceeded.

Per step (:class:`StepLevels`, the guard's default on such a certificate). Two terms of W_ai are
worst cases over what the guard knows at the decision: |E_a x - u_ai| <= a_max + ubar bounds the
achieved acceleration's distance from the new input over all of S and U, and the delay term
assumes u(k-1) anywhere in U. At the step both are measured: |E_a x - u_ai| <= |E_a x_m - u_ai| +
e_a (e_a the estimate error of a) and u(k-1) is the input the guard itself sent, so

    W_k = |A| e + process_w + |dC|max (|E_a x_m - u_ai| + e_a) + delay bound of |u(k-1) - u_ai|

bounds the same x+ - f(x_m, u_ai) for this step alone, and accepting only if f(x_m, u_ai) is in
{||x||_P <= sqrt(c1) - w_S,k} (w_S,k = max over W_k of ||w||_P) keeps the true x+ in S, as above.
W_k lies between the constant part (both terms at their least) and W_ai (at their most), so the
Supervisor is built at the loosest level (the constant part's) and
:func:`guard.decide.step.supervise` rejects a proposal that passes it but not this step's level.
S_O keeps c2' from W_ai (it binds rarely; the pair's level stays the worst case). Without a known
u(k-1) (the first step) the delay term is the worst case.

The vertex check (``exact``, what the guard flies). The level above splits ||f + w||_P <= ||f||_P +
||w||_P, the triangle inequality, which is tight only where the worst w points along f. The exact
condition for the same box is max over w in W_k of ||f(x_m, u_ai) + w||_P^2 <= c1; the function is
convex in w, so its maximum over the box is at one of the 2^n vertices (64 on the planar lag model,
512 in three axes), all evaluated: L^-1 f plus the columns L^-1 (s o W_k) already formed for w_S,k.
A proposal passes if every vertex is in S (with the EPS_B margin). Since the box is symmetric, a
passing f has ||f||_P^2 + ||w||_P^2 <= c1 at every vertex w (the mean of the +w and -w vertices),
so ||f||_P^2 <= c1 - w_S^2 for the constant part's w_S: the Supervisor is built at that level, and
:func:`guard.decide.step.supervise` rejects what passes it but not the vertex check. It is never
tighter than the level above (whatever passes ||f|| + w_S,k <= sqrt(c1) passes every vertex).
A proposal whose f is within the worst-case level c1' (W_ai, sound on its own for a true state in S)
is accepted without forming W_k: the step's box is only needed between c1' and c1 - w_S^2.

The delay term's sign (``signed``, what the guard flies). W_k bounds the delay term
Gamma(d) (u(k-1) - u_ai) by +-gamma |u(k-1) - u_ai|, but its sign is known: Gamma(d) >= 0 per entry
(:func:`certificates.mismatch.delay_bound`: g(s) = e^(A_c s) B_c >= 0, for every d in [0, delay] and
every time constant in the range), so entry i lies between 0 and gamma_i (u(k-1) - u_ai): a setpoint
applied late leaves the state where u(k-1) would have taken it. That interval is the centre
c_k = gamma (u(k-1) - u_ai) / 2 with half-width gamma |u(k-1) - u_ai| / 2, so

    x+ - f(x_m, u_ai) in c_k + W'_k,   W'_k = W_k - gamma |du| / 2   (a box, symmetric),

and the vertex check is made on f + c_k over W'_k: every corner of c_k + W'_k is in S. The shifted box
lies inside W_k, so this accepts whatever the vertex check accepts, and more where the input switches
(half the delay term, which the switch makes the largest term of the box). A passing f has
||f + c_k||_P^2 <= c1 - w_S^2 (as above), so ||f||_P <= sqrt(c1 - w_S^2) + max ||c_k||_P over
|du| <= du_max: the Supervisor is built at that level (at most c1). Without u(k-1) the sign is not
known and the box is W_k, centred.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from certificates.errors import ConfigError
from certificates.format import Box, Certificate
from certificates.mismatch import accel_selection, dc_max, delay_bound, model_info
from certificates.verify import (
    augmented_closed_loop,
    augmented_transform,
    certified_mismatch,
    certified_w_bound,
    contraction,
    verify,
)
from guard.decide.deadman import DeadmanCheck
from guard.decide.supervisor import Supervisor, WitnessPolicy

#: The per-step safety checks by the name a guard's log records (``"per_step_check"``)
PER_STEP_CHECKS = ("box", "vertex", "signed")

__all__ = ["PER_STEP_CHECKS", "RobustLevels", "StepLevels", "SupervisorSetup", "make_supervisor", "mismatch_levels",
           "robust_levels"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class StepLevels:
    """This step's safety level from the measured |E_a x_m - u_ai| and |u(k-1) - u_ai| (module
    docstring): :meth:`level` is (sqrt(c1) - w_S,k)^2, between the worst case c1' and
    :attr:`loosest` (the level the Supervisor is built at)."""

    c1: float
    Linv: Array  # L^-1, Q = L L'
    const: Array  # |A| e + process_w + |dC|max e_a (per state)
    dc: Array  # |dC|max (n x m)
    Ea: Array  # m x n: the achieved accelerations of x
    gamma: Array  # n x m: the delay bound per unit |du| (linear in du)
    du_max: Array  # hi - lo: |u(k-1) - u_ai| with u(k-1) unknown
    signs: Array  # n x 2^n: the box's vertices of a unit box
    #: the vertex check (module docstring): the Supervisor's level is c1 - w_S^2 and
    #: :meth:`vertex_quadratic` decides; False: the level (sqrt(c1) - w_S,k)^2
    exact: bool = False
    #: with ``exact``: the worst-case level c1' of the budget (:func:`mismatch_levels`), sound on its
    #: own for a true state in S; f(x_m, u) below it is accepted without this step's box (0: never)
    worst: float = 0.0
    #: with ``exact``: the delay term's sign is used (module docstring): the check is made on
    #: f + :meth:`shift` over :meth:`box`, whose delay part is then half as wide
    signed: bool = False

    @classmethod
    def for_certificate(cls, cert: Certificate, exact: bool = False) -> StepLevels | None:
        """None where the certificate states no mismatch budget (nothing per step to gain)."""
        mm = certified_mismatch(cert)
        if mm is None:
            return None
        n, m = cert.n, cert.m
        info = model_info(dict(cert.raw["model"]), n)
        Ea = accel_selection(info, n, m)
        dc = dc_max(info, mm, n, m)
        lo, hi = cert.input_box.lower, cert.input_box.upper
        gamma = np.column_stack([delay_bound(info, mm.delay, np.eye(m)[k], mm.tau_range) for k in range(m)])
        const = (np.asarray(mm.process_w) + np.abs(cert.A) @ mm.estimate_e + dc @ (Ea @ np.asarray(mm.estimate_e)))
        L = np.asarray(np.linalg.cholesky(cert.Q), dtype=np.float64)
        signs = np.ascontiguousarray(Box(-np.ones(n), np.ones(n)).vertices().T)
        return cls(float(cert.c1), np.asarray(np.linalg.inv(L), dtype=np.float64), np.asarray(const, dtype=np.float64),
                   dc, Ea, np.asarray(gamma, dtype=np.float64).reshape(n, m), np.asarray(hi - lo, dtype=np.float64),
                   np.asarray(signs, dtype=np.float64), bool(exact))  # fmt: skip

    def box(self, x: Array, u: Array, u_prev: Array | None) -> Array:
        """W_k: the per-state bound of x+ - f(x_m, u) - :meth:`shift` at this step (inflated by 1e-12
        relative); ``signed`` with u(k-1) known: W'_k, the delay part half as wide."""
        return self.box_and_shift(x, u, u_prev)[0]

    def box_and_shift(self, x: Array, u: Array, u_prev: Array | None) -> tuple[Array, Array | None]:
        """(:meth:`box`, L^-1 :meth:`shift` or None) in one pass: what the guard's check needs per step."""
        lshift = None
        if u_prev is None:
            delay = self.gamma @ self.du_max
        else:
            du = np.asarray(u_prev, dtype=np.float64) - u
            if self.signed:
                delay = self._gamma_half @ np.abs(du)  # type: ignore[attr-defined]
                lshift = self._Lgamma_half @ du  # type: ignore[attr-defined]
            else:
                delay = self.gamma @ np.abs(du)
        w = self.const + self.dc @ np.abs(self.Ea @ x - u) + delay
        return w * (1.0 + 1e-12), lshift

    def shift(self, u: Array, u_prev: Array | None) -> Array | None:
        """c_k = gamma (u(k-1) - u) / 2, the centre of the delay term's interval (module docstring),
        or None: not ``signed``, or u(k-1) unknown (the box is then centred on f)."""
        if not self.signed or u_prev is None:
            return None
        return np.asarray(0.5 * (self.gamma @ (np.asarray(u_prev, dtype=np.float64) - u)), dtype=np.float64)

    def w_S(self, box: Array) -> float:
        """max ||w||_P over the box (at a vertex: ||.||_P is convex)."""
        z = self.Linv @ (self.signs * box[:, None])
        return float(np.sqrt(np.max(np.einsum("ij,ij->j", z, z))))

    def level(self, x: Array, u: Array, u_prev: Array | None) -> float:
        """(sqrt(c1) - w_S,k)^2: f(x_m, u) at or below it keeps the true x+ in S (0: no room)."""
        return self.level_of_box(self.box(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64), u_prev))

    def level_of_box(self, box: Array) -> float:
        """:meth:`level` for this step's box W_k (:meth:`box`)."""
        r = math.sqrt(self.c1) - self.w_S(box)
        return r * r if r > 0.0 else 0.0

    def __post_init__(self) -> None:
        M = self.Linv.T @ self.Linv  # Q^-1
        object.__setattr__(self, "_LinvT", np.ascontiguousarray(self.Linv.T))
        Qinv = np.ascontiguousarray((M + M.T) / 2.0)
        object.__setattr__(self, "_Qinv", Qinv)
        object.__setattr__(self, "_Qinv_abs", np.abs(Qinv))
        gh = np.ascontiguousarray(0.5 * self.gamma)
        object.__setattr__(self, "_gamma_half", gh)
        object.__setattr__(self, "_Lgamma_half", np.ascontiguousarray(self.Linv @ gh))

    def vertex_quadratic(self, y: Array, box: Array) -> float:
        """max over the box's vertices w of ||y + w||_P^2 (the exact max over the box: convex in w)."""
        return self.vertex_quadratic_l(self.Linv @ np.asarray(y, dtype=np.float64), box)

    def vertex_quadratic_l(self, ly: Array, box: Array) -> float:
        """:meth:`vertex_quadratic` of y given ly = L^-1 y: every vertex evaluated."""
        z = (self.Linv * box) @ self.signs  # column j: L^-1 (s_j o box)
        z += ly[:, None]
        return float(np.max(np.einsum("ij,ij->j", z, z)))

    def vertex_bounds(self, ly: Array, box: Array) -> tuple[float, float]:
        """(lo, hi) with lo <= max over the vertices w of ||y + w||_P^2 - ||y||_P^2 <= hi, from
        ly = L^-1 y, without visiting the 2^n vertices.

        ||y + D s||_P^2 = ||y||_P^2 + 2 g'(D s) + (D s)' Q^-1 (D s) with g = Q^-1 y = L^-T ly, D the
        box's diagonal and s in {-1, 1}^n. The linear term is largest at s = sign(g), where it is
        2 sum_i box_i |g_i|: ``lo`` is that vertex's own value (a vertex, so a lower bound of the
        maximum), ``hi`` adds the quadratic term's bound box' |Q^-1| box over every s instead. On
        the guard's steps they decide almost every proposal (the aligned vertex is the maximiser
        whenever a proposal fails; the bound is within the margin whenever it passes), so
        :meth:`vertex_quadratic_l` runs only between them."""
        g = self._LinvT @ ly  # type: ignore[attr-defined]
        bs = np.copysign(box, g)  # D s at s = sign(g)
        t = 2.0 * float(bs @ g)
        lo = t + float(bs @ (self._Qinv @ bs))  # type: ignore[attr-defined]
        hi = t + float(box @ (self._Qinv_abs @ box))  # type: ignore[attr-defined]
        return lo, hi

    @property
    def loosest(self) -> float:
        """The Supervisor's level: every step's level (or, ``exact``, every ||f||_P^2 that passes the
        vertex check) is at most this; at |E_a x_m - u| = 0 and u(k-1) = u."""
        w = self.w_S(self.const * (1.0 + 1e-12))
        if self.exact and self.signed:  # ||f||_P <= sqrt(c1 - w_S^2) + max ||c_k||_P (module docstring)
            m = self.gamma.shape[1]
            du = Box(-np.ones(m), np.ones(m)).vertices().T * self.du_max[:, None]
            zc = self.Linv @ (0.5 * (self.gamma @ du))
            r = math.sqrt(max(0.0, self.c1 - w * w)) + float(np.sqrt(np.max(np.einsum("ij,ij->j", zc, zc))))
            return min(self.c1, r * r * (1.0 + 1e-12))
        if self.exact:
            return max(0.0, self.c1 - w * w)
        r = math.sqrt(self.c1) - w
        return r * r if r > 0.0 else 0.0


@dataclass(frozen=True)
class RobustLevels:
    w_bound: Array  # per-component bound on the one-step model residual
    c1_check: float
    c2_check: float
    w_S: float  # max ||w||_P over the box
    w_SO: float
    rho_S: float
    rho_SO: float
    basis: str  # why the fallback keeps S and S_O invariant under this disturbance
    #: What a measured one-step residual may be within the budget (None: w_bound). With an estimate
    #: error this is larger than w_bound (the next measurement's error adds to it).
    residual_bound: Array | None = None
    #: The certificate's estimate-error bound the Supervisor's start check covers (None: exact state).
    estimate_e: Array | None = None
    #: The safety level per step (a mismatch budget, built with ``per_step``): the Supervisor then
    #: checks at :attr:`StepLevels.loosest` and :func:`guard.decide.step.supervise` at this step's.
    per_step: StepLevels | None = None

    def exceeds(self, residual: Array) -> bool:
        """True if a measured one-step residual is outside the stated bound."""
        bound = self.w_bound if self.residual_bound is None else self.residual_bound
        return bool(np.any(np.abs(np.asarray(residual, dtype=np.float64)) > bound))

    def describe(self) -> str:
        return (
            f"disturbance bound |w| <= {self.w_bound.tolist()} per step ({self.basis}): "
            f"w_S = {self.w_S:.3g}, w_SO = {self.w_SO:.3g}; AI checked at c1' = {self.c1_check:.6g}, "
            f"c2' = {self.c2_check:.6g}"
            + ("" if self.per_step is None else
               f"; per step: the safety level from the measured |a - u_ai| and |u(k-1) - u_ai|, between c1' and "
               f"{self.per_step.loosest:.6g}")
        )


def robust_levels(cert: Certificate, w_bound: Array | list[float] | float) -> RobustLevels:
    """Size c1' and c2' from a per-step disturbance bound.

    The fallback must keep S and S_O invariant despite w: either the certificate carries a verified
    ``robust.w_bound`` that covers the requested bound (robust invariance by the S-procedure,
    checked by ``cert verify``), or the contraction margins absorb it by the triangle inequality
    (rho sqrt(c) + w <= sqrt(c)). ConfigError if neither holds.
    """
    n = cert.n
    w = np.broadcast_to(np.asarray(w_bound, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ConfigError("disturbance bound must be finite and >= 0")
    verts = Box(-w, w).vertices()
    L = np.asarray(np.linalg.cholesky(cert.Q), dtype=np.float64)
    rho_S = contraction(L, cert.A + cert.B @ cert.K)
    w_S = float(np.max(np.linalg.norm(np.linalg.solve(L, verts.T), axis=0)))
    T = augmented_transform(n)
    W = T @ cert.Qo @ T.T
    Lw = np.asarray(np.linalg.cholesky((W + W.T) / 2.0), dtype=np.float64)
    rho_SO = contraction(Lw, T @ augmented_closed_loop(cert) @ np.linalg.inv(T))
    pair = np.hstack([verts, np.zeros_like(verts)])
    w_SO = float(np.max(np.linalg.norm(np.linalg.solve(Lw, T @ pair.T), axis=0)))
    s1, s2 = math.sqrt(cert.c1), math.sqrt(cert.c2)
    certified = certified_w_bound(cert)
    if certified is not None and bool(np.all(w <= certified)) and verify(cert).ok:
        basis = f"certified robust invariance for |w| <= {certified.tolist()}"
    elif rho_S * s1 + w_S <= s1 and rho_SO * s2 + w_SO <= s2:
        basis = "contraction margin"
    else:
        cw = certified.tolist() if certified is not None else "none"
        raise ConfigError(
            f"disturbance bound {w.tolist()} is not covered by the certificate (certified robust bound {cw}; "
            f"contraction absorbs w_S <= {(1 - rho_S) * s1:.3g}, w_SO <= {(1 - rho_SO) * s2:.3g}, "
            f"this bound needs {w_S:.3g} and {w_SO:.3g})"
        )
    if w_S >= s1 or w_SO >= s2:
        raise ConfigError(f"disturbance bound {w.tolist()} leaves no room to accept any AI input")
    return RobustLevels(w, (s1 - w_S) ** 2, (s2 - w_SO) ** 2, w_S, w_SO, rho_S, rho_SO, basis)


def _box_norms(cert: Certificate, box: Array) -> tuple[float, float]:
    """(max over the box's vertices of ||w||_P, of ||[w; 0]||_Po): convex, so the vertices suffice."""
    n = cert.n
    verts = Box(-box, box).vertices()
    L = np.asarray(np.linalg.cholesky(cert.Q), dtype=np.float64)
    w_S = float(np.max(np.linalg.norm(np.linalg.solve(L, verts.T), axis=0)))
    T = augmented_transform(n)
    W = T @ cert.Qo @ T.T
    Lw = np.asarray(np.linalg.cholesky((W + W.T) / 2.0), dtype=np.float64)
    pair = np.hstack([verts, np.zeros_like(verts)])
    w_SO = float(np.max(np.linalg.norm(np.linalg.solve(Lw, T @ pair.T), axis=0)))
    return w_S, w_SO


def mismatch_levels(cert: Certificate) -> RobustLevels:
    """Acceptance levels c1', c2' for a certificate verified for a ``mismatch`` budget (docstring).
    ConfigError if the certificate states none, or does not verify."""
    mm = certified_mismatch(cert)
    if mm is None:
        raise ConfigError(f"certificate {cert.name}: states no (well-formed) mismatch budget")
    report = verify(cert)
    if not report.ok:
        raise ConfigError(f"certificate {cert.name}: does not verify ({', '.join(c.name for c in report.failed)})")
    n, m = cert.n, cert.m
    info = model_info(dict(cert.raw["model"]), n)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    ubar = np.minimum(-lo, hi)
    Ea = accel_selection(info, n, m)
    amax = np.sqrt(cert.c1 * np.einsum("ij,jk,ik->i", Ea, cert.Q, Ea))  # sup_S |a_k| (0 without lag)
    box = (np.asarray(mm.process_w) + np.abs(cert.A) @ mm.estimate_e + dc_max(info, mm, n, m) @ (amax + ubar)
           + delay_bound(info, mm.delay, hi - lo, mm.tau_range))
    w_S, w_SO = _box_norms(cert, box)
    s1, s2 = math.sqrt(cert.c1), math.sqrt(cert.c2)
    if w_S >= s1 or w_SO >= s2:
        raise ConfigError(f"certificate {cert.name}: its mismatch budget leaves no room to accept any AI input")
    L = np.asarray(np.linalg.cholesky(cert.Q), dtype=np.float64)
    rho_S = contraction(L, cert.A + cert.B @ cert.K)
    T = augmented_transform(n)
    W = T @ cert.Qo @ T.T
    Lw = np.asarray(np.linalg.cholesky((W + W.T) / 2.0), dtype=np.float64)
    rho_SO = contraction(Lw, T @ augmented_closed_loop(cert) @ np.linalg.inv(T))
    basis = "certified mismatch budget (S and S_O robustly invariant under the fallbacks for all of it)"
    return RobustLevels(box, (s1 - w_S) ** 2, (s2 - w_SO) ** 2, w_S, w_SO, rho_S, rho_SO, basis,
                        residual_bound=box + np.asarray(mm.estimate_e), estimate_e=np.asarray(mm.estimate_e))


@dataclass(frozen=True)
class SupervisorSetup:
    """A Supervisor with its acceptance levels, the levels' derivation and a description for logs."""

    sup: Supervisor
    levels: RobustLevels | None
    info: dict[str, Any] = field(default_factory=dict)


def make_supervisor(
    cert: Certificate,
    witness_policy: WitnessPolicy = "paper",
    disturbance_bound: Literal["auto"] | Sequence[float] | None = None,
    deadman: DeadmanCheck | None = None,
    per_step: bool | str = False,
) -> SupervisorSetup:
    """The one way to build a Supervisor with robust acceptance levels (guard, campaign, replay).

    ``disturbance_bound``: ``"auto"`` takes the bound the certificate is verified robust for (none
    if it states none); None or an empty sequence: no tightening (c1' = c1, c2' = c2); otherwise
    the per-step bound (one number, or one per state component) sized by :func:`robust_levels`.
    ConfigError if the certificate does not cover the bound. ``deadman``: the dead-man gate
    (:class:`guard.decide.deadman.DeadmanCheck`), passed to the Supervisor (None: no gate).
    ``per_step``: with a mismatch budget, the safety level per step (:class:`StepLevels`): the
    Supervisor is built at the loosest level and ``levels.per_step`` must be passed to every
    :func:`guard.decide.step.supervise` call (the guard and replay do; a campaign keeps the worst
    case). ``per_step`` is ``"signed"`` (the vertex check with the delay term's sign, what the guard
    flies), ``"vertex"`` (the vertex check with the delay term centred: logs recorded before the
    sign was used replay with it), ``"box"`` or True (the level of the triangle inequality: logs
    recorded before the vertex check) or False. Without a budget it changes nothing.
    """
    if per_step not in (False, True, *PER_STEP_CHECKS):
        raise ConfigError(f"per-step check must be 'signed', 'vertex', 'box' or off, got {per_step!r}")
    bound: Sequence[float] | None
    budget = False
    if isinstance(disturbance_bound, str):
        if disturbance_bound != "auto":
            raise ConfigError(f"disturbance bound must be 'auto', numbers or none, got {disturbance_bound!r}")
        cw = certified_w_bound(cert)
        bound = None if cw is None else cw.tolist()
        budget = cert.raw.get("mismatch") is not None
    else:
        bound = disturbance_bound
    info: dict[str, Any] = {"witness_policy": witness_policy, "disturbance_bound": None}
    levels = None
    if budget:
        levels = mismatch_levels(cert)
        ps = StepLevels.for_certificate(cert, exact=per_step in ("vertex", "signed")) if per_step else None
        if ps is not None and ps.exact:
            ps = replace(ps, worst=float(levels.c1_check), signed=per_step == "signed")
        if ps is not None:
            levels = replace(levels, per_step=ps)
            info["per_step"] = True
            info["per_step_check"] = ("signed" if ps.signed else "vertex") if ps.exact else "box"
        info["disturbance_bound"] = levels.w_bound.tolist()
        info["mismatch"] = {k: v for k, v in dict(cert.raw["mismatch"]).items() if k != "meaning"}
        info["robust"] = levels.describe()
    elif bound is not None and len(bound) > 0:
        try:
            levels = robust_levels(cert, list(bound))
        except ValueError as err:
            raise ConfigError(f"disturbance-bound {list(bound)}: {err}") from err
        info["disturbance_bound"] = levels.w_bound.tolist()
        info["robust"] = levels.describe()
    c1c = None if levels is None else float(levels.c1_check if levels.per_step is None else levels.per_step.loosest)
    c2c = None if levels is None else float(levels.c2_check)
    est = None if levels is None or levels.estimate_e is None else levels.estimate_e.tolist()
    sup = Supervisor(cert, witness_policy, c1_check=c1c, c2_check=c2c, deadman=deadman, estimate_e=est)
    info.update(c1=cert.c1, c2=cert.c2, c1_check=sup.c1_check, c2_check=sup.c2_check)
    if deadman is not None:
        info["deadman"] = {"loss_timeout": deadman.loss_timeout, "fly_window": list(deadman.fly_window),
                           "eps": deadman.eps, "hold_model": deadman.hold.kind,
                           "hold": {k: getattr(deadman.hold, v) for k, v in
                                                        (("MPC_ACC_HOR", "brake_accel"), ("SIM_HOLD_KP", "kp"),
                                                         ("SIM_HOLD_KD", "kd"),
                                                         ("MPC_TILTMAX_AIR", "tilt_max_deg"))}}
    return SupervisorSetup(sup, levels, info)
