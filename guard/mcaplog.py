"""MCAP JSON logs: a small, topic-agnostic writer and a crash-tolerant reader.

The log convention is Foxglove's (DESIGN.md, "MCAP log"): every message is a UTF-8 JSON object
(message encoding ``json``) on a channel whose schema is a JSON Schema (schema encoding
``jsonschema``), so Foxglove can plot any field. Chunks are zstd-compressed.

Writer::

    with McapJsonWriter("flight.mcap", profile="", library="safesec-sim") as log:
        log.add_topic("/sim/truth", "safesec.SimTruth", {"type": "object", ...})
        log.write("/sim/truth", {"t": 0.0, "x": [0, 0, 0, 0]}, log_time_ns=0)

Durability: the writer closes the chunk in progress and flushes the stream (``flush()``) whenever
``flush_interval_ns`` of *log time* (default 0.5 s) or ``flush_every`` messages have passed since
the last flush, so a writer killed with SIGKILL loses at most the last ~0.5 s of messages. The
module never reads a clock: the caller's ``log_time_ns`` drives everything. ``close()`` writes the
summary section and footer (a properly finished, indexed MCAP file).

Reader: :func:`read_messages` streams records from the start of the file and yields
``(topic, log_time_ns, dict)``. A file without footer or with a torn/corrupt tail (a killed
writer) yields every intact message before the damage and then stops, without raising. A file
that is not MCAP at all (wrong magic, empty, unreadable) raises :class:`LogError` with one line.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from certificates.errors import LogError

__all__ = ["MCAP_MAGIC", "McapJsonWriter", "read_messages"]

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: Default flush policy: at most this much log time or this many messages are lost on a crash.
DEFAULT_FLUSH_INTERVAL_NS = 500_000_000
DEFAULT_FLUSH_EVERY = 2000
DEFAULT_CHUNK_SIZE = 64 * 1024


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (JSON has no NaN/inf)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def _encode(obj: Mapping[str, Any]) -> bytes:
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False)
    except TypeError as err:
        raise LogError(f"mcap log: message is not JSON-serialisable ({err})") from err
    return text.encode("utf-8")


class McapJsonWriter:
    """Write JSON messages to an MCAP file (a path) or any writable binary stream."""

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        profile: str = "",
        library: str = "safesec",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_ns: int = DEFAULT_FLUSH_INTERVAL_NS,
        flush_every: int = DEFAULT_FLUSH_EVERY,
    ) -> None:
        self._own: IO[bytes] | None = None
        if isinstance(output, str | Path):
            try:
                self._own = open(output, "wb")  # noqa: SIM115 - closed in close()
            except OSError as err:
                raise LogError(f"mcap log {output}: cannot open ({err.strerror or err})") from err
            stream: IO[bytes] = self._own
        else:
            stream = output
        self._name = str(output) if isinstance(output, str | Path) else "<stream>"
        self._writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._channels: dict[str, int] = {}
        self._flush_interval_ns = int(flush_interval_ns)
        self._flush_every = max(1, int(flush_every))
        self._since_flush = 0
        self._last_flush_ns: int | None = None
        self._closed = False
        try:
            self._writer.start(profile=profile, library=library)
            self._writer.flush()
        except OSError as err:
            raise LogError(f"mcap log {self._name}: cannot write ({err.strerror or err})") from err

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(self._channels)

    def add_topic(self, topic: str, schema_name: str, jsonschema: Mapping[str, Any]) -> None:
        """Register ``topic`` with a JSON Schema (idempotent for an already registered topic)."""
        if topic in self._channels:
            return
        data = json.dumps(jsonschema, separators=(",", ":")).encode("utf-8")
        schema_id = self._writer.register_schema(name=schema_name, encoding="jsonschema", data=data)
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id
        )

    def write(self, topic: str, obj: Mapping[str, Any], log_time_ns: int) -> None:
        """Append one message; flushes per the policy in the module docstring."""
        if self._closed:
            raise LogError(f"mcap log {self._name}: write after close")
        channel = self._channels.get(topic)
        if channel is None:
            raise LogError(f"mcap log {self._name}: topic {topic!r} was not added")
        t = int(log_time_ns)
        try:
            self._writer.add_message(
                channel_id=channel, log_time=t, data=_encode(obj), publish_time=t
            )
        except OSError as err:
            raise LogError(f"mcap log {self._name}: cannot write ({err.strerror or err})") from err
        self._since_flush += 1
        if self._last_flush_ns is None:
            self._last_flush_ns = t
        due = t - self._last_flush_ns >= self._flush_interval_ns
        if due or self._since_flush >= self._flush_every:
            self.flush(t)

    def flush(self, log_time_ns: int | None = None) -> None:
        """Close the chunk in progress and flush it to the stream (not fsync)."""
        if self._closed:
            return
        try:
            self._writer.flush()
        except OSError as err:
            raise LogError(f"mcap log {self._name}: cannot write ({err.strerror or err})") from err
        self._since_flush = 0
        if log_time_ns is not None:
            self._last_flush_ns = int(log_time_ns)

    def close(self) -> None:
        """Write the summary section and footer; close the file if this writer opened it."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        except OSError as err:
            raise LogError(f"mcap log {self._name}: cannot finish ({err.strerror or err})") from err
        finally:
            if self._own is not None:
                self._own.close()

    def __enter__(self) -> McapJsonWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def read_messages(
    path: str | Path, topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, message)`` for every intact JSON message, in file order."""
    wanted = None if topics is None else set(topics)
    try:
        fh = open(path, "rb")  # noqa: SIM115 - closed in the finally below
    except OSError as err:
        raise LogError(f"mcap log {path}: cannot open ({err.strerror or err})") from err
    try:
        head = fh.read(len(MCAP_MAGIC))
        if not head:
            raise LogError(f"mcap log {path}: empty file, not an MCAP log")
        if head != MCAP_MAGIC[: len(head)]:
            raise LogError(f"mcap log {path}: not an MCAP file (bad magic)")
        if len(head) < len(MCAP_MAGIC):
            return  # torn inside the magic: a writer killed at once, no messages
        fh.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records = StreamReader(fh, validate_crcs=True).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception:
                # A torn or corrupt tail (EndOfFile, CRC, zstd, struct errors, ...): keep what was
                # intact before it and stop, as a crash-tolerant reader must.
                return
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or channel.message_encoding != "json":
                    continue
                if wanted is not None and channel.topic not in wanted:
                    continue
                try:
                    obj = json.loads(record.data.decode("utf-8"))
                except (UnicodeDecodeError, json.JSONDecodeError):
                    return
                if isinstance(obj, dict):
                    yield channel.topic, int(record.log_time), obj
            elif isinstance(record, Footer):
                return
    finally:
        fh.close()
