"""Flights written as the guard and the sim write them, for the log tests and the audit benchmark
(not a test module): a guarded flight from a secret start, and a sim truth log."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from certificates import Certificate
from guard.decide.robust import make_supervisor
from guard.decide.step import StepOutcome, supervise
from guard.log.recorder import McapRecorder
from guard.log.records import Timeline, step_record
from guard.view.scene import SceneBuilder

#: A secret start per input count (2: planar, 3: three axes).
SECRET_START = {2: [0.4, 0.6, -0.2, -0.5], 3: [0.4, 0.6, -0.2, -0.5, 0.25, 0.7]}


def fly_guarded(path: Path, cert: Certificate, steps: int = 200, *, seed: int = 0, ref_alt: float | None = None,
                tamper_k: int | None = None) -> list[dict[str, Any]]:
    """A guarded flight from a secret start with a random AI (some proposals outside U, some
    missing), written as the guard writes it; returns the step records."""
    setup = make_supervisor(cert, "paper", "auto")
    sup = setup.sup
    x = np.array(SECRET_START[cert.m])
    sup.reset(x)
    rec = McapRecorder(str(path), "test", scene=SceneBuilder(cert))
    options: dict[str, Any] = {"witness_policy": "paper", "lockstep": True}
    if ref_alt is not None:
        options["reference_altitude_m"] = ref_alt
    rec.write("/guard/config", {"certificate": dict(cert.raw), "sha256": cert.sha256, "version": "t",
                                "options": options, "supervisor": setup.info})
    rng = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        u_ai = rng.uniform(-2.6, 2.6, cert.m) if k % 9 else None
        xh = sup.xhat.copy()
        d = supervise(sup, x, None if u_ai is None else u_ai.tolist(), None, None)
        so = StepOutcome(k=k, t=k * cert.dt, x=x, x_measured=x, xhat=xh, u_ai=u_ai, decision=d, reason=d.reason,
                         source="measured", ai="ok" if u_ai is not None else "silent", ai_source=None,
                         guarantee=True, apply_offset_ms=0.0, events=(), hold=False)
        r = step_record(so, Timeline(time_boot_ms=round(k * cert.dt * 1000)))
        if tamper_k == k:
            r["u"] = (np.asarray(r["u"]) + 0.01).tolist()
        rec.write("/guard/step", r)
        out.append(r)
        x = cert.A @ x + cert.B @ d.u
    rec.write("/guard/event", {"t": steps * cert.dt, "level": "info", "text": "done"})
    rec.close()
    return out


def truth_log(path: Path, x0: list[float], altitude: float, accel: list[float], steps: int) -> None:
    """A ``/sim/truth`` log (the sim's schema) of the sim's physics (100 Hz exact ZOH) flown with a
    constant 3-axis acceleration in armed OFFBOARD from the first record."""
    from guard.log.writer import McapJsonWriter
    from sim.vehicle.dynamics import DynamicsConfig, Physics, PhysicsState
    from sim.vehicle.truth import TRUTH_SCHEMA, TRUTH_TOPIC

    physics = Physics(DynamicsConfig())
    state = PhysicsState(x=(x0[0], x0[1], x0[2], x0[3]), z=-altitude, vz=0.0, on_ground=False)
    w = McapJsonWriter(path, profile="", library="test")
    w.add_topic(TRUTH_TOPIC, "safesec.SimTruth", TRUTH_SCHEMA)
    for i in range(steps * 10 + 1):
        t = i * 0.01
        w.write(TRUTH_TOPIC, {"t": t, "step": i, "x": list(state.x), "altitude": -state.z,
                              "vertical_speed": -state.vz, "mode": "OFFBOARD", "armed": True,
                              "accel": list(state.a_applied), "accel_z": state.a_z, "failsafe": False},
                round(t * 1e9))
        state = physics.step(state, (accel[0], accel[1]), accel[2])
    w.close()
