"""Output files named on the command line: checked before the work that fills them, and the
plotting library their ``--plot`` needs."""

from __future__ import annotations

import os
from types import ModuleType

from certificates.errors import ConfigError

__all__ = ["check_output", "pyplot"]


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


def pyplot() -> ModuleType:
    """matplotlib's pyplot on the file-only Agg backend, or a one-line error naming the extra."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ConfigError("--plot needs matplotlib: pip install 'safesec[plot]'") from err
    return plt
