"""``safesec cert fit``: identify the mismatch budget of a vehicle from flight logs.

    fit = fit_logs(["truth.mcap", "guard.mcap"], dt=0.1, quantile=0.999)
    fit.to_json()   # {"tau": [per axis], "process_w": [per state], "estimate_e": [per state], "samples": N, ...}
    fit.spec_section()   # the TOML to paste into a spec

Inputs: the simulator's truth log (``/sim/truth`` every physics step: ``t``, ``x`` = [p_n, v_n,
p_e, v_e(, p_d, v_d)], or in the lag layout [p_n, v_n, a_n, p_e, v_e, a_e(, p_d, v_d, a_d)] when the
sim flew a response-lag certificate, ``accel`` = the achieved horizontal acceleration [a_n, a_e],
``accel_z`` the vertical one) and, optionally, the guard's log (``/guard/step`` every period: ``t``,
``x_measured`` in the same layout as the truth's, ``u``). The layout is the lag one when ``x`` holds
``accel`` at indices 2 and 5 in every record, with three axes when it also holds ``accel_z`` at 8
(a px4_lag_3d flight: tau, process_w and estimate_e then per axis north, east and down; otherwise
north and east). Only the flight is used (records armed in OFFBOARD).

Time constant, from the truth alone. Between two setpoint switches the command u is constant and the
first-order response gives, at the physics step h, a(j+1) - u = phi (a(j) - u), phi = e^(-h/tau), so
da(j+1) = phi da(j) for consecutive differences da(j) = a(j+1) - a(j) that do not straddle a switch.
The estimate is phi = the median of da(j+1) / da(j) over the pairs with |da(j)| above the noise floor
(a switch spoils at most two ratios per period, a minority the median ignores), tau = -h / ln(phi),
per axis. Fewer than MIN_RATIOS usable ratios (no lag: a jumps at the switches only): tau = 0.

Process disturbance, per state of the lag model [p, v, a] per axis, at the certificate's period dt:
the one-step residual of the truth sampled at the guard's decision times, r(k) = x(k+1) - A x(k) -
B u(k), with A, B the ZOH of (dt, tau) and u(k) the guard's applied input (without a guard log: the
command recovered from the truth, u = (a(j+1) - phi a(j)) / (1 - phi), median over the period). The
bound is the ``quantile`` of |r_i| (the maximum is reported too). It holds the wind, the gusts, the
delay's effect and everything else the model does not describe.

Estimate error (needs the guard log): |x_measured(k) - x_true(t_k)| per state, the same quantile. A
guard log in the lag layout carries the guard's a_hat (tracked through its model, or measured from
ATTITUDE), so the entry of a is measured against the truth's a as p and v are; a log without it
leaves that entry 0 (the guard's model error is then in process_w).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import ConfigError
from certificates.model import lag_integrator

__all__ = ["MIN_RATIOS", "Fit", "fit_logs", "fit_records", "read_records"]

Array = NDArray[np.float64]
#: Fewest usable acceleration-difference ratios for a time constant (else: no lag seen, tau = 0).
MIN_RATIOS = 20


@dataclass(frozen=True)
class Fit:
    tau: list[float]
    process_w: list[float]
    estimate_e: list[float]
    samples: int
    quantile: float
    dt: float
    process_w_max: list[float] = field(default_factory=list)
    estimate_e_max: list[float] = field(default_factory=list)
    tau_ratios: list[int] = field(default_factory=list)
    estimate_samples: int = 0
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "tau": self.tau, "process_w": self.process_w, "estimate_e": self.estimate_e, "samples": self.samples,
            "quantile": self.quantile, "dt": self.dt, "process_w_max": self.process_w_max,
            "estimate_e_max": self.estimate_e_max, "tau_ratios": self.tau_ratios,
            "estimate_samples": self.estimate_samples, "notes": self.notes,
        }

    def spec_section(self) -> str:
        def fmt(v: Sequence[float]) -> str:
            return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"

        tau = max(self.tau) if self.tau else 0.0
        lines = [
            f"# safesec cert fit: {self.samples} steps of dt = {self.dt:g} s, bounds at the {self.quantile:g} quantile"
            f" (max: process_w {fmt(self.process_w_max)}, estimate_e {fmt(self.estimate_e_max)})",
            "[model]",
            'kind = "lag_double_integrator"',
            f"tau = {tau:.4g}   # per axis {fmt(self.tau)}",
            "[mismatch]",
            f"process_w = {fmt(self.process_w)}",
            f"estimate_e = {fmt(self.estimate_e)}",
        ]
        return "\n".join(lines)


def read_records(paths: Iterable[str | Path]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(/sim/truth records, /guard/step records) of MCAP files, each sorted by ``t``. ConfigError
    (one line) for a file that cannot be read."""
    from mcap.reader import make_reader

    truth: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    for p in paths:
        try:
            with open(p, "rb") as fh:
                reader = make_reader(fh)
                for _schema, channel, message in reader.iter_messages(topics=["/sim/truth", "/guard/step"]):
                    try:
                        rec = json.loads(message.data)
                    except (ValueError, UnicodeDecodeError):
                        continue
                    if isinstance(rec, dict):
                        (truth if channel.topic == "/sim/truth" else steps).append(rec)
        except OSError as err:
            raise ConfigError(f"cert fit: {p}: cannot read ({err.strerror or err})") from err
        except Exception as err:  # the mcap reader raises its own errors on damaged files
            raise ConfigError(f"cert fit: {p}: not a readable MCAP file ({type(err).__name__}: {err})") from err

    def key(r: Mapping[str, Any]) -> float:
        t = r.get("t")
        return float(t) if isinstance(t, int | float) and not isinstance(t, bool) else math.inf

    return sorted(truth, key=key), sorted(steps, key=key)


def _flight(truth: list[dict[str, Any]]) -> list[dict[str, Any]]:
    fl = [r for r in truth if r.get("armed") and r.get("mode") == "OFFBOARD"]
    return fl if len(fl) > 10 else truth


def _lag_layout(truth: list[dict[str, Any]]) -> int:
    """The axes of the truth's ``x`` in the lag layout [p, v, a] per axis (``accel`` at indices 2
    and 5 of every record, and ``accel_z`` at 8 in every 9-value record: 3), or 0 for another layout
    (the double integrator's 6-value layout holds positions at 2 and 5)."""
    axes = 0
    for r in truth:
        x, a = r.get("x"), r.get("accel")
        if not (isinstance(x, list) and isinstance(a, list) and len(a) == 2):
            continue
        if len(x) not in (6, 9) or x[2] != a[0] or x[5] != a[1]:
            return 0
        three = len(x) == 9 and r.get("accel_z") is not None and x[8] == r.get("accel_z")
        if axes and axes != (3 if three else 2):
            return 0
        axes = 3 if three else 2
    return axes


def _state(x: list[float], a: list[float], axes: int) -> list[float]:
    """[p, v, a] per axis of a truth record (``x`` in the lag layout of ``axes``, or [p_n, v_n, p_e,
    v_e, ...] with ``accel`` [a_n, a_e]: two axes)."""
    if axes:
        return x[: 3 * axes]
    return [x[0], x[1], a[0], x[2], x[3], a[1]] if len(x) >= 4 and len(a) == 2 else []


def _pva(x: list[float], axes: int) -> list[float]:
    """[p, v, a] per axis of a guard ``x_measured`` (a nan where it has none), [] if short."""
    if axes and len(x) >= 3 * axes:
        return x[: 3 * axes]
    if not axes and len(x) >= 4:
        return [x[0], x[1], math.nan, x[2], x[3], math.nan]
    return []


def _tau(a: Array, h: float) -> tuple[float, int]:
    """Median-ratio estimate of tau from achieved accelerations a (one axis) at step h (docstring)."""
    da = np.diff(a)
    if da.size < 3:
        return 0.0, 0
    floor = 1e-9 + 1e-4 * float(np.max(np.abs(da)))
    num, den = da[1:], da[:-1]
    ok = (np.abs(den) > floor) & (np.abs(num) > floor * 1e-3)
    r = num[ok] / den[ok]
    r = r[(r > 0.0) & (r < 1.0)]
    if r.size < MIN_RATIOS:
        return 0.0, int(r.size)
    phi = float(np.median(r))
    return -h / math.log(phi), int(r.size)


def _quant(v: Array, q: float) -> list[float]:
    if v.size == 0:
        return []
    return [float(x) for x in np.quantile(np.abs(v), q, axis=0)]


def fit_records(truth: list[dict[str, Any]], steps: list[dict[str, Any]], dt: float = 0.1,
                quantile: float = 0.999) -> Fit:
    """The fit of :mod:`certificates.fit` from decoded records (see the module docstring)."""
    if not (0.5 <= quantile <= 1.0):
        raise ConfigError(f"cert fit: quantile must be in [0.5, 1], got {quantile!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ConfigError(f"cert fit: dt must be > 0, got {dt!r}")
    fl = _flight(truth)
    lag = _lag_layout(fl)
    axes = lag or 2
    n = 3 * axes
    rows = []
    for r in fl:
        x, a, t = r.get("x"), r.get("accel"), r.get("t")
        try:
            sv = _state([float(v) for v in x], [float(v) for v in a], lag)  # type: ignore[union-attr]
            tv = float(t)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
        if len(sv) == n and all(map(math.isfinite, [*sv, tv])):
            rows.append([tv, *sv])
    if len(rows) < 20:
        raise ConfigError(f"cert fit: {len(rows)} usable /sim/truth records in the flight; need at least 20")
    R = np.array(rows)
    t = R[:, 0]
    h = float(np.median(np.diff(t)))
    if not h > 0:
        raise ConfigError("cert fit: /sim/truth times do not increase")
    S = R[:, 1:]  # state [p, v, a] per axis, at every physics step
    taus, counts = [], []
    for i in range(axes):
        tau_i, c = _tau(S[:, 3 * i + 2], h)
        taus.append(tau_i)
        counts.append(c)
    notes: list[str] = []
    if any(v == 0.0 for v in taus):
        notes.append(f"no first-order response seen on some axis (usable ratios {counts}): tau 0 there")
    tau = max(taus)

    def at(tq: float) -> Array:
        j = int(np.clip(np.searchsorted(t, tq), 0, len(t) - 1))
        if j > 0 and abs(t[j - 1] - tq) <= abs(t[j] - tq):
            j -= 1
        return S[j]

    # decision times and inputs: the guard's, else one per dt from the truth
    usable = []
    for s in steps:
        try:
            tk = float(s["t"])
            u = [float(v) for v in s["u"]][:axes]
            xm = _pva([float(v) for v in s.get("x_measured") or s.get("x") or []], lag)
        except (KeyError, TypeError, ValueError):
            continue
        if len(u) == axes and t[0] <= tk <= t[-1] and all(map(math.isfinite, [tk, *u])):
            usable.append((tk, u, xm))
    if usable:
        times = np.array([u[0] for u in usable])
        U = np.array([u[1] for u in usable])
    else:
        notes.append("no guard log: inputs recovered from the truth, estimate error not measured (zeros)")
        times = np.arange(t[0], t[-1] - dt, dt)
        U = np.zeros((len(times), axes))
        if tau > 0:
            phi = math.exp(-h / tau)
            for k, tk in enumerate(times):
                sel = (t > tk) & (t <= tk + dt)
                idx = np.nonzero(sel)[0]
                idx = idx[idx > 0]
                for i in range(axes):
                    a = S[:, 3 * i + 2]
                    est = (a[idx] - phi * a[idx - 1]) / (1.0 - phi)
                    U[k, i] = float(np.median(est)) if est.size else 0.0
        else:
            for k, tk in enumerate(times):
                U[k] = at(tk + dt)[2::3]
    if tau > 0:
        A, B = lag_integrator(dt, tau, axes)
    else:  # no lag: a follows u at once; the [p, v, a] model with a = u
        from certificates.model import double_integrator

        Ad, Bd = double_integrator(dt, 1)
        a3 = np.zeros((3, 3))
        a3[:2, :2] = Ad
        b3 = np.vstack([Bd, [[1.0]]])
        A = np.asarray(np.kron(np.eye(axes), a3), dtype=np.float64)
        B = np.asarray(np.kron(np.eye(axes), b3), dtype=np.float64)
    X = np.array([at(tk) for tk in times])
    res = X[1:] - X[:-1] @ A.T - U[:-1] @ B.T
    gaps = np.diff(times)
    res = res[np.abs(gaps - dt) <= 0.25 * dt]  # consecutive decisions only
    est = np.zeros((0, n))
    if usable:
        rows_e = []
        for tk, _u, xm in usable:
            if len(xm) == n:
                xt = at(tk)
                rows_e.append([xm[j] - xt[j] for j in range(n)])  # nan where a is not logged
        est = np.array(rows_e) if rows_e else est
    e_q = [0.0] * n
    e_max = [0.0] * n
    if est.shape[0]:
        for j in range(n):
            col = est[:, j]
            col = col[np.isfinite(col)]
            if col.size:
                e_q[j] = float(np.quantile(np.abs(col), quantile))
                e_max[j] = float(np.max(np.abs(col)))
        if not np.any(np.isfinite(est[:, 2])):
            notes.append("the guard log has no achieved acceleration: its estimate_e is left 0 (the guard's "
                         "model error is in process_w)")
    return Fit(
        tau=[float(v) for v in taus],
        process_w=_quant(res, quantile),
        estimate_e=e_q,
        samples=int(res.shape[0]),
        quantile=quantile,
        dt=dt,
        process_w_max=[float(v) for v in np.max(np.abs(res), axis=0)] if res.size else [],
        estimate_e_max=e_max,
        tau_ratios=counts,
        estimate_samples=int(est.shape[0]),
        notes=notes,
    )


def fit_logs(paths: Iterable[str | Path], dt: float = 0.1, quantile: float = 0.999) -> Fit:
    """Read the logs (:func:`read_records`) and fit (:func:`fit_records`)."""
    truth, steps = read_records(paths)
    if not truth:
        raise ConfigError("cert fit: no /sim/truth records in the logs (the simulator's --truth log is needed)")
    return fit_records(truth, steps, dt, quantile)
