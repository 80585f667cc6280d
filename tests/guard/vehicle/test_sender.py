"""The senders (guard.vehicle.sender): the thread and the worker process, real, on the real monotonic clock,
over real UDP sockets and a pseudo-terminal."""

from __future__ import annotations

import os
import signal
import socket
import time
from collections.abc import Callable

import pytest

from guard.ports import TimedChannel
from guard.vehicle.sender import ProcessSender, Sender, SendJob, open_sender


def job_for(pack: Callable[[int, tuple[float, ...]], tuple[bytes, tuple[str, int] | None]], at: float,
            tbm: int, u: tuple[float, ...]) -> SendJob:
    """A job for the send workers: the setpoint packed as the guard packs it when it decides."""
    packet, peer = pack(tbm, u)
    return SendJob(at, tbm, u, packet, peer)


def test_sends_each_job_at_or_after_its_instant_with_its_setpoint() -> None:
    sent: list[tuple[int, tuple[float, float], float]] = []
    sender = Sender(lambda tbm, u: sent.append((tbm, u, time.monotonic())), realtime=False)
    try:
        assert sender.rt == "not requested"
        for k in range(3):
            at = time.monotonic() + 0.01
            sender.submit(SendJob(at, 100 * k, (float(k), -float(k))))
            job = sender.wait(2.0)
            assert job is not None and job.sent is not None and job.error is None
            assert job.sent >= at and sent[-1][2] >= at  # never early: it spins up to the instant
            assert sent[-1][:2] == (100 * k, (float(k), -float(k)))
    finally:
        sender.close()
    assert len(sent) == 3


def test_a_failing_send_is_reported_not_fatal() -> None:
    def boom(tbm: int, u: tuple[float, float]) -> None:
        raise OSError("socket gone")

    sender = Sender(boom, realtime=False)
    try:
        sender.submit(SendJob(time.monotonic(), 1, (0.0, 0.0)))
        job = sender.wait(2.0)
        assert job is not None and job.error is not None and "socket gone" in job.error
        sender.submit(SendJob(time.monotonic(), 2, (0.0, 0.0)))  # the thread is still alive
        assert sender.wait(2.0) is not None
    finally:
        sender.close()


def test_real_time_priority_is_granted_or_explained() -> None:
    sender = Sender(lambda tbm, u: None, realtime=True)
    try:
        assert sender.rt is None or "SCHED_FIFO" in sender.rt or "not available" in sender.rt
    finally:
        sender.close()


# ---------------------------------------------------------------------- the send worker process


def _udp_pair() -> tuple[socket.socket, socket.socket]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    tx.setblocking(False)
    return rx, tx


def test_the_worker_process_sends_each_packet_at_its_instant_to_the_peer() -> None:
    rx, tx = _udp_pair()
    peer = rx.getsockname()
    packed: list[tuple[int, tuple[float, ...]]] = []

    def pack(tbm: int, u: tuple[float, ...]) -> tuple[bytes, tuple[str, int] | None]:
        packed.append((tbm, u))
        return f"setpoint {tbm} {u}".encode(), (str(peer[0]), int(peer[1]))

    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=False)
    try:
        assert sender.rt == "not requested" and not sender.dead
        for k in range(4):
            at = time.monotonic() + 0.02
            sender.submit(job_for(pack, at, 100 * k, (float(k), -1.0)))
            job = sender.wait(2.0)
            got = rx.recv(1024)
            arrived = time.monotonic()
            assert job is not None and job.error is None and job.sent is not None
            assert at <= job.sent <= arrived  # never early; stamped after the send returned
            assert got == f"setpoint {100 * k} {(float(k), -1.0)}".encode()
            assert rx.getsockname() == peer and tx.getsockname() != peer
    finally:
        sender.close()
    assert packed == [(100 * k, (float(k), -1.0)) for k in range(4)]
    assert sender.dead  # closed: the worker has ended
    rx.close()
    tx.close()


def test_the_worker_sends_from_the_links_own_socket() -> None:
    """The vehicle pins the guard's address: the worker's datagrams must come from it."""
    rx, tx = _udp_pair()
    peer = rx.getsockname()
    pack = lambda tbm, u: (b"x", peer)  # noqa: E731
    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=False)
    try:
        sender.submit(job_for(pack, time.monotonic(), 1, (0.0, 0.0)))
        assert sender.wait(2.0) is not None
        _, src = rx.recvfrom(16)
        assert src == tx.getsockname()
    finally:
        sender.close()
    rx.close()
    tx.close()


def test_a_serial_line_gets_each_packet_in_one_write() -> None:
    master, slave = os.openpty()
    os.set_blocking(master, False)
    pack = lambda tbm, u: (bytes([tbm]) * 40, None)  # noqa: E731
    sender = ProcessSender(TimedChannel(slave, "serial"), realtime=False)
    try:
        for k in (1, 2):
            sender.submit(job_for(pack, time.monotonic() + 0.005, k, (0.0, 0.0)))
            job = sender.wait(2.0)
            assert job is not None and job.error is None
        time.sleep(0.05)
        assert os.read(master, 4096) == bytes([1]) * 40 + bytes([2]) * 40
    finally:
        sender.close()
        os.close(master)
        os.close(slave)


def test_no_pinned_peer_and_no_packet_are_refused_without_sending() -> None:
    rx, tx = _udp_pair()
    calls = {"n": 0}

    def pack(tbm: int, u: tuple[float, ...]) -> tuple[bytes, tuple[str, int] | None]:
        calls["n"] += 1
        if tbm == 2:
            return b"", rx.getsockname()  # nothing packed
        return b"x", None  # UDP, but no vehicle pinned yet

    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=False)
    try:
        for tbm, why in ((1, "no vehicle pinned"), (2, "no packet")):
            sender.submit(job_for(pack, time.monotonic(), tbm, (0.0, 0.0)))
            job = sender.wait(1.0)
            assert job is not None and job.sent is None and job.error is not None and why in job.error
        assert calls["n"] == 2 and not sender.dead
        rx.settimeout(0.1)
        with pytest.raises(TimeoutError):
            rx.recv(16)
    finally:
        sender.close()
    rx.close()
    tx.close()


def test_a_killed_worker_is_reported_dead_and_a_give_up_report_is_not_taken_for_the_next() -> None:
    rx, tx = _udp_pair()
    peer = rx.getsockname()
    pack = lambda tbm, u: (bytes([tbm]), peer)  # noqa: E731
    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=False)
    try:
        sender.submit(job_for(pack, time.monotonic() + 0.3, 1, (0.0, 0.0)))
        assert sender.wait(0.01) is None  # the caller gives up on job 1 (it is still due)
        sender.submit(job_for(pack, time.monotonic() + 0.35, 2, (0.0, 0.0)))
        job = sender.wait(2.0)
        assert job is not None and job.time_boot_ms == 2 and job.error is None
        assert rx.recv(16) == bytes([1]) and rx.recv(16) == bytes([2])  # in order, each once
        for w in sender._workers:
            w.proc.kill()
            w.proc.wait(2.0)
        sender.submit(job_for(pack, time.monotonic(), 3, (0.0, 0.0)))
        job = sender.wait(1.0)
        assert job is not None and job.sent is None and job.error is not None and "send worker" in job.error
        assert sender.dead
    finally:
        sender.close()
    rx.close()
    tx.close()


def test_waiting_on_a_silent_worker_ends_at_its_timeout() -> None:
    """The wait for one worker's reply (the start-up's ready report uses it) returns None when the
    timeout passes with nothing to read: the reply pipe blocks, so it must not be read unasked
    (a start-up whose worker never reports then fails with a LinkError instead of hanging)."""
    import threading

    rx, tx = _udp_pair()
    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=False)
    try:
        w = sender._workers[0]
        out: list[object] = []
        t = threading.Thread(target=lambda: out.append(sender._reply_of(w, 0.05)), daemon=True)
        t0 = time.monotonic()
        t.start()
        t.join(5.0)
        assert not t.is_alive(), "the wait for a silent worker did not return"
        assert out == [None] and time.monotonic() - t0 < 2.0
    finally:
        sender.close()
    rx.close()
    tx.close()


def _received(rx: socket.socket, wait: float = 0.2) -> list[bytes]:
    rx.settimeout(wait)
    got = []
    while True:
        try:
            got.append(rx.recv(64))
        except TimeoutError:
            return got


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one CPU: one worker")
def test_one_worker_per_cpu_each_packet_sent_once() -> None:
    rx, tx = _udp_pair()
    peer = rx.getsockname()
    pack = lambda tbm, u: (tbm.to_bytes(2, "little"), peer)  # noqa: E731
    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=False)
    try:
        cpus = sorted(os.sched_getaffinity(0))[:2]
        assert [os.sched_getaffinity(w.proc.pid) for w in sender._workers] == [{c} for c in cpus]
        for k in range(20):
            sender.submit(job_for(pack, time.monotonic() + 0.002, k, (0.0, 0.0)))
            job = sender.wait(2.0)
            assert job is not None and job.error is None and job.sent is not None
        assert _received(rx) == [k.to_bytes(2, "little") for k in range(20)]
        # claims do not pile up: each skip report removes its job's claim. A worker that lags on a
        # loaded machine reports its skips late (the sender reads them at its next wait): once they
        # are in, at most the last job's claim is left, whose skip report may still be on its way
        deadline = time.monotonic() + 5.0
        while set(sender._outstanding) - {sender._ids} and time.monotonic() < deadline:
            for w in sender._workers:
                rep = sender._reply_of(w, 0.05)
                if rep is not None:
                    sender._reported(rep[0])
        assert set(sender._outstanding) <= {sender._ids} and set(os.listdir(str(sender._claims))) <= {str(sender._ids)}
    finally:
        sender.close()
    assert sender._claims is not None and not os.path.exists(sender._claims)
    rx.close()
    tx.close()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one CPU: one worker")
def test_a_stalled_worker_does_not_delay_the_send_and_never_sends_it_again() -> None:
    """SIGSTOP stands for a stalled CPU: the other worker sends on time; the stalled one, resumed
    after its instants, finds them claimed and skips them."""
    rx, tx = _udp_pair()
    peer = rx.getsockname()
    pack = lambda tbm, u: (tbm.to_bytes(2, "little"), peer)  # noqa: E731
    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=False)
    try:
        for stalled in sender._workers:
            os.kill(stalled.proc.pid, signal.SIGSTOP)
            try:
                for k in range(5):
                    at = time.monotonic() + 0.01
                    sender.submit(job_for(pack, at, k, (0.0, 0.0)))
                    job = sender.wait(2.0)
                    assert job is not None and job.error is None and job.sent is not None
                    assert at <= job.sent < at + 0.5
            finally:
                os.kill(stalled.proc.pid, signal.SIGCONT)
            assert _received(rx) == [k.to_bytes(2, "little") for k in range(5)]  # once each, none again
        sender.submit(job_for(pack, time.monotonic(), 9, (0.0, 0.0)))
        assert sender.wait(2.0) is not None and _received(rx) == [(9).to_bytes(2, "little")]
        # the resumed worker's skip reports may still be on their way (a loaded machine): they are
        # read as later jobs are waited for, and then no claim is left but the newest job's
        for _ in range(20):
            if set(sender._outstanding) <= {sender._ids}:
                break
            time.sleep(0.05)
            sender.submit(job_for(pack, time.monotonic(), 10, (0.0, 0.0)))
            assert sender.wait(2.0) is not None
        assert set(sender._outstanding) <= {sender._ids}
    finally:
        sender.close()
    rx.close()
    tx.close()


def test_worker_real_time_priority_is_granted_or_explained() -> None:
    rx, tx = _udp_pair()
    sender = ProcessSender(TimedChannel(tx.fileno(), "udp"), realtime=True)
    try:
        assert sender.rt is None or "SCHED_FIFO" in sender.rt or "not available" in sender.rt
        if sender.rt is None:
            assert all(os.sched_getscheduler(w.proc.pid) == os.SCHED_FIFO for w in sender._workers)
    finally:
        sender.close()
    rx.close()
    tx.close()


def test_open_sender_uses_the_process_only_with_a_channel_and_the_monotonic_clock() -> None:
    rx, tx = _udp_pair()
    chan = TimedChannel(tx.fileno(), "udp")

    def pack(tbm: int, u: tuple[float, ...]) -> tuple[bytes, tuple[str, int] | None]:
        return b"", None

    for channel, clock, kind in (
        (chan, time.monotonic, ProcessSender),
        (None, time.monotonic, Sender),
        (chan, time.perf_counter, Sender),
    ):
        sender, why = open_sender(lambda tbm, u: None, clock, channel, realtime=False)
        try:
            assert type(sender) is kind and why is None
        finally:
            sender.close()
    rx.close()
    tx.close()
