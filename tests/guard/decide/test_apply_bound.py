"""The application instant bounded from the link (guard.decide.apply_bound): pure, no clock."""

from __future__ import annotations

import numpy as np
import pytest

from guard.decide.apply_bound import DRIFT, WINDOW_S, LinkClock, application_bound


def exchange(rng: np.random.Generator, l1: float, theta: float, fwd_max: float, back_max: float) -> tuple:
    """One TIMESYNC exchange: sent at local l1, taken by the vehicle after a forward delay, answered
    after a return delay; (l1, tc1 in vehicle s, l2)."""
    fwd, back = rng.uniform(0.0, fwd_max), rng.uniform(0.0, back_max)
    return l1, l1 + fwd + theta, l1 + fwd + back


@pytest.mark.parametrize("seed", range(5))
def test_bound_contains_every_true_application_instant(seed: int) -> None:
    """Setpoints with delays no larger than the requests' are applied inside the bound, for any
    clock offset, any return delay and any controller phase."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-50.0, 50.0)  # vehicle = local + theta
    fwd_max, period = 0.002, 0.01
    clock = LinkClock()
    t = 100.0
    for _ in range(30):
        assert clock.observe(*exchange(rng, t, theta, fwd_max, 0.02))
        t += 0.1
    link = clock.timing(t)
    assert link is not None and link.samples == 30
    assert link.theta_lo <= theta <= link.theta_hi
    assert link.lead_max <= theta + fwd_max + DRIFT * WINDOW_S + 1e-12
    for _ in range(200):
        w_lo = t + rng.uniform(0.0, 0.05)
        w_hi = w_lo + rng.uniform(0.0, 0.0005)
        write = rng.uniform(w_lo, w_hi)
        # the setpoint is taken no later than the slowest request seen (the stated assumption)
        taken = write + theta + rng.uniform(0.0, 1.0) * (link.lead_max - theta)
        applied = taken + rng.uniform(0.0, period)  # the next controller cycle
        intended = w_lo + theta + 0.0005
        lo, hi = application_bound(w_lo, w_hi, link, period, intended)
        assert lo <= applied - intended <= hi


def test_width_is_the_send_window_plus_the_link_plus_the_controller_period() -> None:
    clock = LinkClock(drift=0.0)
    theta = 7.0
    clock.observe(10.0, 10.0002 + theta, 10.0004)  # 0.2 ms each way
    clock.observe(10.1, 10.1001 + theta, 10.1002)  # 0.1 ms each way
    link = clock.timing(10.2)
    assert link is not None
    assert link.theta_lo == pytest.approx(theta - 0.0001)  # the tightest answer
    assert link.theta_hi == pytest.approx(theta + 0.0001)
    assert link.lead_max == pytest.approx(theta + 0.0002)  # the slowest request
    assert (link.rtt_min, link.rtt_max) == (pytest.approx(0.0002), pytest.approx(0.0004))
    lo, hi = application_bound(20.0, 20.0001, link, 0.01, 20.0 + theta)
    assert lo == pytest.approx(-0.0001) and hi == pytest.approx(0.0001 + 0.0002 + 0.01)
    lo0, hi0 = application_bound(20.0, 20.0001, link, 0.0, 20.0 + theta)  # applies at receipt
    assert hi - hi0 == pytest.approx(0.01) and lo0 == lo


def test_old_samples_expire_and_drift_widens_the_interval() -> None:
    clock = LinkClock(window_s=3.0, drift=1e-4)
    clock.observe(0.0, 5.0001, 0.0002)
    a = clock.timing(0.0002)
    b = clock.timing(2.0)
    assert a is not None and b is not None
    assert b.theta_lo < a.theta_lo and b.theta_hi > a.theta_hi and b.lead_max > a.lead_max
    assert b.theta_hi - a.theta_hi == pytest.approx(1e-4 * (2.0 - 0.0002))
    assert clock.timing(3.1) is None  # outside the window: no bound at all
    clock.observe(4.0, 9.0001, 4.0002)
    clock.clear()
    assert clock.timing(4.0003) is None


def test_impossible_answers_are_ignored() -> None:
    clock = LinkClock()
    assert not clock.observe(1.0, 3.0, 0.5)  # answered before it was sent
    assert not clock.observe(1.0, 3.0, 1.0 + WINDOW_S)  # a round trip as long as the window
    assert clock.timing(1.0) is None
