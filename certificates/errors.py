"""The one exception tree of safesec.

It lives in the lowest layer (``certificates``) so that every package can raise from it without
import cycles; ``guard.errors`` re-exports it.

    SafesecError                 base: a user sees ``str(err)``, one line, never a traceback
    +-- CertificateError         a certificate file is malformed, or fails verification
    +-- ConfigError              a bad flag, config file or option value
    +-- LinkError                a MAVLink or zenoh link could not be opened or was lost
    +-- LogError                 an MCAP log cannot be written or read

Third-party exceptions are wrapped with ``raise SafesecError(...) from err``.
"""

from __future__ import annotations

__all__ = ["CertificateError", "ConfigError", "LinkError", "LogError", "SafesecError"]


class SafesecError(Exception):
    """Base of every error safesec raises on purpose. Its message is one line."""


class CertificateError(SafesecError):
    """A certificate is malformed (missing key, wrong shape, non-finite value, ...)."""


class ConfigError(SafesecError):
    """A configuration value (CLI flag, TOML key, option) is invalid."""


class LinkError(SafesecError):
    """A communication link (MAVLink, zenoh) failed."""


class LogError(SafesecError):
    """An MCAP log could not be written or read."""
