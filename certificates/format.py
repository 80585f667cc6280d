"""Certificate file format ``safesec-certificate/1`` (DESIGN.md, "Certificate file").

A certificate is a JSON object; matrices are lists of rows. :func:`parse_certificate` turns the
decoded JSON into a frozen :class:`Certificate` after checking every key, shape and number, and
raises :class:`CertificateError` with a one-line message naming the offending key otherwise.
Nothing here checks the *mathematical* conditions (invariance, inclusions): that is
:mod:`certificates.verify`.

Notation (paper, Section II-III): x(k+1) = A x + B u, y = C x; U is ``input_box``; the safe set
is {x : H x <= 1} (the a_i of (II.4)); B(x) = x' Q^-1 x - c1 and B_O(z) = z' Qo^-1 z - c2 (III.7),
z = [x; x_hat]; the fallback is u_s = K x and the witness fallback u_hat = Ko z.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates.errors import CertificateError

__all__ = [
    "FORMAT",
    "Box",
    "Certificate",
    "certificate_to_dict",
    "load_certificate",
    "parse_certificate",
    "save_certificate",
    "shipped_certificates",
    "with_changes",
]

FORMAT = "safesec-certificate/1"
Array = NDArray[np.float64]

#: A matrix is called symmetric when max |M - M'| <= SYM_TOL * max(1, max |M|).
SYM_TOL = 1e-12


@dataclass(frozen=True)
class Box:
    """The axis-aligned box {x : lower <= x <= upper} (a degenerate side, lower == upper, is allowed)."""

    lower: Array
    upper: Array

    def __post_init__(self) -> None:
        self.lower.setflags(write=False)
        self.upper.setflags(write=False)

    @property
    def dim(self) -> int:
        return int(self.lower.shape[0])

    def contains(self, x: Array, tol: Array | float = 0.0) -> bool:
        """x in the box inflated by ``tol`` on every side (elementwise tolerance allowed)."""
        return bool(np.all(x >= self.lower - tol) and np.all(x <= self.upper + tol))

    def inside(self, other: Box) -> bool:
        """This box is contained in ``other``."""
        return bool(np.all(self.lower >= other.lower) and np.all(self.upper <= other.upper))

    def vertices(self) -> Array:
        """All distinct vertices, one per row (degenerate sides are not doubled)."""
        axes = [
            (lo,) if lo == hi else (lo, hi)
            for lo, hi in zip(self.lower.tolist(), self.upper.tolist(), strict=True)
        ]
        grid = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=1).astype(np.float64)

    def center(self) -> Array:
        return 0.5 * (self.lower + self.upper)

    def clip(self, x: Array) -> Array:
        return np.minimum(np.maximum(x, self.lower), self.upper)

    def to_json(self) -> dict[str, list[float]]:
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist()}


def _ro(a: Array) -> Array:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Certificate:
    """A parsed, shape-checked certificate. Arrays are read-only float64."""

    name: str
    dt: float
    A: Array
    B: Array
    C: Array
    input_box: Box
    H: Array
    initial_set: tuple[Box, ...]
    secret_set: Box
    delta: float
    Q: Array
    c1: float
    K: Array
    Qo: Array
    c2: float
    Ko: Array
    xhat0_set: Box
    raw: Mapping[str, Any] = field(repr=False)
    sha256: str = ""

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.B.shape[1])

    @property
    def q(self) -> int:
        return int(self.C.shape[0])

    @property
    def description(self) -> str:
        return str(self.raw.get("description", ""))

    def in_initial_set(self, x: Array, tol: Array | float = 0.0) -> bool:
        return any(b.contains(x, tol) for b in self.initial_set)


# --------------------------------------------------------------------------- parsing helpers


def _get(obj: Mapping[str, Any], key: str, path: str) -> Any:
    if not isinstance(obj, Mapping):
        raise CertificateError(f"certificate: {path or 'top level'} must be an object")
    if key not in obj:
        where = f"{path}.{key}" if path else key
        raise CertificateError(f"certificate: missing key {where!r}")
    return obj[key]


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CertificateError(f"certificate: {key} must be a number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise CertificateError(f"certificate: {key} is not finite ({value!r})")
    return out


def _matrix(value: Any, key: str, shape: tuple[int | None, int | None]) -> Array:
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise CertificateError(f"certificate: {key} must be a non-empty list of rows")
    widths = {len(r) for r in value}
    if len(widths) != 1:
        raise CertificateError(f"certificate: {key} has rows of different lengths")
    rows = [[_number(v, f"{key}[{i}][{j}]") for j, v in enumerate(r)] for i, r in enumerate(value)]
    a = np.array(rows, dtype=np.float64)
    for axis, want in enumerate(shape):
        if want is not None and a.shape[axis] != want:
            raise CertificateError(
                f"certificate: {key} has shape {a.shape[0]}x{a.shape[1]}, expected "
                f"{shape[0] if shape[0] is not None else 'r'}x{shape[1] if shape[1] is not None else 'c'}"
            )
    return _ro(a)


def _vector(value: Any, key: str, length: int) -> Array:
    if not isinstance(value, list):
        raise CertificateError(f"certificate: {key} must be a list of {length} numbers")
    if len(value) != length:
        raise CertificateError(f"certificate: {key} has length {len(value)}, expected {length}")
    return _ro(np.array([_number(v, f"{key}[{i}]") for i, v in enumerate(value)], dtype=np.float64))


def _box(value: Any, key: str, dim: int) -> Box:
    lower = _vector(_get(value, "lower", key), f"{key}.lower", dim)
    upper = _vector(_get(value, "upper", key), f"{key}.upper", dim)
    bad = np.nonzero(lower > upper)[0]
    if bad.size:
        raise CertificateError(f"certificate: {key} has lower > upper at index {int(bad[0])}")
    return Box(lower.copy(), upper.copy())


def _symmetric(a: Array, key: str) -> Array:
    asym = float(np.max(np.abs(a - a.T)))
    if asym > SYM_TOL * max(1.0, float(np.max(np.abs(a)))):
        raise CertificateError(f"certificate: {key} is not symmetric (max |M - M'| = {asym:.3g})")
    return a


def _positive(value: float, key: str) -> float:
    if value <= 0.0:
        raise CertificateError(f"certificate: {key} must be > 0, got {value!r}")
    return value


def parse_certificate(obj: Any, *, source: str = "<memory>") -> Certificate:
    """Check and convert a decoded certificate JSON object. Raises :class:`CertificateError`."""
    if not isinstance(obj, Mapping):
        raise CertificateError(f"certificate {source}: top level must be a JSON object")
    fmt = _get(obj, "format", "")
    if fmt != FORMAT:
        raise CertificateError(f"certificate: format is {fmt!r}, expected {FORMAT!r}")
    name = _get(obj, "name", "")
    if not isinstance(name, str) or not name:
        raise CertificateError("certificate: name must be a non-empty string")

    model = _get(obj, "model", "")
    dt = _positive(_number(_get(model, "dt", "model"), "model.dt"), "model.dt")
    A = _matrix(_get(model, "A", "model"), "model.A", (None, None))
    n = A.shape[0]
    if A.shape != (n, n):
        raise CertificateError(f"certificate: model.A must be square, got {A.shape[0]}x{A.shape[1]}")
    B = _matrix(_get(model, "B", "model"), "model.B", (n, None))
    m = B.shape[1]
    C = _matrix(_get(model, "C", "model"), "model.C", (None, n))

    input_box = _box(_get(obj, "input_box", ""), "input_box", m)
    H = _matrix(_get(_get(obj, "safe_set", ""), "H", "safe_set"), "safe_set.H", (None, n))

    init = _get(obj, "initial_set", "")
    if not isinstance(init, list) or not init:
        raise CertificateError("certificate: initial_set must be a non-empty list of boxes")
    initial_set = tuple(_box(b, f"initial_set[{i}]", n) for i, b in enumerate(init))
    secret_set = _box(_get(obj, "secret_set", ""), "secret_set", n)
    delta = _positive(_number(_get(obj, "delta", ""), "delta"), "delta")

    cbf = _get(obj, "cbf", "")
    Q = _symmetric(_matrix(_get(cbf, "Q", "cbf"), "cbf.Q", (n, n)), "cbf.Q")
    c1 = _positive(_number(_get(cbf, "c1", "cbf"), "cbf.c1"), "cbf.c1")
    K = _matrix(_get(cbf, "K", "cbf"), "cbf.K", (m, n))

    acbf = _get(obj, "acbf", "")
    Qo = _symmetric(_matrix(_get(acbf, "Qo", "acbf"), "acbf.Qo", (2 * n, 2 * n)), "acbf.Qo")
    c2 = _positive(_number(_get(acbf, "c2", "acbf"), "acbf.c2"), "acbf.c2")
    Ko = _matrix(_get(acbf, "Ko", "acbf"), "acbf.Ko", (m, 2 * n))
    xhat0_set = _box(_get(obj, "xhat0_set", ""), "xhat0_set", n)

    canonical = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return Certificate(
        name=name,
        dt=dt,
        A=A,
        B=B,
        C=C,
        input_box=input_box,
        H=H,
        initial_set=initial_set,
        secret_set=secret_set,
        delta=delta,
        Q=Q,
        c1=c1,
        K=K,
        Qo=Qo,
        c2=c2,
        Ko=Ko,
        xhat0_set=xhat0_set,
        raw=dict(obj),
        sha256=hashlib.sha256(canonical.encode()).hexdigest(),
    )


def _reject_constant(token: str) -> float:
    raise CertificateError(f"certificate: non-finite number {token} in JSON")


def shipped_certificates() -> list[str]:
    """Names of the certificates shipped in ``certificates/data``."""
    root = resources.files("certificates") / "data"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


def _resolve(name_or_path: str | Path) -> tuple[str, bytes]:
    text = str(name_or_path)
    if isinstance(name_or_path, str) and "/" not in text and not text.endswith(".json"):
        res = resources.files("certificates") / "data" / f"{text}.json"
        if res.is_file():
            return f"{text} (shipped)", res.read_bytes()
        if not Path(text).exists():
            known = ", ".join(shipped_certificates()) or "none"
            raise CertificateError(f"certificate {text!r}: no such shipped name or file (shipped: {known})")
    path = Path(text)
    try:
        return str(path), path.read_bytes()
    except OSError as err:
        raise CertificateError(f"certificate {path}: cannot read ({err.strerror or err})") from err


def load_certificate(name_or_path: str | Path) -> Certificate:
    """Load a shipped certificate by name (e.g. ``"quadrotor_2d"``) or any JSON file by path."""
    source, data = _resolve(name_or_path)
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as err:
        raise CertificateError(f"certificate {source}: not UTF-8 text") from err
    except json.JSONDecodeError as err:
        raise CertificateError(
            f"certificate {source}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}"
        ) from err
    try:
        return parse_certificate(obj, source=source)
    except CertificateError as err:
        raise CertificateError(f"{err} [{source}]") from None


def _rows(a: Array) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(a, dtype=np.float64)]


def _extra_model_keys(cert: Certificate) -> dict[str, Any]:
    """Optional keys of ``model`` (e.g. ``kind``) kept from the parsed JSON."""
    model = cert.raw.get("model")
    if not isinstance(model, Mapping):
        return {}
    return {k: v for k, v in model.items() if k not in ("dt", "A", "B", "C")}


def certificate_to_dict(cert: Certificate, **extra: Any) -> dict[str, Any]:
    """The JSON object of ``cert`` (optional keys kept from ``cert.raw``, overridden by ``extra``)."""
    out: dict[str, Any] = {
        "format": FORMAT,
        "name": cert.name,
        "model": {**_extra_model_keys(cert), "dt": cert.dt, "A": _rows(cert.A), "B": _rows(cert.B),
                  "C": _rows(cert.C)},
        "input_box": cert.input_box.to_json(),
        "safe_set": {"H": _rows(cert.H)},
        "initial_set": [b.to_json() for b in cert.initial_set],
        "secret_set": cert.secret_set.to_json(),
        "delta": cert.delta,
        "cbf": {"Q": _rows(cert.Q), "c1": cert.c1, "K": _rows(cert.K)},
        "acbf": {"Qo": _rows(cert.Qo), "c2": cert.c2, "Ko": _rows(cert.Ko)},
        "xhat0_set": cert.xhat0_set.to_json(),
    }
    required = set(out)
    for key, value in cert.raw.items():
        if key not in required:
            out[key] = value
    out.update(extra)
    return out


def save_certificate(obj: Certificate | Mapping[str, Any], path: str | Path) -> None:
    """Write a certificate (parsed or as a JSON object) to ``path``; it is validated first."""
    data = certificate_to_dict(obj) if isinstance(obj, Certificate) else dict(obj)
    parse_certificate(data, source=str(path))
    text = json.dumps(data, indent=1, allow_nan=False)
    try:
        Path(path).write_text(text + "\n", encoding="utf-8")
    except OSError as err:
        raise CertificateError(f"certificate {path}: cannot write ({err.strerror or err})") from err


def with_changes(cert: Certificate, **changes: Any) -> Certificate:
    """A copy of ``cert`` with some JSON keys replaced (dotted keys like ``"acbf.Ko"`` allowed)."""
    data = json.loads(json.dumps(certificate_to_dict(cert)))
    for dotted, value in changes.items():
        keys = dotted.split(".")
        node = data
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value.tolist() if isinstance(value, np.ndarray) else value
    return parse_certificate(data)
