"""An UNGUARDED relay: the AI's setpoints go straight to the vehicle. For comparison only.

``safesec demo --no-guard`` uses this to show what the AI does without the Safe-Sec-visor: the
same zenoh keys as the guard (``<ns>/state`` out, ``<ns>/ai/setpoint`` in), the same MAVLink
setpoints (type_mask 3387; 3135 with a 3-axis certificate, guard/axes.py), no checks at all beyond
the vehicle's own. It is deliberately not an
option of ``safesec guard``: the guard has no switch that turns the guarantee off.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from certificates import Certificate
from certificates.errors import LinkError
from guard.ai.zenoh_link import AiLink
from guard.decide.axes import vehicle_axes
from guard.decide.lag import LagTracker
from guard.vehicle.link import VehicleLink

__all__ = ["PassthroughStats", "run_passthrough"]


@dataclass
class PassthroughStats:
    steps: int = 0
    silent: int = 0
    max_speed: float = 0.0
    max_abs_p: float = 0.0


def run_passthrough(
    cert: Certificate,
    vehicle_url: str,
    vehicle_id: str,
    zenoh_listen: Sequence[str],
    steps: int,
    lockstep: bool,
    on_step: Callable[[int, np.ndarray, PassthroughStats], None] | None = None,
    wait_ai: float = 10.0,
) -> PassthroughStats:
    axes = vehicle_axes(cert)
    link = VehicleLink(vehicle_url, axes=axes)
    ai = AiLink.open(vehicle_id, list(zenoh_listen), [], m=axes.m)
    stats = PassthroughStats()
    try:
        link.wait_heartbeat(10.0)
        s = link.wait_state(0, 5.0)
        if s is None:
            raise LinkError("passthrough: no LOCAL_POSITION_NED from the vehicle")
        z = s.z
        end = time.monotonic() + wait_ai
        while not ai.has_token and time.monotonic() < end:
            time.sleep(0.05)

        hover = 0.0 if axes.vertical else None  # a_d = 0 is hover (gravity-compensated)

        def keepalive() -> None:
            st = link.newest_state()
            link.send_setpoint(st.time_boot_ms if st else 0, 0.0, 0.0, z, a_d=hover)

        for _ in range(5):  # PX4: a live setpoint stream before OFFBOARD
            keepalive()
            time.sleep(0.05)
        link.arm(between=keepalive)
        link.set_offboard(between=keepalive)
        seq, tbm = 0, -1
        t_start = time.monotonic()
        # a response-lag certificate: the AI gets its state [p, v, a] per axis, a from the inputs sent
        # (applied at the state's instant, from rest), as the guard tracks it (guard.decide.lag)
        lag = LagTracker(axes.lag_tau, axes.count) if axes.lag_tau is not None else None
        if lag is not None:
            lag.reset(s.time_boot_ms / 1000.0, [0.0] * axes.count)
        for k in range(steps):
            if lockstep:
                sample = link.wait_state(seq, 2.0, tbm)
            else:  # wall-clock period: the newest state at each tick
                time.sleep(max(0.0, t_start + k * cert.dt - time.monotonic()))
                sample = link.wait_state(seq, 2.0)
            if sample is None:
                raise LinkError("passthrough: vehicle telemetry stopped")
            seq, tbm = sample.seq, sample.time_boot_ms
            ai.open_step(k)
            t_s = sample.time_boot_ms / 1000.0
            x_ai = sample.x if lag is None else axes.certificate_state(sample.x, lag.at(t_s))
            ai.publish_state(k, t_s, x_ai.tolist())
            # lockstep: simulated time waits for the answer (deterministic); real time: half a period
            prop = ai.wait_setpoint(k, time.monotonic() + (1.0 if lockstep else 0.5 * cert.dt))
            if prop.accel is None:
                stats.silent += 1
                u = (0.0,) * axes.m
            else:
                u = prop.accel
            link.send_setpoint(sample.time_boot_ms, u[0], u[1], z, a_d=u[2] if axes.vertical else None)
            if lag is not None:
                with contextlib.suppress(TypeError, ValueError):  # a malformed proposal: a stays
                    lag.applied(t_s, [float(v) for v in u][: axes.count])
            stats.steps += 1
            x = sample.x
            stats.max_speed = max(stats.max_speed, float(np.max(np.abs(x[[1, 3]]))))
            stats.max_abs_p = max(stats.max_abs_p, float(np.max(np.abs(x[[0, 2]]))))
            if on_step:
                on_step(k, x, stats)
        return stats
    finally:
        ai.close()
        link.close()
