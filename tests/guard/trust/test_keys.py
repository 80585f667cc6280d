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
    # every key file of the directory is checked, whichever identity this host plays
    with pytest.raises(ConfigError, match=r"ai\.key"):
        KeyDir.load(tmp_path, identities=("guard",))
    (tmp_path / "ai.key").chmod(0o600)
    (tmp_path / "mavlink.key").chmod(0o604)
    for ids in (("guard",), ("observer",), ()):
        with pytest.raises(ConfigError, match=r"mavlink\.key"):
            KeyDir.load(tmp_path, identities=ids)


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


def _uris(cert: x509.Certificate) -> list[str]:
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return list(san.get_values_for_type(x509.UniformResourceIdentifier))


def test_fleet_directory_has_identities_per_vehicle(tmp_path: Path) -> None:
    paths = init_keys(tmp_path, vehicles=["uav1", "uav2"], ros_domains={"uav2": 3})
    names = {p.name for p in paths}
    for v in ("uav1", "uav2"):
        assert {f"ai-{v}.pem", f"ai-{v}.key", f"guard-{v}.pem", f"guard-{v}.key", f"observer-{v}.pem",
                f"observer-{v}.key", f"mavlink-{v}.key"} <= names  # fmt: skip
    assert {"ca.pem", "ca.key", "observer.pem", "observer.key", "router.pem", "router.key", "fleet.json"} <= names
    assert not {"ai.pem", "guard.pem", "mavlink.key"} & names
    ca = _cert(tmp_path / "ca.pem")
    for v in ("uav1", "uav2"):
        for role in ("ai", "guard", "observer"):
            cert = _cert(tmp_path / f"{role}-{v}.pem")
            cert.verify_directly_issued_by(ca)
            assert _cn(cert) == f"{role}-{v}"
            assert f"urn:safesec:vehicle:{v}" in _uris(cert)
            assert ("urn:safesec:ros-domain:3" in _uris(cert)) is (v == "uav2")
    assert _cn(_cert(tmp_path / "router.pem")) == "router" and _uris(_cert(tmp_path / "router.pem")) == []
    assert _cn(_cert(tmp_path / "observer.pem")) == "observer"
    for p in paths:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p.name


def test_keydir_picks_the_vehicle_and_refuses_a_mismatch(tmp_path: Path) -> None:
    init_keys(tmp_path, vehicles=["uav1", "uav2"], ros_domains={"uav2": 3})
    kd = KeyDir.load(tmp_path, ("guard",), vehicle="uav2")
    assert kd.cert("guard") == tmp_path / "guard-uav2.pem" and kd.key("guard") == tmp_path / "guard-uav2.key"
    assert kd.mavlink_key == tmp_path / "mavlink-uav2.key" and kd.ros_domain == 3
    assert kd.cn("ai") == "ai-uav2" and kd.e2e_public("ai").cn == "ai-uav2"
    assert KeyDir.load(tmp_path, ("ai",), vehicle="uav1").ros_domain is None
    with pytest.raises(ConfigError, match="no identities for vehicle 'uav3'") as err:
        KeyDir.load(tmp_path, ("guard",), vehicle="uav3")
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="--vehicle-id"):
        KeyDir.load(tmp_path, ("ai",))  # two vehicles: which one?
    assert KeyDir.load(tmp_path, ("observer", "router")).cert("observer") == tmp_path / "observer.pem"
    # a certificate swapped in for another vehicle's is refused by its binding
    (tmp_path / "ai-uav1.pem").write_bytes((tmp_path / "ai-uav2.pem").read_bytes())
    with pytest.raises(ConfigError, match="bound to vehicle uav2"):
        KeyDir.load(tmp_path, ("ai",), vehicle="uav1")


def test_single_directory_is_bound_to_uav1(tmp_path: Path) -> None:
    init_keys(tmp_path)
    assert not (tmp_path / "fleet.json").exists()
    kd = KeyDir.load(tmp_path, ("guard",), vehicle="uav1")
    assert kd.cert("guard") == tmp_path / "guard.pem" and kd.cn("ai") == "ai"
    assert "urn:safesec:vehicle:uav1" in _uris(_cert(tmp_path / "ai.pem"))
    with pytest.raises(ConfigError, match="no identities for vehicle 'uav2'"):
        KeyDir.load(tmp_path, ("guard",), vehicle="uav2")


def test_every_key_file_mode_is_checked_first(tmp_path: Path) -> None:
    init_keys(tmp_path, vehicles=["uav1", "uav2"])
    (tmp_path / "mavlink-uav2.key").chmod(0o644)
    for ids, vid in ((("guard",), "uav1"), (("observer",), None), ((), "uav1"), (("ai",), "nosuch")):
        with pytest.raises(ConfigError, match=r"mavlink-uav2\.key is readable by others"):
            KeyDir.load(tmp_path, ids, vehicle=vid, mavlink=not ids)


def test_end_to_end_keys_are_in_the_certificates_and_derived_from_the_keys(tmp_path: Path) -> None:
    from cryptography.hazmat.primitives.asymmetric import ec

    from guard.trust.keys import E2E_OID, e2e_private

    init_keys(tmp_path, vehicles=["uav1"])
    kd = KeyDir.load(tmp_path, ("guard", "ai"), vehicle="uav1")
    raw = serialization.Encoding.Raw, serialization.PublicFormat.Raw
    for role in ("guard", "ai"):
        pub = kd.e2e_public(role)
        xk, ek = kd.e2e_own(role)
        assert pub.x25519.public_bytes(*raw) == xk.public_key().public_bytes(*raw)
        assert pub.ed25519.public_bytes(*raw) == ek.public_key().public_bytes(*raw)
        key = serialization.load_pem_private_key(kd.key(role).read_bytes(), None)
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        assert e2e_private(key)[1].public_key().public_bytes(*raw) == pub.ed25519.public_bytes(*raw)
        assert _cert(kd.cert(role)).extensions.get_extension_for_oid(E2E_OID).critical is False
    # a certificate from another CA does not pass as the AI's
    other = tmp_path / "other"
    init_keys(other, vehicles=["uav1"])
    (tmp_path / "ai-uav1.pem").write_bytes((other / "ai-uav1.pem").read_bytes())
    with pytest.raises(ConfigError, match=r"not signed by ca\.pem"):
        kd.e2e_public("ai")


def test_cli_init_vehicles_and_ros_domains(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    keys_cmd.configure(parser)
    d = tmp_path / "fleet"
    assert keys_cmd.run(parser.parse_args(["init", str(d), "--vehicles", "uav1,uav2", "--ros-domains", "uav2=3"])) == 0
    out = capsys.readouterr().out
    assert "uav2 AI host" in out and "ai-uav2.key" in out and "mavlink-uav1.key" in out
    assert KeyDir.load(d, ("ai",), vehicle="uav2").ros_domain == 3
    for bad in (["--vehicles", "uav1,uav1"], ["--vehicles", "a b"], ["--ros-domains", "uav1=1"],
                ["--vehicles", "uav1,uav2", "--ros-domains", "uav1=1,uav2=1"],
                ["--vehicles", "uav1", "--ros-domains", "uav9=1"]):  # fmt: skip
        with pytest.raises(ConfigError):
            keys_cmd.run(parser.parse_args(["init", str(tmp_path / "x"), *bad]))
