"""The guard's MCAP log: ``/guard/config``, ``/guard/step``, ``/guard/event`` with their schemas
(:mod:`guard.records`), written by :class:`guard.mcaplog.McapJsonWriter`, and, with a
:class:`guard.foxglove_scene.SceneBuilder`, the Foxglove scene channels built from each of them
(:data:`guard.foxglove_scene.SCENE_TOPICS`). Log times are the wall clock (ns).
:class:`NullRecorder` records nothing (no ``--log``)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from guard.mcaplog import McapJsonWriter
from guard.records import CONFIG_SCHEMA, EVENT_SCHEMA, STEP_SCHEMA

if TYPE_CHECKING:
    from guard.foxglove_scene import SceneBuilder

__all__ = ["McapRecorder", "NullRecorder"]


class McapRecorder:
    """``/guard/step`` records are hash-chained (:mod:`guard.logchain`), and authenticated with a key
    derived from ``hmac_key`` (the MAVLink key of ``--keys``) when one is given."""

    def __init__(
        self, path: str, library: str, hmac_key: bytes | None = None, scene: SceneBuilder | None = None
    ) -> None:
        self._w: McapJsonWriter | None = McapJsonWriter(
            path, library=library, chain_topics=("/guard/step",), hmac_key=hmac_key
        )
        self._w.add_topic("/guard/config", "safesec.GuardConfig", CONFIG_SCHEMA)
        self._w.add_topic("/guard/step", "safesec.GuardStep", STEP_SCHEMA)
        self._w.add_topic("/guard/event", "safesec.GuardEvent", EVENT_SCHEMA)
        self._scene = scene
        if scene is not None:
            from guard.foxglove_scene import SCENE_TOPICS, foxglove_jsonschema

            for topic, name in SCENE_TOPICS.items():
                self._w.add_topic(topic, name, foxglove_jsonschema(name))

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
