"""The guard's MCAP log: ``/guard/config``, ``/guard/step``, ``/guard/event`` with their schemas
(:mod:`guard.records`), written by :class:`guard.mcaplog.McapJsonWriter`. Log times are the wall
clock (ns). :class:`NullRecorder` records nothing (no ``--log``)."""

from __future__ import annotations

import time
from typing import Any

from guard.mcaplog import McapJsonWriter
from guard.records import CONFIG_SCHEMA, EVENT_SCHEMA, STEP_SCHEMA

__all__ = ["McapRecorder", "NullRecorder"]


class McapRecorder:
    """``/guard/step`` records are hash-chained (:mod:`guard.logchain`), and authenticated with a key
    derived from ``hmac_key`` (the MAVLink key of ``--keys``) when one is given."""

    def __init__(self, path: str, library: str, hmac_key: bytes | None = None) -> None:
        self._w: McapJsonWriter | None = McapJsonWriter(
            path, library=library, chain_topics=("/guard/step",), hmac_key=hmac_key
        )
        self._w.add_topic("/guard/config", "safesec.GuardConfig", CONFIG_SCHEMA)
        self._w.add_topic("/guard/step", "safesec.GuardStep", STEP_SCHEMA)
        self._w.add_topic("/guard/event", "safesec.GuardEvent", EVENT_SCHEMA)

    def write(self, topic: str, obj: dict[str, Any]) -> None:
        if self._w is not None:
            self._w.write(topic, obj, time.time_ns())

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None


class NullRecorder:
    def write(self, topic: str, obj: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass
