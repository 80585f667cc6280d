"""Ground-truth recorder: the sim's true state every physics step, to MCAP topic ``/sim/truth``.

Independent of what the sim sends (no sensor noise, no link effects), so tests and audits judge
safety on the truth and not on the guard's view. Fields (DESIGN.md, "MCAP log"):

    t               s, simulated time (step / physics rate); log_time = t in ns
    step            physics step index
    x               [p_n, v_n, p_e, v_e] (m, m/s), local NED; with a 3-axis certificate
                    [p_n, v_n, p_e, v_e, p_d, v_d], p_d = z - z_ref (guard/axes.py); with a
                    response-lag certificate its layout [p, v, a] per axis, a the achieved
                    acceleration (the lag state: ``accel``, and ``accel_z`` on the vertical axis),
                    so that a truth log alone can be audited against the certificate
    altitude        m above home (= -z)
    vertical_speed  m/s, positive up (= -vz)
    mode            PX4 mode label (POSCTL, OFFBOARD, AUTO.LOITER, AUTO.LAND)
    armed           bool
    accel           [a_n, a_e] m/s^2: the horizontal acceleration applied over the step that
                    ended at t (after saturation and lag; disturbances excluded)
    accel_z         m/s^2, vertical demand applied over that step (NED)
    failsafe        bool, the offboard-loss failsafe is active

Events (mode changes, rejected setpoints, failsafes, refused commands) go to ``/sim/event`` as
``{t, level, text}``.

With a certificate, the log also gets the Foxglove scene of the truth
(:mod:`guard.view.scene`: the certificate's sets, the true vehicle at its true altitude, the
flown path, the events as ``foxglove.Log``), drawn every ``scene_every`` physics steps (the
certificate's period).
"""

from __future__ import annotations

from pathlib import Path
from typing import IO, Any

from certificates.format import Certificate
from guard.log.writer import McapJsonWriter
from guard.ports import LEVELS
from guard.view.scene import SCENE_TOPICS, SceneBuilder
from guard.view.schema import foxglove_jsonschema
from sim.vehicle.core import Event, VehicleCore

__all__ = ["EVENT_TOPIC", "TRUTH_SCHEMA", "TRUTH_TOPIC", "TruthRecorder", "truth_record"]

TRUTH_TOPIC = "/sim/truth"
EVENT_TOPIC = "/sim/event"

_NUM = {"type": "number"}
TRUTH_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "safesec.SimTruth",
    "properties": {
        "t": _NUM,
        "step": {"type": "integer"},
        "x": {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 9},
        "altitude": _NUM,
        "vertical_speed": _NUM,
        "mode": {"type": "string"},
        "armed": {"type": "boolean"},
        "accel": {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2},
        "accel_z": _NUM,
        "failsafe": {"type": "boolean"},
    },
    "required": ["t", "x", "altitude", "vertical_speed", "mode", "armed", "accel"],
}
EVENT_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "safesec.Event",
    "properties": {"t": _NUM, "level": {"type": "string", "enum": list(LEVELS)}, "text": {"type": "string"}},
    "required": ["t", "level", "text"],
}


def truth_record(core: VehicleCore, z_ref: float | None = None, lag: bool = False) -> dict[str, Any]:
    """The truth record; ``z_ref`` (3-axis certificate): x gets p_d = z - z_ref and v_d = vz;
    ``lag``: x in the lag layout [p, v, a] per axis."""
    s = core.state
    x = list(s.x) if z_ref is None else [*s.x, s.z - z_ref, s.vz]
    if lag:
        acc = [*s.a_applied] + ([] if z_ref is None else [s.a_z])
        x = [v for i in range(len(acc)) for v in (x[2 * i], x[2 * i + 1], acc[i])]
    return {
        "t": core.t,
        "step": core.step_index,
        "x": x,
        "altitude": s.altitude,
        "vertical_speed": -s.vz,
        "mode": core.mode.label,
        "armed": core.armed,
        "accel": list(s.a_applied),
        "accel_z": s.a_z,
        "failsafe": core.failsafe,
    }


class TruthRecorder:
    """Writes ``/sim/truth`` and ``/sim/event`` to an MCAP file or binary stream."""

    def __init__(
        self,
        output: str | Path | IO[bytes],
        cert: Certificate | None = None,
        scene_every: int = 1,
        z_ref: float | None = None,
        lag: bool = False,
    ) -> None:
        self._z_ref, self._lag = z_ref, lag
        self._log = McapJsonWriter(output, profile="", library="safesec-sim")
        self._log.add_topic(TRUTH_TOPIC, "safesec.SimTruth", TRUTH_SCHEMA)
        self._log.add_topic(EVENT_TOPIC, "safesec.Event", EVENT_SCHEMA)
        self._scene = None if cert is None else SceneBuilder(cert, name="safesec-sim")
        self._every = max(1, int(scene_every))
        if self._scene is not None:
            for topic, name in SCENE_TOPICS.items():
                self._log.add_topic(topic, name, foxglove_jsonschema(name))
        self._static_due = self._scene is not None  # the sets go out with the first record

    def record(self, core: VehicleCore) -> None:
        rec = truth_record(core, self._z_ref, self._lag)
        t_ns = round(core.t * 1e9)
        self._log.write(TRUTH_TOPIC, rec, t_ns)
        if self._scene is not None and self._static_due:
            self._static_due = False
            for topic, msg in self._scene.static(core.t):
                self._log.write(topic, msg, t_ns)
        if self._scene is not None and core.step_index % self._every == 0:
            for topic, msg in self._scene.step(rec, z=-float(core.state.altitude)):
                self._log.write(topic, msg, t_ns)

    def event(self, ev: Event) -> None:
        rec = {"t": ev.t, "level": ev.level, "text": ev.text}
        t_ns = round(ev.t * 1e9)
        self._log.write(EVENT_TOPIC, rec, t_ns)
        if self._scene is not None:
            for topic, msg in self._scene.event(rec):
                self._log.write(topic, msg, t_ns)

    def close(self) -> None:
        self._log.close()
