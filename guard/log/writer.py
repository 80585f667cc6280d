"""MCAP JSON logs, written: a small, topic-agnostic writer.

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
summary section and footer (a properly finished, indexed MCAP file). Chunk CRCs and the data
section CRC are on, so a reader can tell a damaged file from an intact one.

Chained topics (``chain_topics=("/guard/step",)``, optional ``hmac_key`` = the 32-byte
mavlink.key): each record written on them is linked into a hash chain by :mod:`guard.log.chain`
(fields ``chain_seq``, ``chain``, ``hmac``; the schema gets :data:`guard.log.chain.CHAIN_PROPERTIES`
merged in), anchored on the last ``chain_anchor`` record (``/guard/config``) written before it, and
``close()`` stores the chain's end in a metadata record, so ``safesec audit`` detects an edited,
dropped, reordered or duplicated record and records cut off the end.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from certificates.errors import LogError
from guard.log.chain import CHAIN_PROPERTIES, END_METADATA, ChainEnd, anchor_of, derive_log_key, end_tag, link

__all__ = ["McapJsonWriter", "json_finite"]

#: Default flush policy: at most this much log time or this many messages are lost on a crash.
DEFAULT_FLUSH_INTERVAL_NS = 500_000_000
DEFAULT_FLUSH_EVERY = 2000
DEFAULT_CHUNK_SIZE = 64 * 1024


def json_finite(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (JSON has no NaN/inf)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): json_finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_finite(v) for v in obj]
    return obj


def _encode(obj: Mapping[str, Any]) -> bytes:
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(json_finite(obj), separators=(",", ":"), allow_nan=False)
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
        chain_topics: Iterable[str] = (),
        hmac_key: bytes | None = None,
        chain_anchor: str | None = "/guard/config",
    ) -> None:
        """``chain_topics``: topics whose records are hash-chained; ``hmac_key``: mavlink.key (32
        bytes) to add an HMAC to every link (K_log is derived from it, see :mod:`guard.log.chain`);
        ``chain_anchor``: the topic whose last record before a chain's first link anchors it."""
        self._chain_topics = frozenset(chain_topics)
        try:
            self._log_key = derive_log_key(hmac_key) if hmac_key is not None else None
        except ValueError as err:
            raise LogError(f"mcap log: {err}") from err
        self._chain_anchor = chain_anchor
        self._anchor = anchor_of(None)
        self._chains: dict[str, tuple[int, bytes]] = {}  # topic -> (next chain_seq, previous link)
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
        self._writer = Writer(
            stream, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True
        )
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
        if topic in self._chain_topics and isinstance(jsonschema.get("properties"), Mapping):
            # The chain fields join the schema (already present: left as they are).
            jsonschema = {**jsonschema, "properties": {**CHAIN_PROPERTIES, **jsonschema["properties"]}}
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
        data = self._chained(topic, obj) if topic in self._chain_topics else _encode(obj)
        if topic == self._chain_anchor and not self._chains:
            self._anchor = anchor_of(json.loads(data))
        try:
            self._writer.add_message(channel_id=channel, log_time=t, data=data, publish_time=t)
        except OSError as err:
            raise LogError(f"mcap log {self._name}: cannot write ({err.strerror or err})") from err
        self._since_flush += 1
        if self._last_flush_ns is None:
            self._last_flush_ns = t
        due = t - self._last_flush_ns >= self._flush_interval_ns
        if due or self._since_flush >= self._flush_every:
            self.flush(t)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (closes the chunk in progress)."""
        if self._closed:
            raise LogError(f"mcap log {self._name}: write after close")
        try:
            self._writer.add_metadata(str(name), {str(k): str(v) for k, v in data.items()})
        except OSError as err:
            raise LogError(f"mcap log {self._name}: cannot write ({err.strerror or err})") from err

    def _chained(self, topic: str, obj: Mapping[str, Any]) -> bytes:
        seq, prev = self._chains.get(topic, (0, self._anchor))
        try:
            rec = link(prev, obj, seq, self._log_key)
        except (TypeError, ValueError) as err:
            raise LogError(f"mcap log: message is not JSON-serialisable ({err})") from err
        self._chains[topic] = (seq + 1, bytes.fromhex(rec["chain"]))
        return json.dumps(rec, separators=(",", ":"), allow_nan=False).encode("utf-8")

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
            for topic in sorted(self._chain_topics & set(self._channels)):
                count, head = self._chains.get(topic, (0, self._anchor))
                tag = end_tag(self._log_key, topic, count, head) if self._log_key is not None else None
                self._writer.add_metadata(END_METADATA, ChainEnd(topic, count, head, tag).as_metadata())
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
