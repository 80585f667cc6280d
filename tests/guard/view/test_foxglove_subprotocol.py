"""Which WebSocket subprotocol names the guard's live Foxglove server (foxglove-sdk) accepts.

foxglove-sdk serves the v1 Foxglove WebSocket protocol under the name ``foxglove.sdk.v1`` only: its
handshake answers a client that does not offer that name with HTTP 400 (every release on PyPI,
0.5.0 to 0.30.3, was tried; README "Seeing a flight"). A client speaking the v1 protocol therefore
connects by offering ``foxglove.sdk.v1`` beside ``foxglove.websocket.v1``, as the Foxglove app does.
The first test turns red on a foxglove-sdk that also accepts the old name: then widen the pin and
the README.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
from support.foxglove_ws import SUBPROTOCOL, SUBPROTOCOLS, FoxgloveClient

from guard.view.live import GUARD_CHANNELS, LiveServer

SDK_NAME = "foxglove.sdk.v1"


@pytest.fixture
def server() -> Iterator[LiveServer]:
    s = LiveServer("127.0.0.1", 0, name="safesec-subprotocol")
    yield s
    s.close()


def test_the_old_name_alone_is_refused(server: LiveServer) -> None:
    with pytest.raises(ConnectionError, match=" 400 "):
        FoxgloveClient("127.0.0.1", server.port, timeout=5, protocols=(SUBPROTOCOL,))


@pytest.mark.parametrize("offered", [(SDK_NAME,), SUBPROTOCOLS], ids=["sdk-name", "both-names"])
def test_a_v1_client_offering_the_sdk_name_gets_server_info_and_the_channels(
    server: LiveServer, offered: tuple[str, ...]
) -> None:
    client = FoxgloveClient("127.0.0.1", server.port, timeout=10, protocols=offered)
    try:
        assert client.protocol == SDK_NAME
        info = client.next()
        assert isinstance(info, dict) and info["op"] == "serverInfo"  # v1 messages, whatever the name
        adv = client.next()
        assert isinstance(adv, dict) and adv["op"] == "advertise"
        assert set(GUARD_CHANNELS) <= {c["topic"] for c in adv["channels"]}
    finally:
        client.close()


def test_the_pin_is_the_release_line_tested() -> None:
    meta = tomllib.loads((Path(__file__).resolve().parents[3] / "pyproject.toml").read_text())
    deps = [d for d in meta["project"]["dependencies"] if d.startswith("foxglove-sdk")]
    assert deps == ["foxglove-sdk>=0.30,<0.31"]
