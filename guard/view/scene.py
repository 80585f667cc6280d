"""Foxglove scene of a flight: well-known ``foxglove.*`` messages (JSON encoding) built from the
certificate and each record, beside the ``safesec.*`` channels (DESIGN.md, "MCAP log").

Pure builders, no IO. The jsonschemas are Foxglove's own (:mod:`guard.view.schema`).

Channels (:data:`SCENE_TOPICS`):

* ``/foxglove/scene`` (``foxglove.SceneUpdate``): static entities from the certificate, sent with
  the config (fence box of the safe set's polytope, the safe set S = {x : x'Qx <= c1} projected on
  the position plane, the secret region X_s) and per step the vehicle x(k), the witness x_hat(k) and
  the delta disc {y : |y - C x_hat(k)| <= delta} around it (Theorem 3.6's output bound).
  A three-axis certificate (outputs p_n, p_e, p_d) is drawn in 3-D at true positions
  z_NED = z_ref + p_d (z_ref = -reference altitude, :func:`guard.decide.opacity.reference_altitude` of the
  ``/guard/config`` record, else the constructor's, else 10 m): the fence as a wireframe box (the
  altitude band), S's shadow on the position space as a translucent ellipsoid {p : p' ((Q^-1)_JJ)^-1
  p <= c1} with its horizontal ring at z_ref, the secret region as a box, and the delta *ball*
  around the witness output.
* ``/foxglove/tf`` (``foxglove.FrameTransform``): ``world`` (ENU, z up) -> ``ned`` once, ``ned`` ->
  ``vehicle`` per step.
* ``/foxglove/path`` and ``/foxglove/witness_path`` (``foxglove.PosesInFrame``): flown and witness
  paths so far (at most :data:`PATH_POINTS` poses, the oldest dropped).
* ``/foxglove/log`` (``foxglove.Log``): the events.

Positions are the certificate's outputs y = C x (p_n, p_e[, z_ref + p_d]) in the ``ned`` frame; a
planar certificate is drawn at z = 0 (the truth scene uses the sim's altitude, and reads the
horizontal state of a ``/sim/truth`` record for either certificate).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from certificates.format import Certificate
from guard.decide.axes import DEFAULT_REFERENCE_ALTITUDE_M
from guard.decide.opacity import position_indices, reference_altitude
from guard.view.schema import foxglove_jsonschema

__all__ = [
    "LOG_TOPIC",
    "PATH_POINTS",
    "PATH_TOPIC",
    "SCENE_TOPIC",
    "SCENE_TOPICS",
    "TF_TOPIC",
    "WITNESS_PATH_TOPIC",
    "SceneBuilder",
    "box_edges",
    "position_indices",
    "projected_ellipse",
    "projected_ellipsoid",
]

SCENE_TOPIC = "/foxglove/scene"
TF_TOPIC = "/foxglove/tf"
PATH_TOPIC = "/foxglove/path"
WITNESS_PATH_TOPIC = "/foxglove/witness_path"
LOG_TOPIC = "/foxglove/log"
#: topic -> well-known schema name.
SCENE_TOPICS: Mapping[str, str] = {
    SCENE_TOPIC: "foxglove.SceneUpdate",
    TF_TOPIC: "foxglove.FrameTransform",
    PATH_TOPIC: "foxglove.PosesInFrame",
    WITNESS_PATH_TOPIC: "foxglove.PosesInFrame",
    LOG_TOPIC: "foxglove.Log",
}
PATH_POINTS = 600
ELLIPSE_POINTS = 96

# --------------------------------------------------------------------------- geometry


def projected_ellipse(Q: np.ndarray, c: float, idx: Sequence[int], points: int = ELLIPSE_POINTS) -> list[list[float]]:
    """Boundary of the shadow of {x : x'Qx <= c} on the plane of components ``idx[:2]``:
    {p : p' ((Q^-1)_JJ)^-1 p <= c}, a closed polyline (first point repeated)."""
    J = list(idx[:2])
    P = np.linalg.inv(np.asarray(Q, dtype=np.float64))[np.ix_(J, J)] * float(c)
    L = np.linalg.cholesky(P)
    th = np.linspace(0.0, 2.0 * math.pi, points + 1)
    pts = L @ np.vstack([np.cos(th), np.sin(th)])
    return [[float(a), float(b)] for a, b in pts.T]


def projected_ellipsoid(Q: np.ndarray, c: float, idx: Sequence[int]) -> tuple[list[float], np.ndarray]:
    """The shadow of {x : x'Qx <= c} on the space of components ``idx[:3]``, the ellipsoid
    {p : p' P^-1 p <= 1} with P = c (Q^-1)_JJ: (its diameters, the rotation whose columns are its
    axes, det +1)."""
    J = list(idx[:3])
    P = np.linalg.inv(np.asarray(Q, dtype=np.float64))[np.ix_(J, J)] * float(c)
    lam, V = np.linalg.eigh(P)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return [2.0 * math.sqrt(max(v, 0.0)) for v in lam], V


def _quaternion(R: np.ndarray) -> dict[str, float]:
    """Unit quaternion of a rotation matrix (Shepperd's method)."""
    t = float(np.trace(R))
    if t > 0:
        r = math.sqrt(1.0 + t) * 2.0
        w, x, y, z = 0.25 * r, (R[2, 1] - R[1, 2]) / r, (R[0, 2] - R[2, 0]) / r, (R[1, 0] - R[0, 1]) / r
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        r = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        w, x, y, z = (R[2, 1] - R[1, 2]) / r, 0.25 * r, (R[0, 1] + R[1, 0]) / r, (R[0, 2] + R[2, 0]) / r
    elif R[1, 1] > R[2, 2]:
        r = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        w, x, y, z = (R[0, 2] - R[2, 0]) / r, (R[0, 1] + R[1, 0]) / r, 0.25 * r, (R[1, 2] + R[2, 1]) / r
    else:
        r = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        w, x, y, z = (R[1, 0] - R[0, 1]) / r, (R[0, 2] + R[2, 0]) / r, (R[1, 2] + R[2, 1]) / r, 0.25 * r
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def box_edges(lo: Sequence[float], hi: Sequence[float]) -> list[tuple[float, float, float]]:
    """The 12 edges of the box [lo, hi] (3-D) as 24 points, pairs for a LINE_LIST."""
    corners = [(a, b, c) for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])]
    out: list[tuple[float, float, float]] = []
    for i, p in enumerate(corners):
        for j in range(i + 1, len(corners)):
            q = corners[j]
            if sum(1 for u, v in zip(p, q, strict=True) if u != v) == 1:
                out += [p, q]
    return out


def fence_box(cert: Certificate, idx: Sequence[int]) -> tuple[list[float], list[float]] | None:
    """The position box of the safe-set polytope {x : H x <= 1}: rows with one nonzero on a position."""
    lo = [-math.inf] * len(idx)
    hi = [math.inf] * len(idx)
    for row in np.asarray(cert.H):
        nz = np.flatnonzero(np.abs(row) > 0)
        if len(nz) == 1 and int(nz[0]) in idx:
            j, h = idx.index(int(nz[0])), float(row[nz[0]])
            if h > 0:
                hi[j] = min(hi[j], 1.0 / h)
            else:
                lo[j] = max(lo[j], 1.0 / h)
    if not all(math.isfinite(v) for v in lo[:2] + hi[:2]):
        return None
    return lo, hi


# --------------------------------------------------------------------------- messages


def stamp(t: float) -> dict[str, int]:
    """Foxglove time of ``t`` seconds (>= 0)."""
    ns = max(0, round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


_ZERO = {"sec": 0, "nsec": 0}
_QI = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
# world (ENU) <- ned: the rotation by pi about (1, 1, 0)/sqrt 2 maps n -> y, e -> x, d -> -z.
_Q_NED = {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0}


def _v3(p: Sequence[float]) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _color(r: float, g: float, b: float, a: float) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _pose(p: Sequence[float]) -> dict[str, Any]:
    return {"position": _v3(p), "orientation": dict(_QI)}


def _entity(t: float, eid: str, frame: str = "ned", **prims: list[dict[str, Any]]) -> dict[str, Any]:
    e: dict[str, Any] = {
        "timestamp": stamp(t),
        "frame_id": frame,
        "id": eid,
        "lifetime": dict(_ZERO),
        "frame_locked": False,
        "metadata": [],
    }
    for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[k] = prims.get(k, [])
    return e


def _line(
    points: Sequence[Sequence[float]], color: dict[str, float], thickness: float = 0.15, kind: int = 0
) -> dict[str, Any]:
    return {
        "type": kind,  # 0 LINE_STRIP, 2 LINE_LIST
        "pose": _pose((0.0, 0.0, 0.0)),
        "thickness": thickness,
        "scale_invariant": False,
        "points": [_v3(p) for p in points],
        "color": color,
        "colors": [],
        "indices": [],
    }


def _sphere(p: Sequence[float], d: float, color: dict[str, float]) -> dict[str, Any]:
    return {"pose": _pose(p), "size": _v3((d, d, d)), "color": color}


def _ellipsoid(
    p: Sequence[float], diameters: Sequence[float], R: np.ndarray, color: dict[str, float]
) -> dict[str, Any]:
    return {"pose": {"position": _v3(p), "orientation": _quaternion(R)}, "size": _v3(diameters), "color": color}


def _cube(center: Sequence[float], size: Sequence[float], color: dict[str, float]) -> dict[str, Any]:
    return {"pose": _pose(center), "size": _v3(size), "color": color}


def _cylinder(center: Sequence[float], d: float, h: float, color: dict[str, float]) -> dict[str, Any]:
    return {
        "pose": _pose(center),
        "size": _v3((d, d, h)),
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": color,
    }


def _text(p: Sequence[float], text: str) -> dict[str, Any]:
    return {
        "pose": _pose(p),
        "billboard": True,
        "font_size": 14.0,
        "scale_invariant": True,
        "color": _color(1, 1, 1, 1),
        "text": text,
    }


def scene_update(entities: list[dict[str, Any]]) -> dict[str, Any]:
    return {"deletions": [], "entities": entities}


def frame_transform(t: float, parent: str, child: str, p: Sequence[float], q: Mapping[str, float]) -> dict[str, Any]:
    return {
        "timestamp": stamp(t),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _v3(p),
        "rotation": dict(q),
    }


_LOG_LEVELS = {"info": 2, "warn": 3, "error": 4}


def log_message(t: float, level: str, text: str, name: str) -> dict[str, Any]:
    """A ``foxglove.Log`` of one event (level info/warn/error -> INFO/WARNING/ERROR)."""
    return {
        "timestamp": stamp(t),
        "level": _LOG_LEVELS.get(level, 0),
        "message": text,
        "name": name,
        "file": "",
        "line": 0,
    }


def _finite_vec(v: Any) -> np.ndarray | None:
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


class SceneBuilder:
    """Builds the scene messages of one flight from its certificate (pure; keeps the paths).

    :meth:`static` once (the config), :meth:`step` per record (a ``/guard/step`` or ``/sim/truth``
    dict), :meth:`event` per event. Each returns ``[(topic, message), ...]``; a record it cannot
    draw (missing or non-finite state) yields no message, never an exception.
    """

    def __init__(
        self,
        cert: Certificate,
        name: str = "safesec-guard",
        path_points: int = PATH_POINTS,
        path_every: int = 5,
        reference_alt: float | None = None,
    ) -> None:
        """``path_points``: poses kept per path; ``path_every``: paths sent every that many steps;
        ``reference_alt``: a three-axis certificate's reference altitude above home (m; default
        :data:`guard.decide.opacity.DEFAULT_REFERENCE_ALTITUDE_M`; a ``/guard/config`` record stating
        ``reference_altitude_m`` replaces it)."""
        self.cert = cert
        self.path_every = max(1, int(path_every))
        self._steps = 0
        self.name = name
        self.idx = position_indices(cert)
        self.three = len(self.idx) >= 3
        self.reference_alt = DEFAULT_REFERENCE_ALTITUDE_M if reference_alt is None else float(reference_alt)
        self.delta = float(cert.delta)
        self._path: deque[dict[str, Any]] = deque(maxlen=path_points)
        self._witness: deque[dict[str, Any]] = deque(maxlen=path_points)

    @property
    def z_ref(self) -> float:
        """NED z of p_d = 0 (three-axis certificates): -reference altitude."""
        return -self.reference_alt

    def _pos(self, x: np.ndarray, z: float | None = None) -> list[float]:
        """Where to draw state ``x``: (p_n, p_e, z) in NED; z is ``z`` if given (truth), else
        z_ref + p_d (three axes), else 0."""
        if self.three:
            p = [float(x[i]) for i in self.idx[:2]]
            p.append(float(z) if z is not None else self.z_ref + float(x[self.idx[2]]))
            return p
        p = [float(x[i]) for i in self.idx[:3]]
        while len(p) < 2:  # a single output: drawn on the north axis
            p.append(0.0)
        if len(p) < 3:
            p.append(0.0 if z is None else z)
        elif z is not None:
            p[2] = z
        return p

    def static(self, t: float) -> list[tuple[str, dict[str, Any]]]:
        """The certificate's sets: fence box, S projected on the position plane, secret region;
        and the world -> ned transform."""
        c = self.cert
        if self.three:
            return self._static_3d(t)
        if len(self.idx) < 2:  # a single output: no plane to draw the sets on
            tf = frame_transform(t, "world", "ned", (0.0, 0.0, 0.0), _Q_NED)
            return [(TF_TOPIC, tf), (SCENE_TOPIC, scene_update([]))]
        ents = []
        box = fence_box(c, self.idx)
        if box is not None:
            (l0, l1, *_), (h0, h1, *_) = box
            ring = [(l0, l1, 0.0), (h0, l1, 0.0), (h0, h1, 0.0), (l0, h1, 0.0), (l0, l1, 0.0)]
            ents.append(_entity(t, "fence", lines=[_line(ring, _color(1.0, 0.6, 0.0, 1.0), 0.5)]))
        ell = projected_ellipse(c.Q, c.c1, self.idx)
        ents.append(_entity(t, "safe_set", lines=[_line([(a, b, 0.0) for a, b in ell], _color(0.2, 0.9, 0.3, 1.0))]))
        lo = [float(c.secret_set.lower[i]) for i in self.idx[:2]]
        hi = [float(c.secret_set.upper[i]) for i in self.idx[:2]]
        size = [max(h - lw, 0.05) for lw, h in zip(lo, hi, strict=True)]
        centre = [(lw + h) / 2.0 for lw, h in zip(lo, hi, strict=True)]
        ents.append(
            _entity(
                t,
                "secret",
                cubes=[_cube((*centre, 0.0), (*size, 0.1), _color(0.9, 0.1, 0.1, 0.5))],
                texts=[_text((centre[0], centre[1], -1.0), "secret X_s")],
            )
        )
        return [
            (TF_TOPIC, frame_transform(t, "world", "ned", (0.0, 0.0, 0.0), _Q_NED)),
            (SCENE_TOPIC, scene_update(ents)),
        ]

    def _static_3d(self, t: float) -> list[tuple[str, dict[str, Any]]]:
        """The three-axis scene's sets at true NED positions (z = z_ref + p_d)."""
        c = self.cert
        zr = self.z_ref
        ents = []
        box = fence_box(c, self.idx)
        if box is not None and all(math.isfinite(v) for v in (*box[0], *box[1])):
            lo = [box[0][0], box[0][1], zr + box[0][2]]
            hi = [box[1][0], box[1][1], zr + box[1][2]]
            ents.append(_entity(t, "fence", lines=[_line(box_edges(lo, hi), _color(1.0, 0.6, 0.0, 1.0), 0.3, 2)]))
        elif box is not None:  # no altitude limit among the rows: the horizontal ring at z_ref
            (l0, l1, *_), (h0, h1, *_) = box
            ring = [(l0, l1, zr), (h0, l1, zr), (h0, h1, zr), (l0, h1, zr), (l0, l1, zr)]
            ents.append(_entity(t, "fence", lines=[_line(ring, _color(1.0, 0.6, 0.0, 1.0), 0.5)]))
        ell = projected_ellipse(c.Q, c.c1, self.idx)
        diam, R = projected_ellipsoid(c.Q, c.c1, self.idx)
        ents.append(
            _entity(
                t,
                "safe_set",
                lines=[_line([(a, b, zr) for a, b in ell], _color(0.2, 0.9, 0.3, 1.0))],
                spheres=[_ellipsoid((0.0, 0.0, zr), diam, R, _color(0.2, 0.9, 0.3, 0.08))],
            )
        )
        s = c.secret_set
        lo = [float(s.lower[i]) for i in self.idx[:3]]
        hi = [float(s.upper[i]) for i in self.idx[:3]]
        size = [max(h - lw, 0.05) for lw, h in zip(lo, hi, strict=True)]
        centre = [(lw + h) / 2.0 for lw, h in zip(lo, hi, strict=True)]
        centre[2] += zr
        ents.append(
            _entity(
                t,
                "secret",
                cubes=[_cube(centre, size, _color(0.9, 0.1, 0.1, 0.5))],
                texts=[_text((centre[0], centre[1], centre[2] - size[2] / 2.0 - 1.0), "secret X_s")],
            )
        )
        return [
            (TF_TOPIC, frame_transform(t, "world", "ned", (0.0, 0.0, 0.0), _Q_NED)),
            (SCENE_TOPIC, scene_update(ents)),
        ]

    def step(self, rec: Mapping[str, Any], *, z: float | None = None) -> list[tuple[str, dict[str, Any]]]:
        """The vehicle x(k), the witness x_hat(k) with its delta disc (ball, three axes) if the
        record has one, the paths; ``z``: the vehicle's z in NED (truth: -altitude; then a record
        with only the horizontal state [p_n, v_n, p_e, v_e], as ``/sim/truth``, is drawn too)."""
        x = _finite_vec(rec.get("x"))
        t = rec.get("t")
        if x is None or not isinstance(t, int | float) or not math.isfinite(t):
            return []
        if len(x) != self.cert.n and not (z is not None and math.isfinite(z) and len(x) > max(self.idx[:2])):
            return []
        t = float(t)
        p = self._pos(x, z)
        out: list[tuple[str, dict[str, Any]]] = [(TF_TOPIC, frame_transform(t, "ned", "vehicle", p, _QI))]
        ents = [_entity(t, "vehicle", spheres=[_sphere(p, 1.0, _color(0.2, 0.5, 1.0, 1.0))])]
        self._path.append(_pose(p))
        xh = _finite_vec(rec.get("xhat"))
        if xh is not None and len(xh) == self.cert.n:
            ph = self._pos(xh, z)
            verdict = str(rec.get("verdict", ""))
            label = [_text((ph[0], ph[1], ph[2] - 1.5), f"x_hat  k={rec.get('k', '')} {verdict}")]
            marker = _sphere(ph, 0.8, _color(1.0, 1.0, 0.2, 1.0))
            if self.three:  # the delta ball {y : |y - C x_hat| <= delta} in position space
                ball = _sphere(ph, 2.0 * self.delta, _color(1.0, 1.0, 0.2, 0.25))
                ents.append(_entity(t, "witness", spheres=[marker, ball], texts=label))
            else:
                disc = _cylinder(ph, 2.0 * self.delta, 0.05, _color(1.0, 1.0, 0.2, 0.25))
                ents.append(_entity(t, "witness", spheres=[marker], cylinders=[disc], texts=label))
            self._witness.append(_pose(ph))
        out.append((SCENE_TOPIC, scene_update(ents)))
        self._steps += 1
        if (self._steps - 1) % self.path_every:
            return out
        out.append((PATH_TOPIC, {"timestamp": stamp(t), "frame_id": "ned", "poses": list(self._path)}))
        if self._witness:
            out.append(
                (WITNESS_PATH_TOPIC, {"timestamp": stamp(t), "frame_id": "ned", "poses": list(self._witness)})
            )
        return out

    @staticmethod
    def channels() -> list[tuple[str, str, dict[str, Any]]]:
        """(topic, schema name, jsonschema) of every scene channel, for a recorder to add."""
        return [(topic, name, foxglove_jsonschema(name)) for topic, name in SCENE_TOPICS.items()]

    def messages_for(self, topic: str, rec: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        """The scene messages of one guard record: ``/guard/config`` -> :meth:`static`,
        ``/guard/step`` -> :meth:`step`, ``/guard/event`` -> :meth:`event`, others none."""
        if topic == "/guard/config":
            try:
                ref = reference_altitude(rec)
            except ValueError:
                ref = None  # malformed: keep the one we have (the log's own audit reports it)
            if ref is not None:
                self.reference_alt = ref
            return self.static(0.0)
        if topic == "/guard/step":
            return self.step(rec)
        if topic == "/guard/event":
            return self.event(rec)
        return []

    def event(self, rec: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        t = rec.get("t")
        if not isinstance(t, int | float) or not math.isfinite(t):
            return []
        return [(LOG_TOPIC, log_message(float(t), str(rec.get("level", "")), str(rec.get("text", "")), self.name))]
