"""The guard's MCAP log: ``/guard/config``, ``/guard/step``, ``/guard/event`` with their schemas
(:mod:`guard.log.records`), written by :class:`guard.log.writer.McapJsonWriter`, and, with a
:class:`Derived` source (the Foxglove scene, :class:`guard.view.scene.SceneBuilder`), the channels
it builds from each record. Log times are the wall clock (ns). :class:`NullRecorder` records nothing
(no ``--log``)."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any, Protocol

from guard.log.records import CONFIG_SCHEMA, EVENT_SCHEMA, STEP_SCHEMA
from guard.log.writer import McapJsonWriter

__all__ = ["Derived", "McapRecorder", "NullRecorder"]


class Derived(Protocol):
    """Channels built from the guard's records and logged beside them."""

    def channels(self) -> list[tuple[str, str, dict[str, Any]]]: ...
    def messages_for(self, topic: str, rec: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]: ...


class McapRecorder:
    """``/guard/step`` records are hash-chained (:mod:`guard.log.chain`), and authenticated with a key
    derived from ``hmac_key`` (the MAVLink key of ``--keys``) when one is given."""

    def __init__(
        self, path: str, library: str, hmac_key: bytes | None = None, scene: Derived | None = None
    ) -> None:
        self._w: McapJsonWriter | None = McapJsonWriter(
            path, library=library, chain_topics=("/guard/step",), hmac_key=hmac_key
        )
        self._w.add_topic("/guard/config", "safesec.GuardConfig", CONFIG_SCHEMA)
        self._w.add_topic("/guard/step", "safesec.GuardStep", STEP_SCHEMA)
        self._w.add_topic("/guard/event", "safesec.GuardEvent", EVENT_SCHEMA)
        self._scene = scene
        if scene is not None:
            for topic, name, schema in scene.channels():
                self._w.add_topic(topic, name, schema)

    def write(self, topic: str, obj: dict[str, Any]) -> None:
        if self._w is not None:
            now = time.time_ns()
            self._w.write(topic, obj, now)
            if self._scene is not None:
                for t, msg in self._scene.messages_for(topic, obj):
                    self._w.write(t, msg, now)

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None


class NullRecorder:
    def write(self, topic: str, obj: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass
