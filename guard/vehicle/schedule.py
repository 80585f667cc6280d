"""Which state each step uses, waited for on the vehicle link (the timing rules are
:mod:`guard.decide.timing`)."""

from __future__ import annotations

from collections.abc import Callable

from guard.decide.timing import DECIDE_BUDGET_S, LOCKSTEP_STALE_S
from guard.ports import StateSample, VehiclePort

__all__ = ["StateSchedule"]


class StateSchedule:
    """Which state each step uses: :meth:`next` waits for it on the vehicle link (None: stale).

    ``last`` is the newest state used; ``stale_run`` counts consecutive stale steps; ``tbm`` is the
    vehicle-clock stamp (ms) of the current step (extrapolated by whole periods while stale).
    """

    def __init__(
        self,
        vehicle: VehiclePort,
        s0: StateSample,
        dt: float,
        *,
        lockstep: bool,
        telemetry_timeout: float,
        clock: Callable[[], float],
    ) -> None:
        self._vehicle = vehicle
        self._dt_ms = round(dt * 1000)
        self._lockstep = lockstep
        self._timeout = telemetry_timeout
        self._clock = clock
        self.last = s0
        self._target_ms = s0.time_boot_ms
        self._used_seq = s0.seq - 1  # s0 itself counts as fresh for the first step
        self._first = True
        self.stale_run = 0

    @property
    def tbm(self) -> int:
        """The vehicle time (ms) of the current step."""
        if self.stale_run:
            return self.last.time_boot_ms + self.stale_run * self._dt_ms
        return self.last.time_boot_ms

    def restart_at(self, target_ms: int) -> None:
        """Real time: the next step uses the state stamped ``target_ms`` + dt (after arming)."""
        self._target_ms = target_ms

    def next(self, send_at: Callable[[float], float | None]) -> StateSample | None:
        """This step's state, or None if it did not arrive in time. ``send_at(t)`` gives the local
        send instant of the step at vehicle time t (None: sent at once), which bounds the wait."""
        sample = self._wait(send_at)
        self._first = False
        if sample is not None:
            self.last, self._used_seq = sample, sample.seq
            self.stale_run = 0
        else:
            self.stale_run += 1
        return sample

    def _wait(self, send_at: Callable[[float], float | None]) -> StateSample | None:
        v, last = self._vehicle, self.last
        if self._lockstep:
            if self._first:
                return last
            return v.wait_state(self._used_seq, LOCKSTEP_STALE_S, last.time_boot_ms)
        if self._first:
            newest = v.newest_state() or last
            self._target_ms = newest.time_boot_ms
            return newest
        self._target_ms += self._dt_ms
        due = last.received + (self._target_ms - last.time_boot_ms) / 1000.0
        until = due + self._timeout
        sa = send_at(self._target_ms / 1000.0)
        if sa is not None:  # the send stays on time: a later state makes the step stale
            until = min(until, sa - DECIDE_BUDGET_S)
        sample = v.wait_state_at(self._target_ms, max(0.0, until - self._clock()))
        if sample is not None and sample.time_boot_ms - self._target_ms >= self._dt_ms // 2:
            self._target_ms = sample.time_boot_ms  # the stream jumped (or we were late)
        return sample
