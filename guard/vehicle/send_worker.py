"""The send worker: a process that does nothing but send pre-built packets at their instants.

Run by :class:`guard.vehicle.sender.ProcessSender` as
``python -I -S send_worker.py FD KIND JOBS REPLIES PRIORITY CPU CLAIMS [SPIN]`` (KIND ``udp``: FD is a
UDP socket, else a serial line; PRIORITY 0: no SCHED_FIFO requested; CPU -1: not pinned; CLAIMS: a
directory shared with the other workers, ``-``: none; SPIN: seconds spun before each instant, default
:data:`SPIN_S`), standard library only, no site-packages.

Why a process and not a thread: a thread of the guard, however high its priority, must take the
interpreter lock back from the guard's other threads when it wakes; under load that measured up to
4.2 ms (README, "Real time"). This process has an interpreter of its own, so the only wait left at
the instant is the kernel's.

Why several: a SCHED_FIFO process pinned to one CPU of this 2-vCPU machine is still stalled now and
then, 4-5 ms (up to 52 ms seen) with nothing of ours running, and mostly one CPU at a time. So one
worker is pinned to each CPU, each is given every job, and at the instant each tries to claim the
job (``mkdir CLAIMS/ID``: atomic, exactly one succeeds); the one that claims it sends it, the
others report a skip. The first worker awake sends; none sends twice.

Protocol (pipes, every message well below PIPE_BUF, so each write is atomic):

    jobs     <dI4sHH  at (CLOCK_MONOTONIC s), job id, IPv4 address, port, length; then the packet.
                      KIND udp: sendto(address, port) on FD; else write the packet to FD.
    replies  <Idi     job id, sent (CLOCK_MONOTONIC s, after the send returned), errno (0: sent whole;
                      -1: partial write; SKIPPED: claimed by another worker). First reply: id READY,
                      sent 0, errno of SCHED_FIFO (0: granted, -1: not requested or not available).

End of the jobs pipe (the guard closed it, or died) ends the worker: it never sends on its own.
It ignores SIGINT and SIGTERM: a Ctrl-C or a stop of the whole process group reaches the guard,
which sends its last setpoints through the worker and then closes the pipe.
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import socket
import struct
import sys
import time

JOB = struct.Struct("<dI4sHH")
REPLY = struct.Struct("<Idi")
READY = 0xFFFFFFFF
SKIPPED = -2
#: The last this many seconds before the instant are spun (the guard passes ``--send-spin-ms``). A
#: SCHED_FIFO process on a *busy* vCPU wakes within 0.2 ms of its sleep's end; on an *idle* one the
#: vCPU has halted (HLT: the hypervisor deschedules it) and its timer wake-up measured up to 2 ms
#: late (p99 1.7 ms, 1 ms sleeps at FIFO on this 2-vCPU VM, nothing else running): the spin must
#: start before the wake-up can be late, and it keeps the vCPU from halting until the instant.
SPIN_S = 0.001


def _read_exact(fd: int, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        try:
            part = os.read(fd, n - len(buf))
        except InterruptedError:
            continue
        if not part:
            return None
        buf += part
    return buf


def _fifo(priority: int) -> int:
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None or not hasattr(os, "SCHED_FIFO"):
        return -1
    try:
        setter(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        return err.errno or -1
    return 0


def _claim(claims: str | None, job_id: int) -> bool:
    """True if this worker is the one to send job ``job_id`` (always, without a claims directory)."""
    if claims is None:
        return True
    try:
        os.mkdir(f"{claims}/{job_id}")
    except OSError:  # claimed by another worker (or no directory: then nobody sends, the guard sees it)
        return False
    return True


def serve(
    fd: int, udp: bool, jobs: int, replies: int, priority: int, cpu: int, claims: str | None, spin: float = SPIN_S
) -> int:
    """The worker's loop (returns when the jobs pipe ends)."""
    gc.disable()  # the loop makes no cycles: no collection can hold it at an instant
    sock = socket.socket(fileno=fd) if udp else None
    if cpu >= 0 and hasattr(os, "sched_setaffinity"):
        with contextlib.suppress(OSError):  # unpinned, it is still a worker
            os.sched_setaffinity(0, {cpu})
    os.write(replies, REPLY.pack(READY, 0.0, _fifo(priority) if priority > 0 else -1))
    clock, sleep = time.monotonic, time.sleep
    while True:
        head = _read_exact(jobs, JOB.size)
        if head is None:
            return 0
        at, job_id, addr, port, length = JOB.unpack(head)
        packet = _read_exact(jobs, length)
        if packet is None:
            return 0
        left = at - clock()
        if left > spin:
            sleep(left - spin)
        while clock() < at:
            pass
        if not _claim(claims, job_id):
            os.write(replies, REPLY.pack(job_id, clock(), SKIPPED))
            continue
        err = 0
        try:
            if sock is not None:
                sock.sendto(packet, (socket.inet_ntoa(addr), port))
            elif os.write(fd, packet) != len(packet):
                err = -1
        except OSError as exc:
            err = exc.errno or -1
        sent = clock()
        os.write(replies, REPLY.pack(job_id, sent, err))


def main(argv: list[str]) -> int:
    fd, kind, jobs, replies, priority = int(argv[1]), argv[2], int(argv[3]), int(argv[4]), int(argv[5])
    cpu, claims = int(argv[6]), (None if argv[7] == "-" else argv[7])
    spin = float(argv[8]) if len(argv) > 8 else SPIN_S
    if not 0.0 <= spin < 1.0:  # never a busy loop without end, never a negative sleep
        spin = SPIN_S
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    try:
        return serve(fd, kind == "udp", jobs, replies, priority, cpu, claims, spin)
    except (BrokenPipeError, KeyboardInterrupt):
        return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
