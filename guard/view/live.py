"""``--foxglove HOST:PORT``: the guard's channels served live over Foxglove's WebSocket protocol
(v1, which foxglove-sdk accepts only under the subprotocol name ``foxglove.sdk.v1``; README) with the
``foxglove-sdk`` package.

:class:`LiveRecorder` is a :class:`guard.ports.RecorderPort` wrapped around the real one: ``write``
passes the record on and puts ``(topic, record)`` on a queue (one ``SimpleQueue.put``: the control
loop never waits for a client, a serialisation or the server). A daemon thread takes the records,
builds the scene (:class:`guard.view.scene.SceneBuilder`) and logs the ``safesec.*`` channels
and the ``foxglove.*`` scene channels to the server. Records beyond :data:`MAX_BACKLOG` waiting are
dropped and counted (a stalled publisher cannot grow memory).

Binding anything but 127.0.0.1 needs ``allow_remote`` (``--foxglove-allow-remote``): the stream
shows the vehicle's position and the witness, which is what the opacity guarantee protects.
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Mapping
from typing import Any

from certificates.errors import ConfigError
from certificates.format import Certificate
from guard.log.records import CONFIG_SCHEMA, EVENT_SCHEMA, STEP_SCHEMA
from guard.log.writer import json_finite
from guard.ports import RecorderPort
from guard.view.scene import SCENE_TOPICS, SceneBuilder
from guard.view.schema import foxglove_jsonschema

__all__ = ["GUARD_CHANNELS", "MAX_BACKLOG", "LiveRecorder", "LiveServer", "parse_endpoint"]

MAX_BACKLOG = 10_000
#: the config and the static scene are sent again every this many steps (late joiners).
RESEND_EVERY = 20
#: topic -> (schema name, jsonschema) of the guard's own channels.
GUARD_CHANNELS: Mapping[str, tuple[str, Mapping[str, Any]]] = {
    "/guard/config": ("safesec.GuardConfig", CONFIG_SCHEMA),
    "/guard/step": ("safesec.GuardStep", STEP_SCHEMA),
    "/guard/event": ("safesec.GuardEvent", EVENT_SCHEMA),
}
LOOPBACK = "127.0.0.1"


def parse_endpoint(text: str, allow_remote: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); a host other than 127.0.0.1 without ``allow_remote`` is a
    :class:`ConfigError` (one line)."""
    host, sep, port_s = str(text).rpartition(":")
    if not sep or not host:
        raise ConfigError(f"config: --foxglove {text!r}: expected HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"config: --foxglove {text!r}: port {port_s!r} is not a number") from None
    if not 0 < port < 65536:
        raise ConfigError(f"config: --foxglove {text!r}: port {port} out of range")
    if host != LOOPBACK and not allow_remote:
        raise ConfigError(
            f"config: --foxglove {text!r}: binding {host} (not {LOOPBACK}) serves the vehicle's position to "
            "the network; spell out --foxglove-allow-remote to do so"
        )
    return host, port


class LiveServer:
    """A Foxglove WebSocket server with the guard's channels and the scene channels advertised."""

    def __init__(self, host: str, port: int, name: str = "safesec-guard") -> None:
        import foxglove

        self._ctx = foxglove.Context()
        self._channels: dict[str, Any] = {}
        for topic, (sname, schema) in GUARD_CHANNELS.items():
            self._channels[topic] = self._channel(foxglove, topic, sname, schema)
        for topic, sname in SCENE_TOPICS.items():
            self._channels[topic] = self._channel(foxglove, topic, sname, foxglove_jsonschema(sname))
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except Exception as err:  # the SDK raises its own error types (port in use, bad host)
            raise ConfigError(f"config: --foxglove {host}:{port}: cannot serve ({err})") from err

    def _channel(self, foxglove: Any, topic: str, name: str, schema: Mapping[str, Any]) -> Any:
        sch = foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode("utf-8"))
        return foxglove.Channel(topic, schema=sch, message_encoding="json", context=self._ctx)

    @property
    def port(self) -> int:
        return int(self._server.port)

    def log(self, topic: str, obj: Mapping[str, Any], log_time_ns: int | None = None) -> None:
        ch = self._channels.get(topic)
        if ch is not None:
            try:
                text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
            except ValueError:  # NaN/inf: null, as in the log (guard.log.writer)
                text = json.dumps(json_finite(obj), separators=(",", ":"), allow_nan=False)
            ch.log(text.encode("utf-8"), log_time=log_time_ns)

    def close(self) -> None:
        self._server.stop()


_STOP = object()


class LiveRecorder:
    """``RecorderPort`` that passes records to ``inner`` and publishes them live off the hot path."""

    def __init__(self, inner: RecorderPort, server: LiveServer, cert: Certificate) -> None:
        self._inner = inner
        self._server = server
        self._scene = SceneBuilder(cert, path_every=5, path_points=300)
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.dropped = 0
        self.published = 0
        self.errors = 0
        self._static: list[tuple[str, dict[str, Any]]] = []  # config + static scene, resent
        self._steps = 0
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()

    def write(self, topic: str, obj: dict[str, Any]) -> None:
        self._inner.write(topic, obj)
        if self._q.qsize() >= MAX_BACKLOG:
            self.dropped += 1
            return
        self._q.put((topic, obj))

    def _run(self) -> None:
        import time

        while True:
            item = self._q.get()
            if item is _STOP:
                return
            topic, obj = item
            try:
                now = time.time_ns()
                msgs = self._scene.messages_for(topic, obj)
                if topic == "/guard/config":
                    self._static = [(topic, obj), *msgs]
                elif topic == "/guard/step":
                    self._steps += 1
                    if self._steps % RESEND_EVERY == 0:  # for clients that joined after the config
                        for t, msg in self._static:
                            self._server.log(t, msg, now)
                self._server.log(topic, obj, now)
                for t, msg in msgs:
                    self._server.log(t, msg, now)
                self.published += 1
            except Exception:
                self.errors += 1

    def close(self) -> None:
        self._q.put(_STOP)
        self._thread.join(timeout=5.0)
        try:
            self._server.close()
        finally:
            self._inner.close()
