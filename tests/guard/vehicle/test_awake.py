"""Keeping the CPUs awake in real time: the PM QoS request and the SCHED_IDLE spinners."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from certificates.errors import ConfigError
from guard.run.config import load_config
from guard.vehicle.awake import KEEP_AWAKE, KeepAwake
from tests.support.wait import wait_for


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_unknown_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="keep-awake mode"):
        KeepAwake("always")
    with pytest.raises(ConfigError, match="keep-awake must be one of"):
        load_config({"keep_awake": "always", "insecure": True})
    assert load_config({"insecure": True}).keep_awake == "qos"
    assert set(KEEP_AWAKE) == {"off", "qos", "spin"}


def test_off_starts_nothing() -> None:
    ka = KeepAwake("off")
    assert ka.spinners == 0
    assert "off" in ka.status
    ka.close()


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling classes")
def test_spin_runs_one_idle_class_spinner_per_cpu_and_stops_them() -> None:
    cpus = sorted(os.sched_getaffinity(0))[:2]
    with KeepAwake("spin", cpus) as ka:
        pids = [p.pid for p in ka._spinners]
        assert len(pids) == len(cpus)
        assert wait_for(lambda: all(os.sched_getscheduler(p) == os.SCHED_IDLE for p in pids))
        assert [os.sched_getaffinity(p) for p in pids] == [{c} for c in cpus]
        assert ka.spinners == len(cpus)
        assert "SCHED_IDLE spinner" in ka.status
    assert ka.spinners == 0
    # killed: a SCHED_IDLE process on a CPU kept busy by others may take a while to be scheduled and die
    assert wait_for(lambda: not any(_alive(p) for p in pids), 20)
    ka.close()  # idempotent


def test_a_spinner_dies_with_its_guard() -> None:
    """The guard killed (no close): its spinners must not outlive it and burn the CPU."""
    code = (
        "import sys, os; from guard.vehicle.awake import KeepAwake; "
        "ka = KeepAwake('spin', [sorted(os.sched_getaffinity(0))[0]]); "
        "print(ka._spinners[0].pid, flush=True); sys.stdin.read()"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))  # fmt: skip
    assert parent.stdout is not None
    pid = int(parent.stdout.readline())
    assert wait_for(lambda: _alive(pid))
    parent.kill()
    parent.wait()
    assert wait_for(lambda: not _alive(pid)), "spinner outlived its guard"


def test_qos_request_is_held_or_named() -> None:
    """The PM QoS request is held where the device may be opened, and named as not granted otherwise."""
    with KeepAwake("qos") as ka:
        assert ka.spinners == 0
        if os.access("/dev/cpu_dma_latency", os.W_OK):
            assert "PM QoS 0 us held" in ka.status
            assert ka._qos is not None
        else:
            assert "PM QoS not granted" in ka.status
