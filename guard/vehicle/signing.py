"""MAVLink 2 message signing, one implementation for the guard and ``safesec sim``.

The key
-------
:func:`load_signing_key` reads a 32-byte secret from a file, one rule everywhere: the file holds
exactly 32 raw bytes (not all printable text), or 64 hex digits (surrounding whitespace ignored;
``safesec keys init`` writes ``mavlink.key`` this way). Anything else, a passphrase included, is
refused with a one-line :class:`ConfigError`: a passphrase is low-entropy, and a damaged hex
file must not silently become a different key. A MAVProxy ``signing setup PASSPHRASE`` key is its
SHA-256; write its hex to the file (``printf %s PASSPHRASE | sha256sum | cut -c1-64 > FILE``).

Checking
--------
:class:`SignatureCheck` verifies one whole received packet (MAVLink 2 spec, "Message signing"):
the 48-bit signature is the first 6 bytes of SHA-256(key + header + payload + CRC + link id +
timestamp); the 48-bit timestamp (10 us since 2015-01-01) must increase per (link id, system,
component) stream, and a new stream may start at most one minute before our wall clock. Unlike
pymavlink 2.4's built-in check, the stream's timestamp is recorded only *after* the signature
verified, so one forged packet with a huge timestamp cannot lock the real sender out.

Signing
-------
:func:`enable_signing` makes a pymavlink ``MAVLink`` object sign what it packs; call
:func:`refresh_timestamp` before each pack so the timestamp follows the wall clock (pymavlink
only adds 1 per packet, which drifts behind real time and eventually looks like a stale stream).
Use separate ``MAVLink`` objects for sending and parsing: a parser with a ``secret_key`` would run
pymavlink's own check instead of this one.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from certificates.errors import ConfigError

__all__ = [
    "BAD_SIGNATURE",
    "NEW_STREAM_TOO_OLD",
    "REPLAYED",
    "SIGNING_EPOCH",
    "UNSIGNED",
    "SignatureCheck",
    "enable_signing",
    "load_signing_key",
    "refresh_timestamp",
    "signing_timestamp_now",
]

MAVLINK_IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)
#: MAVLink signing epoch: 2015-01-01T00:00:00Z; timestamp unit 10 us.
SIGNING_EPOCH = 1420070400
#: A new stream may start at most this far (10 us units: one minute) behind our clock.
NEW_STREAM_WINDOW = 60 * 100_000

#: Reasons :meth:`SignatureCheck.verify` gives (also used as counter keys).
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad signature"
REPLAYED = "replayed or old timestamp"
NEW_STREAM_TOO_OLD = "new stream too old"


def signing_timestamp_now() -> int:
    """The MAVLink 2 signing timestamp of the wall clock (10 us units since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH) * 100_000)


def load_signing_key(path: str | Path, what: str = "--signing-key") -> bytes:
    """The 32-byte key in ``path``: 64 hex digits (whitespace around ignored) or 32 raw bytes.

    ``what`` names the key's source in the one-line ConfigError (a flag, or ``--keys DIR``).
    """
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise ConfigError(f"{what} {path}: cannot read ({err.strerror or err})") from err
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32 and not all(32 <= b < 127 for b in data):
        return data
    if not text:
        raise ConfigError(f"{what} {path}: file is empty")
    raise ConfigError(
        f"{what} {path}: expected 64 hex digits or 32 raw bytes (a passphrase is not accepted: "
        "use the hex of its SHA-256)"
    )


class SignatureCheck:
    """Checks incoming packets against one secret key; keeps the per-stream timestamps."""

    def __init__(self, key: bytes, now: Callable[[], int] = signing_timestamp_now) -> None:
        if len(key) != 32:
            raise ConfigError("signing key must be 32 bytes")
        self._key = key
        self._now = now
        self._last: dict[tuple[int, int, int], int] = {}

    def verify(self, msgbuf: bytes | bytearray, incompat_flags: int, sysid: int, compid: int) -> str:
        """'' if ``msgbuf`` (one whole packet) is validly signed, else the reason it is not."""
        if not incompat_flags & MAVLINK_IFLAG_SIGNED or len(msgbuf) < SIGNATURE_LEN + 12:
            return UNSIGNED
        link_id = msgbuf[-13]
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        digest = hashlib.sha256(self._key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            return BAD_SIGNATURE
        stream = (link_id, sysid, compid)
        last = self._last.get(stream)
        if last is None:
            if ts + NEW_STREAM_WINDOW < self._now():
                return NEW_STREAM_TOO_OLD
        elif ts <= last:
            return REPLAYED
        self._last[stream] = ts  # only now: the signature verified
        return ""


def enable_signing(mav: Any, key: bytes, link_id: int = 0) -> None:
    """Make the pymavlink ``MAVLink`` object ``mav`` sign every packet it packs with ``key``."""
    if len(key) != 32:
        raise ConfigError("signing key must be 32 bytes")
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = signing_timestamp_now()


def refresh_timestamp(mav: Any) -> None:
    """Bring a signing ``mav``'s timestamp up to the wall clock (never back): call before pack."""
    now = signing_timestamp_now()
    if mav.signing.timestamp < now:
        mav.signing.timestamp = now
