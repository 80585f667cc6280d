"""Numpy-only verification of a certificate: every condition of DESIGN.md, each with its margin.

Nothing here trusts a solver. Each condition is reduced to a closed-form quantity of a
*well-conditioned* matrix and compared against its bound:

========================  =========================================================  ==========
check                     quantity (must be <= bound, margin = relative slack)       paper
========================  =========================================================  ==========
Q_pd / Qo_pd              min eigenvalue of the Jacobi-equilibrated form > 0          Def. 3.3
S_invariant               rho = ||L^-1 (A + B K) L||_2 <= 1,  Q = L L'                (III.3)
S_robust_invariant        max over |w| <= w_bound of sup_S ||(A+BK)x + w||_Q^-1 <= 1  optional
SO_robust_invariant       the same for S_O, the disturbance entering as [w; 0]       optional
SO_invariant              rho_o = ||L_w^-1 T A_cl T^-1 L_w||_2 <= 1                   (III.5)
S_in_safe_set             sqrt(c1 a_i Q a_i') <= 1                                    (III.4)
K_in_U                    sqrt(c1 K_i Q K_i') <= min(-lower_i, upper_i)               (cd.1)
X0_in_S                   max over vertices v of X0 of v' Q^-1 v <= c1                (cd.2)
Ko_in_U                   sqrt(c2 Ko_i Qo Ko_i') <= min(-lower_i, upper_i)            (cd.3)
R0_in_SO                  max over vertices of Xs x xhat0_set of z' Qo^-1 z <= c2     (cd.4)
xhat0_in_X0_minus_Xs      xhat0_set inside a box of X0 and strictly off Xs            (cd.4)
output_within_delta       sqrt(c2 lambda_max((C,-C) Qo (C,-C)')) <= delta            (III.2)/(III.6)
nonsecret_pairs_in_SO     (x0, x0) in S_O for every vertex of the non-secret boxes   Alg. 1, l. 4
C_full_row_rank           sigma_min(C) / sigma_max(C) > 0 (C = 0 makes opacity empty) y = C x
model_zoh                 max |A - A_zoh(dt)|, |B - B_zoh(dt)| <= 1e-9 max(1, dt)      (II.9)
                          (when model.kind is "double_integrator", or when A, B are
                          recognisably the ZOH double integrator of some step; for
                          "lag_double_integrator" the ZOH of (dt, model.tau))
mismatch_budget           the ``mismatch`` section is well formed (certificates.mismatch)  optional
S_mismatch_invariant      sup over x in S, the tau polytope and the disturbance          optional
                          zonotope of ||x+||_Q^-1 / sqrt(c1) <= 1 (whole budget)
SO_mismatch_invariant     the same for S_O under both fallbacks (whole budget)           optional
K_in_U_mismatch           (sqrt(c1 K_i Q K_i') + |K_i| e) / ubar_i <= 1: K x_m in U      optional
Ko_in_U_mismatch          the same for Ko over S_O with the error on x                  optional
========================  =========================================================  ==========

:func:`require_verified` is the one gate for every consumer (guard, campaign, sim, demo): it
returns the report or raises :class:`CertificateNotVerified` (a CertificateError) whose message
lists the failing checks, one per line.

Robust invariance (optional key ``robust.w_bound``): the sup over the ellipsoid is a trust-region
problem, bounded from above exactly through its S-lemma dual (:func:`trust_region_max`), so the
check never under-estimates.

Robust invariance under the whole mismatch budget (optional key ``mismatch``; what each source
adds is derived in :mod:`certificates.mismatch`). The true closed loop under the fallback is
v+ = (M0 + sum_j delta_j F_j) v + G s with delta in a box (the response-time uncertainty) and s in
[-1, 1]^r (the disturbance zonotope: process disturbance, delay, estimate error); v = x with the shape
matrix Q and level c1 for S (M0 = A + B K), v = w = T z with T Qo T' and c2 for S_O. Write
P = Q^-1 (resp. (T Qo T')^-1), L L' = P^-1, N = L^-1 M L and c = L^-1 d / sqrt(level). S is robustly
invariant iff max over (delta, s) of sup_{||y|| <= 1} ||N(delta) y + c(s)||^2 <= 1. For fixed y the
norm is convex in (delta, s), so the corners of the delta box and the points G s, s in {-1, 1}^r, suffice
(the zonotope's vertices are among them). For each corner pair, the S-lemma (the same duality as
:func:`trust_region_max`) gives, for every mu > sigma_max(N'N),

    sup_{||y|| <= 1} ||N y + c||^2 <= U(mu) = mu + c'c + b' (mu I - N'N)^-1 b,   b = N'c.

When P, M0, the F_j and the generators split into groups of states with no coupling (the synthesis'
per-axis blocks: a union-find over their non-zero patterns, exact zeros), N, b and c'c split too,
U(mu) = mu + sum_g U_g(mu), and max over corners of U(mu) = mu + sum_g max over the group's corners of
U_g(mu). Every mu gives an upper bound, so the reported value sqrt(min_mu [mu + sum_g max U_g(mu)]) (a
convex function of mu, minimised by golden section) never under-estimates; it is the synthesis'
S-procedure condition (mu = rho^2 with per-group slacks tau_g, sum tau_g <= 1 - rho^2) at its best mu.

Conditioning. In z = [x; x_hat] the augmented ellipsoid is ~1e5 long along x = x_hat and ~1
across; its Cholesky factor would lose five digits. Every augmented quantity is therefore computed
in w = T z = [x; x - x_hat] (T has entries 0 and +-1, so the transform is exact up to one rounding
per entry) and then Jacobi-equilibrated (D^-1/2 M D^-1/2, D = diag M), which leaves forms with
condition numbers of order 1e2-1e4 here. A computed margin carries a floating-point error of at
most ~ n * eps * cond of the form it came from; a check passes only if its margin exceeds the
stated tolerance ``tol`` = max(TOL_FLOOR, 1000 * n * eps * cond), reported with each check.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import CertificateError
from certificates.format import Box, Certificate
from certificates.mismatch import Uncertainty, fallback_uncertainty, mismatch_problems, model_info, parse_mismatch
from certificates.model import (
    DOUBLE_INTEGRATOR,
    LAG_DOUBLE_INTEGRATOR,
    ZOH_TOL,
    detect_double_integrator,
    double_integrator,
    lag_mismatch,
)

__all__ = [
    "TOL_FLOOR",
    "CertificateNotVerified",
    "Check",
    "VerificationReport",
    "certified_mismatch",
    "certified_w_bound",
    "failure_lines",
    "mismatch_invariance",
    "require_verified",
    "robust_invariance",
    "trust_region_max",
    "verify",
]

Array = NDArray[np.float64]
EPS = float(np.finfo(np.float64).eps)
#: Smallest margin a condition needs to pass, whatever the conditioning.
TOL_FLOOR = 1e-9


@dataclass(frozen=True)
class Check:
    """One verified condition: ``value`` compared to ``bound`` (``value <= bound`` passes)."""

    name: str
    ref: str
    value: float
    bound: float
    margin: float  # relative slack, (bound - value) / |bound|; must exceed tol
    tol: float
    cond: float
    text: str

    @property
    def passed(self) -> bool:
        return bool(math.isfinite(self.margin) and self.margin > self.tol)

    def failure_line(self) -> str:
        """One readable line: name, paper reference, what it means, value against bound."""
        if not math.isfinite(self.value):
            return f"{self.name} {self.ref}: {self.text}"
        return (f"{self.name} {self.ref}: {self.text}: value {self.value:.6g} against bound {self.bound:.6g} "
                f"(margin {self.margin:.3g}, needs > {self.tol:.1g})")


@dataclass(frozen=True)
class VerificationReport:
    certificate: str
    sha256: str
    checks: tuple[Check, ...]
    tol_rule: str = field(default="tol = max(1e-9, 1000 * n * eps * cond(form))")
    #: Extra figures (not pass/fail): contraction factors, coverage of S by Proj_x(S_O).
    figures: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]

    def failure_lines(self) -> list[str]:
        """One line per failing check (empty if the certificate verifies)."""
        return [c.failure_line() for c in self.failed]

    def check(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    def to_json(self) -> dict[str, Any]:
        return {
            "certificate": self.certificate,
            "sha256": self.sha256,
            "ok": self.ok,
            "tol_rule": self.tol_rule,
            "figures": self.figures,
            "checks": [{**asdict(c), "passed": c.passed} for c in self.checks],
        }

    def table(self) -> str:
        rows = [f"certificate {self.certificate}  sha256 {self.sha256[:16]}"]
        rows.append(f"{'check':<24} {'ref':<10} {'value':>12} {'bound':>12} {'margin':>10} {'tol':>8}  result")
        for c in self.checks:
            rows.append(
                f"{c.name:<24} {c.ref:<10} {c.value:>12.6g} {c.bound:>12.6g} {c.margin:>10.3e} "
                f"{c.tol:>8.1e}  {'ok' if c.passed else 'FAIL'}  {c.text}"
            )
        for k, v in self.figures.items():
            rows.append(f"  {k} = {v:.6g}")
        rows.append(f"tolerance: {self.tol_rule}")
        rows.append("ALL CONDITIONS HOLD" if self.ok else f"FAILED: {', '.join(c.name for c in self.failed)}")
        return "\n".join(rows)


# --------------------------------------------------------------------------- numerics


def _tol(n: int, cond: float) -> float:
    if not math.isfinite(cond):
        return math.inf
    return max(TOL_FLOOR, 1000.0 * n * EPS * cond)


def _equilibrate(M: Array) -> tuple[Array, Array]:
    """(M_eq, s) with M = diag(s) M_eq diag(s); s = sqrt(diag M) (or 1 where diag <= 0)."""
    d = np.diag(M).copy()
    s = np.sqrt(np.where(d > 0, d, 1.0))
    return M / np.outer(s, s), s


def _cond_sym(M: Array) -> float:
    ev = np.linalg.eigvalsh(M)
    if ev[0] <= 0:
        return math.inf
    return float(ev[-1] / ev[0])


def _pd(name: str, ref: str, M: Array) -> tuple[Check, Array | None, float]:
    """Positive definiteness through the equilibrated form. Returns (check, chol factor or None, cond)."""
    Meq, s = _equilibrate(M)
    lam = float(np.linalg.eigvalsh(Meq)[0])
    cond = _cond_sym(Meq)
    tol = _tol(M.shape[0], cond if math.isfinite(cond) else 1.0)
    L: Array | None = None
    if lam > 0:
        try:
            L = s[:, None] * np.linalg.cholesky(Meq)
        except np.linalg.LinAlgError:
            L = None
    check = Check(name, ref, -lam, 0.0, lam, tol, cond, "min eigenvalue of equilibrated form > 0")
    return check, L, cond


def _relcheck(name: str, ref: str, value: float, bound: float, n: int, cond: float, text: str) -> Check:
    margin = (bound - value) / abs(bound) if bound != 0 else -value
    if not math.isfinite(value):
        margin = -math.inf
    return Check(name, ref, value, bound, margin, _tol(n, cond), cond, text)


def _input_bound(box: Box) -> Array:
    return np.minimum(-box.lower, box.upper)


def _boxes_disjoint_gap(a: Box, b: Box) -> float:
    """Largest separating gap along an axis (> 0 iff the closed boxes are disjoint)."""
    gaps = np.maximum(b.lower - a.upper, a.lower - b.upper)
    return float(np.max(gaps))


def _box_inside_gap(inner: Box, outer: Box) -> float:
    """min slack of inner inside outer (>= 0 iff contained)."""
    return float(min(np.min(inner.lower - outer.lower), np.min(outer.upper - inner.upper)))


def augmented_transform(n: int) -> Array:
    """T with T [x; x_hat] = [x; x - x_hat]."""
    eye = np.eye(n)
    return np.block([[eye, np.zeros((n, n))], [eye, -eye]])


def augmented_closed_loop(cert: Certificate) -> Array:
    """A_cl of the augmented system under both fallbacks: x+ = (A + B K) x, x_hat+ = A x_hat + B Ko z."""
    n = cert.n
    A, B = cert.A, cert.B
    top = np.hstack([A + B @ cert.K, np.zeros((n, n))])
    bottom = np.hstack([np.zeros((n, n)), A]) + B @ cert.Ko
    return np.vstack([top, bottom])


def trust_region_max(N: Array, c: Array) -> float:
    """A certified upper bound of max_{||y|| <= 1} ||N y + c||^2 (exact up to rounding).

    For every mu > sigma_max(N'N), ||Ny + c||^2 <= mu + c'c + b'(mu I - N'N)^-1 b on the unit ball,
    b = N'c (the S-lemma dual); the bound is tight at the mu where ||(mu I - N'N)^-1 b|| = 1, found
    by bisection from the side that keeps it an upper bound (the hard case is the limit mu -> sigma_max).
    """
    G = N.T @ N
    sig, V = np.linalg.eigh((G + G.T) / 2.0)
    b = V.T @ (N.T @ c)
    cc = float(c @ c)
    smax = float(sig[-1])
    scale = max(1.0, abs(smax))

    def upper(mu: float) -> float:
        return mu + cc + float(np.sum(b * b / (mu - sig)))

    def slope(mu: float) -> float:  # dU/dmu = 1 - ||y(mu)||^2, increasing in mu
        return 1.0 - float(np.sum(b * b / (mu - sig) ** 2))

    lo = smax + 1e-14 * scale
    if slope(lo) >= 0.0:  # hard case: the minimum is at mu -> sigma_max
        return upper(lo)
    hi = smax + float(np.linalg.norm(b)) + 1e-12 * scale
    while slope(hi) < 0.0:
        hi = smax + 2.0 * (hi - smax)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if slope(mid) < 0.0:
            lo = mid
        else:
            hi = mid
    return min(upper(hi), upper(lo) if lo > smax else math.inf)


def certified_w_bound(cert: Certificate) -> Array | None:
    """The per-state disturbance bound the certificate claims robust invariance for, if any."""
    rob = cert.raw.get("robust")
    if not isinstance(rob, dict) or "w_bound" not in rob:
        return None
    try:
        w = np.asarray(rob["w_bound"], dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if w.shape != (cert.n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
        return None
    return w


def robust_invariance(L: Array, M: Array, vertices: Array, level: float) -> float:
    """max over disturbance vertices d of sqrt(max_{v' (LL')^-1 v <= level} ||M v + d||^2 / level).

    <= 1 iff {v' (LL')^-1 v <= level} is robustly invariant under v+ = M v + d, d in conv(vertices)
    (the bound is convex in d, so the vertices suffice)."""
    N = np.asarray(np.linalg.solve(L, M @ L), dtype=np.float64)
    worst = 0.0
    for d in vertices:
        c = np.linalg.solve(L, d) / math.sqrt(level)
        worst = max(worst, trust_region_max(N, c))
    return math.sqrt(max(worst, 0.0))


def contraction(L: Array, M: Array) -> float:
    """||L^-1 M L||_2: the factor by which x' (L L')^-1 x can grow in one step of x+ = M x."""
    X = np.linalg.solve(L, M @ L)
    return float(np.linalg.norm(X, 2))


def model_checks(cert: Certificate) -> list[Check]:
    """C of full row rank, and the model consistent with dt when it is a double integrator."""
    out: list[Check] = []
    sv = np.linalg.svd(cert.C, compute_uv=False)
    smax = float(sv[0]) if sv.size else 0.0
    ratio = float(sv[-1]) / smax if smax > 0 and cert.q <= cert.n else 0.0
    out.append(Check("C_full_row_rank", "y = C x", -ratio, 0.0, ratio, TOL_FLOOR, 1.0 / ratio if ratio else math.inf,
                     f"C ({cert.q}x{cert.n}) must have full row rank: sigma_min / sigma_max = {ratio:.3g}"))
    kind = cert.raw.get("model", {}).get("kind") if isinstance(cert.raw.get("model"), dict) else None
    bound = ZOH_TOL * max(1.0, cert.dt)
    if kind is not None and kind not in (DOUBLE_INTEGRATOR, LAG_DOUBLE_INTEGRATOR, "linear"):
        out.append(Check("model_zoh", "(II.9)", math.nan, bound, -math.inf, 0.0, 1.0,
                         f"model.kind {kind!r} is unknown (known: {DOUBLE_INTEGRATOR}, "
                         f"{LAG_DOUBLE_INTEGRATOR}, linear)"))
    elif kind == LAG_DOUBLE_INTEGRATOR:
        tau = cert.raw["model"].get("tau")
        if isinstance(tau, bool) or not isinstance(tau, int | float) or not (math.isfinite(tau) and tau > 0):
            out.append(Check("model_zoh", "lag", math.nan, bound, -math.inf, 0.0, 1.0,
                             f"model.kind {LAG_DOUBLE_INTEGRATOR!r} needs model.tau, a number > 0, got {tau!r}"))
        else:
            why = lag_mismatch(cert.A, cert.B, cert.dt, float(tau))
            off = 0.0
            if why is None:
                from certificates.model import lag_closed_form

                A0, B0 = lag_closed_form(cert.dt, float(tau), cert.n // 3)
                off = max(float(np.max(np.abs(cert.A - A0))), float(np.max(np.abs(cert.B - B0))))
            value = off if why is None else math.inf
            out.append(Check("model_zoh", "lag", value, bound, (bound - value) / bound if why is None else -math.inf,
                             0.0, 1.0, why or f"A, B must be the ZOH lag model of dt = {cert.dt:g}, "
                             f"tau = {float(tau):g}"))
    elif kind == DOUBLE_INTEGRATOR:
        if cert.n % 2 or cert.B.shape != (cert.n, cert.n // 2):
            out.append(Check("model_zoh", "(II.9)", math.nan, bound, -math.inf, 0.0, 1.0,
                             f"model.kind {DOUBLE_INTEGRATOR!r} needs n = 2 m, got n = {cert.n}, m = {cert.m}"))
        else:
            A0, B0 = double_integrator(cert.dt, cert.n // 2)
            off = max(float(np.max(np.abs(cert.A - A0))), float(np.max(np.abs(cert.B - B0))))
            found = detect_double_integrator(cert.A, cert.B)
            hint = f" (they are the ZOH of dt = {found:g})" if found is not None and off > bound else ""
            out.append(Check("model_zoh", "(II.9)", off, bound, (bound - off) / bound, 0.0, 1.0,
                             f"A, B must be the ZOH double integrator of model.dt = {cert.dt:g}{hint}"))
    elif kind is None:
        found = detect_double_integrator(cert.A, cert.B)
        if found is not None:
            off = abs(found - cert.dt)
            out.append(Check("model_zoh", "(II.9)", off, bound, (bound - off) / bound, 0.0, 1.0,
                             f"A, B are the ZOH double integrator of dt = {found:g}; model.dt = {cert.dt:g} "
                             "must equal it"))
    return out


def certified_mismatch(cert: Certificate) -> Any:
    """The :class:`certificates.mismatch.Mismatch` budget the certificate states, or None (also None
    when the section is malformed: ``verify`` then fails ``mismatch_budget``)."""
    raw = cert.raw.get("mismatch")
    if raw is None:
        return None
    if mismatch_problems(raw, cert.n, _info(cert), certificate=True):
        return None
    return parse_mismatch(raw)


def _info(cert: Certificate) -> Any:
    model = cert.raw.get("model")
    return model_info(model if isinstance(model, dict) else {}, cert.n)


#: Most generators per decoupled group the verifier enumerates (2^(r-1) points).
MAX_GENERATORS = 20


def _groups(n: int, mats: list[Array]) -> list[list[int]]:
    """Connected components of states coupled by a non-zero entry of any matrix (n x n or n x r:
    a column of an n x r matrix couples its non-zero rows)."""
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for M in mats:
        if M.shape == (n, n):
            for i, j in zip(*np.nonzero(M), strict=True):
                parent[find(int(i))] = find(int(j))
        for col in M.T:
            nz = np.nonzero(col)[0]
            for j in nz[1:]:
                parent[find(int(j))] = find(int(nz[0]))
    roots: dict[int, list[int]] = {}
    for i in range(n):
        roots.setdefault(find(i), []).append(i)
    return sorted(roots.values())


def mismatch_invariance(W: Array, level: float, unc: Uncertainty) -> tuple[float, dict[str, float]]:
    """Certified upper bound of max over the budget of sup_{v' W^-1 v <= level} ||v+||_W^-1 / sqrt(level)
    (module docstring: per-group S-lemma bound minimised over the common multiplier mu).

    <= 1 iff (up to the bound's tightness) {v' W^-1 v <= level} is robustly invariant. Returns
    (value, figures); inf with figures["too_many_generators"] if a group has more than
    MAX_GENERATORS generators."""
    N_ = W.shape[0]
    G = unc.G[:, np.any(unc.G != 0, axis=0)] if unc.G.size else unc.G
    groups = _groups(N_, [W, unc.M0, *unc.F, G])
    parts = []  # per group: list over delta corners of (sig, b^2, cc)
    mu0 = 0.0
    for idx in groups:
        I = np.array(idx)
        Wg = W[np.ix_(I, I)]
        Meq, s = _equilibrate(Wg)
        L = s[:, None] * np.linalg.cholesky(Meq)
        js = [j for j, F in enumerate(unc.F) if np.any(F[I] != 0)]
        cols = np.nonzero(np.any(G[I] != 0, axis=0))[0] if G.size else np.array([], dtype=int)
        r = int(cols.size)
        if r > MAX_GENERATORS:
            return math.inf, {"too_many_generators": float(r)}
        if r:
            signs = np.array(np.meshgrid(*([(1.0, -1.0)] * r), indexing="ij")).reshape(r, -1)
            signs = signs[:, signs[0] > 0]  # s and -s give the same bound
            C = np.linalg.solve(L, G[np.ix_(I, cols)] @ signs) / math.sqrt(level)
        else:
            C = np.zeros((len(idx), 1))
        cc = np.sum(C * C, axis=0)
        corners = []
        for dv in unc.vertices_delta(js):
            M = unc.M0[np.ix_(I, I)].copy()
            for t, j in enumerate(js):
                M += dv[t] * unc.F[j][np.ix_(I, I)]
            Nm = np.linalg.solve(L, M @ L)
            sig, V = np.linalg.eigh(Nm.T @ Nm)
            b = V.T @ (Nm.T @ C)
            corners.append((sig, b * b, cc))
            mu0 = max(mu0, float(sig[-1]))
        parts.append(corners)

    def total(mu: float) -> float:
        out = mu
        for corners in parts:
            out += max(float(np.max(cc + np.sum(b2 / (mu - sig)[:, None], axis=0))) for sig, b2, cc in corners)
        return out

    lo = mu0 + 1e-13 * max(1.0, mu0)
    hi = mu0 + max(1.0, mu0)
    best = min(total(lo), total(hi))
    while total(2.0 * hi - mu0) < total(hi) and hi < 1e12:
        hi = 2.0 * hi - mu0
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b_ = lo, hi
    c, d = b_ - g * (b_ - a), a + g * (b_ - a)
    fc, fd = total(c), total(d)
    for _ in range(120):
        if fc < fd:
            b_, d, fd = d, c, fc
            c = b_ - g * (b_ - a)
            fc = total(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b_ - a)
            fd = total(d)
        best = min(best, fc, fd)
    return math.sqrt(max(best, 0.0)), {"groups": float(len(groups)), "contraction": math.sqrt(mu0)}


def _mismatch_checks(cert: Certificate, L: Array | None, Lw: Array | None, condQ: float, condW: float,
                     figures: dict[str, float]) -> list[Check]:
    raw = cert.raw.get("mismatch")
    if raw is None:
        return []
    n = cert.n
    problems = mismatch_problems(raw, n, _info(cert), certificate=True)
    if problems:
        return [Check("mismatch_budget", "mismatch", math.nan, 0.0, -math.inf, TOL_FLOOR, math.inf,
                      "; ".join(problems))]
    mm = parse_mismatch(raw)
    info = _info(cert)
    du = cert.input_box.upper - cert.input_box.lower
    out: list[Check] = []
    text = (f"whole budget: |w| <= {mm.process_w.tolist()}, |e| <= {mm.estimate_e.tolist()}, "
            f"delay <= {mm.delay:g} s" + (f", tau in {list(mm.tau_range)}" if mm.tau_range else ""))
    if L is not None:
        unc = fallback_uncertainty(cert.A, cert.B, cert.K, info, mm, du)
        val, _ = mismatch_invariance(np.asarray(cert.Q, dtype=np.float64), cert.c1, unc)
        figures["rho_S_mismatch"] = val
        out.append(_relcheck("S_mismatch_invariant", "mismatch", val, 1.0, n, condQ,
                             "S invariant under u = K x_m, " + text))
        # The fallback is applied at x_m = x + e: K x_m must stay in U over S for every error.
        ubar = _input_bound(cert.input_box)
        kq = np.sqrt(cert.c1 * np.einsum("ij,jk,ik->i", cert.K, cert.Q, cert.K)) + np.abs(cert.K) @ mm.estimate_e
        out.append(_relcheck("K_in_U_mismatch", "mismatch", float(np.max(kq / ubar)), 1.0, n, condQ,
                             "max_i (sup_S |K_i x| + |K_i| e) / ubar_i <= 1"))
    if Lw is not None:
        ubar = _input_bound(cert.input_box)
        T = augmented_transform(n)
        Kw = cert.Ko @ np.linalg.inv(T)
        W0 = T @ cert.Qo @ T.T
        kq = np.sqrt(cert.c2 * np.einsum("ij,jk,ik->i", Kw, W0, Kw)) + np.abs(cert.Ko[:, :n]) @ mm.estimate_e
        out.append(_relcheck("Ko_in_U_mismatch", "mismatch", float(np.max(kq / ubar)), 1.0, 2 * n, condW,
                             "max_i (sup_SO |Ko_i z| + |Ko_x,i| e) / ubar_i <= 1"))
        unc = fallback_uncertainty(cert.A, cert.B, cert.K, info, mm, du, Ko=cert.Ko)
        T = augmented_transform(n)
        Tinv = np.linalg.inv(T)
        W = T @ cert.Qo @ T.T
        uw = Uncertainty(T @ unc.M0 @ Tinv, tuple(T @ F @ Tinv for F in unc.F), unc.lo, unc.hi, T @ unc.G)
        val, _ = mismatch_invariance((W + W.T) / 2.0, cert.c2, uw)
        figures["rho_SO_mismatch"] = val
        out.append(_relcheck("SO_mismatch_invariant", "mismatch", val, 1.0, 2 * n, condW,
                             "S_O invariant under both fallbacks, " + text))
    return out


class CertificateNotVerified(CertificateError):
    """A certificate failed verification; ``report`` has every check, the message the failing ones."""

    def __init__(self, report: VerificationReport) -> None:
        lines = report.failure_lines()
        head = (f"certificate {report.certificate} (sha256 {report.sha256[:12]}) fails verification: "
                f"{len(lines)} of {len(report.checks)} checks fail")
        super().__init__("\n".join([head, *(f"  {line}" for line in lines)]))
        self.report = report


def require_verified(cert: Certificate) -> VerificationReport:
    """The verification report of ``cert``; raises :class:`CertificateNotVerified` if any check fails.

    The one gate every consumer (guard, campaign, sim, demo) calls before using a certificate."""
    report = verify(cert)
    if not report.ok:
        raise CertificateNotVerified(report)
    return report


def failure_lines(report: VerificationReport) -> list[str]:
    """One readable line per failing check of ``report``."""
    return report.failure_lines()


def verify(cert: Certificate) -> VerificationReport:
    """Check every condition; never raises on a bad certificate (failures are in the report)."""
    n = cert.n
    checks: list[Check] = []
    figures: dict[str, float] = {}
    wb = certified_w_bound(cert)
    if cert.raw.get("robust") is not None and wb is None:
        checks.append(Check("robust_w_bound", "robust", math.nan, 0.0, -math.inf, TOL_FLOOR, math.inf,
                            f"robust.w_bound must be {n} finite numbers >= 0"))

    checks.extend(model_checks(cert))

    # ---- CBF -------------------------------------------------------------------------------
    chk, L, condQ = _pd("Q_pd", "Def. 3.3", cert.Q)
    checks.append(chk)
    T = augmented_transform(n)
    W = T @ cert.Qo @ T.T  # Qo in w = [x; x - x_hat]
    W = (W + W.T) / 2.0
    chk_o, Lw, condW = _pd("Qo_pd", "Def. 3.3", W)
    checks.append(chk_o)

    ubar = _input_bound(cert.input_box)
    if L is not None:
        rho = contraction(L, cert.A + cert.B @ cert.K)
        figures["rho_S"] = rho
        checks.append(_relcheck("S_invariant", "(III.3)", rho, 1.0, n, condQ,
                                "||Q^-1/2 (A+BK) Q^1/2|| <= 1"))
        hq = np.sqrt(cert.c1 * np.einsum("ij,jk,ik->i", cert.H, cert.Q, cert.H))
        checks.append(_relcheck("S_in_safe_set", "(III.4)", float(np.max(hq)), 1.0, n, condQ,
                                "max_i sup_S a_i x <= 1"))
        kq = np.sqrt(cert.c1 * np.einsum("ij,jk,ik->i", cert.K, cert.Q, cert.K))
        ratio = kq / np.where(ubar > 0, ubar, np.nan)
        checks.append(_relcheck("K_in_U", "(cd.1)", float(np.max(ratio)), 1.0, n, condQ,
                                "max_i sup_S |K_i x| / ubar_i <= 1"))
        verts = np.vstack([b.vertices() for b in cert.initial_set])
        vals = np.sum(np.linalg.solve(L, verts.T) ** 2, axis=0)
        checks.append(_relcheck("X0_in_S", "(cd.2)", float(np.max(vals)), cert.c1, n, condQ,
                                "max over X0 vertices of x'Q^-1 x <= c1"))
        if wb is not None:
            val = robust_invariance(L, cert.A + cert.B @ cert.K, Box(-wb, wb).vertices(), cert.c1)
            checks.append(_relcheck("S_robust_invariant", "robust", val, 1.0, n, condQ,
                                    f"S invariant under u = Kx for |w| <= {wb.tolist()}"))
    else:
        for name, ref in (("S_invariant", "(III.3)"), ("S_in_safe_set", "(III.4)"),
                          ("K_in_U", "(cd.1)"), ("X0_in_S", "(cd.2)")):
            checks.append(Check(name, ref, math.nan, 1.0, -math.inf, TOL_FLOOR, math.inf,
                                "not evaluated: Q is not positive definite"))

    # ---- ACBF ------------------------------------------------------------------------------
    if Lw is not None:
        Tinv = np.linalg.inv(T)
        Acl_w = T @ augmented_closed_loop(cert) @ Tinv
        rho_o = contraction(Lw, Acl_w)
        figures["rho_SO"] = rho_o
        checks.append(_relcheck("SO_invariant", "(III.5)", rho_o, 1.0, 2 * n, condW,
                                "||Qo^-1/2 A_cl Qo^1/2|| <= 1"))
        if wb is not None:  # the disturbance moves x, not the model state x_hat: [w; 0]
            dv = Box(-wb, wb).vertices()
            dz = (T @ np.hstack([dv, np.zeros_like(dv)]).T).T
            val = robust_invariance(Lw, Acl_w, dz, cert.c2)
            checks.append(_relcheck("SO_robust_invariant", "robust", val, 1.0, 2 * n, condW,
                                    f"S_O invariant under both fallbacks for |w| <= {wb.tolist()}"))
        Kw = cert.Ko @ Tinv
        kq = np.sqrt(cert.c2 * np.einsum("ij,jk,ik->i", Kw, W, Kw))
        ratio = kq / np.where(ubar > 0, ubar, np.nan)
        checks.append(_relcheck("Ko_in_U", "(cd.3)", float(np.max(ratio)), 1.0, 2 * n, condW,
                                "max_i sup_SO |Ko_i z| / ubar_i <= 1"))
        pairs = np.array([np.concatenate([a, b]) for a in cert.secret_set.vertices()
                          for b in cert.xhat0_set.vertices()])
        vals = np.sum(np.linalg.solve(Lw, T @ pairs.T) ** 2, axis=0)
        checks.append(_relcheck("R0_in_SO", "(cd.4)", float(np.max(vals)), cert.c2, 2 * n, condW,
                                "max over Xs x xhat0_set vertices of z'Qo^-1 z <= c2"))
        We = W[n:, n:]
        out = cert.C @ We @ cert.C.T
        dist = math.sqrt(max(0.0, cert.c2 * float(np.linalg.eigvalsh((out + out.T) / 2)[-1])))
        checks.append(_relcheck("output_within_delta", "(III.6)", dist, cert.delta, 2 * n, condW,
                                "sup_SO ||C x - C x_hat|| <= delta"))
        nonsecret = [b for b in cert.initial_set if _box_inside_gap(b, cert.secret_set) < 0]
        if nonsecret:
            verts = np.vstack([b.vertices() for b in nonsecret])
            zz = np.hstack([verts, verts])
            vals = np.sum(np.linalg.solve(Lw, T @ zz.T) ** 2, axis=0)
            checks.append(_relcheck("nonsecret_pairs_in_SO", "Alg. 1 l.4", float(np.max(vals)),
                                    cert.c2, 2 * n, condW, "(x0, x0) in S_O on non-secret X0 boxes"))
        # Coverage of S by Proj_x(S_O): largest t with t*S/c1 inside Qo_xx/c2 (a figure, not a check).
        if L is not None:
            Mx = np.linalg.solve(L, np.linalg.solve(L, (cert.c2 * W[:n, :n]).T).T) / cert.c1
            figures["coverage_of_S"] = float(np.linalg.eigvalsh((Mx + Mx.T) / 2)[0])
    else:
        for name, ref in (("SO_invariant", "(III.5)"), ("Ko_in_U", "(cd.3)"), ("R0_in_SO", "(cd.4)"),
                          ("output_within_delta", "(III.6)")):
            checks.append(Check(name, ref, math.nan, 1.0, -math.inf, TOL_FLOOR, math.inf,
                                "not evaluated: Qo is not positive definite"))

    checks.extend(_mismatch_checks(cert, L, Lw, condQ, condW, figures))

    inside = max((_box_inside_gap(cert.xhat0_set, b) for b in cert.initial_set), default=-math.inf)
    gap = _boxes_disjoint_gap(cert.xhat0_set, cert.secret_set)
    # Passes iff xhat0_set lies in a box of X0 (slack >= 0) and is strictly off Xs (gap > 0).
    margin = gap if inside >= 0 else min(inside, -TOL_FLOOR)
    checks.append(Check("xhat0_in_X0_minus_Xs", "(cd.4)", -gap, 0.0, margin, 0.0, 1.0,
                        f"inside X0 (slack {inside:.3g}) and off Xs (gap {gap:.3g})"))
    return VerificationReport(cert.name, cert.sha256, tuple(checks), figures=figures)
