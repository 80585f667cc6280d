"""Log integrity on real MCAP files: completeness (truncation, byte flips, SIGKILLed writer) and the
/guard/step hash chain (edited, dropped, reordered, duplicated, forged records; HMAC keys).

Exit codes of ``safesec audit`` / ``replay`` (DESIGN.md, "Deployment contracts"): 0 complete and
holds, 1 violated / differs / chain broken, 2 not MCAP, 3 INCOMPLETE.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from certificates import load_certificate
from guard import Supervisor
from guard.log.chain import (
    CHAIN_PROPERTIES,
    END_METADATA,
    GENESIS,
    anchor_of,
    derive_log_key,
    link,
    verify_chain,
)
from guard.log.flight import check_chain, read_flight
from guard.log.reader import read_log
from guard.log.writer import McapJsonWriter
from sim.program.cli import main

CERT = load_certificate("quadrotor_2d")
KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))
ANY = {"type": "object"}
STEP = {"type": "object", "properties": {"k": {"type": "integer"}}}
DATA = Path(__file__).resolve().parents[2] / "data"


def flight(steps: int = 120) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A guarded flight from the secret start: the config record and the step records."""
    sup = Supervisor(CERT)
    x = np.array([0.5, 0.85, 0.3, 0.85])
    sup.reset(x)
    rng = np.random.default_rng(0)
    config = {"certificate": dict(CERT.raw), "sha256": CERT.sha256, "version": "t",
              "options": {"witness_policy": "paper"}, "supervisor": {}}
    out = []
    for k in range(steps):
        u_ai = rng.uniform(-2, 2, 2).tolist() if k % 7 else None
        xh = sup.xhat
        d = sup.step(x, u_ai)
        out.append({"k": k, "t": k * 0.1, "x": x.tolist(), "xhat": xh.tolist(), "u_ai": u_ai,
                    "u": d.u.tolist(), "uhat": d.uhat.tolist(), "verdict": d.verdict, "reason": d.reason,
                    "barrier": d.barrier, "barrier_o": d.barrier_o, "solve_us": d.solve_us})
        x = CERT.A @ x + CERT.B @ d.u
    return config, out


CONFIG, STEPS = flight()


def write_guard_log(path: Path, *, key: bytes | None = KEY, steps: list[dict[str, Any]] | None = None,
                    flush_every: int = 10) -> None:
    with McapJsonWriter(path, chain_topics=("/guard/step",), hmac_key=key, flush_every=flush_every) as w:
        w.add_topic("/guard/config", "safesec.GuardConfig", ANY)
        w.add_topic("/guard/step", "safesec.GuardStep", STEP)
        w.add_topic("/guard/event", "safesec.GuardEvent", ANY)
        w.write("/guard/config", CONFIG, 0)
        w.write("/guard/event", {"t": 0.0, "level": "info", "text": "engaged"}, 1)
        for rec in steps if steps is not None else STEPS:
            w.write("/guard/step", rec, int(rec["k"] * 1e8) + 2)


def rewrite(src: Path, dst: Path, edit: Callable[[list[dict[str, Any]]], list[dict[str, Any]]],
            *, config: Callable[[dict[str, Any]], dict[str, Any]] = dict, keep_end: bool = True) -> None:
    """Copy a log record by record with a plain writer (chain fields copied, not recomputed), the
    step records passed through ``edit``: what a tool editing the log would produce."""
    read = read_log(src)
    steps = [r.message for r in read.records if r.topic == "/guard/step"]
    with McapJsonWriter(dst) as w:
        for topic in ("/guard/config", "/guard/step", "/guard/event"):
            w.add_topic(topic, topic, ANY)
        for r in read.records:
            if r.topic == "/guard/config":
                w.write(r.topic, config(r.message), r.log_time_ns)
            elif r.topic == "/guard/event":
                w.write(r.topic, r.message, r.log_time_ns)
        for i, rec in enumerate(edit(steps)):
            w.write("/guard/step", rec, int(1e8) * i + 2)
        if keep_end:
            for name, meta in read.metadata:
                w.add_metadata(name, meta)


def run_cli(*argv: str) -> tuple[int, str]:
    r = subprocess.run([sys.executable, "-m", "sim", *argv], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[3])})
    return r.returncode, r.stdout + r.stderr


@pytest.fixture(scope="module")
def guard_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("integrity") / "guard.mcap"
    write_guard_log(path)
    return path


@pytest.fixture
def key_file(tmp_path: Path) -> Callable[[bytes], str]:
    def make(key: bytes) -> str:
        p = tmp_path / f"mavlink-{key[:2].hex()}.key"
        p.write_text(key.hex() + "\n")
        return str(p)

    return make


# --------------------------------------------------------------------------- complete files


def test_chained_log_reads_complete_and_audits_clean(guard_log: Path, key_file: Callable[[bytes], str]) -> None:
    read = read_log(guard_log)
    assert read.complete and read.data_crc == "valid" and read.bad_chunks == 0 and read.chunks > 5
    steps = [r.message for r in read.records if r.topic == "/guard/step"]
    assert [s["chain_seq"] for s in steps] == list(range(len(STEPS)))
    assert all(len(s["chain"]) == 64 and len(s["hmac"]) == 64 for s in steps)
    # The link is over exactly what a reader sees: re-linking the read record gives the same link.
    prev = anchor_of(CONFIG)
    for s in steps[:5]:
        assert link(prev, s, s["chain_seq"], derive_log_key(KEY)) == s
        prev = bytes.fromhex(s["chain"])
    with open(guard_log, "rb") as fh:  # the chain fields joined the step schema
        summary = make_reader(fh).get_summary()
    assert summary is not None
    schema = next(json.loads(s.data) for s in summary.schemas.values() if s.name == "safesec.GuardStep")
    assert set(CHAIN_PROPERTIES) <= set(schema["properties"]) and "k" in schema["properties"]
    assert [name for name, _ in read.metadata] == [END_METADATA]

    rc, out = run_cli("audit", str(guard_log), "--key", key_file(KEY))
    assert rc == 0, out
    assert f"record chain: /guard/step: {len(STEPS)} links intact, HMAC verified, end verified" in out
    assert "INCOMPLETE" not in out
    assert main(["replay", str(guard_log)]) == 0
    assert check_chain(read_flight([guard_log]))["status"] == "ok"  # unkeyed: links only


@pytest.mark.parametrize("name", ["guarded_tracker", "guarded_adversarial"])
def test_reference_logs_are_complete_and_predate_chaining(name: str, key_file: Callable[[bytes], str],
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    files = [str(DATA / f"{name}.mcap"), str(DATA / f"{name}_truth.mcap")]
    assert all(read_log(f).complete for f in files)
    assert main(["audit", *files]) == 0
    assert "record chain: absent (log predates chaining)" in capsys.readouterr().out
    # With --key the audit demands HMACs: an old log cannot be authenticated.
    assert main(["audit", *files, "--key", key_file(KEY)]) == 1
    assert "cannot be authenticated" in capsys.readouterr().out


JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.tuples(inner, inner)
    | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(records=st.lists(st.dictionaries(st.text(max_size=6), JSONISH, max_size=5), min_size=1, max_size=6))
def test_any_json_record_verifies_after_the_round_trip(tmp_path: Path, records: list[dict[str, Any]]) -> None:
    """Canonical JSON is what is written: NaN/inf as null, tuples as lists, unicode, big ints."""
    path = tmp_path / "any.mcap"
    with McapJsonWriter(path, chain_topics=("/s",), hmac_key=KEY) as w:
        w.add_topic("/s", "S", ANY)
        for i, rec in enumerate(records):
            w.write("/s", rec, i)
    got = [r.message for r in read_log(path).records]
    assert len(got) == len(records)
    assert verify_chain(got, KEY, anchor=GENESIS).ok
    for g, rec in zip(got, records, strict=True):
        assert {k: v for k, v in g.items() if k not in CHAIN_PROPERTIES}.keys() == {
            k for k in rec if k not in CHAIN_PROPERTIES}


# --------------------------------------------------------------------------- truncation


def test_every_cut_of_the_file_is_incomplete(guard_log: Path, tmp_path: Path) -> None:
    data = guard_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    last = 0
    for offset in [*range(1, 120), *range(120, len(data), 37), len(data) - 1]:
        cut.write_bytes(data[:offset])
        read = read_log(cut)
        assert read.status == "truncated", (offset, read.damage)
        ks = [r.message["k"] for r in read.records if r.topic == "/guard/step"]
        assert ks == list(range(len(ks))) and len(ks) >= last
        last = len(ks)
    assert last >= len(STEPS) - 10


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(0.0, 1.0, exclude_max=True))
def test_audit_and_replay_never_exit_0_on_a_cut_file(guard_log: Path, tmp_path: Path, fraction: float,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    data = guard_log.read_bytes()
    offset = int(fraction * len(data))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:offset])
    capsys.readouterr()
    if offset == 0:  # an empty file is not an MCAP log at all
        assert main(["audit", str(cut)]) == 2
        return
    assert main(["audit", str(cut), "--key", _key_path(tmp_path)]) == 3
    out = capsys.readouterr().out
    assert "INCOMPLETE, truncated at byte" in out and "records" in out
    assert main(["replay", str(cut)]) == 3


def _key_path(tmp_path: Path) -> str:
    p = tmp_path / "mavlink.key"
    p.write_text(KEY.hex())
    return str(p)


def test_a_log_cut_in_half_replays_incomplete(guard_log: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    data = guard_log.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    assert main(["replay", str(half)]) == 3
    out = capsys.readouterr().out
    assert "INCOMPLETE, truncated at byte" in out and "last good log time" in out
    assert "the replay covers only the part of the log that was read" in out
    assert main(["audit", str(half), "--key", _key_path(tmp_path), "--json", str(tmp_path / "a.json")]) == 3
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "a.json").read_text())
    assert report["integrity"]["complete"] is False and report["integrity"]["files"][0]["status"] == "truncated"
    assert report["chain"]["status"] == "ok" and report["safe"] is True
    assert "safety: SAFE on the part that was read" in out
    assert "links intact, HMAC verified, end not checked (file incomplete)" in out


def test_sigkilled_chained_writer_is_incomplete_and_says_what_was_read(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        from certificates import load_certificate
        from guard import Supervisor
        from guard.log.writer import McapJsonWriter
        cert = load_certificate("quadrotor_2d")
        sup = Supervisor(cert)
        x = np.array([0.5, 0.85, 0.3, 0.85])
        sup.reset(x)
        w = McapJsonWriter({str(path)!r}, chain_topics=("/guard/step",), hmac_key=bytes(range(32)),
                           flush_every=25, flush_interval_ns=10**18)
        w.add_topic("/guard/config", "c", {{"type": "object"}})
        w.add_topic("/guard/step", "s", {{"type": "object"}})
        w.write("/guard/config", {{"certificate": dict(cert.raw), "sha256": cert.sha256, "version": "t",
                                   "options": {{"witness_policy": "paper"}}, "supervisor": {{}}}}, 0)
        k = 0
        while True:
            xh = sup.xhat
            d = sup.step(x, [0.3, -0.2])
            w.write("/guard/step", {{"k": k, "t": k * 0.1, "x": x.tolist(), "xhat": xh.tolist(),
                                    "u_ai": [0.3, -0.2], "u": d.u.tolist(), "uhat": d.uhat.tolist(),
                                    "verdict": d.verdict, "reason": d.reason, "barrier": d.barrier,
                                    "barrier_o": d.barrier_o, "solve_us": d.solve_us}}, 1 + k * 100_000_000)
            x = cert.A @ x + cert.B @ d.u
            k += 1
            if k == 150:
                print("flushed", flush=True)  # 6 flushes of 25: the config and 149 steps are in the file
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[3])})
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"flushed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    read = read_log(path)
    assert read.status == "truncated" and not read.damage
    steps = [r.message for r in read.records if r.topic == "/guard/step"]
    assert len(steps) >= 149 and [s["k"] for s in steps] == list(range(len(steps)))
    rc, out = run_cli("audit", str(path), "--key", _key_path(tmp_path))
    assert rc == 3, out
    assert f"read {read.messages} records" in out and "last good log time" in out
    assert f"{len(steps)} links intact, HMAC verified, end not checked" in out
    assert "safety: SAFE on the part that was read" in out
    rc, out = run_cli("replay", str(path))
    assert rc == 3 and f"replayed {len(steps)} of {len(steps)} read steps" in out, out


# --------------------------------------------------------------------------- damage


def _chunks(path: Path) -> list[tuple[int, int]]:
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


@pytest.mark.parametrize("which", [0, 3, -1])
def test_flipped_bytes_in_a_chunk_are_reported_and_the_rest_is_read(
    guard_log: Path, tmp_path: Path, which: int, capsys: pytest.CaptureFixture[str]
) -> None:
    chunks = _chunks(guard_log)
    start, length = chunks[which]
    data = bytearray(guard_log.read_bytes())
    for i in range(8):
        data[start + length // 2 + i] ^= 0xA5
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    read = read_log(bad)
    assert read.status == "damaged" and read.bad_chunks == 1
    assert read.damage[0].startswith(f"chunk at byte {start}:")
    full = read_log(guard_log)
    assert read.expected_messages == full.messages and 0 < read.messages < full.messages
    ks = [r.message["k"] for r in read.records if r.topic == "/guard/step"]
    assert ks == sorted(ks) and len(ks) < len(STEPS)
    if which != -1:
        assert ks[-1] == len(STEPS) - 1  # chunks after the damaged one were read too
    rc = main(["audit", str(bad), "--key", _key_path(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 3, out  # damage is INCOMPLETE, not tampering
    assert f"INCOMPLETE, damaged: chunk at byte {start}" in out
    if which == 3:
        assert "resumed after 1 damaged stretch(es)" in out
    assert main(["replay", str(bad)]) == 3


def test_a_lost_config_chunk_is_damage_not_tampering(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "g.mcap"
    with McapJsonWriter(path, chain_topics=("/guard/step",), hmac_key=KEY) as w:
        w.add_topic("/guard/config", "c", ANY)
        w.add_topic("/guard/step", "s", STEP)
        w.write("/guard/config", CONFIG, 0)
        w.flush()  # the config alone in the first chunk
        for rec in STEPS:
            w.write("/guard/step", rec, int(rec["k"] * 1e8) + 1)
    start, length = _chunks(path)[0]
    data = bytearray(path.read_bytes())
    data[start + length // 2] ^= 0x01
    path.write_bytes(bytes(data))
    assert main(["audit", str(path), "--key", _key_path(tmp_path), "--certificate", "quadrotor_2d"]) == 3
    out = capsys.readouterr().out
    assert "links intact, HMAC verified, end not checked (file incomplete), resumed after 1" in out, out


def test_random_byte_flips_are_never_complete(guard_log: Path, tmp_path: Path) -> None:
    data = guard_log.read_bytes()
    rng = np.random.default_rng(7)
    bad = tmp_path / "flip.mcap"
    for _ in range(150):
        b = bytearray(data)
        at = int(rng.integers(8, len(b)))
        b[at] ^= int(rng.integers(1, 256))
        bad.write_bytes(bytes(b))
        read = read_log(bad)
        assert not read.complete, at


def unsafe_truth(path: Path, breach_at: int = 700) -> None:
    """A truth log (100 Hz) whose speed limit |v| <= 3 breaks late in the flight."""
    with McapJsonWriter(path, flush_every=50) as w:
        w.add_topic("/sim/truth", "truth", ANY)
        for i in range(900):
            v = 1.0 if i < breach_at else 3.5
            w.write("/sim/truth", {"t": i * 0.01, "x": [0.5, v, 0.3, 0.0], "armed": True, "mode": "OFFBOARD"},
                    i * 10_000_000)


def test_flipped_bytes_early_do_not_hide_a_later_violation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The issue's row: 8 bytes flipped in the truth log of a flight that broke the limits."""
    path = tmp_path / "truth.mcap"
    unsafe_truth(path)
    assert main(["audit", str(path), "--certificate", "quadrotor_2d"]) == 1
    capsys.readouterr()
    start, length = _chunks(path)[1]
    data = bytearray(path.read_bytes())
    for i in range(8):
        data[start + length // 2 + i] ^= 0xFF
    path.write_bytes(bytes(data))
    assert main(["audit", str(path), "--certificate", "quadrotor_2d"]) == 1
    out = capsys.readouterr().out
    assert "INCOMPLETE, damaged: chunk at byte" in out and "safety: VIOLATED" in out
    assert "read 850 of 900 records" in out


def test_damage_outside_chunks_is_reported(guard_log: Path, tmp_path: Path) -> None:
    """A flipped byte in a message index or the summary: data intact, the file still not complete."""
    data = guard_log.read_bytes()
    start, length = _chunks(guard_log)[2]
    at = start + length + 9 + 2 + 4 + 3  # inside the first message index after the 3rd chunk
    bad = tmp_path / "index.mcap"
    b = bytearray(data)
    b[at] ^= 0x10
    bad.write_bytes(bytes(b))
    read = read_log(bad)
    assert read.status == "damaged" and read.messages == read_log(guard_log).messages
    b = bytearray(data)
    b[len(b) - 8 - 29 - 40] ^= 0x01  # inside the summary section
    bad.write_bytes(bytes(b))
    assert read_log(bad).status == "damaged"


def test_not_mcap_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap file at all")
    assert main(["audit", str(p)]) == 2 and main(["replay", str(p)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


# --------------------------------------------------------------------------- the chain


def _other(verdict: str) -> str:
    return "rejected_safety" if verdict == "accepted" else "accepted"


Steps = list[dict[str, Any]]


def _edit(i: int, f: Callable[[dict[str, Any]], dict[str, Any]]) -> Callable[[Steps], Steps]:
    return lambda steps: [f(dict(s)) if j == i else s for j, s in enumerate(steps)]


TAMPER: dict[str, tuple[Callable[[list[dict[str, Any]]], list[dict[str, Any]]], int, str]] = {
    "edited verdict": (_edit(37, lambda s: {**s, "verdict": _other(s["verdict"])}), 37, "changed after it was written"),
    "edited number": (_edit(37, lambda s: {**s, "x": [v + 1e-12 for v in s["x"]]}), 37, "changed after"),
    "dropped": (lambda s: s[:37] + s[38:], 37, "1 record(s) missing before it"),
    "reordered": (lambda s: [*s[:37], s[38], s[37], *s[39:]], 37, "out of order"),
    "duplicated": (lambda s: [*s[:38], s[37], *s[38:]], 38, "duplicate of record chain_seq 37"),
    "first dropped": (lambda s: s[1:], 0, "missing before it"),
}


@pytest.mark.parametrize("case", sorted(TAMPER))
def test_tampered_step_records_break_the_chain_at_the_right_index(
    guard_log: Path, tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    edit, index, reason = TAMPER[case]
    bad = tmp_path / "tampered.mcap"
    rewrite(guard_log, bad, edit)
    assert read_log(bad).complete  # a well-formed file: only the chain tells
    chain = check_chain(read_flight([bad]))
    (topic,) = chain["topics"]
    assert chain["status"] == "broken" and topic["broken_index"] == index and reason in topic["reason"]
    k = edit(STEPS)[index]["k"]
    assert main(["audit", str(bad)]) == 1
    assert f"record chain broken at k={k} (record {index} of /guard/step" in capsys.readouterr().out


def test_untouched_copy_verifies_and_cut_off_tail_is_detected(guard_log: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy.mcap"
    rewrite(guard_log, copy, list)
    assert check_chain(read_flight([copy]), KEY)["status"] == "ok"
    rewrite(guard_log, copy, lambda s: s[:-5])  # the last 5 steps removed, the file re-finished
    (topic,) = check_chain(read_flight([copy]))["topics"]
    assert topic["status"] == "broken" and topic["broken_index"] == len(STEPS) - 5
    assert "chain end says 120 records, the log holds 115" in topic["reason"]
    rewrite(guard_log, copy, list, keep_end=False)
    (topic,) = check_chain(read_flight([copy]))["topics"]
    assert topic["status"] == "broken" and "no chain end record" in topic["reason"]


def test_a_swapped_config_breaks_the_first_link(guard_log: Path, tmp_path: Path) -> None:
    bad = tmp_path / "config.mcap"
    rewrite(guard_log, bad, list, config=lambda c: {**c, "options": {"witness_policy": "zero"}})
    (topic,) = check_chain(read_flight([bad]))["topics"]
    assert topic["status"] == "broken" and topic["broken_index"] == 0 and topic["broken_k"] == 0


def test_hmac_detects_a_wrong_key_and_a_recomputed_forgery(guard_log: Path, tmp_path: Path,
                                                          key_file: Callable[[bytes], str],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["audit", str(guard_log), "--key", key_file(WRONG_KEY)]) == 1
    assert "record chain broken at k=0" in capsys.readouterr().out
    (topic,) = check_chain(read_flight([guard_log]), WRONG_KEY)["topics"]
    assert "HMAC mismatch" in topic["reason"]

    # A forger without the key edits k=50 and recomputes every link after it (unkeyed).
    def forge(steps: list[dict[str, Any]]) -> list[dict[str, Any]]:
        out = steps[:50]
        prev = bytes.fromhex(out[-1]["chain"])
        for s in steps[50:]:
            s = {k: v for k, v in s.items() if k not in CHAIN_PROPERTIES}
            if s["k"] == 50:
                s["verdict"] = _other(s["verdict"])
            rec = link(prev, s, int(s["k"]), None)
            rec["hmac"] = steps[int(s["k"])]["hmac"]  # the old tags, the only ones they have
            prev = bytes.fromhex(rec["chain"])
            out.append(rec)
        return out

    forged = tmp_path / "forged.mcap"
    rewrite(guard_log, forged, forge)
    chain_nokey = check_chain(read_flight([forged]))
    assert chain_nokey["topics"][0]["broken_index"] == len(STEPS)  # links fine; only the end differs
    (topic,) = check_chain(read_flight([forged]), KEY)["topics"]
    assert topic["status"] == "broken" and topic["broken_index"] == 50 and "HMAC mismatch" in topic["reason"]
    assert main(["audit", str(forged), "--key", key_file(KEY)]) == 1


def test_log_without_hmacs_fails_an_audit_with_key(tmp_path: Path, key_file: Callable[[bytes], str],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "nokey.mcap"
    write_guard_log(path, key=None)
    assert main(["audit", str(path)]) == 0
    assert "links intact, end verified" in capsys.readouterr().out
    assert main(["audit", str(path), "--key", key_file(KEY)]) == 1
    assert "record has no HMAC" in capsys.readouterr().out


def test_verify_chain_pure() -> None:
    recs: list[Mapping[str, Any]] = []
    prev = GENESIS
    lk = derive_log_key(KEY)
    for i in range(5):
        r = link(prev, {"k": i, "v": math.pi * i, "n": float("nan")}, i, lk)
        prev = bytes.fromhex(r["chain"])
        recs.append(r)
    rep = verify_chain(recs, KEY)
    assert rep.ok and rep.links == 5 and rep.authenticated and rep.head == prev
    assert verify_chain(recs[2:], KEY, anchor=None).ok  # resumed mid-chain
    assert not verify_chain(recs[2:], KEY).ok
    rep = verify_chain([*recs[:3], {**recs[3], "chain": "zz"}], None)
    assert rep.first_broken_index == 3 and "no chain link" in rep.reason
    with pytest.raises(ValueError):
        derive_log_key(b"short")
