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

The SDP is solved with ``margin`` slack on every inequality so that the certificate verifies with
room to spare after rounding; ``rho`` < 1 builds in the contraction margin that the guard's
robust (tightened) check relies on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import CertificateError, ConfigError
from certificates.format import FORMAT, Box, parse_certificate

__all__ = ["ProblemSpec", "double_integrator", "load_spec", "synthesize"]

Array = NDArray[np.float64]


def double_integrator(dt: float, axes: int = 2) -> tuple[Array, Array, Array]:
    """Exact zero-order-hold double integrator per axis, state [p, v] per axis (paper (II.9))."""
    a = np.array([[1.0, dt], [0.0, 1.0]])
    b = np.array([[dt * dt / 2.0], [dt]])
    c = np.array([[1.0, 0.0]])
    eye = np.eye(axes)
    return np.kron(eye, a), np.kron(eye, b), np.kron(eye, c)


@dataclass(frozen=True)
class ProblemSpec:
    """What a certificate is synthesised from: model, sets, delta and synthesis options."""

    name: str
    dt: float
    A: Array
    B: Array
    C: Array
    input_box: Box
    H: Array
    initial_set: tuple[Box, ...]
    secret_set: Box
    xhat0_set: Box
    delta: float
    description: str = ""
    rho: float = 0.998
    rho_o: float = 0.998
    #: Optional per-state bound on an additive one-step disturbance w (x+ = A x + B u + w). When
    #: given, (III.3)/(III.5) are replaced by robust invariance under the fallback for every w in
    #: the box (S-procedure LMIs with multiplier lambda = rho^2), which implies contraction rho.
    robust_w: tuple[float, ...] | None = None
    margin: float = 1e-3
    coverage: float = 4.0
    c1: float = 1.0
    c2: float = 1.0
    solver: str = "CLARABEL"


def _box(obj: Any, key: str, dim: int) -> Box:
    try:
        lo = np.array(obj["lower"], dtype=float)
        hi = np.array(obj["upper"], dtype=float)
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"spec: {key} must be {{lower, upper}} lists of numbers") from err
    if lo.shape != (dim,) or hi.shape != (dim,) or not np.all(np.isfinite(lo + hi)):
        raise ConfigError(f"spec: {key} must have {dim} finite numbers in lower and upper")
    if np.any(lo > hi):
        raise ConfigError(f"spec: {key} has lower > upper")
    return Box(lo, hi)


def load_spec(path: str | Path) -> ProblemSpec:
    """Read a problem spec (JSON or TOML). ``model`` is either {dt, A, B, C} or
    {kind = "double_integrator", dt, axes}; ``safe_box`` = {lower, upper} may replace ``safe_set.H``
    for a box centred at 0."""
    import json
    import tomllib

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"spec {p}: cannot read ({err.strerror or err})") from err
    try:
        obj = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"spec {p}: cannot parse ({err})") from err
    try:
        model = obj["model"]
        dt = float(model["dt"])
        if model.get("kind") == "double_integrator":
            A, B, C = double_integrator(dt, int(model.get("axes", 2)))
        else:
            A, B, C = (np.array(model[k], dtype=float) for k in ("A", "B", "C"))
        n, m = A.shape[0], B.shape[1]
        if "safe_box" in obj:
            sb = _box(obj["safe_box"], "safe_box", n)
            if np.any(sb.lower >= 0) or np.any(sb.upper <= 0):
                raise ConfigError("spec: safe_box must contain 0 strictly")
            H = np.vstack([np.diag(1.0 / sb.upper), np.diag(1.0 / sb.lower)])
        else:
            H = np.array(obj["safe_set"]["H"], dtype=float)
        opts = obj.get("synthesis", {})
        return ProblemSpec(
            name=str(obj["name"]),
            dt=dt,
            A=A,
            B=B,
            C=C,
            input_box=_box(obj["input_box"], "input_box", m),
            H=H,
            initial_set=tuple(_box(b, "initial_set", n) for b in obj["initial_set"]),
            secret_set=_box(obj["secret_set"], "secret_set", n),
            xhat0_set=_box(obj["xhat0_set"], "xhat0_set", n),
            delta=float(obj["delta"]),
            description=str(obj.get("description", "")),
            rho=float(opts.get("rho", 0.998)),
            rho_o=float(opts.get("rho_o", 0.998)),
            robust_w=tuple(float(v) for v in opts["robust_w"]) if "robust_w" in opts else None,
            margin=float(opts.get("margin", 1e-3)),
            coverage=float(opts.get("coverage", 4.0)),
            solver=str(opts.get("solver", "CLARABEL")).upper(),
        )
    except KeyError as err:
        raise ConfigError(f"spec {p}: missing key {err.args[0]!r}") from err
    except (TypeError, ValueError) as err:
        raise ConfigError(f"spec {p}: {err}") from err


def _import_cvxpy() -> Any:
    try:
        import cvxpy as cp
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ConfigError("certificate synthesis needs the 'synth' extra: pip install 'safesec[synth]'") from err
    return cp


def _solve(cp: Any, prob: Any, solver: str) -> None:
    try:
        if solver == "CLARABEL":
            prob.solve(solver=solver, max_iter=500, tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9)
        else:
            prob.solve(solver=solver, eps=1e-8, max_iters=100000)
    except Exception as err:  # cvxpy raises SolverError and friends
        if solver != "CLARABEL":
            raise CertificateError(f"synthesis: solver {solver} failed ({err})") from err
        # Clarabel occasionally stalls on these LMIs; SCS is the (slower) backup.
        _solve(cp, prob, "SCS")
        return
    if prob.status not in ("optimal", "optimal_inaccurate"):
        raise CertificateError(f"synthesis: SDP is {prob.status}")


def _sym(cp: Any, M: Any) -> Any:
    return (M + M.T) / 2


def _input_bound(box: Box) -> Array:
    """Largest symmetric bound |u_i| <= ubar_i inside U (the fallbacks are linear, so U must hold 0)."""
    if np.any(box.lower >= 0) or np.any(box.upper <= 0):
        raise ConfigError("spec: input_box must contain 0 strictly (linear fallbacks)")
    return np.minimum(-box.lower, box.upper)


def _stage1(cp: Any, spec: ProblemSpec) -> tuple[Array, Array, dict[str, Any]]:
    n, m = spec.A.shape[0], spec.B.shape[1]
    # Scale: D = half-widths of the safe set along each axis (from H, which is |x_i| <= 1/|h|).
    D = _state_scale(spec)
    ubar = _input_bound(spec.input_box)
    Du = np.diag(ubar)
    Dinv = np.linalg.inv(D)
    As, Bs, Hs = Dinv @ spec.A @ D, Dinv @ spec.B @ Du, spec.H @ D
    Qs = cp.Variable((n, n), symmetric=True)
    Ys = cp.Variable((m, n))
    g = As @ Qs + Bs @ Ys
    mg = 1.0 - spec.margin
    if spec.robust_w is None:
        cons = [_sym(cp, cp.bmat([[spec.rho**2 * Qs, g.T], [g, Qs]])) >> 0]
    else:
        dist = [Dinv @ w / np.sqrt(spec.c1) for w in _disturbance_vertices(spec)]
        cons = _rpi_lmis(cp, Qs, g, dist, spec.rho**2, mg)
    cons += [Hs[i] @ Qs @ Hs[i] <= mg / spec.c1 for i in range(Hs.shape[0])]
    cons += [
        _sym(cp, cp.bmat([[np.array([[mg / spec.c1]]), Ys[i : i + 1, :]], [Ys[i : i + 1, :].T, Qs]])) >> 0
        for i in range(m)
    ]
    x0_cons = []
    for box in spec.initial_set:
        for v in box.vertices():
            vs = (Dinv @ v).reshape(n, 1)
            x0_cons.append(_sym(cp, cp.bmat([[np.array([[spec.c1 * mg]]), vs.T], [vs, Qs]])) >> 0)
    t0 = time.perf_counter()
    # (cd.2) is usually inactive (X0 is small) and its many redundant LMIs upset the interior-point
    # method; solve without them first and add them only if the answer violates them.
    prob = cp.Problem(cp.Maximize(cp.log_det(Qs)), cons)
    _solve(cp, prob, spec.solver)
    verts = np.vstack([Dinv @ v for b in spec.initial_set for v in b.vertices()])
    if np.max(np.sum(verts @ np.linalg.inv(_symmetrize(Qs.value)) * verts, axis=1)) > spec.c1 * mg:
        prob = cp.Problem(cp.Maximize(cp.log_det(Qs)), cons + x0_cons)
        _solve(cp, prob, spec.solver)
    Qsv = _symmetrize(Qs.value)
    Ks = Ys.value @ np.linalg.inv(Qsv)
    Q = D @ Qsv @ D
    K = Du @ Ks @ Dinv
    return _symmetrize(Q), K, {"status": prob.status, "seconds": round(time.perf_counter() - t0, 3)}


def _symmetrize(M: Array) -> Array:
    return (np.asarray(M, dtype=float) + np.asarray(M, dtype=float).T) / 2.0


def _stage2(cp: Any, spec: ProblemSpec, Q: Array, K: Array) -> tuple[Array, Array, dict[str, Any]]:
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

    N = 2 * n
    Qw = cp.Variable((N, N), symmetric=True)
    Yw = cp.Variable((m, N))
    Be = cp.Variable((n, n), symmetric=True)
    g = Aw @ Qw + Bw @ Yw
    mg = 1.0 - spec.margin
    a = spec.coverage
    if spec.robust_w is None:
        inv = [_sym(cp, cp.bmat([[spec.rho_o**2 * Qw, g.T], [g, Qw]])) >> 0]
    else:  # the disturbance moves x, not the model state x_hat: it enters the pair as [w; 0]
        dist = [T @ np.concatenate([w, np.zeros(n)]) / np.sqrt(spec.c2) for w in _disturbance_vertices(spec)]
        inv = _rpi_lmis(cp, Qw, g, dist, spec.rho_o**2, mg)
    cons = [
        *inv,
        _sym(cp, spec.c2 * Dw @ Qw @ Dw.T) << mg * spec.delta**2 * np.eye(Dw.shape[0]),
        # S_O contains {x_s' Qs^-1 x_s / a + e_w' Be^-1 e_w <= 1}, hence S x {e : e' Be^-1 e <= 1 - 1/a}
        Qw - cp.bmat([[a * Qs, np.zeros((n, n))], [np.zeros((n, n)), Be]]) >> 0,
    ]
    cons += [
        _sym(cp, cp.bmat([[np.array([[mg / spec.c2]]), Yw[i : i + 1, :]], [Yw[i : i + 1, :].T, Qw]])) >> 0
        for i in range(m)
    ]
    for z in _product_vertices(spec.secret_set, spec.xhat0_set):
        wz = (T @ z).reshape(N, 1)
        cons.append(_sym(cp, cp.bmat([[np.array([[spec.c2 * mg]]), wz.T], [wz, Qw]])) >> 0)
    t0 = time.perf_counter()
    prob = cp.Problem(cp.Maximize(cp.log_det(Be)), cons)
    _solve(cp, prob, spec.solver)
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
        "guaranteed_error_halfwidths": [round(float(v), 6) for v in np.sqrt(np.diag(room))],
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return Qo, Ko, info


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
    return Box(-w, w).vertices()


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


def _product_vertices(a: Box, b: Box) -> Array:
    va, vb = a.vertices(), b.vertices()
    return np.array([np.concatenate([x, y]) for x in va for y in vb])


def synthesize(spec: ProblemSpec) -> dict[str, Any]:
    """Solve both SDP stages and return the certificate JSON object (not yet verified)."""
    cp = _import_cvxpy()
    if not (0.0 < spec.rho <= 1.0 and 0.0 < spec.rho_o <= 1.0):
        raise ConfigError("spec: synthesis.rho and rho_o must be in (0, 1]")
    if not 0.0 <= spec.margin < 0.5:
        raise ConfigError("spec: synthesis.margin must be in [0, 0.5)")
    Q, K, info1 = _stage1(cp, spec)
    Qo, Ko, info2 = _stage2(cp, spec, Q, K)
    obj: dict[str, Any] = {
        "format": FORMAT,
        "name": spec.name,
        "description": spec.description,
        "model": {"dt": spec.dt, "A": spec.A.tolist(), "B": spec.B.tolist(), "C": spec.C.tolist()},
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
            "solver": spec.solver,
            "rho": spec.rho,
            "rho_o": spec.rho_o,
            "robust_w": list(spec.robust_w) if spec.robust_w is not None else None,
            "coverage": spec.coverage,
            "margin": spec.margin,
            "stage1": info1,
            "stage2": info2,
        },
    }
    if spec.robust_w is not None:
        obj["robust"] = {
            "w_bound": list(spec.robust_w),
            "meaning": "S and S_O are invariant under the fallbacks for x+ = A x + B u + w, |w_i| <= w_bound_i",
        }
    parse_certificate(obj)  # shape-check before anyone saves it
    return obj
