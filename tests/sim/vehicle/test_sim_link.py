"""Pure link helpers: seeded loss/latency, MAVLink 2 signature checks, stream schedule."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from certificates.errors import ConfigError
from sim.vehicle.link import Impairment, ImpairmentConfig, SignatureCheck, load_signing_key
from sim.vehicle.streams import StreamSchedule

KEY = bytes(range(32))


def test_impairment_off_delivers_everything_now() -> None:
    imp = Impairment(ImpairmentConfig())
    assert all(imp.deliver_at(1.5) == 1.5 for _ in range(100))


def test_impairment_is_seeded_and_close_to_its_loss_rate() -> None:
    a = Impairment(ImpairmentConfig(loss=0.3, latency=0.05, seed=9))
    b = Impairment(ImpairmentConfig(loss=0.3, latency=0.05, seed=9))
    ra = [a.deliver_at(0.0) for _ in range(5000)]
    assert ra == [b.deliver_at(0.0) for _ in range(5000)]
    assert 0.25 < ra.count(None) / 5000 < 0.35
    assert all(t == pytest.approx(0.05) for t in ra if t is not None)


def signed_packet(mav: mavlink2.MAVLink) -> tuple[bytes, int]:
    buf = bytes(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return buf, buf[2]


def signer(key: bytes, ts: int) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = ts
    return mav


def test_signature_check_accepts_good_rejects_bad_and_replays() -> None:
    check = SignatureCheck(KEY)
    now = int((time.time() - 1420070400) * 100_000)
    good = signer(KEY, now)
    buf, flags = signed_packet(good)
    assert check.verify(buf, flags, 255, 190) == ""
    assert check.verify(buf, flags, 255, 190) == "replayed or old timestamp"
    tampered = bytearray(signed_packet(good)[0])
    tampered[12] ^= 1
    assert check.verify(bytes(tampered), flags, 255, 190) == "bad signature"
    unsigned = bytes(mavlink2.MAVLink(None).command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0,
                                                                0).pack(mavlink2.MAVLink(None)))
    assert check.verify(unsigned, unsigned[2], 255, 190) == "unsigned"


def test_forged_future_timestamp_does_not_lock_out_the_real_sender() -> None:
    check = SignatureCheck(KEY)
    now = int((time.time() - 1420070400) * 100_000)
    forged, flags = signed_packet(signer(bytes(32), now + 10**12))  # wrong key, huge timestamp
    assert check.verify(forged, flags, 255, 190) == "bad signature"
    buf, flags = signed_packet(signer(KEY, now))
    assert check.verify(buf, flags, 255, 190) == ""


def test_load_signing_key(tmp_path: Path) -> None:
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    (tmp_path / "raw").write_bytes(KEY)
    (tmp_path / "bad").write_text("short")
    assert load_signing_key(tmp_path / "hex") == KEY == load_signing_key(tmp_path / "raw")
    for name in ("bad", "missing"):
        with pytest.raises(ConfigError):
            load_signing_key(tmp_path / name)


def test_stream_schedule_rates_and_intervals() -> None:
    sched = StreamSchedule()
    counts: dict[str, int] = {}
    for step in range(1000):  # 10 s at 100 Hz
        for name in sched.due(step / 100):
            counts[name] = counts.get(name, 0) + 1
    assert counts["LOCAL_POSITION_NED"] == pytest.approx(300, abs=2)
    assert counts["HEARTBEAT"] == 10 and counts["ATTITUDE"] == 1000
    assert sched.set_interval_us(32, 200_000, 10.0) and sched.interval_us(32) == 200_000
    assert sched.set_interval_us(32, -1, 10.0) and sched.interval_us(32) == -1
    assert sched.set_interval_us(32, 0, 10.0) and sched.interval_us(32) == 33333
    assert not sched.set_interval_us(12345, 1000, 10.0) and sched.interval_us(12345) is None
