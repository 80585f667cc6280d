"""Link helpers, pure: seeded packet loss and latency.

:class:`Impairment` decides, for one direction of the link, whether a datagram is lost and when
it is delivered (``now`` is passed in; nothing here reads a clock). With loss 0 and latency 0 it
delivers everything at once and draws no random numbers.

MAVLink 2 signing (the key file, the signature check) is :mod:`guard.vehicle.signing`, shared with the
guard; its names are re-exported here for the sim's callers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from guard.vehicle.signing import SignatureCheck, load_signing_key, signing_timestamp_now

__all__ = ["Impairment", "ImpairmentConfig", "SignatureCheck", "load_signing_key",
           "signing_timestamp_now"]


@dataclass(frozen=True)
class ImpairmentConfig:
    loss: float = 0.0  #: probability a datagram is dropped, 0..1
    latency: float = 0.0  #: s, added to every delivered datagram
    jitter: float = 0.0  #: s, uniform extra delay 0..jitter
    seed: int = 0

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.latency > 0 or self.jitter > 0


class Impairment:
    def __init__(self, config: ImpairmentConfig) -> None:
        self.config = config
        self._rng = np.random.default_rng(config.seed)
        self.dropped = 0

    def deliver_at(self, now: float) -> float | None:
        """When a datagram handed over at ``now`` arrives, or None if it is lost."""
        cfg = self.config
        if cfg.loss > 0 and float(self._rng.random()) < cfg.loss:
            self.dropped += 1
            return None
        delay = cfg.latency
        if cfg.jitter > 0:
            delay += cfg.jitter * float(self._rng.random())
        return now + delay
