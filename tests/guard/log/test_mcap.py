"""The MCAP writer and reader (guard.log.writer, guard.log.reader) with real files: round trip,
summary, truncation anywhere, SIGKILLed writer."""

from __future__ import annotations

import io
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from certificates.errors import LogError
from guard.log.reader import read_messages
from guard.log.writer import McapJsonWriter

SCHEMA = {"type": "object", "properties": {"i": {"type": "integer"}, "v": {"type": "number"}}}


def write_log(path: Path, n: int = 2000, dt_ns: int = 10_000_000) -> None:
    with McapJsonWriter(path, library="test") as log:
        log.add_topic("/a", "test.A", SCHEMA)
        log.add_topic("/b", "test.B", SCHEMA)
        for i in range(n):
            log.write("/a" if i % 4 else "/b", {"i": i, "v": i * 0.5}, i * dt_ns)


def test_round_trip_and_a_proper_summary(tmp_path: Path) -> None:
    path = tmp_path / "ok.mcap"
    write_log(path)
    got = list(read_messages(path))
    assert [m["i"] for _, _, m in got] == list(range(2000))
    assert got[5] == ("/a", 50_000_000, {"i": 5, "v": 2.5})
    assert {t for t, _, _ in got} == {"/a", "/b"}
    assert all(t == "/b" for t, _, _ in read_messages(path, topics=["/b"]))
    with open(path, "rb") as fh:  # the official reader sees the summary, schemas, JSON encoding
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 2000
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        assert len(summary.chunk_indexes) > 10  # flushed often, not one big chunk


def test_binary_stream_and_non_finite_values() -> None:
    buf = io.BytesIO()
    log = McapJsonWriter(buf)
    log.add_topic("/x", "X", {"type": "object"})
    log.write("/x", {"v": float("nan"), "w": [1.0, float("inf")]}, 0)
    with pytest.raises(LogError):
        log.write("/unknown", {}, 1)
    log.close()
    assert buf.getvalue().startswith(b"\x89MCAP0\r\n")


def test_truncated_at_every_offset_yields_an_intact_prefix(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    write_log(path, n=600)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    last = -1
    for offset in list(range(1, 200)) + list(range(200, len(data), 97)) + [len(data) - 1]:
        cut.write_bytes(data[:offset])
        got = [m["i"] for _, _, m in read_messages(cut)]
        assert got == list(range(len(got)))  # intact prefix, in order, nothing invented
        assert len(got) >= last  # more bytes never lose messages
        last = len(got)
    assert last > 500


def test_corrupted_bytes_stop_without_raising(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    write_log(path, n=600)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[3]
    data = bytearray(path.read_bytes())
    at = chunk.chunk_start_offset + chunk.chunk_length // 2  # inside the 4th chunk's zstd data
    data[at : at + 40] = b"\xff" * 40
    path.write_bytes(bytes(data))
    got = [m["i"] for _, _, m in read_messages(path)]
    assert got == list(range(len(got))) and 0 < len(got) < 600


@pytest.mark.parametrize("content", [b"", b"hello world, not an mcap", b"{\"json\": true}\n"])
def test_not_mcap_raises_one_line(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError) as err:
        list(read_messages(path))
    assert "\n" not in str(err.value)
    with pytest.raises(LogError):
        list(read_messages(tmp_path / "missing.mcap"))


def test_sigkilled_writer_loses_at_most_about_one_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = textwrap.dedent(
        f"""
        import sys, time
        from guard.log.writer import McapJsonWriter
        log = McapJsonWriter({str(path)!r})
        log.add_topic("/a", "A", {{"type": "object"}})
        t0 = time.monotonic()
        print("started", flush=True)
        i = 0
        while True:
            log.write("/a", {{"i": i}}, int((time.monotonic() - t0) * 1e9))
            i += 1
            time.sleep(0.005)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"started"
        t_start = time.monotonic()
        time.sleep(2.5)
        elapsed = time.monotonic() - t_start
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    got = list(read_messages(path))
    assert [m["i"] for _, _, m in got] == list(range(len(got)))
    last_s = got[-1][1] / 1e9
    assert last_s >= elapsed - 1.0, (last_s, elapsed)
