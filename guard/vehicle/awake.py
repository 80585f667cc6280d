"""Keep the CPUs awake while the guard flies in real time.

A timer wake-up is late when the CPU it lands on has gone idle. On a VM an idle vCPU halts (HLT:
the hypervisor deschedules it) and its next wake-up measured up to 2 ms late, up to 6 ms in a
flight; on bare metal a deep C-state costs its exit latency. Both are a late send, and a late send
is a step the timing bound does not cover. A busy CPU wakes on time (README, "Real time": four
CPU-bound processes beside a flight made it *better*). :class:`KeepAwake` gives the guard that
without the load, in two ways (``--keep-awake``):

``qos``
    The kernel's PM QoS request (``/dev/cpu_dma_latency``, 0 us, held open for the flight, as
    cyclictest does): no CPU enters an idle state with an exit latency above 0, i.e. only polling
    idle. This is the way on real hardware with a cpuidle driver; where there is none (this VM:
    ``/sys/devices/system/cpu/cpuidle/current_driver`` is ``none``) the idle loop is HLT whatever
    is requested, and this alone does nothing.
``spin``
    ``qos``, plus one spinner process per CPU of the guard's affinity, pinned, at ``SCHED_IDLE``
    (the lowest class there is: it runs only when nothing else on that CPU wants to, and any other
    thread preempts it at once), so the CPU never reaches its idle loop. It costs power, not time:
    the CPU is shown busy, but every other task, the guard's included, gets it as if it were idle.
    Not for a battery-limited companion computer whose idle states have a low exit latency.

A spinner dies with the guard: ``PR_SET_PDEATHSIG`` (SIGKILL) and, as a second line, a parent
check every few hundred thousand iterations. Run as ``python -I -S awake.py CPU PARENT``.
"""

from __future__ import annotations

import contextlib
import os
import struct
import subprocess
import sys
from pathlib import Path

__all__ = ["KEEP_AWAKE", "KeepAwake", "cpuidle_driver"]

#: The ``--keep-awake`` choices.
KEEP_AWAKE = ("off", "qos", "spin")

_QOS_DEVICE = "/dev/cpu_dma_latency"
_PR_SET_PDEATHSIG = 1


def cpuidle_driver() -> str | None:
    """The kernel's cpuidle driver (``none``: the idle loop is HLT or the architecture's default),
    or None where the kernel does not say."""
    try:
        return Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip() or None
    except OSError:
        return None


class KeepAwake:
    """Hold the PM QoS request and (``spin``) one SCHED_IDLE spinner per CPU until :meth:`close`.

    ``status`` is one line for the guard's log: what was granted and what was not (nothing here is
    fatal: the timing bound still judges every send; this only makes fewer of them late).
    """

    def __init__(self, mode: str, cpus: list[int] | None = None) -> None:
        if mode not in KEEP_AWAKE:
            raise ValueError(f"keep-awake mode must be one of {', '.join(KEEP_AWAKE)}, got {mode!r}")
        self.mode = mode
        self._qos: int | None = None
        self._spinners: list[subprocess.Popen[bytes]] = []
        notes: list[str] = []
        if mode == "off":
            self.status = "keep-awake off: an idle CPU may wake late"
            return
        try:
            fd = os.open(_QOS_DEVICE, os.O_WRONLY)
            try:
                os.write(fd, struct.pack("i", 0))
            except OSError:
                os.close(fd)
                raise
            self._qos = fd
            driver = cpuidle_driver()
            notes.append("PM QoS 0 us held" + (f" (cpuidle driver {driver}: no idle state to keep out of)"
                                               if driver == "none" else ""))
        except OSError as err:
            notes.append(f"PM QoS not granted ({_QOS_DEVICE}: {err.strerror or err})")
        if mode == "spin":
            getaff = getattr(os, "sched_getaffinity", None)
            use = cpus if cpus is not None else (sorted(getaff(0)) if getaff is not None else [])
            for cpu in use:
                try:
                    self._spinners.append(subprocess.Popen(
                        [sys.executable, "-I", "-S", "-B", str(Path(__file__).resolve()), str(cpu), str(os.getpid())],
                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                        close_fds=True))
                except OSError as err:
                    notes.append(f"spinner on CPU {cpu} not started ({err.strerror or err})")
            if self._spinners:
                notes.append(f"{len(self._spinners)} SCHED_IDLE spinner(s), one per CPU "
                             f"{','.join(str(c) for c in use)}")
        self.status = "keep-awake " + mode + ": " + "; ".join(notes)

    @property
    def spinners(self) -> int:
        """How many spinner processes are running."""
        return sum(1 for p in self._spinners if p.poll() is None)

    def close(self) -> None:
        """Release the PM QoS request and stop the spinners (idempotent)."""
        for p in self._spinners:
            with contextlib.suppress(OSError):
                p.kill()
        for p in self._spinners:
            with contextlib.suppress(OSError, subprocess.TimeoutExpired):
                p.wait(timeout=2.0)
        self._spinners = []
        if self._qos is not None:
            with contextlib.suppress(OSError):
                os.close(self._qos)  # closing the device ends the request
            self._qos = None

    def __enter__(self) -> KeepAwake:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _spin(cpu: int, parent: int) -> int:
    """The spinner: pinned to ``cpu``, SCHED_IDLE, a busy loop until the parent is gone."""
    with contextlib.suppress(Exception):  # best effort: without it the getppid check below ends us
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:
        return 0
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        with contextlib.suppress(OSError):
            os.nice(19)  # the lowest a spinner may be without SCHED_IDLE
    while os.getppid() == parent:
        for _ in range(200_000):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(_spin(int(sys.argv[1]), int(sys.argv[2])))
