"""guard.vehicle.signing: one key-file rule and one signature check for the guard and the sim."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from certificates.errors import ConfigError
from guard.vehicle.signing import (
    BAD_SIGNATURE,
    NEW_STREAM_TOO_OLD,
    REPLAYED,
    UNSIGNED,
    SignatureCheck,
    enable_signing,
    load_signing_key,
    refresh_timestamp,
    signing_timestamp_now,
)

KEY = bytes(range(32))


def test_key_file_rule(tmp_path: Path) -> None:
    raw = b"\x00" + os.urandom(31)  # binary (a random key is all-printable with p ~ 1e-14)
    cases = {"hex": KEY.hex() + "\n", "HEX": "  " + KEY.hex().upper() + "\r\n"}
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        assert load_signing_key(tmp_path / name) == KEY
    (tmp_path / "raw").write_bytes(raw)
    assert load_signing_key(tmp_path / "raw") == raw
    bad = {
        "passphrase": b"correct horse battery staple\n",
        "text32": b"abcdefghijklmnopqrstuvwxyz012345",  # 32 printable bytes: a passphrase, not a key
        "hex63": KEY.hex()[:63].encode(),
        "nonhex": b"g" * 64,
        "empty": b" \n",
    }
    for name, data in bad.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ConfigError) as err:
            load_signing_key(tmp_path / name, "--keys")
        assert str(err.value).startswith("--keys ") and "\n" not in str(err.value), name
    with pytest.raises(ConfigError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


def packet(m: mav.MAVLink) -> bytes:
    buf = bytes(m.heartbeat_encode(2, 12, 0, 0, 3).pack(m))
    m.seq = (m.seq + 1) % 256
    return buf


def test_check_order_and_new_stream_window() -> None:
    now = signing_timestamp_now()
    check = SignatureCheck(KEY, now=lambda: now)
    tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    enable_signing(tx, KEY, link_id=3)
    tx.signing.timestamp = now - 61 * 100_000  # a new stream more than a minute old
    old = packet(tx)
    assert check.verify(old, old[2], 1, 1) == NEW_STREAM_TOO_OLD
    refresh_timestamp(tx)
    assert tx.signing.timestamp >= now
    good = packet(tx)
    assert check.verify(good, good[2], 1, 1) == ""
    assert check.verify(good, good[2], 1, 1) == REPLAYED
    assert check.verify(old, old[2], 1, 1) == REPLAYED  # now that the stream exists: old
    unsigned = packet(mav.MAVLink(None, srcSystem=1, srcComponent=1))
    assert check.verify(unsigned, unsigned[2], 1, 1) == UNSIGNED
    forged_tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    enable_signing(forged_tx, os.urandom(32), link_id=3)
    forged_tx.signing.timestamp = 2**47
    forged = packet(forged_tx)
    assert check.verify(forged, forged[2], 1, 1) == BAD_SIGNATURE
    assert check.verify(packet(tx), 1, 1, 1) == ""  # the forgery did not move the stream's timestamp


def test_refresh_never_goes_back() -> None:
    tx = mav.MAVLink(None)
    enable_signing(tx, KEY)
    tx.signing.timestamp = signing_timestamp_now() + 10**9
    ahead = tx.signing.timestamp
    refresh_timestamp(tx)
    assert tx.signing.timestamp == ahead
    with pytest.raises(ConfigError):
        enable_signing(tx, b"short")
    with pytest.raises(ConfigError):
        SignatureCheck(b"short")
