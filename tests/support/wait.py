"""Polling a condition in tests: the one helper the process and link tests share."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["wait_for"]


def wait_for(cond: Callable[[], bool], timeout: float = 10.0, period: float = 0.01) -> bool:
    """True as soon as ``cond()`` holds, polled every ``period`` s; its last value after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(period)
    return cond()
