"""Send on time: a dedicated thread that holds the precomputed setpoint and sends it at its instant.

The guard decides step k ahead of its application instant (:class:`guard.decide.timing.ApplyOffset`),
so the only deadline left is the send itself. :class:`Sender` is a thread that does nothing else:
:meth:`Sender.submit` hands it (instant, setpoint); it sleeps until shortly before the instant,
spins the rest (:data:`SPIN_S`), sends, and stamps the send. Its priority is raised to
``SCHED_FIFO`` (:data:`FIFO_PRIORITY`) where the OS permits it (Linux, root or CAP_SYS_NICE;
``os.sched_setscheduler(0, ...)`` applies to the calling thread; the rest of the process at
:data:`PROCESS_PRIORITY`, :func:`raise_process_priority`); where not, :attr:`Sender.rt`
says why and the process logs a warn event. The measured send-instant error (sent - scheduled)
is returned for the step record.

The GIL: a woken thread waits at most the interpreter's switch interval for the GIL, so the
process lowers it to :data:`SWITCH_INTERVAL_S` while a sender runs (restored on close). That is
not enough under load (sends up to 4.2 ms late with four CPU hogs, every guard thread SCHED_FIFO):
so where the vehicle link can hand out its file descriptor (UDP, serial: :meth:`guard.vehicle.link.
VehicleLink.timed_channel`), :class:`ProcessSender` sends from a process of its own instead
(:mod:`guard.vehicle.send_worker`, standard library only, its own interpreter lock). The guard builds and
signs the packet when it decides; the worker only sleeps, spins and writes. Both senders have the
same ``submit``/``wait``/``close`` and ``rt``; :func:`open_sender` picks one.
"""

from __future__ import annotations

import contextlib
import os
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from certificates.errors import LinkError
from guard.ports import TimedChannel
from guard.vehicle import send_worker

__all__ = [
    "FIFO_PRIORITY",
    "PROCESS_PRIORITY",
    "SPIN_S",
    "SWITCH_INTERVAL_S",
    "ProcessSender",
    "SendJob",
    "Sender",
    "open_sender",
    "raise_process_priority",
]

#: SCHED_FIFO priority of the sender thread (1..99; above ordinary threads, below kernel IRQ threads).
FIFO_PRIORITY = 50
#: SCHED_FIFO priority of the rest of the guard process (below the sender).
PROCESS_PRIORITY = 40
#: The last this many seconds before the instant are spun, not slept. Not for the sleep's overshoot
#: (a lone FIFO thread here wakes within 0.2 ms even with four CPU hogs) but for the GIL: the woken
#: sender must re-acquire it from the guard's other threads. 60 s demos under four CPU hogs: 6 of 10
#: held the model guarantee with 0.5 ms, 12 of 15 with 3 ms (README, "Real time"). Costs 3 % of a
#: core at FIFO; the GIL is still handed over every switch interval while spinning.
SPIN_S = 0.003
#: Interpreter switch interval while a sender runs (default 5 ms: a GIL holder would delay the send).
SWITCH_INTERVAL_S = 0.0005


@dataclass
class SendJob:
    """One setpoint to send at local time ``at``; ``sent`` is stamped by the sender. For the send
    workers, ``packet`` is the setpoint already packed and signed when the step was decided
    (:meth:`guard.vehicle.link.VehicleLink.pack_setpoint`) and ``peer`` the UDP address to send it to
    (None: none pinned yet, or a serial line)."""

    at: float
    time_boot_ms: int
    u: tuple[float, ...]
    packet: bytes = b""
    peer: tuple[str, int] | None = None
    sent: float | None = None
    error: str | None = None


def raise_process_priority(priority: int = PROCESS_PRIORITY) -> str | None:
    """SCHED_FIFO at ``priority`` for every thread of this process (Linux: /proc/self/task; the
    vehicle link's receive thread and zenoh's threads too, so that a state or a proposal is
    handled as soon as it arrives, whatever else the machine runs). None on success, else why not.
    Threads started later inherit the policy."""
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None or not hasattr(os, "SCHED_FIFO"):
        return "os.sched_setscheduler is not available on this platform"
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    failed = 0
    for tid in tids:
        try:
            setter(tid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as err:
            if tid in (0, threading.get_native_id()):
                return f"SCHED_FIFO not permitted ({err.strerror or err})"
            failed += 1  # a thread that ended meanwhile
    return None if not failed or failed < len(tids) else "SCHED_FIFO not permitted"


class Sender:
    """The sender thread (where no :class:`ProcessSender` can be used: a TCP link, in-memory test
    links, or a clock other than ``time.monotonic``). ``send(time_boot_ms, u)`` does the MAVLink
    send; ``clock`` is the clock of the scheduled instants. :meth:`submit` then :meth:`wait` (the
    caller has nothing else to do until the send is out: the step record is written after it)."""

    def __init__(
        self,
        send: Callable[[int, tuple[float, ...]], None],
        clock: Callable[[], float] = time.monotonic,
        *,
        realtime: bool = True,
    ) -> None:
        self._send, self._clock = send, clock
        self._cond = threading.Condition()
        self._job: SendJob | None = None
        self._done: SendJob | None = None
        self._closed = False
        self._ready = threading.Event()
        #: None: SCHED_FIFO on; otherwise why not (for a warn event).
        self.rt: str | None = "not requested" if not realtime else None
        self._want_rt = realtime
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, SWITCH_INTERVAL_S))
        self.name = "sender thread"
        self._thread = threading.Thread(target=self._run, name="safesec-sender", daemon=True)
        self._thread.start()
        self._ready.wait(5.0)

    @property
    def dead(self) -> bool:
        return not self._thread.is_alive()

    def _set_fifo(self) -> None:
        if not self._want_rt:
            return
        setter = getattr(os, "sched_setscheduler", None)
        if setter is None or not hasattr(os, "SCHED_FIFO"):
            self.rt = "os.sched_setscheduler is not available on this platform"
            return
        try:
            setter(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        except OSError as err:
            self.rt = f"SCHED_FIFO not permitted ({err.strerror or err})"

    def _run(self) -> None:
        self._set_fifo()
        self._ready.set()
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                job = self._job
                self._job = None
            assert job is not None
            left = job.at - self._clock()
            if left > SPIN_S:
                time.sleep(left - SPIN_S)
            while self._clock() < job.at:
                pass
            try:
                self._send(job.time_boot_ms, job.u)
            except Exception as err:  # never let the sender die: the caller logs it
                job.error = f"{type(err).__name__}: {err}"
            job.sent = self._clock()
            with self._cond:
                self._done = job
                self._cond.notify_all()

    def submit(self, job: SendJob) -> None:
        with self._cond:
            self._done = None
            self._job = job
            self._cond.notify_all()

    def wait(self, timeout: float) -> SendJob | None:
        """The submitted job once sent (None: not within ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._done is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            done, self._done = self._done, None
            return done

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(1.0)
        sys.setswitchinterval(self._switch)


#: How long a worker process may take to start and report its priority (s).
WORKER_START_S = 10.0
#: At most this many workers, one pinned to each CPU this process may run on (the first ones).
MAX_WORKERS = 2


@dataclass
class _Worker:
    proc: subprocess.Popen[bytes]
    jobs: int  # our end of its job pipe (-1: closed)
    replies: int  # our end of its reply pipe (-1: closed)
    buf: bytes = b""
    dead: str | None = None


def _claims_dir() -> str:
    """A private directory for the workers' claims, on tmpfs where there is one (a claim is a mkdir)."""
    shm = "/dev/shm"
    base = shm if os.path.isdir(shm) and os.access(shm, os.W_OK | os.X_OK) else None
    return tempfile.mkdtemp(prefix="safesec-send-", dir=base)


class ProcessSender:
    """The send worker processes (:mod:`guard.vehicle.send_worker`) behind the :class:`Sender` interface.

    ``channel``: the link's descriptor (:class:`guard.ports.TimedChannel`); each job carries its
    packet (:class:`SendJob`), so the workers only wait, spin and write.
    One worker per CPU (up to :data:`MAX_WORKERS`, ``workers`` to choose fewer), each pinned to its
    CPU and given every job; the first awake at the instant claims and sends it, so a stall of one
    CPU does not delay the send. The instants are ``time.monotonic`` (CLOCK_MONOTONIC, the same in
    every process). The workers end when this object closes or the guard dies (end of their job
    pipes): they never send on their own. LinkError if none starts.
    """

    def __init__(
        self,
        channel: TimedChannel,
        *,
        realtime: bool = True,
        workers: int = MAX_WORKERS,
        spin: float = send_worker.SPIN_S,
    ) -> None:
        self._udp = channel.kind == "udp"
        self._spin = float(spin)
        self._ids = 0
        self._pending: SendJob | None = None
        self._pending_id = -1
        self._outstanding: dict[int, int] = {}  # job id -> workers yet to report it
        getaff = getattr(os, "sched_getaffinity", None)
        cpus = sorted(getaff(0)) if getaff is not None else [-1]
        cpus = cpus[: max(1, min(workers, MAX_WORKERS))]
        self._claims = _claims_dir() if len(cpus) > 1 else None
        self._workers: list[_Worker] = []
        fifo: list[int] = []
        try:
            for cpu in cpus:
                w = self._start(channel, cpu, realtime)
                self._workers.append(w)
                ready = self._reply_of(w, WORKER_START_S)
                if ready is None or ready[0] != send_worker.READY:
                    why = w.dead or "bad reply"
                    raise LinkError(f"send worker: no ready report within {WORKER_START_S:g} s ({why})")
                fifo.append(ready[2])
        except LinkError:
            self.close()
            raise
        n = len(self._workers)
        self.name = "send worker process" if n == 1 else f"{n} send worker processes (CPUs {', '.join(map(str, cpus))})"
        #: None: SCHED_FIFO on; otherwise why not (for a warn event).
        self.rt: str | None = None
        bad = next((e for e in fifo if e), 0)
        if not realtime:
            self.rt = "not requested"
        elif bad == -1:
            self.rt = "os.sched_setscheduler is not available on this platform"
        elif bad:
            self.rt = f"SCHED_FIFO not permitted ({os.strerror(bad)})"

    def _start(self, channel: TimedChannel, cpu: int, realtime: bool) -> _Worker:
        jobs_r, jobs_w = os.pipe()
        rep_r, rep_w = os.pipe()
        worker = str(Path(send_worker.__file__).resolve())
        argv = [sys.executable, "-I", "-S", "-B", worker, str(channel.fd), channel.kind, str(jobs_r), str(rep_w)]
        argv += [str(FIFO_PRIORITY if realtime else 0), str(cpu), self._claims or "-", repr(self._spin)]
        try:
            fds = (channel.fd, jobs_r, rep_w)
            proc = subprocess.Popen(argv, pass_fds=fds, stdin=subprocess.DEVNULL, close_fds=True)
        except OSError as err:
            for fd in (jobs_r, rep_w, jobs_w, rep_r):
                os.close(fd)
            raise LinkError(f"send worker: cannot start ({err.strerror or err})") from err
        os.close(jobs_r)  # the worker's ends: its exit is then the end of our pipes
        os.close(rep_w)
        return _Worker(proc, jobs_w, rep_r)

    @property
    def dead(self) -> bool:
        """Every worker has ended (none can send any more): use another sender."""
        return all(w.dead is not None or w.proc.poll() is not None for w in self._workers)

    def _live(self) -> list[_Worker]:
        return [w for w in self._workers if w.dead is None]

    def _reply_of(self, w: _Worker, timeout: float) -> tuple[int, float, int] | None:
        """The next reply of worker ``w`` within ``timeout`` s (None: none yet; EOF marks it dead)."""
        deadline = time.monotonic() + timeout
        while True:
            rep = self._take(w)
            if rep is not None or w.dead is not None:
                return rep
            left = deadline - time.monotonic()
            if left <= 0.0:
                return None
            try:
                ready, _, _ = select.select([w.replies], [], [], left)
            except InterruptedError:
                continue
            if ready:  # the pipe blocks: read only what select saw (else a silent worker hangs us)
                self._read(w)

    def _read(self, w: _Worker) -> None:
        try:
            part = os.read(w.replies, 4096)
        except BlockingIOError:
            return
        except OSError as err:
            part, w.dead = b"", f"reply pipe: {err.strerror or err}"
        if not part:
            w.dead = w.dead or "the worker ended"
        w.buf += part

    def _take(self, w: _Worker) -> tuple[int, float, int] | None:
        size = send_worker.REPLY.size
        if len(w.buf) < size:
            return None
        job_id, sent, err = send_worker.REPLY.unpack(w.buf[:size])
        w.buf = w.buf[size:]
        return int(job_id), float(sent), int(err)

    def _reported(self, job_id: int) -> None:
        """One more worker has reported job ``job_id``; its claim goes once all live ones have (a
        worker still to report it could otherwise claim it afresh and send it late)."""
        left = self._outstanding.get(job_id)
        if left is None:
            return
        if left > 1:
            self._outstanding[job_id] = left - 1
            return
        del self._outstanding[job_id]
        if self._claims is not None:
            with contextlib.suppress(OSError):
                os.rmdir(f"{self._claims}/{job_id}")

    def submit(self, job: SendJob) -> None:
        self._pending, self._pending_id = job, -1
        live = self._live()
        if not live or self.dead:
            job.error = "send worker: every worker has ended"
            return
        packet, peer = job.packet, job.peer
        if not packet:
            job.error = "no packet to send"
            return
        if self._udp and peer is None:
            job.error = "no vehicle pinned yet"
            return
        addr, port = (b"\0\0\0\0", 0) if peer is None else (socket.inet_aton(peer[0]), peer[1])
        self._ids = self._ids % (send_worker.READY - 1) + 1
        msg = send_worker.JOB.pack(job.at, self._ids, addr, port, len(packet)) + packet
        given = 0
        for w in live:
            try:
                os.write(w.jobs, msg)
                given += 1
            except OSError as err:
                w.dead = f"job pipe: {err.strerror or err}"
        if not given:
            job.error = "send worker: every worker has ended"
            return
        self._outstanding[self._ids] = given
        self._pending_id = self._ids

    def wait(self, timeout: float) -> SendJob | None:
        """The submitted job once sent or refused (None: no report within ``timeout`` s)."""
        job = self._pending
        if job is None:
            return None
        if self._pending_id < 0:  # refused at submit: job.error says why
            self._pending = None
            return job
        deadline = time.monotonic() + timeout
        skipped = 0
        while True:
            for w in self._workers:
                while (rep := self._take(w)) is not None:
                    job_id, sent, err = rep
                    self._reported(job_id)
                    if job_id != self._pending_id:
                        continue  # a skip, or the late report of a job the caller gave up on
                    if err == send_worker.SKIPPED:
                        skipped += 1
                        continue
                    job.sent = sent
                    if err:
                        job.error = "partial write" if err == -1 else os.strerror(err)
                    self._pending = None
                    return job
            live = self._live()
            if not live or skipped >= len(live):
                job.error = "send worker: " + ("every worker has ended" if not live else "no worker sent it")
                self._pending = None
                return job
            left = deadline - time.monotonic()
            if left <= 0.0:
                return None
            try:
                ready, _, _ = select.select([w.replies for w in live], [], [], left)
            except InterruptedError:
                continue
            for w in live:
                if w.replies in ready:
                    self._read(w)

    def close(self) -> None:
        """End the workers (the end of their job pipes), wait for them, remove the claims."""
        for w in self._workers:
            if w.jobs >= 0:
                os.close(w.jobs)
                w.jobs = -1
        for w in self._workers:
            try:
                w.proc.wait(2.0)
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait(2.0)
            if w.replies >= 0:
                os.close(w.replies)
                w.replies = -1
            w.dead = w.dead or "closed"
        if self._claims is not None:
            shutil.rmtree(self._claims, ignore_errors=True)


def open_sender(
    send: Callable[[int, tuple[float, ...]], None],
    clock: Callable[[], float],
    channel: TimedChannel | None,
    *,
    realtime: bool = True,
    spin: float = send_worker.SPIN_S,
) -> tuple[Sender | ProcessSender, str | None]:
    """The send worker process where the link and the clock allow it, else the sender thread; and
    why not the process (None: it is the process, or there is no channel to give it). ``spin``: how
    long (s) before each instant the workers stop sleeping and spin."""
    if channel is not None and clock is time.monotonic:
        try:
            return ProcessSender(channel, realtime=realtime, spin=spin), None
        except LinkError as err:
            return Sender(send, clock, realtime=realtime), str(err)
    return Sender(send, clock, realtime=realtime), None
