"""``safesec agent --keys DIR`` / ``--zenoh-config FILE`` as a real process against the guard's
:class:`AiLink` over mutual TLS on 127.0.0.1."""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from certificates.errors import ConfigError
from guard.ai.zenoh_link import AiLink
from guard.trust.keys import KeyDir, init_keys
from sim.agents import cli as agent_cli
from tests.support.wait import wait_for


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])



@pytest.fixture
def keydir(tmp_path: Path) -> Path:
    init_keys(tmp_path / "k")
    return tmp_path / "k"


def agent(*flags: str, vehicle: str = "uav1") -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "sim", "agent", "tracker", "--vehicle-id", vehicle, "--seconds", "60", *flags]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:
        p.terminate()
        p.wait(10)


def fly_three_steps(link: AiLink, proc: subprocess.Popen[str]) -> list[str | None]:
    assert wait_for(lambda: link.ready or proc.poll() is not None, 20.0), "agent never became ready"
    assert proc.poll() is None, proc.communicate()[0]
    sources = []
    for k in range(3):
        link.open_step(k)
        link.publish_state(k, 0.1 * k, [0.3, 0.0, -0.2, 0.0])
        p = link.wait_setpoint(k, time.monotonic() + 20)
        assert p.reason == "ok", p
        sources.append(p.source)
    return sources


def test_agent_with_keys_connects_as_ai(keydir: Path, procs: list[subprocess.Popen[str]]) -> None:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    link = AiLink.open("uav1", [ep], [], keys=KeyDir.load(keydir))
    try:
        procs.append(agent("--keys", str(keydir), "--zenoh-connect", ep))
        sources = fly_three_steps(link, procs[0])
        assert [ln.auth_identifier for ln in link._session.info.links()] == ["ai"]
        assert sources == ["ai"] * 3  # the signing identity (end to end)
    finally:
        link.close()


def test_agent_zenoh_config_file_is_merged(keydir: Path, tmp_path: Path, procs: list[subprocess.Popen[str]]) -> None:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    zid = "a1a1a1a1a1a1a1a1a1a1a1a1a1a1a1a1"
    conf = tmp_path / "ai.json5"
    conf.write_text(f'{{ id: "{zid}", connect: {{ endpoints: ["{ep}"] }} }}  // the endpoint comes from here\n')
    link = AiLink.open("uav1", [ep], [], keys=KeyDir.load(keydir))
    try:
        procs.append(agent("--keys", str(keydir), "--zenoh-config", str(conf)))
        assert fly_three_steps(link, procs[0]) == ["ai"] * 3
        assert [str(ln.zid) for ln in link._session.info.links()] == [zid]
    finally:
        link.close()


def test_agent_with_keys_cannot_reach_a_plain_guard(keydir: Path, procs: list[subprocess.Popen[str]]) -> None:
    port = free_tcp_port()
    link = AiLink.open("uav1", [f"tcp/127.0.0.1:{port}"], [])
    try:
        proc = agent("--keys", str(keydir), "--zenoh-connect", f"tcp/127.0.0.1:{port}")
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 2 and "tls/" in out and "Traceback" not in out
        assert list(link._session.info.links()) == []
    finally:
        link.close()


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    agent_cli.configure(parser)
    return parser.parse_args(["tracker", *argv])


def test_agent_refuses_a_bad_key_dir(keydir: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a directory"):
        agent_cli.run(_args("--keys", str(tmp_path / "none")))
    (keydir / "ai.key").chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        agent_cli.run(_args("--keys", str(keydir)))


def test_agent_picks_its_vehicle_of_a_fleet_directory(tmp_path: Path, procs: list[subprocess.Popen[str]]) -> None:
    d = tmp_path / "fleet"
    init_keys(d, vehicles=["uav1", "uav2"])
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    link = AiLink.open("uav2", [ep], [], keys=KeyDir.load(d, ("guard",), vehicle="uav2"))
    try:
        procs.append(agent("--keys", str(d), "--zenoh-connect", ep, vehicle="uav2"))
        assert fly_three_steps(link, procs[0]) == ["ai-uav2"] * 3
        assert [ln.auth_identifier for ln in link._session.info.links()] == ["ai-uav2"]
    finally:
        link.close()
    with pytest.raises(ConfigError, match="no identities for vehicle 'uav3'"):
        agent_cli.run(_args("--keys", str(d), "--vehicle-id", "uav3"))
    (d / "mavlink-uav1.key").chmod(0o644)  # not the AI's file, still refused: every key is checked
    with pytest.raises(ConfigError, match=r"mavlink-uav1\.key is readable by others"):
        agent_cli.run(_args("--keys", str(d), "--vehicle-id", "uav2"))
