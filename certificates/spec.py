"""Problem specs for ``safesec cert synth``: reading, checking before any SDP, and building.

    obj = read_spec("certificates/specs/quadrotor_2d.toml")   # ConfigError if unreadable
    problems = check_spec(obj)          # [] or one line per problem, each naming key and rule
    spec = build_spec(obj)              # a ProblemSpec (only after check_spec(obj) == [])
    spec = load_spec(path)              # all three; ConfigError naming the first problem

A spec is a TOML (or JSON) object with these keys (unknown keys are problems, with a did-you-mean):

=================  ===========================================================================
key                meaning
=================  ===========================================================================
name               short identifier of the certificate (required)
description        free text (optional)
delta              intruder precision, > 0 (II.7), (III.6)
model              ``{kind = "double_integrator", dt, axes}`` (A, B, C from :mod:`certificates.model`;
                   A, B may be given too and must then be its ZOH of dt; C defaults to the positions)
                   or ``{kind = "lag_double_integrator", dt, axes, tau}``: the response-lag model,
                   state [p, v, a] per axis (:mod:`certificates.model`; A, B if given must be its
                   ZOH of dt and tau)
                   or ``{kind = "linear", dt, A, B, C}`` (``kind`` may be omitted for "linear")
safe_box           ``{lower, upper}``, containing 0 strictly: the safe set |x| box (II.4) ...
safe_set           ... or ``{H}``: safe iff H x <= 1 row-wise (exactly one of the two)
input_box          ``{lower, upper}``, U, containing 0 strictly (the fallbacks are linear)
initial_set        list of ``{lower, upper}`` boxes, X0, inside the safe set
secret_set         ``{lower, upper}``, Xs, inside a box of X0 and inside the safe set
xhat0_set          ``{lower, upper}``, R_0's witness starts: inside a box of X0, off Xs (cd.4)
synthesis          options, all optional (table below)
mismatch           optional budget of what the real vehicle does differently from the model:
                   ``{process_w, estimate_e, delay, tau_range}`` (:mod:`certificates.mismatch`);
                   S and S_O are then made robustly invariant for all of it at once (instead of
                   ``synthesis.robust_w``, which states process_w alone)
=================  ===========================================================================

Synthesis options (:data:`SYNTHESIS_OPTIONS`):

==========  =======================  ========  ====================================================
option      range                    default   effect
==========  =======================  ========  ====================================================
rho         (0, 1]                   0.998     contraction of S under u = K x (III.3); with robust_w
                                               rho^2 is the S-procedure multiplier. Closer to 1:
                                               larger S; lower: more room for the disturbance term
rho_o       (0, 1]                   0.998     the same for S_O (III.5)
margin      [0, 0.5)                 1e-3      relative slack on every LMI so the answer verifies
                                               after rounding
coverage    (1, 1e6]                 4         stage 2 requires Proj_x(S_O) to hold ``coverage`` * S
                                               (in the x_s' Q^-1 x_s metric); lower trades the
                                               volume the AI may use for feasibility
robust_w    n numbers >= 0           none      per-step disturbance bound |w_i| of x+ = Ax+Bu+w;
                                               S and S_O are made robustly invariant for it
solver      name or list of names    CLARABEL  SDP solver(s): a list is an explicit fallback order,
                                               each use of a fallback is reported; a single name
                                               never falls back
relax       true / false             true      when a stage is infeasible, search coverage (stage 2)
                                               and rho / rho_o for values that are feasible; the
                                               values chosen are reported and recorded
decouple    true / false             true      when the model splits into decoupled axes (a double
                                               integrator), S and S_O are block diagonal per axis:
                                               exact by symmetry for symmetric boxes, and what
                                               makes 3D synthesis fast; false: full matrices
==========  =======================  ========  ====================================================
"""

from __future__ import annotations

import difflib
import heapq
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import ConfigError
from certificates.format import Box
from certificates.mismatch import Mismatch, mismatch_problems, model_info, parse_mismatch
from certificates.model import (
    DOUBLE_INTEGRATOR,
    LAG_DOUBLE_INTEGRATOR,
    double_integrator,
    lag_integrator,
    lag_mismatch,
    lag_position_output,
    position_output,
    zoh_mismatch,
)

__all__ = [
    "KNOWN_SOLVERS",
    "SYNTHESIS_OPTIONS",
    "ProblemSpec",
    "box_difference",
    "build_spec",
    "check_spec",
    "load_spec",
    "read_spec",
    "secret_cover_distance",
]

Array = NDArray[np.float64]

TOP_KEYS = ("name", "description", "delta", "model", "safe_box", "safe_set", "input_box",
            "initial_set", "secret_set", "xhat0_set", "synthesis", "mismatch")
MODEL_KEYS = ("kind", "dt", "axes", "tau", "A", "B", "C")
MODEL_KINDS = (DOUBLE_INTEGRATOR, LAG_DOUBLE_INTEGRATOR, "linear")
#: option -> (default, one-line rule). The docstring table above says what each one does.
SYNTHESIS_OPTIONS: dict[str, tuple[Any, str]] = {
    "rho": (0.998, "a number in (0, 1]"),
    "rho_o": (0.998, "a number in (0, 1]"),
    "margin": (1e-3, "a number in [0, 0.5)"),
    "coverage": (4.0, "a number in (1, 1e6]"),
    "robust_w": (None, "a list of n numbers >= 0 (one per state)"),
    "solver": ("CLARABEL", "a solver name or a list of names"),
    "relax": (True, "true or false"),
    "decouple": (True, "true or false"),
}
KNOWN_SOLVERS = ("CLARABEL", "SCS", "MOSEK", "CVXOPT", "COPT")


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
    #: Solvers in order; the second and later are an explicit, reported fallback.
    solvers: tuple[str, ...] = ("CLARABEL",)
    relax: bool = True
    #: Block-diagonal S and S_O per decoupled axis (see synthesis._axis_groups).
    decouple: bool = True
    #: "double_integrator", "lag_double_integrator" or "linear" (``model.kind`` in the certificate).
    kind: str = "linear"
    #: The lag model's response time constant (``model.tau``), None for the other kinds.
    tau: float | None = None
    #: The whole mismatch budget (process disturbance, estimate error, delay, tau range), or None.
    mismatch: Mismatch | None = None

    @property
    def solver(self) -> str:
        return self.solvers[0]


# --------------------------------------------------------------------------- reading


def read_spec(path: str | Path) -> dict[str, Any]:
    """The decoded TOML (``.toml``) or JSON object of a spec file. ConfigError (one line) if unreadable."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise ConfigError(f"spec {p}: cannot read ({reason})") from err
    try:
        obj = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"spec {p}: invalid TOML ({err})") from err
    except json.JSONDecodeError as err:
        raise ConfigError(f"spec {p}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}") from err
    if not isinstance(obj, dict):
        raise ConfigError(f"spec {p}: top level must be an object")
    return obj


def load_spec(path: str | Path) -> ProblemSpec:
    """Read, check and build a spec; ConfigError naming the first problem (and how many more)."""
    obj = read_spec(path)
    problems = check_spec(obj)
    if problems:
        more = f" (and {len(problems) - 1} more: safesec cert synth lists them)" if len(problems) > 1 else ""
        raise ConfigError(f"spec {path}: {problems[0].removeprefix('spec: ')}{more}")
    return build_spec(obj)


# --------------------------------------------------------------------------- checking


class _Problems:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def add(self, key: str, rule: str) -> None:
        self.lines.append(f"{key}: {rule}")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _unknown(pr: _Problems, obj: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
    for key in obj:
        if key in allowed:
            continue
        near = [k for k in allowed if k.lower() == str(key).lower()] or difflib.get_close_matches(
            str(key), list(allowed), n=1, cutoff=0.6)
        hint = f" (did you mean {near[0]!r}?)" if near else f" (known: {', '.join(allowed)})"
        pr.add(f"{where}{key}", f"unknown key{hint}")


def _num(pr: _Problems, obj: Mapping[str, Any], key: str, where: str, lo: float | None = None,
         hi: float | None = None, lo_open: bool = True, hi_open: bool = False) -> float | None:
    v = obj.get(key)
    name = f"{where}{key}"
    if not isinstance(v, int | float) or isinstance(v, bool):
        pr.add(name, f"must be a number, got {type(v).__name__ if v is not None else 'nothing'}")
        return None
    x = float(v)
    lo_t = f"{'>' if lo_open else '>='} {lo:g}" if lo is not None else ""
    hi_t = f"{'<' if hi_open else '<='} {hi:g}" if hi is not None else ""
    rng = " and ".join(t for t in (lo_t, hi_t) if t) or "finite"
    if not math.isfinite(x):
        pr.add(name, f"must be finite ({rng}), got {v!r}")
        return None
    if (lo is not None and (x <= lo if lo_open else x < lo)) or (hi is not None and (x >= hi if hi_open else x > hi)):
        pr.add(name, f"must be {rng}, got {v!r}")
        return None
    return x


def _matrix(pr: _Problems, v: Any, name: str) -> Array | None:
    if (not isinstance(v, list) or not v or not all(isinstance(r, list) and r for r in v)
            or len({len(r) for r in v}) != 1):
        pr.add(name, "must be a non-empty list of rows of equal length")
        return None
    if not all(_is_number(e) and math.isfinite(float(e)) for r in v for e in r):
        pr.add(name, "must hold finite numbers only")
        return None
    return np.array(v, dtype=np.float64)


def _vector(pr: _Problems, v: Any, name: str, dim: int | None) -> Array | None:
    if not isinstance(v, list) or not all(_is_number(e) for e in v):
        pr.add(name, "must be a list of numbers" if dim is None else f"must be a list of {dim} numbers")
        return None
    a = np.array(v, dtype=np.float64)
    if dim is not None and a.shape != (dim,):
        pr.add(name, f"must have {dim} numbers, got {len(v)}")
        return None
    if not np.all(np.isfinite(a)):
        pr.add(name, "must hold finite numbers only")
        return None
    return a


def _box(pr: _Problems, v: Any, name: str, dim: int | None) -> Box | None:
    if not isinstance(v, Mapping):
        pr.add(name, "must be a table {lower, upper}")
        return None
    _unknown(pr, v, ("lower", "upper"), f"{name}.")
    if "lower" not in v or "upper" not in v:
        pr.add(name, "needs both lower and upper")
        return None
    lo = _vector(pr, v["lower"], f"{name}.lower", dim)
    hi = _vector(pr, v["upper"], f"{name}.upper", dim)
    if lo is None or hi is None:
        return None
    if lo.shape != hi.shape:
        pr.add(name, f"lower has {lo.size} numbers, upper {hi.size}")
        return None
    bad = np.nonzero(lo > hi)[0]
    if bad.size:
        pr.add(name, f"lower > upper at index {int(bad[0])}")
        return None
    return Box(lo, hi)


def _model(pr: _Problems, obj: Any) -> tuple[str, float | None, Array | None, Array | None, Array | None]:
    """(kind, dt, A, B, C) with None where a problem was recorded."""
    if not isinstance(obj, Mapping):
        pr.add("model", "must be a table")
        return "linear", None, None, None, None
    _unknown(pr, obj, MODEL_KEYS, "model.")
    kind = obj.get("kind", "linear")
    if kind not in MODEL_KINDS:
        pr.add("model.kind", f"unknown model kind {kind!r} (known: {', '.join(MODEL_KINDS)})")
        return str(kind), None, None, None, None
    dt = _num(pr, obj, "dt", "model.", lo=0.0)
    given = {k: _matrix(pr, obj[k], f"model.{k}") if k in obj else None for k in ("A", "B", "C")}
    A, B, C = given["A"], given["B"], given["C"]
    if "tau" in obj and kind != LAG_DOUBLE_INTEGRATOR:
        pr.add("model.tau", f"only for kind = {LAG_DOUBLE_INTEGRATOR!r}")
    if kind == LAG_DOUBLE_INTEGRATOR:
        axes_v = obj.get("axes", 2)
        if isinstance(axes_v, bool) or not isinstance(axes_v, int) or not 1 <= axes_v <= 3:
            pr.add("model.axes", f"must be an integer in 1..3 for a lag model, got {axes_v!r}")
            return kind, dt, None, None, None
        tau = _num(pr, obj, "tau", "model.", lo=0.0)
        if dt is None or tau is None:
            return kind, None, None, None, None
        A0, B0 = lag_integrator(dt, tau, axes_v)
        for k, given_m, want in (("A", A, A0), ("B", B, B0)):
            if given_m is not None and given_m.shape != want.shape:
                pr.add(f"model.{k}", f"is {given_m.shape[0]}x{given_m.shape[1]}, a {axes_v}-axis lag model "
                       f"has {want.shape[0]}x{want.shape[1]}")
                return kind, dt, None, None, None
        if A is not None or B is not None:
            why = lag_mismatch(A if A is not None else A0, B if B is not None else B0, dt, tau)
            if why is not None:
                pr.add("model.A/model.B", f"kind = {LAG_DOUBLE_INTEGRATOR!r} needs the exact ZOH of dt and tau: {why}")
        if C is not None and C.shape[1] != A0.shape[0]:
            pr.add("model.C", f"must have {A0.shape[0]} columns (n), got {C.shape[1]}")
            return kind, dt, A0, B0, None
        return kind, dt, A0, B0, C if C is not None else lag_position_output(axes_v)
    if kind == DOUBLE_INTEGRATOR:
        axes_v = obj.get("axes", 2)
        if isinstance(axes_v, bool) or not isinstance(axes_v, int) or not 1 <= axes_v <= 3:
            pr.add("model.axes", f"must be an integer in 1..3 for a double integrator, got {axes_v!r}")
            return kind, dt, None, None, None
        if dt is None:
            return kind, None, None, None, None
        A0, B0 = double_integrator(dt, axes_v)
        for k, given_m, want in (("A", A, A0), ("B", B, B0)):
            if given_m is not None and given_m.shape != want.shape:
                pr.add(f"model.{k}", f"is {given_m.shape[0]}x{given_m.shape[1]}, a {axes_v}-axis double "
                       f"integrator has {want.shape[0]}x{want.shape[1]}")
                return kind, dt, None, None, None
        if A is not None or B is not None:
            why = zoh_mismatch(A if A is not None else A0, B if B is not None else B0, dt)
            if why is not None:
                pr.add("model.A/model.B", f"kind = {DOUBLE_INTEGRATOR!r} needs the exact ZOH of dt: {why}")
        if C is not None and C.shape[1] != A0.shape[0]:
            pr.add("model.C", f"must have {A0.shape[0]} columns (n), got {C.shape[1]}")
            return kind, dt, A0, B0, None
        C = C if C is not None else position_output(axes_v)
        return kind, dt, A0, B0, C
    for k, v in given.items():
        if v is None and k not in obj:
            pr.add(f"model.{k}", f"missing (a {kind!r} model needs dt, A, B, C; or use kind = "
                   f"{DOUBLE_INTEGRATOR!r} with dt, axes)")
    if A is not None and A.shape[0] != A.shape[1]:
        pr.add("model.A", f"must be square, got {A.shape[0]}x{A.shape[1]}")
        A = None
    if A is not None and B is not None and B.shape[0] != A.shape[0]:
        pr.add("model.B", f"must have {A.shape[0]} rows (n), got {B.shape[0]}")
        B = None
    if A is not None and C is not None and C.shape[1] != A.shape[0]:
        pr.add("model.C", f"must have {A.shape[0]} columns (n), got {C.shape[1]}")
        C = None
    return str(kind), dt, A, B, C


def check_spec(obj: Mapping[str, Any]) -> list[str]:
    """Every problem of a decoded spec, one line each naming the key and the rule; [] if none.

    Checks, in order: unknown keys (with a did-you-mean), types and ranges, the model (a known
    kind; a double integrator's A, B the exact ZOH of dt; C of full row rank), the sets (X0 and Xs
    inside the safe set, Xs inside X0, U and the safe box holding 0, xhat0_set inside X0 and off
    Xs), the synthesis options, and two necessary conditions of feasibility: (II.7) (every secret
    start has a non-secret start within delta in output) and (cd.4) with (III.6) (every pair of
    Xs x xhat0_set is within delta in output, since R_0 must lie in S_O)."""
    pr = _Problems()
    if not isinstance(obj, Mapping):
        return ["spec: top level must be an object"]
    _unknown(pr, obj, TOP_KEYS, "")
    name = obj.get("name")
    if not isinstance(name, str) or not name.strip():
        pr.add("name", "must be a non-empty string")
    if "description" in obj and not isinstance(obj["description"], str):
        pr.add("description", "must be a string")
    delta = _num(pr, obj, "delta", "", lo=0.0)

    if "model" not in obj:
        pr.add("model", "missing (a table with kind, dt, ...)")
        A, B, C = None, None, None
    else:
        _, _, A, B, C = _model(pr, obj["model"])
    n = A.shape[0] if A is not None else None
    m = B.shape[1] if B is not None else None
    if C is not None and n is not None:
        rank = int(np.linalg.matrix_rank(C))
        if rank < C.shape[0]:
            pr.add("model.C", f"must have full row rank {C.shape[0]}, has rank {rank} (the outputs the "
                   "intruder sees must be independent; C = 0 makes opacity empty)")

    # ---- sets -----------------------------------------------------------------------------
    H = None
    if ("safe_box" in obj) == ("safe_set" in obj):
        pr.add("safe_box/safe_set", "give exactly one: safe_box {lower, upper} or safe_set {H}")
    elif "safe_box" in obj:
        sb = _box(pr, obj["safe_box"], "safe_box", n)
        if sb is not None:
            if np.any(sb.lower >= 0) or np.any(sb.upper <= 0):
                pr.add("safe_box", "must contain 0 strictly (lower < 0 < upper on every axis)")
            else:
                H = np.vstack([np.diag(1.0 / sb.upper), np.diag(1.0 / sb.lower)])
    else:
        ss = obj["safe_set"]
        if not isinstance(ss, Mapping) or "H" not in ss:
            pr.add("safe_set", "must be a table {H}")
        else:
            _unknown(pr, ss, ("H",), "safe_set.")
            H = _matrix(pr, ss["H"], "safe_set.H")
            if H is not None and n is not None and H.shape[1] != n:
                pr.add("safe_set.H", f"must have {n} columns (n), got {H.shape[1]}")
                H = None
            if H is not None and np.any(np.all(H == 0, axis=0)):
                pr.add("safe_set.H", "must bound every state (a column of H is zero)")
                H = None

    ubox = _box(pr, obj["input_box"], "input_box", m) if "input_box" in obj else None
    if "input_box" not in obj:
        pr.add("input_box", "missing ({lower, upper}, one number per input)")
    elif ubox is not None and (np.any(ubox.lower >= 0) or np.any(ubox.upper <= 0)):
        pr.add("input_box", "must contain 0 strictly (the fallbacks u = K x are linear)")

    init: list[Box] = []
    raw_init = obj.get("initial_set")
    if not isinstance(raw_init, list) or not raw_init:
        pr.add("initial_set", "must be a non-empty list of boxes {lower, upper}")
    else:
        for i, b in enumerate(raw_init):
            box = _box(pr, b, f"initial_set[{i}]", n)
            if box is not None:
                init.append(box)
    boxes: dict[str, Box | None] = {}
    for key in ("secret_set", "xhat0_set"):
        boxes[key] = _box(pr, obj[key], key, n) if key in obj else None
        if key not in obj:
            pr.add(key, "missing ({lower, upper}, one number per state)")
    secret, xhat0 = boxes["secret_set"], boxes["xhat0_set"]

    if H is not None:
        for label, box in [*((f"initial_set[{i}]", b) for i, b in enumerate(init)), ("secret_set", secret)]:
            if box is None or box.dim != H.shape[1]:
                continue
            worst = float(np.max(H @ box.vertices().T))
            if worst > 1.0:
                pr.add(label, f"must lie inside the safe set (H x <= 1): a vertex reaches H x = {worst:.4g}")
    complete = secret is not None and init and len(init) == len(raw_init or [])
    if complete and secret is not None and not any(secret.inside(b) for b in init):
        pr.add("secret_set", "must lie inside one box of initial_set (Xs is a subset of X0)")
    if xhat0 is not None and init:
        if not any(xhat0.inside(b) for b in init):
            pr.add("xhat0_set", "must lie inside one box of initial_set (cd.4: witness starts are in X0)")
        if secret is not None and float(np.max(np.maximum(secret.lower - xhat0.upper,
                                                           xhat0.lower - secret.upper))) <= 0:
            pr.add("xhat0_set", "must be strictly off secret_set (cd.4: witness starts are non-secret)")

    # ---- options ----------------------------------------------------------------------------
    syn = obj.get("synthesis", {})
    if not isinstance(syn, Mapping):
        pr.add("synthesis", "must be a table of options")
        syn = {}
    _unknown(pr, syn, tuple(SYNTHESIS_OPTIONS), "synthesis.")
    for key in ("rho", "rho_o"):
        if key in syn:
            _num(pr, syn, key, "synthesis.", lo=0.0, hi=1.0)
    if "margin" in syn:
        _num(pr, syn, "margin", "synthesis.", lo=0.0, hi=0.5, lo_open=False, hi_open=True)
    if "coverage" in syn:
        _num(pr, syn, "coverage", "synthesis.", lo=1.0, hi=1e6)
    if "robust_w" in syn:
        w = _vector(pr, syn["robust_w"], "synthesis.robust_w", n)
        if w is not None and np.any(w < 0):
            pr.add("synthesis.robust_w", "must be >= 0 on every state")
    if "solver" in syn:
        sv = syn["solver"]
        names = [sv] if isinstance(sv, str) else sv
        if not isinstance(names, list) or not names or not all(isinstance(s, str) for s in names):
            pr.add("synthesis.solver", "must be a solver name or a non-empty list of names")
        else:
            for s in names:
                if s.upper() not in KNOWN_SOLVERS:
                    pr.add("synthesis.solver", f"unknown solver {s!r} (known: {', '.join(KNOWN_SOLVERS)})")
    for key in ("relax", "decouple"):
        if key in syn and not isinstance(syn[key], bool):
            pr.add(f"synthesis.{key}", "must be true or false")

    # ---- mismatch budget --------------------------------------------------------------------
    if "mismatch" in obj:
        model_obj = obj.get("model") if isinstance(obj.get("model"), Mapping) else {}
        info = model_info(model_obj, n) if n is not None and isinstance(model_obj, Mapping) else None
        for line in mismatch_problems(obj["mismatch"], n, info):
            key, _, rule = line.partition(": ")
            pr.add(key, rule)
        if "robust_w" in syn:
            pr.add("synthesis.robust_w", "give the disturbance as mismatch.process_w when a mismatch budget is "
                   "stated (not both)")

    # ---- feasibility conditions that need no SDP ----------------------------------------------
    if delta is not None and C is not None and secret is not None and init and not pr.lines:
        worst, where = secret_cover_distance(init, secret, C)
        if worst > delta:
            pr.add("delta", f"(II.7) fails: the secret start with output {_fmt(C @ where)} is {worst:.3g} from every "
                   f"non-secret start of X0 in output (C x), more than delta = {delta:g}")
        if xhat0 is not None:
            far, pair = _farthest_pair(secret, xhat0, C)
            if far > delta:
                pr.add("delta", f"(cd.4) with (III.6) fails: the secret start with output {_fmt(C @ pair[0])} "
                       f"and the witness start {_fmt(C @ pair[1])} of xhat0_set are {far:.3g} apart in output, "
                       f"more than delta = {delta:g} (R_0 = Xs x xhat0_set must lie in S_O)")
    return [f"spec: {line}" for line in pr.lines]


def _fmt(x: Array) -> str:
    return "[" + ", ".join(f"{v:.4g}" for v in x) + "]"


def _farthest_pair(a: Box, b: Box, C: Array) -> tuple[float, tuple[Array, Array]]:
    """max over a x b of ||C x - C y||: a convex function on a box, so attained at a vertex pair."""
    va, vb = a.vertices(), b.vertices()
    d = np.linalg.norm((C @ va.T)[:, :, None] - (C @ vb.T)[:, None, :], axis=0)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    return float(d[i, j]), (va[i], vb[j])


# --------------------------------------------------------------------------- (II.7) geometry


def box_difference(b: Box, s: Box) -> list[Box]:
    """Closed boxes whose union is the closure of b minus s (empty if b is inside s)."""
    if float(np.max(np.maximum(s.lower - b.upper, b.lower - s.upper))) > 0:
        return [b]  # disjoint
    lo, hi = b.lower.copy(), b.upper.copy()
    out: list[Box] = []
    for j in range(b.dim):
        if lo[j] < s.lower[j]:
            plo, phi = lo.copy(), hi.copy()
            phi[j] = s.lower[j]
            out.append(Box(plo, phi))
            lo[j] = s.lower[j]
        if hi[j] > s.upper[j]:
            plo, phi = lo.copy(), hi.copy()
            plo[j] = s.upper[j]
            out.append(Box(plo, phi))
            hi[j] = s.upper[j]
    return out


def _box_distance(C: Array, x: Array, piece: Box) -> float:
    """min over y in piece of ||C x - C y|| (exact: closed form for a coordinate-selecting C,
    bounded least squares otherwise)."""
    nz = np.abs(C) > 0
    if np.all(np.sum(nz, axis=1) == 1) and np.all(np.sum(nz, axis=0) <= 1):
        cols = np.argmax(nz, axis=1)
        y = C @ x
        c = C[np.arange(C.shape[0]), cols]
        lo = np.minimum(c * piece.lower[cols], c * piece.upper[cols])
        hi = np.maximum(c * piece.lower[cols], c * piece.upper[cols])
        return float(np.linalg.norm(y - np.clip(y, lo, hi)))
    free = piece.upper > piece.lower
    target = C @ (x - np.where(free, 0.0, piece.lower))
    if not np.any(free):
        return float(np.linalg.norm(target))
    from scipy.optimize import lsq_linear

    res = lsq_linear(C[:, free], target, bounds=(piece.lower[free], piece.upper[free]), tol=1e-12)
    return float(np.linalg.norm(C[:, free] @ res.x - target))


def secret_cover_distance(initial_set: Sequence[Box], secret: Box, C: Array,
                          tol: float = 1e-6, max_boxes: int = 4000) -> tuple[float, Array]:
    """max over secret starts x0 (X0 cap Xs) of the distance in output from C x0 to the nearest
    non-secret start (X0 minus Xs): (II.7) holds iff this is <= delta. Returns (value, worst x0).

    Exact for boxes: the distance to each closed piece of X0 minus Xs is convex in x0, so with one
    piece the max is at a vertex; with several, branch and bound on the secret boxes (upper bound
    min over pieces of the max at a region's vertices, lower bound its value at them) to ``tol``.
    The returned value is the certified upper bound (never below the true maximum). inf if X0 has no
    non-secret start."""
    pieces = [p for b in initial_set for p in box_difference(b, secret)]
    starts = []
    for b in initial_set:
        lo, hi = np.maximum(b.lower, secret.lower), np.minimum(b.upper, secret.upper)
        if np.all(lo <= hi):
            starts.append(Box(lo, hi))
    if not starts:
        return 0.0, secret.center()
    if not pieces:
        return math.inf, starts[0].center()
    used = np.any(np.abs(C) > 0, axis=0)  # the distance depends on these states only

    def region_bounds(lo: Array, hi: Array) -> tuple[float, float, Array]:
        r = Box(lo.copy(), np.where(used, hi, lo))
        verts = r.vertices()
        d = np.array([[_box_distance(C, v, p) for p in pieces] for v in verts])
        upper = float(np.min(np.max(d, axis=0)))
        vals = np.min(d, axis=1)
        k = int(np.argmax(vals))
        return upper, float(vals[k]), verts[k]

    best_lb, best_x = -math.inf, starts[0].center()
    heap: list[tuple[float, int, Array, Array]] = []
    count = 0
    for s in starts:
        ub, lb, x = region_bounds(s.lower, s.upper)
        if lb > best_lb:
            best_lb, best_x = lb, x
        heapq.heappush(heap, (-ub, count, s.lower.copy(), s.upper.copy()))
        count += 1
    while heap:
        neg_ub, _, lo, hi = heapq.heappop(heap)
        if -neg_ub <= best_lb + tol or count >= max_boxes:
            return max(best_lb, -neg_ub), best_x
        widths = np.where(used, hi - lo, 0.0)
        j = int(np.argmax(widths))
        mid = 0.5 * (lo[j] + hi[j])
        for a, b in ((lo[j], mid), (mid, hi[j])):
            clo, chi = lo.copy(), hi.copy()
            clo[j], chi[j] = a, b
            ub, lb, x = region_bounds(clo, chi)
            if lb > best_lb:
                best_lb, best_x = lb, x
            heapq.heappush(heap, (-ub, count, clo, chi))
            count += 1
    return best_lb, best_x


# --------------------------------------------------------------------------- building


def build_spec(obj: Mapping[str, Any]) -> ProblemSpec:
    """The ProblemSpec of a spec object for which :func:`check_spec` found no problem."""
    model = obj["model"]
    dt = float(model["dt"])
    kind = str(model.get("kind", "linear"))
    tau = float(model["tau"]) if kind == LAG_DOUBLE_INTEGRATOR else None
    if kind == LAG_DOUBLE_INTEGRATOR:
        axes = int(model.get("axes", 2))
        assert tau is not None
        A, B = lag_integrator(dt, tau, axes)
        C = np.array(model["C"], dtype=float) if "C" in model else lag_position_output(axes)
    elif kind == DOUBLE_INTEGRATOR:
        A, B = double_integrator(dt, int(model.get("axes", 2)))
        C = np.array(model["C"], dtype=float) if "C" in model else position_output(int(model.get("axes", 2)))
    else:
        A, B, C = (np.array(model[k], dtype=float) for k in ("A", "B", "C"))
    if "safe_box" in obj:
        lo, hi = np.array(obj["safe_box"]["lower"], float), np.array(obj["safe_box"]["upper"], float)
        H = np.vstack([np.diag(1.0 / hi), np.diag(1.0 / lo)])
    else:
        H = np.array(obj["safe_set"]["H"], dtype=float)

    def box(v: Mapping[str, Any]) -> Box:
        return Box(np.array(v["lower"], dtype=float), np.array(v["upper"], dtype=float))

    syn = obj.get("synthesis", {})
    opt = {k: syn.get(k, default) for k, (default, _) in SYNTHESIS_OPTIONS.items()}
    solvers = (opt["solver"],) if isinstance(opt["solver"], str) else tuple(opt["solver"])
    return ProblemSpec(
        name=str(obj["name"]),
        dt=dt,
        A=A,
        B=B,
        C=C,
        input_box=box(obj["input_box"]),
        H=H,
        initial_set=tuple(box(b) for b in obj["initial_set"]),
        secret_set=box(obj["secret_set"]),
        xhat0_set=box(obj["xhat0_set"]),
        delta=float(obj["delta"]),
        description=str(obj.get("description", "")),
        rho=float(opt["rho"]),
        rho_o=float(opt["rho_o"]),
        robust_w=tuple(float(v) for v in opt["robust_w"]) if opt["robust_w"] is not None else None,
        margin=float(opt["margin"]),
        coverage=float(opt["coverage"]),
        solvers=tuple(s.upper() for s in solvers),
        relax=bool(opt["relax"]),
        decouple=bool(opt["decouple"]),
        kind=kind,
        tau=tau,
        mismatch=parse_mismatch(obj["mismatch"]) if "mismatch" in obj else None,
    )
