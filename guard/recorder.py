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
    def __init__(self, path: str, library: str) -> None:
        self._w: McapJsonWriter | None = McapJsonWriter(path, library=library)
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
