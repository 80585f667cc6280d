"""Re-export of the exception tree (drawn in :mod:`certificates.errors`)."""

from certificates.errors import CertificateError, ConfigError, LinkError, LogError, SafesecError

__all__ = ["CertificateError", "ConfigError", "LinkError", "LogError", "SafesecError"]
