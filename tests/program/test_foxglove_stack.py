"""``safesec guard --foxglove HOST:PORT`` on the real stack (sim, guard, agent processes on
loopback): a raw Foxglove WebSocket client receives the advertisements and the live messages, and
the guard and truth logs carry the Foxglove scene, every message valid against its schema."""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from support.foxglove_ws import SUBPROTOCOLS, FoxgloveClient, drain
from support.jsonschema_lite import violations
from support.stack import ENV, PY, Stack, free_port

from guard.log.reader import read_log
from guard.view.scene import PATH_TOPIC, SCENE_TOPIC, SCENE_TOPICS, TF_TOPIC, WITNESS_PATH_TOPIC


def _connect(port: int, proc: Any, timeout: float = 60.0) -> FoxgloveClient:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.stderr.read().decode(errors="replace")
        try:
            return FoxgloveClient("127.0.0.1", port)
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"no Foxglove server on port {port}")


def _check_log(path: Path) -> dict[str, int]:
    got = read_log(path)
    assert got.complete, got.damage
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    schemas = {c.topic: (summary.schemas[c.schema_id].name, json.loads(summary.schemas[c.schema_id].data))
               for c in summary.channels.values()}  # fmt: skip
    counts: dict[str, int] = {}
    for rec in got.records:
        name, schema = schemas[rec.topic]
        if rec.topic in SCENE_TOPICS:
            assert name == SCENE_TOPICS[rec.topic]
        assert violations(schema, rec.message) == [], rec.topic
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
    return counts


def test_live_guard_serves_the_scene_and_the_logs_carry_it(tmp_path: Path) -> None:
    st = Stack(tmp_path)
    port = free_port(socket.SOCK_STREAM)
    steps = 60
    client = None
    try:
        st.sim()
        guard = st.guard("--foxglove", f"127.0.0.1:{port}", "--max-steps", str(steps))
        client = _connect(port, guard)
        assert client.protocol in SUBPROTOCOLS
        st.agent("tracker")
        want = {"/guard/config", "/guard/step", SCENE_TOPIC, TF_TOPIC, PATH_TOPIC, WITNESS_PATH_TOPIC}
        seen, got = drain(client, want, timeout=90)
        assert seen["info"]["op"] == "serverInfo"
        assert set(seen["channels"]) >= want
        for topic, name in SCENE_TOPICS.items():
            assert seen["channels"][topic]["schemaName"] == name
        assert got["/guard/step"]["verdict"] and isinstance(got["/guard/step"]["k"], int)
        _, err = guard.communicate(timeout=120)
        assert guard.returncode == 0, err.decode(errors="replace")
    finally:
        if client is not None:
            client.close()
        st.close()
    counts = _check_log(st.log)
    assert counts["/guard/step"] == steps and counts[SCENE_TOPIC] == 1 + steps
    truth = _check_log(st.truth)
    assert truth[SCENE_TOPIC] >= steps and truth[TF_TOPIC] >= steps


def test_demo_passes_foxglove_to_the_guard_which_refuses_a_remote_bind(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_STREAM)
    p = subprocess.run(
        [*PY, "demo", "--lockstep", "--seconds", "1", "-q", "--log", str(tmp_path / "d.mcap"), "--truth",
         str(tmp_path / "t.mcap"), "--foxglove", f"0.0.0.0:{port}"],
        env=ENV, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode != 0 and "--foxglove-allow-remote" in p.stderr, p.stderr
