"""Hash chain over log records: an edited, dropped, reordered or duplicated record is detected.

Pure functions, no IO and no clock. The MCAP writer (:class:`guard.log.writer.McapJsonWriter`,
``chain_topics=...``) links every record of a chained topic as it writes it; ``safesec audit``
checks the links with :func:`verify_chain`.

Link ``i`` of a topic's chain (``i = 0, 1, ...`` in write order)::

    record_i["chain_seq"] = i
    chain_i = SHA-256(prev_i || canonical(record_i without "chain" and "hmac"))     (hex in "chain")
    prev_0  = anchor = SHA-256(canonical(the /guard/config record written before it)), or
              GENESIS = SHA-256(b"safesec log chain v1 genesis") when there is none
    prev_i  = chain_{i-1} (32 raw bytes)
    hmac_i  = HMAC-SHA256(K_log, chain_i)                     (hex in "hmac", only with a key)
    K_log   = HMAC-SHA256(mavlink.key, b"safesec log chain v1")   (:func:`derive_log_key`)

Anchoring link 0 on the config record binds the certificate the audit uses to the steps. At
``close()`` the writer also stores the chain's end (``count``, ``head`` and, with a key,
``HMAC(K_log, b"end" || topic || count || head)``) in an MCAP metadata record named
:data:`END_METADATA`, so records cut off the *end* of a re-finished file are detected as well.

Canonical JSON (:func:`canonical`): the record as a JSON reader sees it (non-finite floats are
null, tuples are lists, keys are strings), serialised with sorted keys, no whitespace, ASCII
escapes and Python's shortest round-trip float repr. A record read back with ``json.loads`` has
the same canonical form as the record the writer linked, whatever the key order in the file.

What it protects against: without a key, the chain detects any change by someone who does not
recompute it (a hand edit, a tool rewriting records, a spliced log); a deliberate forger can
recompute an unkeyed chain as easily as strip it. With the key, only a holder of ``mavlink.key``
can produce a record the audit accepts, and an audit given the key fails a log with no HMACs.
"""

from __future__ import annotations

import hashlib
import hmac as _hmac
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "CHAIN_FIELDS",
    "CHAIN_PROPERTIES",
    "END_METADATA",
    "GENESIS",
    "ChainEnd",
    "ChainReport",
    "anchor_of",
    "canonical",
    "derive_log_key",
    "end_tag",
    "link",
    "normalise",
    "verify_chain",
    "verify_end",
]

#: The fields a link adds to a record. ``chain_seq`` is hashed; ``chain`` and ``hmac`` are not.
CHAIN_FIELDS = ("chain_seq", "chain", "hmac")
_UNHASHED = frozenset({"chain", "hmac"})

#: JSON Schema properties of the chain fields, merged into a chained topic's schema.
CHAIN_PROPERTIES: dict[str, Any] = {
    "chain_seq": {"type": "integer", "description": "index of this record in its topic's hash chain"},
    "chain": {
        "type": "string",
        "description": "hex SHA-256(previous link || canonical JSON of this record without chain, hmac)",
    },
    "hmac": {
        "type": "string",
        "description": "hex HMAC-SHA256(K_log, chain), K_log = HMAC-SHA256(mavlink.key, 'safesec log chain v1')",
    },
}

GENESIS = hashlib.sha256(b"safesec log chain v1 genesis").digest()
END_METADATA = "safesec.chain"
_KDF_LABEL = b"safesec log chain v1"


def derive_log_key(mavlink_key: bytes) -> bytes:
    """K_log = HMAC-SHA256(mavlink.key, "safesec log chain v1"): never the signing key itself."""
    if len(mavlink_key) != 32:
        raise ValueError(f"log chain key: expected the 32-byte mavlink.key, got {len(mavlink_key)} bytes")
    return _hmac.new(bytes(mavlink_key), _KDF_LABEL, hashlib.sha256).digest()


def _plain(obj: Any) -> Any:
    """``obj`` with non-finite floats None (JSON has no NaN) and tuples as lists."""
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}  # json.dumps turns keys into strings
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def normalise(record: Mapping[str, Any]) -> dict[str, Any]:
    """The record exactly as ``json.loads`` of its written form returns it (the writer links this)."""
    text = json.dumps(_plain(record), separators=(",", ":"), allow_nan=False)
    out = json.loads(text)
    if not isinstance(out, dict):  # pragma: no cover - a Mapping always serialises to an object
        raise TypeError("log record is not a JSON object")
    return out


def canonical(record: Mapping[str, Any]) -> bytes:
    """Canonical JSON of ``record`` without ``chain`` and ``hmac`` (see the module docstring)."""
    body = {k: v for k, v in record.items() if k not in _UNHASHED}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode(
        "ascii"
    )


def anchor_of(config_record: Mapping[str, Any] | None) -> bytes:
    """prev_0: SHA-256 of the config record's canonical JSON, or :data:`GENESIS` without one."""
    if config_record is None:
        return GENESIS
    return hashlib.sha256(canonical(normalise(config_record))).digest()


def _digest(prev: bytes, record: Mapping[str, Any]) -> bytes:
    return hashlib.sha256(prev + canonical(record)).digest()


def link(prev: bytes, record: Mapping[str, Any], seq: int, log_key: bytes | None = None) -> dict[str, Any]:
    """``record`` (normalised) with ``chain_seq = seq``, ``chain`` and, given K_log, ``hmac``.

    ``prev`` is the previous link's 32 raw bytes (``bytes.fromhex(prev_record["chain"])``) or the
    anchor for ``seq = 0``; ``log_key`` is K_log from :func:`derive_log_key`, not mavlink.key.
    """
    out = normalise({k: v for k, v in record.items() if k not in CHAIN_FIELDS})
    out["chain_seq"] = int(seq)
    chain = _digest(prev, out)
    out["chain"] = chain.hex()
    if log_key is not None:
        out["hmac"] = _hmac.new(log_key, chain, hashlib.sha256).hexdigest()
    return out


def end_tag(log_key: bytes, topic: str, count: int, head: bytes) -> str:
    """HMAC(K_log, "end" || topic || count || head), hex: authenticates the chain's last link."""
    msg = b"end\x00" + topic.encode("utf-8") + b"\x00" + str(int(count)).encode("ascii") + b"\x00" + head
    return _hmac.new(log_key, msg, hashlib.sha256).hexdigest()


@dataclass(frozen=True)
class ChainReport:
    """Result of :func:`verify_chain`. ``first_broken_index`` indexes the records passed in."""

    ok: bool
    links: int  # records whose link verified
    first_broken_index: int | None = None
    reason: str = ""
    head: bytes | None = None  # last verified link (32 bytes)
    authenticated: bool = False  # every verified link also carried a valid HMAC

    def describe(self) -> str:
        if self.ok:
            return f"{self.links} links intact" + (", HMAC verified" if self.authenticated else "")
        return f"broken at record {self.first_broken_index}: {self.reason}"


def _hex32(v: Any) -> bytes | None:
    if not isinstance(v, str) or len(v) != 64:
        return None
    try:
        return bytes.fromhex(v)
    except ValueError:
        return None


def verify_chain(
    records: Iterable[Mapping[str, Any]],
    hmac_key: bytes | None = None,
    *,
    anchor: bytes | None = GENESIS,
    start_seq: int = 0,
) -> ChainReport:
    """Check the links of ``records`` (one topic, in file order); stop at the first broken one.

    ``hmac_key`` is mavlink.key (32 bytes; K_log is derived here); with it every record must carry
    a valid ``hmac``. ``anchor`` is prev_0 (:func:`anchor_of`); ``anchor=None`` resumes mid-chain
    (after a damaged stretch of the file): the first record's own ``chain`` and ``chain_seq`` are
    taken as given and the links after it are checked.
    """
    log_key = derive_log_key(hmac_key) if hmac_key is not None else None
    prev = anchor
    expect = start_seq
    seen: dict[int, str] = {}
    n = 0
    recs = list(records)
    for i, rec in enumerate(recs):
        stated = _hex32(rec.get("chain"))
        seq = rec.get("chain_seq")
        if stated is None or not isinstance(seq, int) or isinstance(seq, bool):
            return ChainReport(False, n, i, "record carries no chain link", prev, False)
        if prev is None:
            expect = seq
        elif _digest(prev, rec) != stated:
            if seq == expect:
                why = "record changed after it was written (content does not match its link)"
            elif seq > expect and any(r.get("chain_seq") == expect for r in recs[i + 1 :]):
                why = f"out of order (chain_seq {seq} before {expect})"
            elif seq > expect:
                why = f"{seq - expect} record(s) missing before it (chain_seq {seq}, expected {expect})"
            elif seen.get(seq) == rec.get("chain"):
                why = f"duplicate of record chain_seq {seq}"
            else:
                why = f"out of order (chain_seq {seq}, expected {expect})"
            return ChainReport(False, n, i, why, prev, False)
        elif seq != expect:
            return ChainReport(False, n, i, f"chain_seq {seq}, expected {expect}", prev, False)
        if log_key is not None:
            tag = rec.get("hmac")
            want = _hmac.new(log_key, stated, hashlib.sha256).hexdigest()
            if not isinstance(tag, str):
                return ChainReport(False, n, i, "record has no HMAC (log written without the key)", prev, False)
            if not _hmac.compare_digest(tag, want):
                return ChainReport(False, n, i, "HMAC mismatch (wrong key or forged record)", prev, False)
        seen[seq] = str(rec.get("chain"))
        prev = stated
        expect = seq + 1
        n += 1
    return ChainReport(True, n, None, "", prev, log_key is not None)


@dataclass(frozen=True)
class ChainEnd:
    """The chain's end as the writer stored it at close (metadata :data:`END_METADATA`)."""

    topic: str
    count: int
    head: bytes
    tag: str | None

    @staticmethod
    def parse(meta: Mapping[str, str]) -> ChainEnd | None:
        try:
            head = _hex32(meta["head"])
            count = int(meta["count"])
            topic = str(meta["topic"])
        except (KeyError, ValueError, TypeError):
            return None
        if head is None or count < 0:
            return None
        tag = meta.get("hmac")
        return ChainEnd(topic, count, head, tag if isinstance(tag, str) else None)

    def as_metadata(self) -> dict[str, str]:
        out = {"topic": self.topic, "count": str(self.count), "head": self.head.hex()}
        if self.tag is not None:
            out["hmac"] = self.tag
        return out


def verify_end(end: ChainEnd, report: ChainReport, records: int, hmac_key: bytes | None = None) -> str | None:
    """None when ``end`` closes the verified chain of ``records`` records, else why not (one line)."""
    if end.count != records or report.head is None or not _hmac.compare_digest(end.head, report.head):
        return f"chain end says {end.count} records, the log holds {records} (records cut off or added)"
    if hmac_key is not None:
        want = end_tag(derive_log_key(hmac_key), end.topic, end.count, end.head)
        if end.tag is None or not _hmac.compare_digest(end.tag, want):
            return "chain end HMAC mismatch (wrong key or forged end)"
    return None
