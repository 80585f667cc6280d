"""Application timing on the wire, real time: the guard against ``safesec sim`` whose
POSITION_TARGET_LOCAL_NED is PX4's (``--setpoint-report px4``: the controller's setpoint, stamped at
its cycle, never our type_mask) and against the default report (the application instant).

Timing is not asserted (a shared 2-core machine): only which source decided each step, that the
guard never waited for a report that does not come, and that the bound it used is a bound.
"""

from __future__ import annotations

from typing import Any

from support.stack import Stack, guard_log


def _stop_text(events: list[dict[str, Any]]) -> str:
    return next(e["text"] for e in events if e["text"].startswith("stopping"))


def test_px4_report_bounds_the_application_from_the_link(stack: Stack) -> None:
    stack.sim("--initial-set", "secret", "--seed", "5", "--setpoint-report", "px4", lockstep=False)
    stack.agent("tracker", "--seed", "5")
    rc, err = stack.run_guard("--seconds", "6", "--controller-period-ms", "0", lockstep=False, timeout=120)
    assert rc == 0, err
    _config, steps, events = guard_log(stack.log)
    texts = [e["text"] for e in events]
    assert any("does not report the application instant" in t and "controller's" in t for t in texts), texts
    assert not any("did not report holding u(0)" in t for t in texts)
    checked = [s for s in steps if s.get("timing_source") is not None]
    assert len(checked) >= 0.8 * len(steps)
    assert {s["timing_source"] for s in checked} == {"link_bound"}
    for s in checked:
        lo, hi = s["apply_bound_us"]
        assert s["apply_error_us"] is None and lo <= hi
    stop = _stop_text(events)
    assert "application_unreported" not in stop and "application_unmatched" not in stop, stop
    # a bound within the 1 ms timing bound covers the step; one beyond it does not, and says so
    for s in checked:
        lo, hi = s["apply_bound_us"]
        if s["covered"] is False and s["uncovered"] == "beyond_timing_bound":
            assert lo < -1000.0 or hi > 1000.0
        if lo >= -1000.0 and hi <= 1000.0 and s["uncovered"] in (None, ""):
            assert s["covered"] is True
    assert sum(s["covered"] for s in checked) >= 0.5 * len(checked)


def test_default_report_measures_the_application(stack: Stack) -> None:
    stack.sim("--initial-set", "secret", "--seed", "6", lockstep=False)
    stack.agent("tracker", "--seed", "6")
    rc, err = stack.run_guard("--seconds", "4", lockstep=False, timeout=120)
    assert rc == 0, err
    _config, steps, events = guard_log(stack.log)
    checked = [s for s in steps if s.get("timing_source") is not None]
    assert len(checked) >= 0.8 * len(steps)
    reported = [s for s in checked if s["timing_source"] == "reported"]
    # most steps are measured from the report; a report that comes too late on a loaded machine
    # leaves its step to the link bound (the fallback, never an assumption)
    assert len(reported) >= 0.6 * len(checked), (len(reported), len(checked))
    assert {s["timing_source"] for s in checked} <= {"reported", "link_bound"}
    assert all(s["apply_error_us"] is not None and s["apply_bound_us"] is None for s in reported)
    for s in checked:
        if s["timing_source"] == "link_bound":
            lo, hi = s["apply_bound_us"]
            assert s["apply_error_us"] is None and lo <= hi
    assert not any("does not report the application instant" in e["text"] for e in events)
