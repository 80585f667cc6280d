"""When did the vehicle apply a setpoint, if it does not say? Bounds from the link (pure).

The timing bound (:class:`guard.decide.timing.TimingBound`) assumes that step k's input takes effect
within eps of its instant s_k, and the guard checks it per step. Where the vehicle reports the
application instant (``safesec sim``'s default POSITION_TARGET_LOCAL_NED: the setpoint's own
type_mask, stamped with the instant it took effect), the guard measures the error. PX4 does not:
its POSITION_TARGET_LOCAL_NED (src/modules/mavlink/streams/POSITION_TARGET_LOCAL_NED.hpp) is the
position controller's setpoint (vehicle_local_position_setpoint), its time_boot_ms is that topic's
publish time (the controller cycle, floored to the ms), its type_mask has the IGNORE bit of each
NaN field (an acceleration setpoint with z held, 3387, comes back as 3099), and it is streamed at
10 Hz on an onboard link (mavlink_main.cpp, onboard stream list) only when the topic updated. No
message marks the instant a setpoint is applied. The receiver (mavlink_receiver.cpp,
handle_message_set_position_target_local_ned) publishes the trajectory setpoint stamped with its
own receipt time (hrt_absolute_time(); the message's time_boot_ms is not used), and the position
controller takes it at its next cycle (it runs on each new local position estimate).

So the application instant a_k lies in

    [w_lo + theta_lo,  w_hi + lead_max + T_ctrl]          (vehicle clock)

where [w_lo, w_hi] is the local-clock window of the write (the worker spins to the scheduled
instant w_lo, writes, and stamps w_hi after the write returned), theta = vehicle - local clock,
theta >= theta_lo, lead_max bounds (vehicle instant the setpoint is taken in) - (local instant it
was written), and T_ctrl is the vehicle's controller period (the setpoint waits at most that long
for the next cycle; a vehicle applying at receipt, like ``safesec sim``, has T_ctrl = 0).

TIMESYNC (src/modules/mavlink/mavlink_timesync.cpp): a request carries tc1 = 0 and ts1 = the
sender's time in ns; PX4 answers with tc1 = its boot time in ns (hrt_absolute_time() * 1000) and
ts1 echoed. With our send instant l1 = ts1 and receive instant l2 of the answer, the forward and
return delays are >= 0, so theta is in [tc1 - l2, tc1 - l1] (width = the round trip); theta_lo is
the largest tc1 - l2 in a sliding window (widened by a clock drift allowance for its age). PX4
stamps tc1 when its receiver handles the request, the same receiver that stamps and publishes a
setpoint, so tc1 - l1 = theta + (network delay + handling delay) is exactly the "written ->
taken" lead of that request: lead_max is the largest tc1 - l1 in the window (plus the drift
allowance). The assumption stated here: a setpoint is not taken later after its write than the
slowest TIMESYNC request of the last :data:`WINDOW_S` seconds (``safesec sim`` takes a setpoint at
its kernel arrival instant and stamps tc1 with the request's, for the same reason).
"""

from __future__ import annotations

from collections import deque

from guard.ports import LinkTiming

__all__ = ["DRIFT", "WINDOW_S", "LinkClock", "LinkTiming", "application_bound"]

#: TIMESYNC samples older than this (s, local clock) are forgotten (at 10 Hz: 30 samples; the
#: drift allowance over it is 0.3 ms).
WINDOW_S = 3.0
#: Clock drift allowance between the two clocks (s per s): 100 ppm, twice a common crystal's 50 ppm.
DRIFT = 100e-6


class LinkClock:
    """TIMESYNC samples -> :class:`LinkTiming`. Pure: every time is an argument (local s, vehicle s)."""

    def __init__(self, window_s: float = WINDOW_S, drift: float = DRIFT) -> None:
        self.window = float(window_s)
        self.drift = float(drift)
        self._q: deque[tuple[float, float, float]] = deque()  # (local sent, vehicle stamp, local received)

    def observe(self, sent: float, vehicle: float, received: float) -> bool:
        """One answered request; False (ignored) if it cannot be one (received before sent, or a
        round trip longer than the window)."""
        rtt = received - sent
        if not (0.0 <= rtt < self.window):
            return False
        self._q.append((sent, vehicle, received))
        while self._q and self._q[0][2] < received - self.window:
            self._q.popleft()
        return True

    def timing(self, now: float) -> LinkTiming | None:
        """The bounds at local time ``now`` (None: no sample in the window)."""
        while self._q and self._q[0][2] < now - self.window:
            self._q.popleft()
        if not self._q:
            return None
        d = self.drift
        theta_lo = max(v - r - d * max(0.0, now - r) for _, v, r in self._q)
        theta_hi = min(v - s + d * max(0.0, now - r) for s, v, r in self._q)
        lead_max = max(v - s + d * max(0.0, now - r) for s, v, r in self._q)
        rtts = [r - s for s, _, r in self._q]
        return LinkTiming(theta_lo, theta_hi, lead_max, min(rtts), max(rtts), len(self._q))

    def clear(self) -> None:
        """Forget every sample (the vehicle's clock went back: it rebooted)."""
        self._q.clear()


def application_bound(
    write_lo: float, write_hi: float, link: LinkTiming, controller_period: float, intended: float
) -> tuple[float, float]:
    """[e_lo, e_hi] (s): the application instant less the intended one (vehicle clock), for a
    setpoint written in the local window [write_lo, write_hi] (module docstring)."""
    lo = write_lo + link.theta_lo - intended
    hi = write_hi + link.lead_max + controller_period - intended
    return lo, hi
