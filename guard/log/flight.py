"""A flight as its MCAP logs hold it (:func:`read_flight`): the guard's ``/guard/config`` and
``/guard/step`` records, the sim's ``/sim/truth``, and how completely each file was read.

Integrity (both commands): every file is read with :func:`guard.log.reader.read_log`, which says
whether it was read *completely* (footer and summary present, every chunk's CRC and the data
section CRC valid, every record decoded, the summary's counts and indexes matching). A truncated
or damaged file is INCOMPLETE: what was read is still checked and its verdict printed, with which
damage, how many records were read and the last good log time. The ``/guard/step`` hash chain
(:mod:`guard.log.chain`) is verified; ``--key mavlink.key`` also checks every link's HMAC.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from certificates import Certificate, load_certificate, parse_certificate
from certificates.errors import LogError
from guard.log.chain import END_METADATA, ChainEnd, ChainReport, anchor_of, verify_chain, verify_end
from guard.log.reader import LogRead, LogRecord, read_log

__all__ = ["CHAINED_TOPICS", "FlightLog", "check_chain", "finite_vector", "read_flight"]

Array = NDArray[np.float64]


#: Topics whose records the guard chains (an absent chain on them is reported).
CHAINED_TOPICS = ("/guard/step",)


@dataclass
class FlightLog:
    path: str
    config: dict[str, Any] | None = None
    steps: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)
    files: list[LogRead] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """Every file was read completely (see :func:`guard.log.reader.read_log`)."""
        return all(f.complete for f in self.files)

    def integrity(self) -> dict[str, Any]:
        return {
            "complete": self.complete,
            "files": [
                {
                    "path": f.path,
                    "status": f.status,
                    "records": len(f.records),
                    "messages": f.messages,
                    "expected_messages": f.expected_messages,
                    "last_good_log_time_ns": f.last_good_ns,
                    "read_to_byte": f.read_to,
                    "size": f.size,
                    "bad_chunks": f.bad_chunks,
                    "data_crc": f.data_crc,
                    "damage": list(f.damage),
                }
                for f in self.files
            ],
        }

    def certificate(self, fallback: str | None = None) -> Certificate:
        if self.config is not None:
            try:
                return parse_certificate(
                    self.config["certificate"], source=f"{self.path} /guard/config"
                )
            except (KeyError, TypeError) as err:
                raise LogError(f"{self.path}: /guard/config has no certificate") from err
        if fallback:
            return load_certificate(fallback)
        raise LogError(f"{self.path}: no /guard/config in the log; pass --certificate")


def read_flight(paths: Iterable[str | Path]) -> FlightLog:
    """Read one or more MCAP files (e.g. the guard's log and the simulator's truth log) with
    :func:`guard.log.reader.read_log`: everything intact is read, and ``files`` says whether each
    file was read completely."""
    paths = list(paths)
    log = FlightLog(", ".join(str(p) for p in paths))
    for p in paths:
        read = read_log(p)
        log.files.append(read)
        for topic, _t, msg, _seg in read.records:
            if topic == "/guard/config" and log.config is None:
                log.config = msg
            elif topic == "/guard/step":
                log.steps.append(msg)
            elif topic == "/guard/event":
                log.events.append(msg)
            elif topic == "/sim/truth":
                log.truth.append(msg)
    log.steps.sort(key=lambda m: int(m.get("k", 0)))
    return log


def _chain_of(read: LogRead, topic: str, hmac_key: bytes | None) -> dict[str, Any] | None:
    """Verify ``topic``'s chain in one file; None when the file has no record of it."""
    idx = [i for i, r in enumerate(read.records) if r.topic == topic]
    recs = [read.records[i] for i in idx]
    ends = [ChainEnd.parse(m) for name, m in read.metadata if name == END_METADATA]
    end = next((e for e in ends if e is not None and e.topic == topic), None)
    if not recs and end is None:
        return None
    out: dict[str, Any] = {"file": read.path, "topic": topic, "records": len(recs), "links": 0,
                           "authenticated": False, "resumed_after_damage": 0, "end_checked": False}
    if end is None and not any("chain" in r.message for r in recs):
        out["status"] = "unauthenticated" if hmac_key is not None else "absent"
        return out

    def broken(at: int, reason: str) -> dict[str, Any]:
        k = recs[at].message.get("k") if at < len(recs) else None
        out.update(status="broken", broken_index=at, broken_k=k, reason=reason)
        return out

    groups: list[list[int]] = []  # positions in recs, split where a damaged stretch was skipped
    for j, r in enumerate(recs):
        if not groups or r.segment != recs[groups[-1][-1]].segment:
            groups.append([])
        groups[-1].append(j)
    report: ChainReport | None = None
    for gi, g in enumerate(groups):
        first: LogRecord = recs[g[0]]
        configs = [r for r in read.records[: idx[g[0]]] if r.topic == "/guard/config"]
        if gi == 0 and configs and configs[-1].segment == first.segment:  # the writer's anchor, read intact
            start: bytes | None = anchor_of(configs[-1].message)
        elif gi == 0 and first.segment == 0 and not configs:  # written without a config record: the genesis
            start = anchor_of(None)
        else:
            start = None  # the chain's start was lost with a damaged chunk: resume here
            out["resumed_after_damage"] += 1
        report = verify_chain([recs[j].message for j in g], hmac_key, anchor=start)
        out["links"] += report.links
        if not report.ok:
            return broken(g[0] + int(report.first_broken_index or 0), report.reason)
    out["authenticated"] = hmac_key is not None
    if read.complete:
        if end is None:
            return broken(len(recs), "no chain end record (the log was re-finished, records may be cut off the end)")
        if report is None:
            report = verify_chain([], hmac_key, anchor=anchor_of(next(
                (r.message for r in read.records if r.topic == "/guard/config"), None)))
        why = verify_end(end, report, len(recs), hmac_key)
        if why is not None:
            return broken(len(recs), why)
        out["end_checked"] = True
    out["status"] = "ok"
    return out


def check_chain(log: FlightLog, hmac_key: bytes | None = None) -> dict[str, Any]:
    """The record chain of every chained topic in every file (:mod:`guard.log.chain`).

    ``status``: ``none`` (no chained topic in the log), ``absent`` (records without a chain: a log
    written before chaining), ``ok``, ``broken`` (the first broken link is in ``topics``) or
    ``unauthenticated`` (``hmac_key`` given, the log has no chain to check it against).
    """
    topics: list[dict[str, Any]] = []
    for read in log.files:
        names = dict.fromkeys(
            [*CHAINED_TOPICS, *(r.topic for r in read.records if "chain" in r.message)]
        )
        for topic in names:
            res = _chain_of(read, topic, hmac_key)
            if res is not None:
                topics.append(res)
    found = {t["status"] for t in topics}
    status = next((s for s in ("broken", "unauthenticated", "ok", "absent") if s in found), "none")
    return {"status": status, "topics": topics}


def finite_vector(v: Any, n: int) -> Array | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        return None
    return a
