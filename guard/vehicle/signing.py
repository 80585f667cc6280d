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
component) stream. A stream not seen before may start at most one minute behind the *local
signing timestamp* (:class:`SigningClock`), and (with a ``floor``) must lie above every timestamp
this key's holder had sent or accepted before it restarted. Unlike pymavlink 2.4's built-in check,
the stream's timestamp is recorded only *after* the signature verified, so one forged packet with a
huge timestamp cannot lock the real sender out.

The local signing timestamp (MAVLink signing spec, "Handling Timestamps"; the MAVLink C library's
``mavlink_signature_check`` and ``mavlink_sign_packet``, which PX4's mavlink module runs)
----------------------------------------------------------------------------------------------
One value per system: every packet it signs carries the next one (+1 per packet), every validly
signed packet it accepts raises it to that packet's timestamp, and it starts at the larger of the
system clock and the value stored when it last ran. The guard's :class:`SigningClock` is that
(``follow_wall``), kept in :class:`TimestampStore` (a file beside the key, written before any
timestamp at or above the stored one is sent or accepted), so its own timestamps never repeat,
even across a restart whose wall clock went back. PX4 keeps no system clock in it: its value
starts at what SETUP_SIGNING stored (src/modules/mavlink/mavlink_sign_control.cpp: the key file
holds the key and the initial_timestamp, written only when SETUP_SIGNING arrives), so after a power
cycle its stream can be far behind the guard's clock; it catches up as soon as it accepts one
signed packet from the guard. ``safesec sim`` models that clock (``follow_wall=False``).

Signing
-------
:func:`enable_signing` makes a pymavlink ``MAVLink`` object sign what it packs; call
:func:`refresh_timestamp` with the system's :class:`SigningClock` before each pack (pymavlink only
adds 1 per packet; the clock brings the stream up to the local signing timestamp, never back).
Use separate ``MAVLink`` objects for sending and parsing: a parser with a ``secret_key`` would run
pymavlink's own check instead of this one.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import threading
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
    "STAMP_SUFFIX",
    "UNSIGNED",
    "SignatureCheck",
    "SigningClock",
    "TimestampStore",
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
#: The stored timestamp is kept this far (10 us units: 2 s) above every timestamp sent or accepted,
#: so the file is rewritten about once every 2 s of signing, not once per packet.
STORE_AHEAD = 2 * 100_000
#: :class:`TimestampStore`'s file: the key file's name plus this.
STAMP_SUFFIX = ".stamp"
#: The largest 48-bit timestamp.
MAX_TIMESTAMP = (1 << 48) - 1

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


class TimestampStore:
    """The guard's signing timestamp on disk: one decimal number (10 us units since 2015-01-01) in
    ``path`` (the key file's name + :data:`STAMP_SUFFIX`), written atomically (a temporary file,
    then rename; mode 0600) and never lowered. A missing file is 0; anything else unreadable is a
    one-line ConfigError (fail closed: a damaged store must not silently forget what was seen)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def beside(cls, key_path: str | Path) -> TimestampStore:
        return cls(Path(str(key_path) + STAMP_SUFFIX))

    def load(self) -> int:
        try:
            text = self.path.read_text(encoding="ascii").strip()
        except FileNotFoundError:
            return 0
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(f"signing timestamp {self.path}: cannot read ({err})") from err
        if not text.isdigit() or int(text) > MAX_TIMESTAMP:
            raise ConfigError(f"signing timestamp {self.path}: not a 48-bit timestamp ({text[:40]!r}); "
                              "delete it only if no signed traffic could be replayed to this guard")
        return int(text)

    def save(self, value: int) -> None:
        """Store ``value`` (or keep the larger one already stored), under an exclusive lock on
        ``path.lock`` (two processes with one key cannot lower it). ConfigError if it cannot."""
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        try:
            lock = os.open(self.path.with_name(self.path.name + ".lock"), os.O_WRONLY | os.O_CREAT, 0o600)
        except OSError as err:
            raise ConfigError(f"signing timestamp {self.path}: cannot lock ({err.strerror or err})") from err
        try:
            fcntl.flock(lock, fcntl.LOCK_EX)
            value = max(int(value), self.load())
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.write(fd, f"{value}\n".encode("ascii"))
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
        except OSError as err:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise ConfigError(f"signing timestamp {self.path}: cannot write ({err.strerror or err})") from err
        finally:
            os.close(lock)  # releases the lock


class SigningClock:
    """The local signing timestamp of one system (module docstring), shared by its streams.

    ``follow_wall``: never below the wall clock (``now``, 10 us units): the guard. False: a pure
    counter from ``start`` raised by what is sent and accepted: PX4's. ``store``: keep the value
    persistent (:class:`TimestampStore`): loaded at construction (the value never starts below it;
    :attr:`stored_floor` is what was loaded), and rewritten, :data:`STORE_AHEAD` above, before a
    timestamp at or above the stored one is handed out or accepted. Thread-safe."""

    def __init__(
        self,
        *,
        follow_wall: bool = True,
        start: int = 0,
        now: Callable[[], int] = signing_timestamp_now,
        store: TimestampStore | None = None,
    ) -> None:
        self._now = now
        self._follow = follow_wall
        self._lock = threading.Lock()
        self._store = store
        self.stored_floor = store.load() if store is not None else 0
        self._value = max(int(start), self.stored_floor)
        self._limit = -1
        if store is not None:
            with self._lock:
                self._reserve(self._current())

    def _current(self) -> int:
        return max(self._now(), self._value) if self._follow else self._value

    def current(self) -> int:
        """The local signing timestamp now."""
        with self._lock:
            return self._current()

    def _reserve(self, ts: int) -> None:
        if self._store is not None and ts >= self._limit:
            limit = min(MAX_TIMESTAMP, max(ts, self._current()) + STORE_AHEAD)
            self._store.save(limit)
            self._limit = limit

    def observe(self, ts: int) -> None:
        """A timestamp sent or validly received: the local timestamp is at least ``ts`` from now on."""
        with self._lock:
            self._reserve(ts)
            if ts > self._value:
                self._value = ts

    def reset(self, ts: int) -> None:
        """PX4's SETUP_SIGNING: the value becomes ``ts`` (even a lower one)."""
        with self._lock:
            self._value = int(ts)

    def stamp(self, mav: Any) -> None:
        """Bring the signing ``mav``'s next timestamp up to the local one (never back) and count it."""
        with self._lock:
            ts = max(int(mav.signing.timestamp), self._current())
            self._reserve(ts + 1)
            mav.signing.timestamp = ts
            if ts + 1 > self._value:
                self._value = ts + 1  # pymavlink adds 1 after signing with ts


class SignatureCheck:
    """Checks incoming packets against one secret key; keeps the per-stream timestamps.

    ``clock``: the local signing timestamp (default: a wall-following one from ``now``), raised
    by every accepted packet. ``floor``: a stream not seen before must lie above it (the guard
    passes its :attr:`SigningClock.stored_floor`: nothing it saw before a restart is taken again)."""

    def __init__(
        self,
        key: bytes,
        now: Callable[[], int] = signing_timestamp_now,
        *,
        clock: SigningClock | None = None,
        floor: int = 0,
    ) -> None:
        if len(key) != 32:
            raise ConfigError("signing key must be 32 bytes")
        self._key = key
        self.clock = SigningClock(now=now) if clock is None else clock
        self.floor = int(floor)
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
            if ts <= self.floor:
                return REPLAYED
            if ts + NEW_STREAM_WINDOW < self.clock.current():
                return NEW_STREAM_TOO_OLD
        elif ts <= last:
            return REPLAYED
        self._last[stream] = ts  # only now: the signature verified
        self.clock.observe(ts)
        return ""


def enable_signing(mav: Any, key: bytes, link_id: int = 0, clock: SigningClock | None = None) -> None:
    """Make the pymavlink ``MAVLink`` object ``mav`` sign every packet it packs with ``key``, its
    first timestamp the ``clock``'s (default: the wall clock)."""
    if len(key) != 32:
        raise ConfigError("signing key must be 32 bytes")
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = signing_timestamp_now() if clock is None else clock.current()


def refresh_timestamp(mav: Any, clock: SigningClock | None = None) -> None:
    """Bring a signing ``mav``'s timestamp up to the ``clock``'s (default: the wall clock), never
    back: call before pack."""
    if clock is not None:
        clock.stamp(mav)
        return
    now = signing_timestamp_now()
    if mav.signing.timestamp < now:
        mav.signing.timestamp = now
