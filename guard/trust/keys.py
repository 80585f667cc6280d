"""Deployment keys: a private CA, X.509 identities bound to a vehicle, the MAVLink keys (written by
``safesec keys init DIR``, :mod:`guard.run.keys_cmd`).

A fleet (``safesec keys init DIR --vehicles uav1,uav2``)::

    DIR/ (0700)
      ca.pem  ca.key                       the CA (keep ca.key off-line)
      guard-<id>.pem guard-<id>.key        common name "guard-<id>"    -> that vehicle's guard host
      ai-<id>.pem ai-<id>.key              common name "ai-<id>"       -> that vehicle's AI host
      observer-<id>.pem observer-<id>.key  common name "observer-<id>" -> watches that vehicle only
      mavlink-<id>.key                     32 random bytes (64 hex)    -> that guard and that vehicle
      observer.pem observer.key            common name "observer"      -> watches the whole fleet
      router.pem router.key                common name "router"        -> a zenoh router of the fleet
      fleet.json                           the vehicles and their ROS domains (public; every host)

Without ``--vehicles`` the directory keeps the single-vehicle names (``guard.pem``, ``ai.pem``,
``observer.pem``, ``router.pem``, ``mavlink.key``, common names the roles), bound to vehicle
``uav1``.

Why the vehicle is in the common name: zenoh's access control (``cert_common_names``) matches
subjects by common name only, so a name per vehicle is what lets the guard's, the AI's and the
router's ACL tell ``ai-uav1`` from ``ai-uav2`` on every hop. The binding is also written as a URI
subject alternative name ``urn:safesec:vehicle:<id>`` (and ``urn:safesec:ros-domain:<d>`` for a ROS
domain), which this module reads back: a vehicle id may itself contain ``-``, so the name is not
parsed. Each endpoint certificate carries, in a private extension signed by the CA, the X25519 and
Ed25519 public keys of its end-to-end layer (:mod:`guard.trust.e2e`); both private keys are
derived from the identity's own private key (HKDF-SHA256), so there is no extra secret file.

Every file is written 0600. Keys are ECDSA P-256 (PKCS#8 PEM), which zenoh's TLS (rustls)
accepts; certificates last ten years and also name ``localhost``, ``127.0.0.1`` and ``::1`` (and
any ``--san`` host), because zenoh verifies the listener's name (``verify_name_on_connect``).

:meth:`KeyDir.load` first checks *every* ``*.key`` file of the directory (as ssh does: a private
key the group or others can read is refused, whichever identity this host uses), then that the
identity files of this host are there, and that the directory holds the vehicle asked for
(``--vehicle-id``): a mismatch is a one-line refusal.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
import secrets
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519, x25519
from cryptography.hazmat.primitives.kdf.hkdf import HKDF
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from certificates.errors import ConfigError

__all__ = [
    "E2E_OID",
    "IDENTITIES",
    "LEGACY_VEHICLE",
    "MANIFEST",
    "MAVLINK_KEY",
    "VEHICLE_ROLES",
    "E2EPublic",
    "KeyDir",
    "check_key_modes",
    "e2e_private",
    "init_keys",
    "parse_vehicles",
]

#: The zenoh roles; in a fleet directory guard, ai and observer also exist once per vehicle.
IDENTITIES: tuple[str, ...] = ("guard", "ai", "observer", "router")
#: The roles with one identity per vehicle (``observer`` also has a fleet-wide one).
VEHICLE_ROLES: tuple[str, ...] = ("guard", "ai", "observer")
#: The vehicle a directory without ``--vehicles`` is bound to.
LEGACY_VEHICLE = "uav1"
_DEFAULT_SANS: tuple[str, ...] = ("localhost", "127.0.0.1", "::1")
_VALID_DAYS = 3650
MAVLINK_KEY = "mavlink.key"
MANIFEST = "fleet.json"
_VEHICLE_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_VEHICLE_URI = "urn:safesec:vehicle:"
_DOMAIN_URI = "urn:safesec:ros-domain:"
#: The private extension holding an identity's end-to-end public keys (X25519 || Ed25519, 64 bytes),
#: an OID under 2.25 (a UUID, self-assigned as ITU-T X.667 allows).
E2E_OID = x509.ObjectIdentifier("2.25.216934474717036934512460012591787563810")
_E2E_SALT = b"safesec e2e keys v1"


def parse_vehicles(text: str) -> list[str]:
    """``uav1,uav2`` -> ["uav1", "uav2"]: each 1-64 of [A-Za-z0-9_-], no repeats (ConfigError)."""
    ids = [v.strip() for v in text.split(",")]
    for v in ids:
        if not _VEHICLE_ID.match(v):
            raise ConfigError(f"keys: bad vehicle id {v!r} in --vehicles (1-64 of [A-Za-z0-9_-], comma-separated)")
    if len(set(ids)) != len(ids):
        raise ConfigError(f"keys: --vehicles {text!r} names a vehicle twice")
    return ids


def _seeds(key: ec.EllipticCurvePrivateKey) -> bytes:
    d = key.private_numbers().private_value.to_bytes(32, "big")
    return HKDF(hashes.SHA256(), 64, salt=_E2E_SALT, info=b"x25519|ed25519").derive(d)


def e2e_private(key: ec.EllipticCurvePrivateKey) -> tuple[x25519.X25519PrivateKey, ed25519.Ed25519PrivateKey]:
    """The end-to-end private keys of an identity, derived from its ECDSA key (deterministic)."""
    okm = _seeds(key)
    return x25519.X25519PrivateKey.from_private_bytes(okm[:32]), ed25519.Ed25519PrivateKey.from_private_bytes(okm[32:])


def _e2e_public_bytes(key: ec.EllipticCurvePrivateKey) -> bytes:
    xk, ek = e2e_private(key)
    raw = serialization.Encoding.Raw, serialization.PublicFormat.Raw
    return xk.public_key().public_bytes(*raw) + ek.public_key().public_bytes(*raw)


def _files(vehicles: Sequence[str] | None) -> list[str]:
    names = ["ca.pem", "ca.key"]
    if vehicles is None:
        for ident in IDENTITIES:
            names += [f"{ident}.pem", f"{ident}.key"]
        return [*names, MAVLINK_KEY]
    for ident in ("observer", "router"):
        names += [f"{ident}.pem", f"{ident}.key"]
    for v in vehicles:
        for role in VEHICLE_ROLES:
            names += [f"{role}-{v}.pem", f"{role}-{v}.key"]
        names.append(f"mavlink-{v}.key")
    return [*names, MANIFEST]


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


def _san(hosts: Sequence[str], uris: Sequence[str] = ()) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):  # keep order, drop repeats
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    names += [x509.UniformResourceIdentifier(u) for u in uris]
    return x509.SubjectAlternativeName(names)


def init_keys(
    directory: str | os.PathLike[str],
    *,
    force: bool = False,
    san: Sequence[str] = (),
    vehicles: Sequence[str] | None = None,
    ros_domains: Mapping[str, int] | None = None,
) -> list[Path]:
    """Write a CA, the identities, the MAVLink key(s) and ``fleet.json`` into ``directory``.

    ``vehicles``: one guard, AI, observer identity and MAVLink key per vehicle id (plus the
    fleet-wide observer and router); None: the single-vehicle names, bound to ``uav1``.
    ``ros_domains``: vehicle id -> the ROS domain its ROS 2 AI is bound to (in its certificates).
    Creates ``directory`` (0700) if needed. Refuses (:class:`ConfigError`) to overwrite any
    existing file unless ``force``. ``san`` adds host names or IP addresses to every certificate.
    """
    d = Path(directory)
    for h in san:
        if not h or any(c.isspace() for c in h) or "/" in h:
            raise ConfigError(f"keys: bad --san {h!r}: give a host name or an IP address")
    if vehicles is not None:
        vehicles = parse_vehicles(",".join(vehicles))
    fleet = list(vehicles) if vehicles is not None else [LEGACY_VEHICLE]
    domains = dict(ros_domains or {})
    if domains and vehicles is None:
        raise ConfigError("keys: --ros-domains needs --vehicles")
    for v, dom in domains.items():
        if v not in fleet:
            raise ConfigError(f"keys: --ros-domains names {v!r}, which is not among the vehicles {', '.join(fleet)}")
        if isinstance(dom, bool) or not isinstance(dom, int) or not 0 <= dom <= 232:
            raise ConfigError(f"keys: ROS domain of {v} must be 0-232, got {dom!r}")
    if len(set(domains.values())) != len(domains):
        raise ConfigError("keys: two vehicles share a ROS domain (their topics would be one and the same)")
    paths = [d / n for n in _files(vehicles)]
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

        def identity(cn: str, vehicle: str | None) -> None:
            key = ec.generate_private_key(ec.SECP256R1())
            uris = [] if vehicle is None else [_VEHICLE_URI + vehicle]
            if vehicle is not None and vehicle in domains:
                uris.append(f"{_DOMAIN_URI}{domains[vehicle]}")
            cert = (
                x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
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
                .add_extension(_san([*_DEFAULT_SANS, *san], uris), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
                .add_extension(
                    x509.UnrecognizedExtension(E2E_OID, b"\x04\x40" + _e2e_public_bytes(key)), critical=False
                )
                .sign(ca_key, hashes.SHA256())
            )
            _write(d / f"{cn}.pem", cert.public_bytes(serialization.Encoding.PEM))
            _write(d / f"{cn}.key", _key_pem(key))

        if vehicles is None:
            for ident in IDENTITIES:
                identity(ident, None if ident == "router" else LEGACY_VEHICLE)
            _write(d / MAVLINK_KEY, (secrets.token_bytes(32).hex() + "\n").encode())
        else:
            identity("observer", None)
            identity("router", None)
            for v in vehicles:
                for role in VEHICLE_ROLES:
                    identity(f"{role}-{v}", v)
                _write(d / f"mavlink-{v}.key", (secrets.token_bytes(32).hex() + "\n").encode())
        if vehicles is not None:  # a directory without it is the single layout of uav1
            manifest = {"layout": "fleet", "vehicles": {v: {"ros_domain": domains.get(v)} for v in fleet}}
            _write(d / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())
    except OSError as err:
        raise ConfigError(f"keys: cannot write {d}: {err.strerror or err}") from err
    return paths


def check_key_modes(path: str | os.PathLike[str]) -> None:
    """Refuse (ConfigError, one line) if any ``*.key`` file in ``path`` is not a regular file or is
    readable by group or others. Every command with ``--keys`` calls this before anything else."""
    d = Path(path)
    try:
        entries = sorted(d.iterdir())
    except OSError as err:
        raise ConfigError(f"--keys {d}: cannot list it: {err.strerror or err}") from err
    for p in entries:
        if not p.name.endswith(".key"):
            continue
        try:
            st = p.lstat()
        except OSError as err:
            raise ConfigError(f"--keys {d}: cannot read {p.name}: {err.strerror or err}") from err
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"--keys {d}: {p.name} is not a regular file")
        if st.st_mode & 0o077:
            raise ConfigError(
                f"--keys {d}: {p.name} is readable by others (mode {stat.S_IMODE(st.st_mode):o}); run chmod 600 {p}"
            )


def _uris(cert: x509.Certificate) -> list[str]:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [str(u) for u in san.get_values_for_type(x509.UniformResourceIdentifier)]


@dataclass(frozen=True)
class E2EPublic:
    """An identity's checked certificate: its common name and end-to-end public keys."""

    cn: str
    x25519: x25519.X25519PublicKey
    ed25519: ed25519.Ed25519PublicKey


@dataclass(frozen=True)
class KeyDir:
    """A checked key directory for one host (:meth:`load`): the files of its identities.

    ``vehicle``: the vehicle this host acts for (None: fleet-wide roles only); ``fleet``: whether
    the directory has one identity per vehicle; ``vehicles``: vehicle id -> bound ROS domain.
    """

    path: Path
    vehicle: str | None = None
    fleet: bool = False
    vehicles: Mapping[str, int | None] = field(default_factory=lambda: {LEGACY_VEHICLE: None})

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        identities: Sequence[str] = IDENTITIES,
        *,
        vehicle: str | None = None,
        mavlink: bool = False,
    ) -> KeyDir:
        """Check ``path`` for a host holding ``identities`` (roles) for ``vehicle``.

        Every ``*.key`` file's mode first (:func:`check_key_modes`), then that ``vehicle`` is one
        of the directory's (``--vehicle-id``; a single-vehicle directory is ``uav1``'s), then that
        ``ca.pem`` and each identity's ``.pem``/``.key`` are there and readable (and the MAVLink
        key with ``guard``), and that each certificate names ``vehicle``. ``observer`` without a
        vehicle is the fleet-wide observer. ``mavlink``: the vehicle's MAVLink key is needed (a sim:
        ``identities=()``). Raises :class:`ConfigError` (one line).
        """
        d = Path(path)
        if not d.is_dir():
            raise ConfigError(f"--keys {d}: not a directory (create one with `safesec keys init {d}`)")
        check_key_modes(d)
        for ident in identities:
            if ident not in IDENTITIES:
                raise ConfigError(f"--keys: unknown identity {ident!r} (one of {', '.join(IDENTITIES)})")
        fleet, vehicles = _manifest(d)
        needs_vehicle = mavlink or any(i in ("guard", "ai") for i in identities)
        if vehicle is None and needs_vehicle:
            if len(vehicles) != 1:
                raise ConfigError(f"--keys {d}: holds vehicles {', '.join(vehicles)}; give --vehicle-id")
            vehicle = next(iter(vehicles))
        if vehicle is not None and vehicle not in vehicles:
            raise ConfigError(
                f"--keys {d}: no identities for vehicle {vehicle!r} (it holds {', '.join(vehicles)}); "
                "--vehicle-id must match"
            )
        kd = cls(d, vehicle, fleet, vehicles)
        needed = [("ca.pem", False)] if identities else []
        for ident in identities:
            needed += [(kd.stem(ident) + ".pem", False), (kd.stem(ident) + ".key", True)]
        if mavlink or "guard" in identities:
            needed.append((kd.mavlink_key.name, True))
        for name, _secret in needed:
            p = d / name
            try:
                st = p.stat()
                with p.open("rb") as fh:
                    fh.read(1)
            except OSError as err:
                raise ConfigError(f"--keys {d}: cannot read {name}: {err.strerror or err}") from err
            if not stat.S_ISREG(st.st_mode):
                raise ConfigError(f"--keys {d}: {name} is not a regular file")
        for ident in identities:
            bound = kd.bound_vehicle(ident)
            if bound is not None and vehicle is not None and bound != vehicle:
                raise ConfigError(f"--keys {d}: {kd.stem(ident)}.pem is bound to vehicle {bound}, not {vehicle}")
        return kd

    # ------------------------------------------------------------------ names and files

    def cn(self, role: str, vehicle: str | None = None) -> str:
        """The common name of ``role`` for ``vehicle`` (default: this host's; ``observer`` without
        one is the fleet's): ``ai-uav2`` in a fleet directory, the role itself otherwise."""
        v = self.vehicle if vehicle is None else vehicle
        if not self.fleet or role == "router" or (role == "observer" and v is None):
            return role
        if v is None:
            raise ConfigError(f"--keys {self.path}: identity {role!r} needs a vehicle (--vehicle-id)")
        return f"{role}-{v}"

    def stem(self, role: str, vehicle: str | None = None) -> str:
        return self.cn(role, vehicle)

    def names(self, role: str, vehicle: str | None) -> tuple[str, ...]:
        """Every common name that plays ``role`` for ``vehicle`` (an ACL subject)."""
        if role == "observer" and self.fleet:
            return (self.cn("observer", vehicle), "observer")
        return (self.cn(role, vehicle),)

    @property
    def ca(self) -> Path:
        return self.path / "ca.pem"

    def cert(self, identity: str, vehicle: str | None = None) -> Path:
        return self.path / f"{self.stem(identity, vehicle)}.pem"

    def key(self, identity: str, vehicle: str | None = None) -> Path:
        return self.path / f"{self.stem(identity, vehicle)}.key"

    @property
    def mavlink_key(self) -> Path:
        if self.fleet and self.vehicle is not None:
            return self.path / f"mavlink-{self.vehicle}.key"
        return self.path / MAVLINK_KEY

    @property
    def ros_domain(self) -> int | None:
        """The ROS domain this host's vehicle is bound to (None: not bound)."""
        return None if self.vehicle is None else self.vehicles.get(self.vehicle)

    def bound_vehicle(self, identity: str) -> str | None:
        """The vehicle ``identity``'s certificate names (URI SAN), None if none or unreadable."""
        try:
            cert = x509.load_pem_x509_certificate(self.cert(identity).read_bytes())
        except (OSError, ValueError):
            return None
        for u in _uris(cert):
            if u.startswith(_VEHICLE_URI):
                return u[len(_VEHICLE_URI) :]
        return None

    # ------------------------------------------------------------------ end-to-end keys

    def e2e_public(self, identity: str, vehicle: str | None = None) -> E2EPublic:
        """``identity``'s certificate, checked against ``ca.pem`` (signature, common name, vehicle),
        and its end-to-end public keys. ConfigError (one line) if it is missing or does not check."""
        p = self.cert(identity, vehicle)
        want = self.cn(identity, vehicle)
        try:
            cert = x509.load_pem_x509_certificate(p.read_bytes())
            ca = x509.load_pem_x509_certificate(self.ca.read_bytes())
        except (OSError, ValueError) as err:
            raise ConfigError(f"--keys {self.path}: cannot read {p.name} (end to end needs it): {err}") from err
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature) as err:
            raise ConfigError(f"--keys {self.path}: {p.name} is not signed by ca.pem") from err
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        if not cn or cn[0].value != want:
            raise ConfigError(f"--keys {self.path}: {p.name} is not identity {want!r}")
        v = self.vehicle if vehicle is None else vehicle
        if v is not None and identity != "router":
            uris = _uris(cert)
            if any(u.startswith(_VEHICLE_URI) for u in uris) and _VEHICLE_URI + v not in uris:
                raise ConfigError(f"--keys {self.path}: {p.name} is not bound to vehicle {v}")
        try:
            raw = cert.extensions.get_extension_for_oid(E2E_OID).value
        except x509.ExtensionNotFound as err:
            raise ConfigError(
                f"--keys {self.path}: {p.name} has no end-to-end keys (made by an older safesec: "
                "run `safesec keys init` again)"
            ) from err
        data = raw.value if isinstance(raw, x509.UnrecognizedExtension) else b""
        if len(data) != 66 or data[:2] != b"\x04\x40":
            raise ConfigError(f"--keys {self.path}: {p.name}: malformed end-to-end key extension")
        return E2EPublic(
            want,
            x25519.X25519PublicKey.from_public_bytes(data[2:34]),
            ed25519.Ed25519PublicKey.from_public_bytes(data[34:66]),
        )

    def e2e_own(self, identity: str) -> tuple[x25519.X25519PrivateKey, ed25519.Ed25519PrivateKey]:
        """This host's end-to-end private keys for ``identity`` (derived from its .key)."""
        try:
            key = serialization.load_pem_private_key(self.key(identity).read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as err:
            raise ConfigError(f"--keys {self.path}: cannot load {self.key(identity).name}: {err}") from err
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ConfigError(f"--keys {self.path}: {self.key(identity).name} is not an EC key")
        return e2e_private(key)


def _manifest(d: Path) -> tuple[bool, dict[str, int | None]]:
    """(fleet layout, vehicle id -> bound ROS domain) from ``fleet.json``; a directory without one
    (an older safesec) is the single layout of ``uav1``."""
    p = d / MANIFEST
    if not p.exists():
        return False, {LEGACY_VEHICLE: None}
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
        fleet = obj["layout"] == "fleet"
        vehicles: dict[str, int | None] = {}
        for v, info in obj["vehicles"].items():
            dom = info.get("ros_domain")
            if not _VEHICLE_ID.match(v) or not (dom is None or (isinstance(dom, int) and not isinstance(dom, bool))):
                raise ValueError(v)
            vehicles[v] = dom
        if not vehicles:
            raise ValueError("no vehicles")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise ConfigError(f"--keys {d}: {MANIFEST} is malformed ({err})") from err
    return fleet, vehicles
