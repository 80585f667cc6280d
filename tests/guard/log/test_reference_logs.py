"""Checked-in reference logs recorded from the real stack (sim + guard + agent processes, lockstep).

Regenerate with ``tests/data/README.md``. Each guarded log is replayed through the in-process
Supervisor (identical verdicts and inputs required) and audited; the unguarded truth log must be
unsafe and its secret revealed by the Theorem 3.6 audit.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from guard.log.audit import audit_log
from guard.log.flight import read_flight
from guard.log.replay import replay_log

DATA = Path(__file__).parents[2] / "data"


@pytest.mark.parametrize("name", ["guarded_tracker", "guarded_adversarial"])
def test_guarded_reference_log_replays_identically_and_audits(name: str) -> None:
    log = read_flight([DATA / f"{name}.mcap", DATA / f"{name}_truth.mcap"])
    assert len(log.steps) >= 150 and log.truth
    res = replay_log(log)
    assert res["differences"] == [] and res["replayed"] == len(log.steps)
    a = audit_log(log)
    assert a["safe"] is True and a["truth_safe"] is True
    assert a["witness_ok"] is True and a["secret_start"] is True
    verdicts = {s["verdict"] for s in log.steps}
    assert {"accepted", "rejected_safety"} <= verdicts
    if name == "guarded_adversarial":
        assert "rejected_invalid" in verdicts


def test_unguarded_reference_log_is_unsafe_and_reveals_the_secret() -> None:
    log = read_flight([DATA / "unguarded_tracker_truth.mcap"])
    a = audit_log(log, "quadrotor_2d")
    assert a["guarded"] is False
    assert a["truth_safe"] is False
    assert a["secret_start"] is True
    assert a["revealed"] is True and a["first_reveal_k"] is not None
