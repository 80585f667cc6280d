"""The mismatch budget of a certificate: what a real vehicle may do differently from the model.

Numpy only (the verifier uses it). A certificate (or spec) may state, in its ``mismatch`` section:

==============  ===============================================================================
key             meaning
==============  ===============================================================================
process_w       n numbers >= 0: per-step additive disturbance on the true state,
                x(k+1) = A x(k) + B u(k) + w(k), |w_i| <= process_w_i (wind, gusts, rounding)
estimate_e      n numbers >= 0: the guard decides on a measured state x_m = x + e with
                |e_i| <= estimate_e_i (the true state x is what must stay safe)
delay           s, in [0, dt): each setpoint applies up to ``delay`` after its step starts
                (the previous one acts meanwhile)
tau_range       [lo, hi] with lo <= tau <= hi (lag model only): the true response time
                constant may be anywhere in it
==============  ===============================================================================

How each source enters the fallback closed loop (the proof obligation of ``cert verify``). The
true state under the fallback u = K x_m = K (x + e) of the lag model with time constant tau' is

    x+ = A(tau') x + B(tau') K (x + e) + w + Gamma(d) (u(k-1) - u(k)).

Tau.  Per axis, with a(s) = u + (a - u) e^(-s/tau) over the step, x+ = A_di x + b_di u + c(tau) (a - u)
with c(tau) = [tau^2 (x - 1 + e^-x), tau (1 - e^-x), e^-x], x = dt / tau (see certificates.model).
So A(tau') = A + dC E_a and B(tau') = B - dC with dC = B - B(tau') (n x m, one column per axis,
non-zero on that axis' three states) and E_a the m x n selection of the achieved accelerations.
Each entry of c is increasing in tau (d/dtau of tau (1 - e^-x) is 1 - e^-x (1 + x) > 0; of
tau^2 (x - 1 + e^-x) it is tau (x (1 + e^-x) - 2 (1 - e^-x)) > 0, i.e. x coth(x/2) > 2; e^-x is
increasing), so over tau' in [lo, hi] every entry of dC lies between its values at lo and hi: the
closed loop lies in the polytope M(delta) = M0 + sum_j delta_j F_j, F_j = e_i (E_a - K)_k for the
entry (i, k) of dC, delta_j in [lo_j, hi_j] (:func:`tau_directions`).

Delay.  With u(k-1) acting on [0, d) and u(k) on [d, dt), the exact solution adds
Gamma(d) (u(k-1) - u(k)), Gamma(d) = int_{dt-d}^{dt} e^(A_c s) B_c ds = B_zoh(dt) - B_zoh(dt - d).
The integrand e^(A_c s) B_c is >= 0 entrywise for both model kinds (double integrator [s, 1]; lag
[s - tau (1 - e^(-s/tau)), 1 - e^(-s/tau), e^(-s/tau) / tau]), so every entry of Gamma(d) is >= 0 and
increasing in d: |Gamma(d) du|_i <= sum_k Gamma_ik(delay) |du_k| with |du_k| <= upper_k - lower_k of U
(both inputs are in U) (:func:`delay_bound`). A per-state box, added to process_w.

Estimate error.  B(tau') K e = B K e - dC K e. B K e is a zonotope with generators B K_j e_j
(j = 1..n); the product term is bounded by the box |dC|max (|K| e) and added to process_w. For S_O
the witness fallback sees the same x_m: x_hat+ = A x_hat + B Ko [x + e; x_hat], so z = [x; x_hat]
gets the generators [B K_j; B Ko_x,j] e_j.

Altogether (:func:`fallback_uncertainty`): z+ = M(delta) z + d, d in the zonotope with generators
diag(w_eff) (on x) and the e-generators above, w_eff = process_w + delay_bound + |dC|max |K| e.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.model import DOUBLE_INTEGRATOR, LAG_DOUBLE_INTEGRATOR, double_integrator, lag_closed_form

__all__ = [
    "MISMATCH_KEYS",
    "Mismatch",
    "ModelInfo",
    "Uncertainty",
    "delay_bound",
    "fallback_uncertainty",
    "mismatch_problems",
    "model_info",
    "parse_mismatch",
    "tau_directions",
    "true_step",
    "w_effective",
]

Array = NDArray[np.float64]
MISMATCH_KEYS = ("process_w", "estimate_e", "delay", "tau_range")


@dataclass(frozen=True)
class Mismatch:
    """A parsed mismatch budget (see the module docstring)."""

    process_w: Array
    estimate_e: Array
    delay: float = 0.0
    tau_range: tuple[float, float] | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"process_w": self.process_w.tolist(), "estimate_e": self.estimate_e.tolist(),
                               "delay": self.delay}
        if self.tau_range is not None:
            out["tau_range"] = list(self.tau_range)
        return out

    def scaled(self, s: float) -> Mismatch:
        """Every source times s (tau_range about tau is scaled by the caller, who knows tau)."""
        return Mismatch(self.process_w * s, self.estimate_e * s, self.delay * s, self.tau_range)


@dataclass(frozen=True)
class ModelInfo:
    kind: str
    dt: float
    tau: float | None
    axes: int | None

    @property
    def continuous(self) -> bool:
        """A kind whose continuous form is known (needed for the delay)."""
        return self.kind in (DOUBLE_INTEGRATOR, LAG_DOUBLE_INTEGRATOR) and self.axes is not None


def model_info(model: Mapping[str, Any], n: int) -> ModelInfo:
    """The kind, dt, tau and axes of a certificate's or spec's ``model`` table (n = state count)."""
    kind = str(model.get("kind", "linear"))
    dt = float(model.get("dt", 0.0))
    tau = model.get("tau")
    tau_f = float(tau) if isinstance(tau, int | float) and not isinstance(tau, bool) else None
    axes: int | None = None
    if kind == DOUBLE_INTEGRATOR and n % 2 == 0:
        axes = n // 2
    elif kind == LAG_DOUBLE_INTEGRATOR and n % 3 == 0:
        axes = n // 3
    return ModelInfo(kind, dt, tau_f, axes)


def mismatch_problems(raw: Any, n: int | None, info: ModelInfo | None, where: str = "mismatch",
                      certificate: bool = False) -> list[str]:
    """One line per problem of a ``mismatch`` table, each naming its key and the rule it breaks
    (``certificate``: also allow the free-text ``meaning`` a certificate carries)."""
    out: list[str] = []
    if not isinstance(raw, Mapping):
        return [f"{where}: must be a table with {', '.join(MISMATCH_KEYS)}"]
    for key in raw:
        if key not in MISMATCH_KEYS and not (certificate and key == "meaning"):
            out.append(f"{where}.{key}: unknown key (known: {', '.join(MISMATCH_KEYS)})")
    for key in ("process_w", "estimate_e"):
        if key not in raw:
            out.append(f"{where}.{key}: missing (one bound >= 0 per state; 0 where none)")
            continue
        v = raw[key]
        if not isinstance(v, list) or not all(isinstance(t, int | float) and not isinstance(t, bool) for t in v):
            out.append(f"{where}.{key}: must be a list of numbers (one per state)")
        elif n is not None and len(v) != n:
            out.append(f"{where}.{key}: must have {n} numbers (one per state), got {len(v)}")
        elif not all(math.isfinite(t) and t >= 0 for t in v):
            out.append(f"{where}.{key}: every bound must be finite and >= 0")
    d = raw.get("delay", 0.0)
    if not isinstance(d, int | float) or isinstance(d, bool) or not math.isfinite(d) or d < 0:
        out.append(f"{where}.delay: must be a number of seconds >= 0")
    elif info is not None and d > 0:
        if not info.continuous:
            out.append(f"{where}.delay: needs a model of kind {DOUBLE_INTEGRATOR} or {LAG_DOUBLE_INTEGRATOR} "
                       "(the delay is bounded through the continuous model)")
        elif not d < info.dt:
            out.append(f"{where}.delay: must be < model.dt = {info.dt:g} (a setpoint applies within its step)")
    if "tau_range" in raw:
        tr = raw["tau_range"]
        if info is not None and info.kind != LAG_DOUBLE_INTEGRATOR:
            out.append(f"{where}.tau_range: only for model.kind = {LAG_DOUBLE_INTEGRATOR!r}")
        elif (not isinstance(tr, list) or len(tr) != 2
              or not all(isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) for t in tr)):
            out.append(f"{where}.tau_range: must be [lo, hi], two finite numbers")
        elif not 0 < tr[0] <= tr[1]:
            out.append(f"{where}.tau_range: must have 0 < lo <= hi, got {tr}")
        elif info is not None and info.tau is not None and not tr[0] <= info.tau <= tr[1]:
            out.append(f"{where}.tau_range: must contain model.tau = {info.tau:g}, got {tr}")
    return out


def parse_mismatch(raw: Mapping[str, Any]) -> Mismatch:
    """A Mismatch from a table that :func:`mismatch_problems` found no problem in."""
    tr = raw.get("tau_range")
    return Mismatch(np.array(raw["process_w"], dtype=np.float64), np.array(raw["estimate_e"], dtype=np.float64),
                    float(raw.get("delay", 0.0)), (float(tr[0]), float(tr[1])) if tr is not None else None)


def delay_bound(info: ModelInfo, delay: float, du: Array, tau_range: tuple[float, float] | None = None) -> Array:
    """Per-state bound of Gamma(d) (u(k-1) - u(k)) over d in [0, delay], |du_k| <= du_k, for the true
    time constant anywhere in ``tau_range`` (module docstring).

    Gamma(d) = int_{dt-d}^{dt} g(s) ds with g(s) = e^(A_c s) B_c >= 0, so 0 <= Gamma_i(d) <= delay *
    max g_i over s in [dt - delay, dt] and the time constants. Double integrator: g = [s, 1], so the
    exact Gamma(delay) = [dt^2 - (dt - delay)^2] / 2, delay. Lag model, per axis with y = s / tau:
    g_p = s - tau (1 - e^-y) and g_v = 1 - e^-y increase in s and decrease in tau (d/dtau is
    -(1 - e^-y (1 + y)) < 0, resp. -y e^-y / tau < 0): largest at s = dt, tau = lo; g_a = e^-y / tau
    decreases in s, and in tau it increases below tau = s and decreases above: largest at
    s0 = dt - delay, tau = s0 clipped into [lo, hi]."""
    m = int(info.axes or 0)
    per = 3 if info.kind == LAG_DOUBLE_INTEGRATOR else 2
    if delay <= 0 or not info.continuous:
        return np.zeros(per * m)
    dt = info.dt
    if info.kind == LAG_DOUBLE_INTEGRATOR:
        assert info.tau is not None
        lo, hi = tau_range if tau_range is not None else (info.tau, info.tau)
        one_m = -math.expm1(-dt / lo)
        s0 = dt - delay
        ts = min(max(s0, lo), hi)
        g = np.array([dt - lo * one_m, one_m, math.exp(-s0 / ts) / ts]) * delay
    else:
        g = np.array([(dt * dt - (dt - delay) ** 2) / 2.0, delay])
    gamma = np.kron(np.eye(m), g.reshape(per, 1))
    return np.asarray(gamma @ np.asarray(du, dtype=np.float64) * (1.0 + 1e-12), dtype=np.float64)


def tau_directions(info: ModelInfo, tau_range: tuple[float, float] | None) -> list[tuple[int, int, float, float]]:
    """(i, k, lo, hi): entry (i, k) of dC = B - B(tau') ranges over [lo, hi] for tau' in tau_range."""
    if tau_range is None or info.kind != LAG_DOUBLE_INTEGRATOR or info.tau is None or info.axes is None:
        return []
    B0 = lag_closed_form(info.dt, info.tau, info.axes)[1]
    ends = [B0 - lag_closed_form(info.dt, t, info.axes)[1] for t in tau_range]
    lo = np.minimum(np.minimum(ends[0], ends[1]), 0.0)
    hi = np.maximum(np.maximum(ends[0], ends[1]), 0.0)
    pad = 1e-12 * np.maximum(np.abs(lo), np.abs(hi))  # rounding of the closed form
    out = []
    for i, k in zip(*np.nonzero((hi - lo) > 0), strict=True):
        out.append((int(i), int(k), float(lo[i, k] - pad[i, k]), float(hi[i, k] + pad[i, k])))
    return out


def accel_selection(info: ModelInfo, n: int, m: int) -> Array:
    """E_a (m x n): row k picks axis k's achieved acceleration (lag model; zeros otherwise)."""
    E = np.zeros((m, n))
    if info.kind == LAG_DOUBLE_INTEGRATOR:
        for k in range(m):
            E[k, 3 * k + 2] = 1.0
    return E


@dataclass(frozen=True)
class Uncertainty:
    """z+ = (M0 + sum_j delta_j F_j) z + G s, delta_j in [lo_j, hi_j], s in [-1, 1]^r."""

    M0: Array
    F: tuple[Array, ...]
    lo: Array
    hi: Array
    G: Array  # N x r generators

    def vertices_delta(self, idx: list[int]) -> Array:
        """All corners of the box of the deltas ``idx`` (one row each)."""
        if not idx:
            return np.zeros((1, 0))
        grid = np.meshgrid(*[(self.lo[j], self.hi[j]) for j in idx], indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=1)


def dc_max(info: ModelInfo, mm: Mismatch, n: int, m: int) -> Array:
    """|dC| max per entry (n x m)."""
    out = np.zeros((n, m))
    for i, k, lo, hi in tau_directions(info, mm.tau_range):
        out[i, k] = max(abs(lo), abs(hi))
    return out


def w_effective(info: ModelInfo, mm: Mismatch, eta: Array, du: Array, n: int, m: int) -> Array:
    """process_w + delay_bound + |dC|max eta (eta_k >= |K_k e| over the estimate-error box)."""
    w = np.asarray(mm.process_w, dtype=np.float64) + dc_max(info, mm, n, m) @ np.asarray(eta, dtype=np.float64)
    if mm.delay > 0:
        w = w + delay_bound(info, mm.delay, du, mm.tau_range)
    return w


def fallback_uncertainty(A: Array, B: Array, K: Array, info: ModelInfo, mm: Mismatch, du: Array,
                         Ko: Array | None = None) -> Uncertainty:
    """The closed loop of the true state under the fallback(s) with the whole budget (docstring).

    Ko None: x-space (S, under u = K x_m). Ko given: z = [x; x_hat] (S_O, x under K x_m, x_hat under
    Ko [x_m; x_hat])."""
    n, m = A.shape[0], B.shape[1]
    Ea = accel_selection(info, n, m)
    eta = np.abs(K) @ mm.estimate_e
    w = w_effective(info, mm, eta, du, n, m)
    dirs = tau_directions(info, mm.tau_range)
    Fs: list[Array] = []
    for i, k, _, _ in dirs:
        f = np.zeros((n, n))
        f[i, :] = Ea[k] - K[k]  # (dA + dB K): dA = e_i E_a[k], dB = -e_i e_k'
        Fs.append(f)
    lo = np.array([d[2] for d in dirs])
    hi = np.array([d[3] for d in dirs])
    wcols = [np.eye(n)[:, i] * w[i] for i in range(n) if w[i] > 0]
    ecols = [(B @ K[:, j]) * mm.estimate_e[j] for j in range(n) if mm.estimate_e[j] > 0]
    if Ko is None:
        G = np.array(wcols + ecols).T if wcols or ecols else np.zeros((n, 0))
        return Uncertainty(A + B @ K, tuple(Fs), lo, hi, G.reshape(n, -1))
    N = 2 * n
    M0 = np.vstack([np.hstack([A + B @ K, np.zeros((n, n))]), np.hstack([np.zeros((n, n)), A]) + B @ Ko])
    Fz = []
    for f in Fs:
        fz = np.zeros((N, N))
        fz[:n, :n] = f
        Fz.append(fz)
    cols = [np.concatenate([c, np.zeros(n)]) for c in wcols]
    Kox = Ko[:, :n]
    cols += [np.concatenate([B @ K[:, j], B @ Kox[:, j]]) * mm.estimate_e[j] for j in range(n)
             if mm.estimate_e[j] > 0]
    G = np.array(cols).T if cols else np.zeros((N, 0))
    return Uncertainty(M0, tuple(Fz), lo, hi, G.reshape(N, -1))


def true_step(info: ModelInfo, x: Array, u: Array, u_prev: Array, tau: float | None, d: float, w: Array) -> Array:
    """One step of a vehicle inside the budget: the model (time constant ``tau`` for the lag model)
    with ``u_prev`` still acting for the first ``d`` s (0 <= d < dt), then ``u``, plus ``w``: exactly
    x+ = A x + B u + Gamma(d) (u_prev - u) + w (module docstring). For campaigns and tests."""
    if not info.continuous or info.axes is None:
        raise ValueError(f"model kind {info.kind!r} has no continuous form to simulate the delay with")
    if not 0.0 <= d < info.dt:
        raise ValueError(f"delay {d!r} must be in [0, dt)")
    if info.kind == LAG_DOUBLE_INTEGRATOR:
        t = info.tau if tau is None else tau
        assert t is not None
        A, B = lag_closed_form(info.dt, t, info.axes)
        Bl = lag_closed_form(info.dt - d, t, info.axes)[1]
    else:
        A, B = double_integrator(info.dt, info.axes)
        Bl = double_integrator(info.dt - d, info.axes)[1]
    return np.asarray(A @ x + B @ u + (B - Bl) @ (u_prev - u) + w, dtype=np.float64)
