"""Shared pytest fixtures and options (keep minimal; append, do not rewrite)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from support.stack import Stack


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-slow", action="store_true", default=False, help="run @slow tests")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: long soak / fuzz runs, skipped unless --run-slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--run-slow"):
        return
    skip = pytest.mark.skip(reason="slow: use --run-slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def free_udp_port() -> Callable[[], int]:
    """A function returning a currently free UDP port on 127.0.0.1 (call it once per port)."""
    return _free_udp_port


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Stack]:
    """The programs of one flight as real processes on free ports (tests/support/stack.py); all ended after."""
    s = Stack(tmp_path)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="session")
def guarded_demo_30s(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    """One guarded ``safesec demo --lockstep --seconds 30 --intruder`` from a secret start (seed 1), flown
    once for the tests that judge it (tests/program/test_demo.py, test_intruder.py): its directory (g.mcap,
    t.mcap, summary.json, the intruder's t.mcap.intruder.json), its summary and its stdout."""
    tmp = tmp_path_factory.mktemp("guarded_demo_30s")
    out = tmp / "summary.json"
    r = subprocess.run(
        [sys.executable, "-m", "sim", "demo", "--lockstep", "--seconds", "30", "--quiet", "--seed", "1", "--intruder",
         "--log", str(tmp / "g.mcap"), "--truth", str(tmp / "t.mcap"), "--json", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    return tmp, json.loads(out.read_text()), r.stdout
