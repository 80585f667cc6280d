"""Certificates: the file format, numpy-only verification, and (extra ``synth``) SDP synthesis.

    from certificates import load_certificate, verify
    cert = load_certificate("quadrotor_2d")
    report = verify(cert)          # every condition of DESIGN.md with its margin
    report = require_verified(cert)  # the same, raising CertificateError listing failing checks
"""

from certificates.errors import CertificateError, ConfigError, LinkError, LogError, SafesecError
from certificates.format import (
    FORMAT,
    Box,
    Certificate,
    certificate_to_dict,
    load_certificate,
    parse_certificate,
    save_certificate,
    shipped_certificates,
    with_changes,
)
from certificates.verify import CertificateNotVerified, Check, VerificationReport, require_verified, verify

__all__ = [
    "FORMAT",
    "Box",
    "Certificate",
    "CertificateError",
    "CertificateNotVerified",
    "Check",
    "ConfigError",
    "LinkError",
    "LogError",
    "SafesecError",
    "VerificationReport",
    "certificate_to_dict",
    "load_certificate",
    "parse_certificate",
    "require_verified",
    "save_certificate",
    "shipped_certificates",
    "verify",
    "with_changes",
]
