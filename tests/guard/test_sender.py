"""The sender thread (guard.sender): a real thread on the real monotonic clock."""

from __future__ import annotations

import time

from guard.sender import Sender, SendJob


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
