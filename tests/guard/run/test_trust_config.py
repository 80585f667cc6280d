"""GuardConfig's trust options: --keys, --insecure, --vehicle-sysid, and the refusal rule."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from certificates.errors import ConfigError
from guard.run.config import add_trust_flags, check_trust, load_config
from guard.vehicle.transport import is_serial

KEY = bytes(range(32))


@pytest.fixture
def keys(tmp_path: Path) -> Path:
    d = tmp_path / "keys"
    d.mkdir()
    (d / "mavlink.key").write_text(KEY.hex() + "\n")
    (d / "mavlink.key").chmod(0o600)
    return d


def test_flags_and_toml(keys: Path, tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_trust_flags(parser)
    flags = vars(parser.parse_args(["--keys", str(keys), "--vehicle-sysid", "7"]))
    cfg = load_config(flags)
    assert cfg.keys == str(keys) and cfg.vehicle_sysid == 7 and not cfg.insecure and cfg.signed
    assert cfg.signing_key_path == str(keys / "mavlink.key") and cfg.mavlink_key() == KEY
    toml = tmp_path / "g.toml"
    toml.write_text("insecure = true\nvehicle-sysid = 3\n")
    cfg = load_config({"config": str(toml)})
    assert cfg.insecure and not cfg.signed and cfg.vehicle_sysid == 3 and cfg.mavlink_key() is None
    assert cfg.to_json()["insecure"] is True and cfg.to_json()["signing"] is False


def test_legacy_signing_key_still_works(keys: Path) -> None:
    cfg = load_config({"signing_key": str(keys / "mavlink.key")})
    assert cfg.signed and cfg.mavlink_key() == KEY


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        ({}, "--insecure"),
        ({"vehicle": "udpout:10.0.0.2:14580"}, "--keys"),
        ({"keys": "/nonexistent/dir"}, "--keys /nonexistent/dir: not a directory"),
        ({"keys": "K", "signing_key": "F"}, "keys and signing-key"),
        ({"keys": "K", "insecure": True}, "insecure contradicts"),
        ({"insecure": True, "vehicle_sysid": 0}, "vehicle-sysid"),
        ({"insecure": 1}, "true or false"),
    ],
)
def test_refusals_are_one_line(flags: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(flags)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_serial_needs_no_insecure() -> None:
    for url in ("/dev/ttyACM0", "/dev/ttyUSB0,921600", "/tmp/vehicle-pty,57600"):
        assert is_serial(url)
        check_trust(load_config({"vehicle": url}))
    assert not is_serial("udpin:0.0.0.0:14540") and not is_serial("ttyUSB0")
