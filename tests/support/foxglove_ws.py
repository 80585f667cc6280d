"""A minimal WebSocket client (RFC 6455, standard library only) speaking Foxglove's
``foxglove.websocket.v1`` protocol, for tests. It offers both subprotocol names, ``foxglove.websocket.v1``
and ``foxglove.sdk.v1``: foxglove-sdk 0.30 accepts only the second (Foxglove renamed the subprotocol;
the messages are the v1 protocol's, see foxglove/ros-foxglove-bridge#382). The client reads the
server's JSON control messages (``serverInfo``, ``advertise``, ...), subscribes to channels and decodes the binary
``messageData`` frames (opcode 0x01: u32 subscription id, u64 log time, payload; little-endian).
Not a test module; imported by tests as ``support.foxglove_ws``."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import os
import socket
import struct
import time
from typing import Any

__all__ = ["SUBPROTOCOL", "SUBPROTOCOLS", "FoxgloveClient", "drain"]

SUBPROTOCOL = "foxglove.websocket.v1"
#: offered in this order; the server chooses one
SUBPROTOCOLS = (SUBPROTOCOL, "foxglove.sdk.v1")
_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


class FoxgloveClient:
    def __init__(
        self, host: str, port: int, timeout: float = 10.0, protocols: tuple[str, ...] = SUBPROTOCOLS
    ) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        req = (
            f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {', '.join(protocols)}\r\n\r\n"
        )
        self.sock.sendall(req.encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("server closed during the handshake")
            head += chunk
        head, _, self._buf = head.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        if " 101 " not in lines[0] + " ":
            raise ConnectionError(f"handshake refused: {lines[0]}")
        headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
        accept = base64.b64encode(hashlib.sha1(key.encode() + _GUID).digest()).decode()
        if headers.get("sec-websocket-accept") != accept:
            raise ConnectionError("bad Sec-WebSocket-Accept")
        #: the subprotocol the server chose
        self.protocol = headers.get("sec-websocket-protocol")

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("server closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + masked)

    def frame(self) -> tuple[int, bytes]:
        """The next complete data frame (opcode, payload); answers pings, reassembles fragments."""
        parts: list[bytes] = []
        first_op = None
        while True:
            b0, b1 = self._read(2)
            op, fin = b0 & 0x0F, bool(b0 & 0x80)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack(">H", self._read(2))
            elif n == 127:
                (n,) = struct.unpack(">Q", self._read(8))
            mask = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if mask is not None:
                data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
            if op == 0x9:  # ping
                self._send(0xA, data)
                continue
            if op == 0x8:
                raise ConnectionError("server sent close")
            if op in (0x1, 0x2):
                first_op = op
            parts.append(data)
            if fin and first_op is not None:
                return first_op, b"".join(parts)

    def send_json(self, obj: dict[str, Any]) -> None:
        self._send(0x1, json.dumps(obj).encode())

    def next(self) -> dict[str, Any] | tuple[int, int, bytes]:
        """A JSON control message (dict) or a messageData frame (subscription id, log time, payload)."""
        op, data = self.frame()
        if op == 0x1:
            out: dict[str, Any] = json.loads(data)
            return out
        if data[:1] == b"\x01":
            sub, t = struct.unpack_from("<IQ", data, 1)
            return int(sub), int(t), data[13:]
        return -1, 0, data

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._send(0x8, struct.pack(">H", 1000))
        self.sock.close()


def drain(client: FoxgloveClient, want: set[str], timeout: float = 20.0) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read until every topic in ``want`` delivered a message; (advertised channels, topic -> message)."""
    channels: dict[int, dict[str, Any]] = {}
    subs: dict[int, str] = {}
    got: dict[str, Any] = {}
    info: dict[str, Any] = {}
    end = time.monotonic() + timeout
    while time.monotonic() < end and not want <= set(got):
        m = client.next()
        if isinstance(m, dict):
            if m.get("op") == "serverInfo":
                info = m
            elif m.get("op") == "advertise":
                new = [c for c in m["channels"] if c["id"] not in channels]
                for c in new:
                    channels[c["id"]] = c
                    subs[c["id"]] = c["topic"]
                client.send_json({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                        for c in new]})  # fmt: skip
        else:
            sub, _t, payload = m
            got.setdefault(subs[sub], json.loads(payload))
    return {"info": info, "channels": {c["topic"]: c for c in channels.values()}}, got
