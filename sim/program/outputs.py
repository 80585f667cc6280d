"""Output files named on the command line, checked before the work that fills them."""

from __future__ import annotations

import os

from certificates.errors import ConfigError

__all__ = ["check_output"]


def check_output(path: str | None, flag: str) -> None:
    """Refuse an output file that could not be written, before the work that fills it is done:
    its folder must exist and be writable, and the path must not be a folder."""
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise ConfigError(f"{flag} {path}: is a folder, not a file")
    if not os.path.isdir(folder):
        raise ConfigError(f"{flag} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise ConfigError(f"{flag} {path}: not writable")
