"""A vehicle whose signing clock is a day behind the guard's (PX4 after a power cycle without GPS
time: its timestamp restarts at what SETUP_SIGNING stored) is still pinned: its first signed
HEARTBEATs are too old, the guard answers with one signed HEARTBEAT, the vehicle takes that
timestamp (as the MAVLink C library does) and its next HEARTBEAT pins it. After a guard restart the
stored timestamp refuses the vehicle's older stream until it has caught up again. Real UDP, the sim
with --signing-clock-offset."""

from __future__ import annotations

from pathlib import Path

from support.simproc import SimProcess

from guard.trust.keys import init_keys
from guard.vehicle.link import VehicleLink
from guard.vehicle.signing import NEW_STREAM_TOO_OLD, REPLAYED, TimestampStore, load_signing_key


def test_a_vehicle_a_day_behind_is_pinned_and_again_after_a_guard_restart(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    init_keys(keys)
    key = load_signing_key(keys / "mavlink.key")
    store = TimestampStore.beside(keys / "mavlink.key")
    with SimProcess("--keys", str(keys), "--signing-clock-offset", "-86400") as sim:
        url = f"udpin:127.0.0.1:{sim.companion}"
        link = VehicleLink(url, signing_key=key, signing_store=store)
        try:
            st = link.wait_heartbeat(10.0)
            counts = link.rejected_counts()
            assert counts.get(NEW_STREAM_TOO_OLD, 0) >= 1, counts  # its own clock: a day behind
            assert link.wakes >= 1 and st is not None
            assert link.pinned is not None
            events = " ".join(text for _, text in link.pop_events())
            assert "takes ours" in events and "pinned the vehicle" in events
        finally:
            link.close()
        stored = store.load()
        assert stored > 0
        again = VehicleLink(url, signing_key=key, signing_store=store)  # the guard restarts
        try:
            again.wait_heartbeat(10.0)
            counts = again.rejected_counts()
            # the vehicle's stream is below what the first session stored: refused, then caught up
            assert counts.get(REPLAYED, 0) + counts.get(NEW_STREAM_TOO_OLD, 0) >= 1, counts
            assert again.wakes >= 1
        finally:
            again.close()
        assert store.load() >= stored
