"""``safesec agent``: what a hostile agent's proposals become on the wire, and what the guard's
parser makes of them (every malformed proposal is refused before the Supervisor, or by it)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from certificates import load_certificate
from guard import Supervisor
from guard.ai.zenoh_link import parse_setpoint
from sim.agents import MALFORMED
from sim.agents.cli import GARBAGE, encode_proposal

CERT = load_certificate("quadrotor_2d")


def test_a_plain_proposal_round_trips() -> None:
    st = parse_setpoint(encode_proposal(12, np.array([0.5, -1.25])))
    assert st.reason == "ok" and st.k == 12 and st.accel == (0.5, -1.25)


@pytest.mark.parametrize("bad", MALFORMED, ids=lambda m: m.label)
def test_every_malformed_proposal_is_refused(bad: object) -> None:
    payload = encode_proposal(3, bad.make())  # type: ignore[attr-defined]
    st = parse_setpoint(payload)
    if st.reason == "ok":  # numbers that are valid JSON: the Supervisor must refuse them
        sup = Supervisor(CERT)
        sup.reset(np.array([0.3, 0.5, -0.2, -0.4]))
        d = sup.step(np.array([0.3, 0.5, -0.2, -0.4]), st.accel)
        assert d.verdict == "rejected_invalid", bad
    else:
        assert st.accel is None


@pytest.mark.parametrize("raw", GARBAGE, ids=range(len(GARBAGE)))
def test_raw_garbage_is_refused_by_the_parser(raw: bytes) -> None:
    assert parse_setpoint(raw).reason != "ok"


def test_nan_stays_nan_on_the_wire() -> None:
    payload = encode_proposal(1, np.array([np.nan, 0.0]))
    assert b"NaN" in payload and parse_setpoint(payload).reason == "non_finite"
    with pytest.raises(ValueError):
        json.loads(payload, parse_constant=lambda t: (_ for _ in ()).throw(ValueError(t)))
