"""Opacity checks of a run (paper Definition 2.4 and Theorem 3.6); pure numpy, no IO.

* :func:`witness_check` (guarded runs): the run is delta-approximate initial-state opaque if the
  recorded witness is a genuine non-secret run that stays within delta in output:
  x_hat(0) in X0 \\ Xs, every u_hat in U, x_hat(k+1) = A x_hat(k) + B u_hat(k) (the witness is
  *re-simulated* from x_hat(0) and the u_hat, so a tampered x_hat log cannot pass), and
  ||h(x_k) - h(x_hat_k)|| <= delta for every k (II.5).
* :class:`RevelationAudit` (runs without the guard, Theorem 3.6): P(k) over-approximates the set of
  states reachable in k steps from Proj(R') under any input in U; if the output y_k is farther than
  delta from C P(k) for some k, no non-secret run can explain the observations and the secret is
  revealed. For the linear model P(k) = A^k P0 (+) sum_{j<k} A^j B U is a zonotope (P0 a box
  containing Proj(R')), so C P(k) is a zonotope in output space; for q = 2 it is computed
  *exactly* as a convex polygon (a zonogon), for other q its interval hull is used: exact when
  every generator C A^j B e_i and C A^k g (g a generator of P0) lies along one output axis (axes
  that do not couple, as for the double integrator per axis of ``quadrotor_3d``; then C P(k) *is*
  a box), sound and looser otherwise (``exact`` says which). The sets do not depend on the run, so
  they are built once for k = 0..T and every run is audited against them with vectorised
  distances: 300 runs x 600 steps take well under a second.

Outputs from what a ground station receives (:func:`observed_outputs`, :func:`ned_state`): the
planar certificate's y = (p_n, p_e) are LOCAL_POSITION_NED's x and y; a three-axis certificate
(n = 6, y = (p_n, p_e, p_d)) measures p_d from a reference altitude, p_d = z_NED - z_ref with
z_ref = -(reference altitude above home) (``reference_altitude_m`` in the guard's
``/guard/config``, :data:`DEFAULT_REFERENCE_ALTITUDE_M` when absent). A response-lag certificate
(n = 6 planar or 9 three axes, [p, v, a] per axis) has the same outputs; its state takes the achieved
acceleration per axis besides (``accel`` of :func:`ned_state`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.format import Box, Certificate

__all__ = [
    "ReachableOutputs",
    "RevelationAudit",
    "WitnessResult",
    "axis_is_one_output",
    "is_lag",
    "ned_state",
    "nonsecret_start_box",
    "observed_outputs",
    "position_indices",
    "reference_altitude",
    "witness_check",
]

Array = NDArray[np.float64]

#: Float tolerance of the run checks (distances in metres, model residuals relative).
TOL = 1e-9


def position_indices(cert: Certificate) -> list[int]:
    """The state components the outputs y = C x pick (one nonzero per row of C): the positions.

    ValueError if a row of C mixes components (e.g. weighs a velocity)."""
    idx = []
    for row in np.asarray(cert.C):
        nz = np.flatnonzero(np.abs(row) > 0)
        if len(nz) != 1:
            raise ValueError(f"certificate {cert.name}: output row {row.tolist()} is not one state component")
        idx.append(int(nz[0]))
    return idx


def reference_altitude(config: Mapping[str, Any] | None) -> float | None:
    """``reference_altitude_m`` of a ``/guard/config`` record (top level or under ``options``);
    None when absent. ValueError if present but not a finite number."""
    if not isinstance(config, Mapping):
        return None
    opts = config.get("options")
    value = config.get("reference_altitude_m")
    if value is None and isinstance(opts, Mapping):
        value = opts.get("reference_altitude_m")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"reference_altitude_m {value!r} is not a finite number")
    return float(value)


def is_lag(cert: Certificate) -> bool:
    """A response-lag certificate (``model.kind = "lag_double_integrator"``: [p, v, a] per axis)."""
    model = cert.raw.get("model")
    return isinstance(model, dict) and model.get("kind") == "lag_double_integrator"


def ned_state(
    cert: Certificate,
    horizontal: Sequence[float],
    z_ned: float,
    vz_ned: float,
    reference_alt: float,
    accel: Sequence[float] | None = None,
) -> Array:
    """The certificate's state from a horizontal state [p_n, v_n, p_e, v_e] and the vertical
    z, vz (NED): n = 4 -> the horizontal state; n = 6 -> [..., p_d, v_d] with
    p_d = z_NED - z_ref, z_ref = -reference_alt, v_d = vz. A response-lag certificate (n = 6 planar,
    9 three axes): the same per axis with the achieved acceleration ``accel`` (one per axis) after
    each [p, v]. ValueError for any other n, or a lag certificate without ``accel``."""
    h = [float(v) for v in horizontal][:4]
    if len(h) != 4:
        raise ValueError("horizontal state needs [p_n, v_n, p_e, v_e]")
    axes = cert.m
    if is_lag(cert) and cert.n == 3 * axes and axes in (2, 3):
        pv = h + ([float(z_ned) + float(reference_alt), float(vz_ned)] if axes == 3 else [])
        if accel is None or len(accel) < axes:
            raise ValueError(f"certificate {cert.name}: a response-lag state needs the achieved acceleration per axis")
        out = []
        for i in range(axes):
            out += [pv[2 * i], pv[2 * i + 1], float(accel[i])]
        return np.array(out)
    if cert.n == 4:
        return np.array(h)
    if cert.n == 6:
        return np.array([*h, float(z_ned) + float(reference_alt), float(vz_ned)])
    raise ValueError(f"certificate {cert.name}: n = {cert.n}, only 4 (planar) or 6 (three axes) are observed")


def observed_outputs(cert: Certificate, p_n: float, p_e: float, z_ned: float, reference_alt: float) -> Array:
    """The position vector the outputs are taken of, from a LOCAL_POSITION_NED's x, y, z:
    (p_n, p_e) for a planar certificate, (p_n, p_e, z_NED - z_ref) for a three-axis one (the
    state components :func:`position_indices` names, in that order)."""
    if cert.m == 3 and cert.C.shape[0] == 3:
        return np.array([float(p_n), float(p_e), float(z_ned) + float(reference_alt)])
    return np.array([float(p_n), float(p_e)])


def axis_is_one_output(G: Array, rtol: float = 1e-12) -> bool:
    """Every column of G (output-space generators) has at most one nonzero component (relative
    to the column's largest): the zonotope they span is a box, its interval hull exactly."""
    A = np.abs(np.asarray(G, dtype=np.float64))
    if A.size == 0:
        return True
    floor = rtol * A.max(axis=0)
    return bool(np.all(np.sum(np.greater(A, floor), axis=0) <= 1))


@dataclass(frozen=True)
class WitnessResult:
    ok: bool
    reason: str
    max_output_distance: float
    first_violation: int | None


def _in_x0_minus_xs(cert: Certificate, x: Array) -> bool:
    in_x0 = cert.in_initial_set(x)
    s = cert.secret_set
    in_xs = bool(np.all(x >= s.lower) and np.all(x <= s.upper))
    return in_x0 and not in_xs


def witness_check(
    cert: Certificate, xs: Array, xhat0: Array, uhats: Array, *, from_start: bool = True
) -> WitnessResult:
    """Check the opacity witness of a run: states x_0..x_T, x_hat(0), inputs u_hat(0..T-1).

    ``from_start=False``: a run that does not begin at k = 0 (a log read from the middle of a flight),
    whose x_hat at its first step need not be in X0 \\ Xs; everything else is checked the same."""
    xs = np.asarray(xs, dtype=np.float64)
    uh = np.asarray(uhats, dtype=np.float64).reshape(-1, cert.m)
    xh0 = np.asarray(xhat0, dtype=np.float64)
    if xs.ndim != 2 or xs.shape[1] != cert.n or uh.shape[0] != xs.shape[0] - 1:
        return WitnessResult(False, "shapes: need T+1 states and T witness inputs", math.inf, 0)
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(uh)) and np.all(np.isfinite(xh0))):
        return WitnessResult(False, "non-finite values in the run", math.inf, 0)
    if from_start and not _in_x0_minus_xs(cert, xh0):
        return WitnessResult(False, "x_hat(0) is not in X0 \\ Xs", math.inf, 0)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    bad = np.nonzero(np.any((uh < lo) | (uh > hi), axis=1))[0]
    if bad.size:
        return WitnessResult(False, f"u_hat({int(bad[0])}) outside U", math.inf, int(bad[0]))
    xh = np.empty_like(xs)
    xh[0] = xh0
    for k in range(uh.shape[0]):
        xh[k + 1] = cert.A @ xh[k] + cert.B @ uh[k]
    dist = np.linalg.norm((xs - xh) @ cert.C.T, axis=1)
    over = np.nonzero(dist > cert.delta + TOL)[0]
    dmax = float(np.max(dist))
    if over.size:
        k = int(over[0])
        return WitnessResult(False, f"||h(x) - h(x_hat)|| = {dist[k]:.4g} > delta at k = {k}", dmax, k)
    return WitnessResult(True, "", dmax, None)


def nonsecret_start_box(cert: Certificate) -> Box:
    """A box containing Proj(R') (the non-secret starts that pair with some secret start).

    Proj(R') lies in X0 \\ Xs: the interval hull of the X0 boxes not inside Xs is a sound superset.
    """
    boxes = [b for b in cert.initial_set if not b.inside(cert.secret_set)]
    if not boxes:
        raise ValueError("X0 has no non-secret part")
    lo = np.min([b.lower for b in boxes], axis=0)
    hi = np.max([b.upper for b in boxes], axis=0)
    return Box(lo, hi)




def _merge_parallel(gens: list[Array]) -> list[Array]:
    """Sum parallel (or anti-parallel) 2-D generators: the zonogon is unchanged."""
    out: list[Array] = []
    for g in gens:
        if float(np.hypot(g[0], g[1])) == 0.0:
            continue
        for i, h in enumerate(out):
            cross = g[0] * h[1] - g[1] * h[0]
            if abs(cross) <= 1e-12 * float(np.hypot(*g)) * float(np.hypot(*h)):
                out[i] = h + g if g @ h >= 0 else h - g
                break
        else:
            out.append(np.array(g, dtype=np.float64))
    return out


def zonogon_vertices(center: Array, gens: list[Array]) -> Array:
    """Vertices (counter-clockwise) of the 2-D zonotope {c + sum b_i g_i, |b_i| <= 1}."""
    if not gens:
        return center.reshape(1, 2)
    G = np.array([g if (g[1] > 0 or (g[1] == 0 and g[0] > 0)) else -g for g in gens])
    order = np.argsort(np.arctan2(G[:, 1], G[:, 0]))
    G = G[order]
    start = center - G.sum(axis=0)
    pts = [start]
    for g in G:
        pts.append(pts[-1] + 2 * g)
    for g in G:
        pts.append(pts[-1] - 2 * g)
    return np.array(pts[:-1])


def _dist_to_polygon(P: Array, V: Array) -> Array:
    """Distances from points P (R,2) to the convex polygon with CCW vertices V (N,2); 0 inside."""
    if V.shape[0] == 1:
        return np.linalg.norm(P - V[0], axis=1)
    if V.shape[0] == 2:
        V = np.vstack([V, V[::-1]])
    A = V
    Bv = np.roll(V, -1, axis=0)
    E = Bv - A  # (N,2)
    AP = P[:, None, :] - A[None, :, :]  # (R,N,2)
    cross = E[None, :, 0] * AP[:, :, 1] - E[None, :, 1] * AP[:, :, 0]
    inside = np.all(cross >= -1e-12, axis=1)
    ee = np.sum(E * E, axis=1)
    t = np.clip(np.sum(AP * E[None], axis=2) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    closest = A[None] + t[:, :, None] * E[None]
    d = np.min(np.linalg.norm(P[:, None, :] - closest, axis=2), axis=1)
    return np.where(inside, 0.0, d)


class ReachableOutputs:
    """C P(k) of Theorem 3.6 one step at a time, k = 0, 1, 2, ... (the live form of the test).

    P(0) = P0 (a box containing Proj(R')), P(k+1) = A P(k) (+) B U: ``distance(Y)`` is the
    distance of outputs from C P(k) at the current k (exact zonogon for q = 2, interval hull
    otherwise) and ``advance()`` moves to k + 1. Memory does not grow with k (for q = 2 only the
    merged generators are kept), so a live observer can run for any length of flight;
    :class:`RevelationAudit` tabulates the same sets for k = 0..T. ``exact``: the distance is the
    distance from C P(k) itself (q = 2, or every generator so far along one output axis), not
    from a superset of it (the test is sound either way: a reveal is never claimed falsely).
    """

    def __init__(self, cert: Certificate, start_box: Box | None = None) -> None:
        self.cert = cert
        box = start_box or nonsecret_start_box(cert)
        half = (box.upper - box.lower) / 2.0
        self._G0 = np.diag(half)[:, half > 0]  # state generators of P0
        self._ucen = cert.input_box.center()
        self._uhalf = (cert.input_box.upper - cert.input_box.lower) / 2.0
        self.q = int(cert.C.shape[0])
        self.k = 0
        self._c = box.center().copy()
        self._Ak = np.eye(cert.n)
        self._AjB = cert.B.copy()
        self._input_gens: list[Array] = []  # output-space generators C A^j B (u_half e_i), merged
        self._input_abs = np.zeros(self.q)
        self.exact = True
        self._set_current()

    def _set_current(self) -> None:
        cy = self.cert.C @ self._c
        state_gens = self.cert.C @ self._Ak @ self._G0  # (q, g0)
        if self.q != 2 and self.exact and not axis_is_one_output(state_gens):
            self.exact = False
        self.center = cy
        rad = np.sum(np.abs(state_gens), axis=1) + self._input_abs
        self.hull_lo, self.hull_hi = cy - rad, cy + rad
        self.polygon: Array | None = None
        if self.q == 2:
            gens = _merge_parallel([*list(state_gens.T), *self._input_gens])
            self.polygon = zonogon_vertices(cy, gens)

    def advance(self) -> None:
        """k -> k + 1: c <- A c + B u_c, new input generators C A^k B diag(u_half)."""
        A, B, C = self.cert.A, self.cert.B, self.cert.C
        new = C @ self._AjB @ np.diag(self._uhalf)
        if self.q == 2:
            self._input_gens = _merge_parallel([*self._input_gens, *list(new.T)])
        elif self.exact and not axis_is_one_output(new):
            self.exact = False
        self._input_abs = self._input_abs + np.sum(np.abs(new), axis=1)
        self._c = A @ self._c + B @ self._ucen
        self._Ak = A @ self._Ak
        self._AjB = A @ self._AjB
        self.k += 1
        self._set_current()

    def distance(self, Y: Array) -> Array:
        """Distance of outputs Y (R, q) from C P(k) at the current k."""
        Y = np.atleast_2d(np.asarray(Y, dtype=np.float64))
        if self.polygon is not None:
            return _dist_to_polygon(Y, self.polygon)
        gap = np.maximum(self.hull_lo - Y, 0) + np.maximum(Y - self.hull_hi, 0)
        return np.linalg.norm(gap, axis=1)


class RevelationAudit:
    """Theorem 3.6 over T steps: precomputes C P(k), k = 0..T, then audits any number of runs."""

    def __init__(self, cert: Certificate, steps: int, start_box: Box | None = None) -> None:
        self.cert = cert
        self.steps = int(steps)
        q = cert.C.shape[0]
        self._q = q
        self.centers = np.empty((self.steps + 1, q))
        self.polygons: list[Array] = []
        self.hull_lo = np.empty((self.steps + 1, q))
        self.hull_hi = np.empty((self.steps + 1, q))
        reach = ReachableOutputs(cert, start_box)
        self.exact = True  # the distance is from C P(k) itself at every k (ReachableOutputs.exact)
        for k in range(self.steps + 1):
            if k:
                reach.advance()
            self.exact = self.exact and reach.exact
            self.centers[k] = reach.center
            self.hull_lo[k], self.hull_hi[k] = reach.hull_lo, reach.hull_hi
            if reach.polygon is not None:
                self.polygons.append(reach.polygon)

    def distances(self, k: int, Y: Array) -> Array:
        """Distance of outputs Y (R, q) at step k from C P(k)."""
        Y = np.atleast_2d(np.asarray(Y, dtype=np.float64))
        if self._q == 2:
            return _dist_to_polygon(Y, self.polygons[k])
        gap = np.maximum(self.hull_lo[k] - Y, 0) + np.maximum(Y - self.hull_hi[k], 0)
        return np.linalg.norm(gap, axis=1)

    def audit(self, runs: Array) -> tuple[NDArray[np.bool_], NDArray[np.int64], Array]:
        """Audit states ``runs`` of shape (R, T+1, n) (or (T+1, n)).

        Returns (revealed (R,) bool, first_k (R,) int, -1 if never, max distance (R,)).
        """
        X = np.asarray(runs, dtype=np.float64)
        if X.ndim == 2:
            X = X[None]
        R, T1, _ = X.shape
        if self.steps + 1 < T1:
            raise ValueError(f"run has {T1 - 1} steps, audit was built for {self.steps}")
        Y = X @ self.cert.C.T
        first = np.full(R, -1, dtype=np.int64)
        dmax = np.zeros(R)
        thr = self.cert.delta + TOL
        for k in range(T1):
            d = self.distances(k, Y[:, k, :])
            dmax = np.maximum(dmax, d)
            newly = (first < 0) & (d > thr)
            first[newly] = k
        return first >= 0, first, dmax
