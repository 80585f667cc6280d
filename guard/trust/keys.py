"""Deployment keys: a private CA, one X.509 identity per role, the MAVLink key (written by
``safesec keys init DIR``, :mod:`guard.run.keys_cmd`).

    DIR/ (0700)
      ca.pem  ca.key                 the CA; ca.key signs the four certificates (keep it off-line)
      guard.pem guard.key            common name "guard"    -> guard host
      ai.pem ai.key                  common name "ai"       -> AI host
      observer.pem observer.key      common name "observer" -> whoever watches decisions
      router.pem router.key          common name "router"   -> a zenoh router relaying for them
      mavlink.key                    32 random bytes as 64 hex digits -> guard host and vehicle/sim

Every file is written 0600. Keys are ECDSA P-256 (PKCS#8 PEM), which zenoh's TLS (rustls) accepts;
certificates last ten years. The common name is what zenoh's access control matches
(``cert_common_names``), so the identity is the role. Each certificate also names
``localhost``, ``127.0.0.1`` and ``::1`` (and any ``--san`` host) as subject alternative names,
because zenoh verifies the listener's name against the connected endpoint
(``verify_name_on_connect``) and either side may listen.

:meth:`KeyDir.load` checks every file is there and readable, and *refuses* a private key that
the group or others can read (as ssh does): a key that leaked on its own host is not a key. The
public ``*.pem`` files may have any mode.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from certificates.errors import ConfigError

__all__ = ["IDENTITIES", "MAVLINK_KEY", "KeyDir", "init_keys"]

#: The zenoh identities, each a certificate common name.
IDENTITIES: tuple[str, ...] = ("guard", "ai", "observer", "router")
_DEFAULT_SANS: tuple[str, ...] = ("localhost", "127.0.0.1", "::1")
_VALID_DAYS = 3650
MAVLINK_KEY = "mavlink.key"


def _files() -> list[str]:
    names = ["ca.pem", "ca.key"]
    for ident in IDENTITIES:
        names += [f"{ident}.pem", f"{ident}.key"]
    return [*names, MAVLINK_KEY]


def _write(path: Path, data: bytes) -> None:
    """Create ``path`` 0600 from the first byte (never world-readable, even briefly)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # O_CREAT's mode does not apply to an existing file (--force)
        os.write(fd, data)
    finally:
        os.close(fd)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):  # keep order, drop repeats
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def init_keys(directory: str | os.PathLike[str], *, force: bool = False, san: Sequence[str] = ()) -> list[Path]:
    """Write a CA, the four identities and ``mavlink.key`` into ``directory``; return the paths.

    Creates ``directory`` (0700) if needed. Refuses (:class:`ConfigError`) to overwrite any
    existing file unless ``force``. ``san`` adds host names or IP addresses to every certificate
    (the guard's address on a real network, e.g. ``10.0.0.2``).
    """
    d = Path(directory)
    for h in san:
        if not h or any(c.isspace() for c in h) or "/" in h:
            raise ConfigError(f"keys: bad --san {h!r}: give a host name or an IP address")
    paths = [d / n for n in _files()]
    if not force:
        existing = [p.name for p in paths if p.exists()]
        if existing:
            raise ConfigError(f"keys: {d} already holds {', '.join(existing)}; use --force to replace them")
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        d.chmod(0o700)
        now = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)  # tolerate a little clock skew
        until = now + dt.timedelta(days=_VALID_DAYS)
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "safesec CA")])
        ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
        ca_cert = (
            x509.CertificateBuilder()
            .subject_name(ca_name)
            .issuer_name(ca_name)
            .public_key(ca_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now)
            .not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
            .add_extension(ca_ski, critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write(d / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM))
        _write(d / "ca.key", _key_pem(ca_key))
        for ident in IDENTITIES:
            key = ec.generate_private_key(ec.SECP256R1())
            cert = (
                x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ident)]))
                .issuer_name(ca_name)
                .public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now)
                .not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(
                    x509.KeyUsage(True, False, False, False, False, False, False, False, False), critical=True
                )
                .add_extension(
                    x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                    critical=False,
                )
                .add_extension(_san([*_DEFAULT_SANS, *san]), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
                .sign(ca_key, hashes.SHA256())
            )
            _write(d / f"{ident}.pem", cert.public_bytes(serialization.Encoding.PEM))
            _write(d / f"{ident}.key", _key_pem(key))
        _write(d / MAVLINK_KEY, (secrets.token_bytes(32).hex() + "\n").encode())
    except OSError as err:
        raise ConfigError(f"keys: cannot write {d}: {err.strerror or err}") from err
    return paths


@dataclass(frozen=True)
class KeyDir:
    """A checked key directory: the paths zenoh and MAVLink signing need. Build with :meth:`load`."""

    path: Path

    @classmethod
    def load(cls, path: str | os.PathLike[str], identities: Sequence[str] = IDENTITIES) -> KeyDir:
        """Check ``path`` holds ``ca.pem``, ``mavlink.key`` and ``<id>.pem``/``<id>.key`` for each id.

        ``identities`` may be narrowed to what one host holds (the AI host: ``("ai",)``; then
        ``mavlink.key`` is not needed either unless ``"guard"`` is among them). Raises
        :class:`ConfigError` (one line) for a missing or unreadable file, or a private key
        readable by group or others (fix: ``chmod 600``).
        """
        d = Path(path)
        if not d.is_dir():
            raise ConfigError(f"--keys {d}: not a directory (create one with `safesec keys init {d}`)")
        for ident in identities:
            if ident not in IDENTITIES:
                raise ConfigError(f"--keys: unknown identity {ident!r} (one of {', '.join(IDENTITIES)})")
        needed = [("ca.pem", False)]
        for ident in identities:
            needed += [(f"{ident}.pem", False), (f"{ident}.key", True)]
        if "guard" in identities:
            needed.append((MAVLINK_KEY, True))
        for name, secret in needed:
            p = d / name
            try:
                st = p.stat()
                with p.open("rb") as fh:
                    fh.read(1)
            except OSError as err:
                raise ConfigError(f"--keys {d}: cannot read {name}: {err.strerror or err}") from err
            if not stat.S_ISREG(st.st_mode):
                raise ConfigError(f"--keys {d}: {name} is not a regular file")
            if secret and st.st_mode & 0o077:
                raise ConfigError(
                    f"--keys {d}: {name} is readable by others (mode {stat.S_IMODE(st.st_mode):o}); run chmod 600 {p}"
                )
        return cls(d)

    @property
    def ca(self) -> Path:
        return self.path / "ca.pem"

    def cert(self, identity: str) -> Path:
        return self.path / f"{identity}.pem"

    def key(self, identity: str) -> Path:
        return self.path / f"{identity}.key"

    @property
    def mavlink_key(self) -> Path:
        return self.path / MAVLINK_KEY
