"""Link helpers, pure: seeded packet loss and latency, and MAVLink 2 signature checking.

:class:`Impairment` decides, for one direction of the link, whether a datagram is lost and when
it is delivered (``now`` is passed in; nothing here reads a clock). With loss 0 and latency 0 it
delivers everything at once and draws no random numbers.

:class:`SignatureCheck` verifies MAVLink 2 signatures itself (SHA-256 over key + packet, the
48-bit signature, a per-(link, system, component) timestamp that must increase). Unlike
pymavlink's built-in check it records the timestamp only *after* the signature verified, so a
forged packet with a huge timestamp cannot lock a legitimate sender out.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from certificates.errors import ConfigError

__all__ = ["Impairment", "ImpairmentConfig", "SignatureCheck", "load_signing_key",
           "signing_timestamp_now"]

MAVLINK_IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
#: MAVLink signing epoch: 2015-01-01T00:00:00Z; timestamp unit 10 us.
SIGNING_EPOCH = 1420070400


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


def signing_timestamp_now() -> int:
    """The MAVLink 2 signing timestamp for the wall clock (IO edge: used once at start)."""
    return int((time.time() - SIGNING_EPOCH) * 100_000)


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte key from FILE: 64 hex characters, or exactly 32 raw bytes."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise ConfigError(f"--signing-key {path}: cannot read ({err.strerror or err})") from err
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return data
    raise ConfigError(f"--signing-key {path}: expected 64 hex characters or 32 raw bytes")


class SignatureCheck:
    """Checks incoming packets against one secret key."""

    def __init__(self, key: bytes) -> None:
        if len(key) != 32:
            raise ConfigError("signing key must be 32 bytes")
        self._key = key
        self._last: dict[tuple[int, int, int], int] = {}

    def verify(
        self, msgbuf: bytes | bytearray, incompat_flags: int, sysid: int, compid: int
    ) -> str:
        """'' if ``msgbuf`` (one whole packet) is validly signed, else the reason it is not."""
        if not incompat_flags & MAVLINK_IFLAG_SIGNED or len(msgbuf) < SIGNATURE_LEN + 12:
            return "unsigned"
        link_id = msgbuf[-13]
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        digest = hashlib.sha256(self._key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            return "bad signature"
        key = (link_id, sysid, compid)
        last = self._last.get(key)
        if last is not None and ts <= last:
            return "replayed or old timestamp"
        self._last[key] = ts
        return ""

