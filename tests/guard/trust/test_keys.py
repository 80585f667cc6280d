"""``safesec keys init``: the files, their modes, the certificate chain, and KeyDir's checks."""

from __future__ import annotations

import argparse
import ipaddress
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from certificates.errors import ConfigError
from guard.run import keys_cmd
from guard.trust.keys import IDENTITIES, KeyDir, init_keys

NAMES = {
    "ca.pem",
    "ca.key",
    "guard.pem",
    "guard.key",
    "ai.pem",
    "ai.key",
    "observer.pem",
    "observer.key",
    "router.pem",
    "router.key",
    "mavlink.key",
}


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _cn(cert: x509.Certificate) -> str:
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def test_init_writes_every_file_0600_in_a_0700_dir(tmp_path: Path) -> None:
    d = tmp_path / "keys"
    paths = init_keys(d)
    assert {p.name for p in paths} == NAMES
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for p in paths:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p.name


def test_certificates_have_the_identity_as_cn_and_chain_to_the_ca(tmp_path: Path) -> None:
    init_keys(tmp_path, san=["10.1.2.3", "guard.local"])
    ca = _cert(tmp_path / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for ident in IDENTITIES:
        cert = _cert(tmp_path / f"{ident}.pem")
        assert _cn(cert) == ident
        cert.verify_directly_issued_by(ca)  # raises if the signature or issuer is wrong
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {"localhost", "guard.local"} <= set(san.get_values_for_type(x509.DNSName))
        ips = set(san.get_values_for_type(x509.IPAddress))
        assert {ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("10.1.2.3")} <= ips
        key = serialization.load_pem_private_key((tmp_path / f"{ident}.key").read_bytes(), None)
        assert key.public_key().public_numbers() == cert.public_key().public_numbers()  # type: ignore[union-attr]


def test_a_certificate_from_another_ca_does_not_verify(tmp_path: Path) -> None:
    init_keys(tmp_path / "a")
    init_keys(tmp_path / "b")
    with pytest.raises(Exception):  # noqa: B017 - cryptography raises InvalidSignature or ValueError
        _cert(tmp_path / "b" / "ai.pem").verify_directly_issued_by(_cert(tmp_path / "a" / "ca.pem"))


def test_mavlink_key_is_64_hex_digits(tmp_path: Path) -> None:
    init_keys(tmp_path)
    text = (tmp_path / "mavlink.key").read_text()
    assert text.endswith("\n") and len(text) == 65
    assert len(bytes.fromhex(text.strip())) == 32
    init_keys(tmp_path / "again")
    assert (tmp_path / "again" / "mavlink.key").read_text() != text


def test_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    init_keys(tmp_path)
    before = (tmp_path / "ca.pem").read_bytes()
    with pytest.raises(ConfigError) as err:
        init_keys(tmp_path)
    assert "--force" in str(err.value) and "\n" not in str(err.value)
    assert (tmp_path / "ca.pem").read_bytes() == before
    (tmp_path / "ai.key").chmod(0o644)
    init_keys(tmp_path, force=True)
    assert (tmp_path / "ca.pem").read_bytes() != before
    assert stat.S_IMODE((tmp_path / "ai.key").stat().st_mode) == 0o600


def test_one_existing_file_is_enough_to_refuse(tmp_path: Path) -> None:
    (tmp_path / "mavlink.key").write_text("mine\n")
    with pytest.raises(ConfigError, match=r"mavlink\.key"):
        init_keys(tmp_path)
    assert (tmp_path / "mavlink.key").read_text() == "mine\n"
    assert not (tmp_path / "ca.pem").exists()


def test_bad_san_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--san"):
        init_keys(tmp_path, san=["a b"])


def test_keydir_paths(tmp_path: Path) -> None:
    init_keys(tmp_path)
    kd = KeyDir.load(tmp_path)
    assert kd.ca == tmp_path / "ca.pem"
    assert kd.cert("ai") == tmp_path / "ai.pem" and kd.key("ai") == tmp_path / "ai.key"
    assert kd.mavlink_key == tmp_path / "mavlink.key"


def test_keydir_refuses_a_missing_file(tmp_path: Path) -> None:
    init_keys(tmp_path)
    (tmp_path / "observer.key").unlink()
    with pytest.raises(ConfigError, match=r"observer\.key") as err:
        KeyDir.load(tmp_path)
    assert "\n" not in str(err.value)
    KeyDir.load(tmp_path, identities=("guard", "ai"))  # a host without the observer's files
    with pytest.raises(ConfigError, match="not a directory"):
        KeyDir.load(tmp_path / "nowhere")


def test_keydir_refuses_a_key_readable_by_others_but_not_a_public_pem(tmp_path: Path) -> None:
    init_keys(tmp_path)
    (tmp_path / "ca.pem").chmod(0o644)
    (tmp_path / "ai.pem").chmod(0o644)
    KeyDir.load(tmp_path)
    (tmp_path / "ai.key").chmod(0o640)
    with pytest.raises(ConfigError, match="chmod 600"):
        KeyDir.load(tmp_path)
    KeyDir.load(tmp_path, identities=("guard",))  # the guard host does not hold ai.key
    (tmp_path / "mavlink.key").chmod(0o604)
    with pytest.raises(ConfigError, match=r"mavlink\.key"):
        KeyDir.load(tmp_path, identities=("guard",))
    KeyDir.load(tmp_path, identities=("observer",))  # the observer needs no MAVLink key


def test_keydir_refuses_an_unknown_identity(tmp_path: Path) -> None:
    init_keys(tmp_path)
    with pytest.raises(ConfigError, match="unknown identity"):
        KeyDir.load(tmp_path, identities=("root",))


def test_cli_init_prints_where_files_go(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    keys_cmd.configure(parser)
    d = tmp_path / "deploy"
    assert keys_cmd.run(parser.parse_args(["init", str(d)])) == 0
    out = capsys.readouterr().out
    assert "guard host" in out and "AI host" in out and "vehicle/sim" in out and "mavlink.key" in out
    KeyDir.load(d)
    with pytest.raises(ConfigError):
        keys_cmd.run(parser.parse_args(["init", str(d)]))
    assert keys_cmd.run(parser.parse_args(["init", str(d), "--force", "--san", "192.168.1.5"])) == 0
    san = _cert(d / "guard.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("192.168.1.5") in san.get_values_for_type(x509.IPAddress)
