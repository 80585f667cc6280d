"""Telemetry stream schedule, pure: which messages are due at a given (simulated) time.

Default rates are PX4's onboard-link rates (mavlink_main.cpp, MAVLINK_MODE_ONBOARD) for the
messages the sim sends (GPS_RAW_INT and VFR_HUD added for GCS tools). SET_MESSAGE_INTERVAL
changes a rate (interval -1 disables, 0 restores the default).
Time is an argument; the caller uses simulated time in both clock modes.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DEFAULT_RATES_HZ", "MSG_IDS", "StreamSchedule"]

#: message name -> MAVLink message id
MSG_IDS: dict[str, int] = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "GPS_RAW_INT": 24,
    "ATTITUDE": 30,
    "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33,
    "VFR_HUD": 74,
    "POSITION_TARGET_LOCAL_NED": 85,
    "HOME_POSITION": 242,
    "EXTENDED_SYS_STATE": 245,
}

DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 100.0,
    "GLOBAL_POSITION_INT": 50.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "HOME_POSITION": 0.5,
    "GPS_RAW_INT": 5.0,  #: for GCS tools (mavsummarize, mavtogpx); PX4 streams it on every link
    "VFR_HUD": 4.0,
}


@dataclass
class _Stream:
    interval: float | None  #: s; None = disabled
    next_due: float


class StreamSchedule:
    def __init__(self, rates_hz: dict[str, float] | None = None, start: float = 0.0) -> None:
        rates = dict(DEFAULT_RATES_HZ if rates_hz is None else rates_hz)
        self._streams = {
            name: _Stream(1.0 / hz if hz > 0 else None, start) for name, hz in rates.items()
        }

    def names(self) -> list[str]:
        return list(self._streams)

    def interval(self, name: str) -> float | None:
        return self._streams[name].interval

    def due(self, now: float) -> list[str]:
        """Names due at ``now`` (each at most once); their next due time moves on."""
        out = []
        for name, s in self._streams.items():
            if s.interval is None or now + 1e-9 < s.next_due:
                continue
            out.append(name)
            s.next_due += s.interval
            if s.next_due <= now:  # fell behind (e.g. a lockstep period): do not burst
                s.next_due = now + s.interval
        return out

    def set_interval_us(self, msg_id: int, interval_us: float, now: float) -> bool:
        """SET_MESSAGE_INTERVAL; False if ``msg_id`` is not a stream of this vehicle."""
        name = next((n for n, i in MSG_IDS.items() if i == msg_id), None)
        if name is None or name not in self._streams:
            return False
        s = self._streams[name]
        if interval_us < 0:
            s.interval = None
        elif interval_us == 0:
            hz = DEFAULT_RATES_HZ.get(name, 0.0)
            s.interval = 1.0 / hz if hz > 0 else None
        else:
            s.interval = max(interval_us * 1e-6, 1e-3)
        s.next_due = now
        return True

    def interval_us(self, msg_id: int) -> int | None:
        name = next((n for n, i in MSG_IDS.items() if i == msg_id), None)
        if name is None or name not in self._streams:
            return None
        iv = self._streams[name].interval
        return -1 if iv is None else round(iv * 1e6)
