"""``safesec keys provision``: SETUP_SIGNING to a disarmed vehicle (the sim, over real UDP), then a
heartbeat signed with the key proves it took it; an armed vehicle is refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from support.simproc import Gcs, SimProcess

from guard.trust.keys import init_keys
from guard.vehicle.link import VehicleLink
from guard.vehicle.signing import load_signing_key

ROOT = Path(__file__).resolve().parents[3]


def _provision(keys: Path, sim: SimProcess, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim", "keys", "provision", str(keys), "--vehicle",
         f"udpin:127.0.0.1:{sim.companion}", "--timeout", "10", *extra],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip


def test_an_unsigned_sim_takes_its_key_and_then_signs(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    init_keys(keys)
    key = load_signing_key(keys / "mavlink.key")
    with SimProcess() as sim:  # no key: it accepts anything, as PX4 without one
        r = _provision(keys, sim)
        assert r.returncode == 0, r.stderr
        assert "signs with mavlink.key" in r.stdout
        stamp = keys / "mavlink.key.stamp"  # initial_timestamp came from here, above what it held
        assert stamp.exists() and f"stored in {stamp.name}" in r.stdout
        link = VehicleLink(f"udpin:127.0.0.1:{sim.companion}", signing_key=key)
        try:
            link.wait_heartbeat(10.0)  # only a validly signed heartbeat is let through
            assert link.rejected_counts().get("unsigned", 0) == 0
        finally:
            link.close()
        assert "signing key set (SETUP_SIGNING)" in sim.text()


def test_a_key_directory_for_another_vehicle_is_refused_before_any_link(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    init_keys(keys)
    with SimProcess() as sim:
        r = _provision(keys, sim, "--vehicle-id", "uav7")
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "uav7" in r.stderr
        assert "signing key set" not in sim.text()


def test_an_armed_vehicle_is_refused_and_keeps_no_key(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    init_keys(keys)
    with SimProcess() as sim:
        gcs = Gcs(sim.gcs, sim.address)
        try:
            assert gcs.command(400, 1) == 0  # armed by the operator
        finally:
            gcs.close()
        r = _provision(keys, sim)
        assert r.returncode == 2 and "armed" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "signing key set" not in sim.text()
