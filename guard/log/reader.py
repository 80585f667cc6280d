"""MCAP JSON logs, read back crash-tolerantly (the writer is :mod:`guard.log.writer`; the log
convention is Foxglove's, DESIGN.md "MCAP log").

Readers:

* :func:`read_messages` streams records from the start of the file and yields
  ``(topic, log_time_ns, dict)``. A file without footer or with a torn/corrupt tail (a killed
  writer) yields every intact message before the damage and then stops, without raising: the
  reader for tailing a live log.
* :func:`read_log` reads a whole file and says whether it was read *completely*
  (:class:`LogRead`): magic, every record framed and decoded, every chunk's CRC, the data section
  CRC where present, the summary CRC, and the summary's chunk index, message indexes and message
  count against what was read. A damaged chunk is skipped and reported and reading goes on after
  it (re-synchronised on the next chunk that passes its CRC), so as much as possible is read; a
  file without footer is *truncated*. The reader for audits.

Both raise :class:`LogError` (one line) for a file that is not MCAP at all (wrong magic, empty,
unreadable).
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from io import BytesIO
from pathlib import Path
from typing import Any, Literal, NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader

from certificates.errors import LogError

__all__ = ["MCAP_MAGIC", "LogRead", "LogRecord", "read_log", "read_messages"]

MCAP_MAGIC = b"\x89MCAP0\r\n"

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


# --------------------------------------------------------------------------- complete reader

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA, _OP_DATA_END = 0x07, 0x08, 0x0B, 0x0C, 0x0F
_KNOWN_OPS = frozenset(range(0x01, 0x10))
_FRAME = 9  # opcode (1) + record length (8)
_FOOTER_LEN = _FRAME + 20


class LogRecord(NamedTuple):
    """One JSON message as :func:`read_log` read it; ``segment`` counts the damaged stretches
    (skipped chunks) before it, so records of one segment are contiguous in the written log."""

    topic: str
    log_time_ns: int
    message: dict[str, Any]
    segment: int


@dataclass
class LogRead:
    """What :func:`read_log` read from one file, and whether that was all of it."""

    path: str
    size: int
    records: list[LogRecord] = field(default_factory=list)
    damage: list[str] = field(default_factory=list)  # one line each, file order
    footer: bool = False  # a footer and the closing magic were found (the writer finished)
    data_end: bool = False
    data_crc: Literal["valid", "absent", "invalid"] = "absent"
    read_to: int = 0  # byte offset up to which the file was framed cleanly
    expected_messages: int | None = None  # from the summary statistics, when readable
    messages: int = 0  # every message record read, JSON or not
    chunks: int = 0
    bad_chunks: int = 0
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)

    @property
    def status(self) -> Literal["complete", "truncated", "damaged"]:
        if self.damage:
            return "damaged"
        if not (self.footer and self.data_end):
            return "truncated"
        return "complete"

    @property
    def complete(self) -> bool:
        return self.status == "complete"

    @property
    def last_good_ns(self) -> int | None:
        return self.records[-1].log_time_ns if self.records else None

    def describe(self) -> str:
        """One line: complete, or INCOMPLETE with what, how many records and the last good time."""
        if self.complete:
            crc = ", data CRC valid" if self.data_crc == "valid" else ""
            return f"{self.path}: complete ({len(self.records)} records, {self.chunks} chunks, chunk CRCs valid{crc})"
        of = f" of {self.expected_messages}" if self.expected_messages is not None else ""
        read = f"read {self.messages}{of} records, last good log time {_fmt_ns(self.last_good_ns)}"
        if self.status == "truncated":
            return (
                f"{self.path}: INCOMPLETE, truncated at byte {self.read_to} of {self.size} "
                f"(no summary/footer: writer killed or file cut); {read}"
            )
        more = f" (+{len(self.damage) - 1} more)" if len(self.damage) > 1 else ""
        cut = "" if self.footer else ", and truncated (no summary/footer)"
        return f"{self.path}: INCOMPLETE, damaged: {self.damage[0]}{more}{cut}; {read}"


def _fmt_ns(ns: int | None) -> str:
    if ns is None:
        return "none"
    if ns > 10**17:  # wall-clock log time (ns since the epoch)
        return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
    return f"{ns / 1e9:.3f} s"


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(BytesIO(body))


def _frames(data: bytes, start: int, end: int) -> Iterator[tuple[int, int, bytes]]:
    """``(offset, opcode, body)`` of the records in ``data[start:end]``; raises ValueError on a
    record that does not fit."""
    pos = start
    while pos < end:
        if pos + _FRAME > end:
            raise ValueError(f"torn record header at byte {pos}")
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if op not in _KNOWN_OPS or pos + _FRAME + length > end:
            raise ValueError(f"record at byte {pos} (opcode 0x{op:02x}, length {length}) does not fit")
        yield pos, op, data[pos + _FRAME : pos + _FRAME + length]
        pos += _FRAME + length


def _chunk_records(chunk: Chunk) -> list[tuple[int, int, bytes]]:
    """The records inside a chunk, after decompression and the CRC check (raises on damage)."""
    if chunk.compression == "zstd":
        raw = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        raw = chunk.data
    else:
        raise ValueError(f"unsupported compression {chunk.compression!r}")
    if len(raw) != chunk.uncompressed_size:
        raise ValueError(f"decompressed {len(raw)} bytes, header says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc == 0:
        raise ValueError("chunk has no CRC")
    crc = zlib.crc32(raw)
    if crc != chunk.uncompressed_crc:
        raise ValueError(f"CRC mismatch (stored {chunk.uncompressed_crc:08x}, computed {crc:08x})")
    return list(_frames(raw, 0, len(raw)))


def _try_chunk(data: bytes, pos: int) -> bool:
    """True when a chunk record that passes its CRC starts at ``pos`` (re-synchronisation)."""
    if data[pos] != _OP_CHUNK or pos + _FRAME > len(data):
        return False
    (length,) = struct.unpack_from("<Q", data, pos + 1)
    if pos + _FRAME + length > len(data) or length < 40:
        return False
    try:
        _chunk_records(Chunk.read(_stream(data[pos + _FRAME : pos + _FRAME + length])))
    except Exception:  # any failure just means "not a chunk here"
        return False
    return True


def _next_chunk(data: bytes, start: int, end: int) -> int | None:
    """Offset of the next chunk at or after ``start`` that passes its CRC, if any."""
    q = data.find(bytes([_OP_CHUNK]), start, end)
    while q != -1:
        if _try_chunk(data, q):
            return q
        q = data.find(bytes([_OP_CHUNK]), q + 1, end)
    return None


class _Summary(NamedTuple):
    start: int  # summary section offset (the data section ends here)
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    chunk_indexes: list[ChunkIndex]
    statistics: Statistics | None


def _read_footer(data: bytes, out: LogRead) -> _Summary | None:
    """The footer and, when its CRC holds, the summary section; damage goes to ``out``."""
    if len(data) < len(MCAP_MAGIC) * 2 + _FOOTER_LEN or not data.endswith(MCAP_MAGIC):
        return None
    at = len(data) - len(MCAP_MAGIC) - _FOOTER_LEN
    (length,) = struct.unpack_from("<Q", data, at + 1)
    if data[at] != _OP_FOOTER or length != 20:
        return None  # ends in a magic by chance, no footer: treated as truncated
    footer = Footer.read(_stream(data[at + _FRAME : at + _FOOTER_LEN]))
    out.footer = True
    start = footer.summary_start or at
    if not len(MCAP_MAGIC) <= start <= at:
        out.damage.append(f"footer at byte {at}: summary offset {start} out of range")
        return _Summary(at, {}, {}, [], None)
    if footer.summary_crc and zlib.crc32(data[start : at + _FOOTER_LEN - 4]) != footer.summary_crc:
        out.damage.append(f"summary section (bytes {start}-{at}): CRC mismatch")
        return _Summary(start, {}, {}, [], None)
    summ = _Summary(start, {}, {}, [], None)
    stats: Statistics | None = None
    try:
        for _pos, op, body in _frames(data, start, at):
            if op == _OP_SCHEMA:
                sc = Schema.read(_stream(body))
                summ.schemas[sc.id] = sc
            elif op == _OP_CHANNEL:
                ch = Channel.read(_stream(body))
                summ.channels[ch.id] = ch
            elif op == _OP_CHUNK_INDEX:
                summ.chunk_indexes.append(ChunkIndex.read(_stream(body)))
            elif op == _OP_STATISTICS:
                stats = Statistics.read(_stream(body))
    except Exception as err:  # third-party record parsers raise anything
        out.damage.append(f"summary section: unreadable ({err})")
        return _Summary(start, {}, {}, [], None)
    return summ._replace(statistics=stats)


def read_log(path: str | Path) -> LogRead:
    """Read every intact JSON message of an MCAP file and check that the file is complete.

    Never raises for a damaged or truncated MCAP file (that is reported in the result); raises
    :class:`LogError` for a file that cannot be read or is not MCAP at all.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise LogError(f"mcap log {path}: cannot open ({err.strerror or err})") from err
    out = LogRead(str(path), len(data))
    if not data:
        raise LogError(f"mcap log {path}: empty file, not an MCAP log")
    if data[: len(MCAP_MAGIC)] != MCAP_MAGIC[: len(data)]:
        raise LogError(f"mcap log {path}: not an MCAP file (bad magic)")
    out.read_to = min(len(data), len(MCAP_MAGIC))
    if len(data) < len(MCAP_MAGIC):
        return out  # torn inside the magic: truncated, nothing read
    summ = _read_footer(data, out)
    end = summ.start if summ is not None else len(data)
    channels: dict[int, Channel] = dict(summ.channels) if summ is not None else {}
    good_chunks: set[int] = set()
    last_index: dict[int, list[tuple[int, int]]] | None = None  # offsets of the last good chunk's messages
    unknown_channel = 0
    bad_json = 0
    segment = 0
    pos = len(MCAP_MAGIC)

    def take(log_time: int, channel_id: int, payload: bytes) -> None:
        nonlocal unknown_channel, bad_json
        out.messages += 1
        ch = channels.get(channel_id)
        if ch is None:
            unknown_channel += 1
            return
        if ch.message_encoding != "json":
            return
        try:
            obj = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            bad_json += 1
            return
        if isinstance(obj, dict):
            out.records.append(LogRecord(ch.topic, int(log_time), obj, segment))

    while pos < end:
        try:
            op = data[pos]
            length = 0
            if pos + _FRAME > end:
                raise ValueError("torn record header")
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            if op not in _KNOWN_OPS:
                raise ValueError(f"unknown opcode 0x{op:02x}")
            if pos + _FRAME + length > end:
                raise ValueError(f"record length {length} runs past the end")
        except ValueError as err:
            nxt = _next_chunk(data, pos + 1, end)
            torn = pos + _FRAME > end or (data[pos] in _KNOWN_OPS and pos + _FRAME + length > end)
            if nxt is None and summ is None and (torn or not data[pos:].strip(b"\x00")):
                break  # the tail a killed writer leaves (a torn record, or zeros): truncated
            out.damage.append(
                f"bytes {pos}-{(nxt or end) - 1} unreadable ({err})"
                + ("" if nxt is not None else "; nothing readable after")
            )
            segment += 1
            last_index = None
            if nxt is None:
                break
            pos = nxt
            continue
        body = data[pos + _FRAME : pos + _FRAME + length]
        try:
            if op == _OP_CHUNK:
                out.chunks += 1
                try:
                    chunk = Chunk.read(_stream(body))
                    inner = _chunk_records(chunk)
                    index: dict[int, list[tuple[int, int]]] = {}
                    parsed: list[tuple[int, int, bytes]] = []
                    for ipos, iop, ibody in inner:
                        if iop == _OP_SCHEMA:
                            Schema.read(_stream(ibody))
                        elif iop == _OP_CHANNEL:
                            ch = Channel.read(_stream(ibody))
                            channels.setdefault(ch.id, ch)
                        elif iop == _OP_MESSAGE:
                            msg = Message.read(_stream(ibody), len(ibody))
                            index.setdefault(msg.channel_id, []).append((msg.log_time, ipos))
                            parsed.append((msg.log_time, msg.channel_id, msg.data))
                except Exception as err:  # zstd, struct, EndOfFile, CRC, unicode ...
                    out.bad_chunks += 1
                    out.damage.append(f"chunk at byte {pos}: {err}; its messages skipped")
                    segment += 1
                    last_index = None
                else:
                    for log_time, channel_id, payload in parsed:
                        take(log_time, channel_id, payload)
                    good_chunks.add(pos)
                    last_index = index
            elif op == _OP_HEADER:
                if pos != len(MCAP_MAGIC):
                    out.damage.append(f"header record at byte {pos}, not at the start")
                Header.read(_stream(body))
            elif op == _OP_MESSAGE_INDEX:
                mi = MessageIndex.read(_stream(body))
                if last_index is not None and sorted(mi.records) != sorted(last_index.get(mi.channel_id, [])):
                    out.damage.append(f"message index at byte {pos} does not match its chunk")
            elif op == _OP_CHANNEL:
                ch = Channel.read(_stream(body))
                channels.setdefault(ch.id, ch)
            elif op == _OP_SCHEMA:
                Schema.read(_stream(body))
            elif op == _OP_MESSAGE:
                msg = Message.read(_stream(body), len(body))
                take(msg.log_time, msg.channel_id, msg.data)
            elif op == _OP_METADATA:
                md = Metadata.read(_stream(body))
                out.metadata.append((md.name, dict(md.metadata)))
            elif op == _OP_DATA_END:
                de = DataEnd.read(_stream(body))
                out.data_end = True
                if de.data_section_crc:
                    ok = zlib.crc32(data[:pos]) == de.data_section_crc
                    out.data_crc = "valid" if ok else "invalid"
                    if not ok and not out.damage:  # already explained by the damage found
                        out.damage.append("data section CRC mismatch")
            elif op == _OP_FOOTER:
                out.damage.append(f"footer at byte {pos} inside the data section")
        except Exception as err:  # a record that frames but does not decode
            out.damage.append(f"record at byte {pos} (opcode 0x{op:02x}) does not decode ({err})")
        pos += _FRAME + length
        out.read_to = pos
        if op == _OP_DATA_END:
            break
    if unknown_channel:
        out.damage.append(f"{unknown_channel} messages on channels whose definition was lost")
    if bad_json:
        out.damage.append(f"{bad_json} messages are not JSON")
    if summ is not None and out.footer:
        if not out.data_end and not out.damage:
            out.damage.append("no data-end record before the summary")
        missing = [ci.chunk_start_offset for ci in summ.chunk_indexes if ci.chunk_start_offset not in good_chunks]
        if missing and not out.bad_chunks:
            out.damage.append(f"{len(missing)} indexed chunks not found (first at byte {missing[0]})")
        if summ.statistics is not None:
            out.expected_messages = summ.statistics.message_count
            if summ.statistics.message_count != out.messages and not out.damage:
                out.damage.append(
                    f"summary counts {summ.statistics.message_count} messages, {out.messages} were read"
                )
    return out
