"""A chunk's Supervisors from one derivation of the levels are make_supervisor's Supervisors."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from guard.decide.deadman import DeadmanCheck
from guard.decide.robust import make_supervisor
from guard.vehicle.deadman_setup import DEADMAN_EPS
from sim.program.campaign import secret_starts
from sim.program.supervisors import supervisor_maker


@pytest.mark.parametrize(("name", "bound", "loss"), [
    ("px4_lag_2d", "auto", None),  # the mismatch budget: levels, estimate error
    ("quadrotor_2d", [0.002, 0.01, 0.002, 0.01], None),  # a disturbance bound
    ("quadrotor_2d", None, 0.5),  # the dead-man gate
])
def test_made_supervisors_decide_as_make_supervisors(name: str, bound: object, loss: float | None) -> None:
    cert = load_certificate(name)
    dm = None if loss is None else DeadmanCheck(cert, loss, eps=DEADMAN_EPS)
    make = supervisor_maker(cert, "paper", bound, dm)  # type: ignore[arg-type]
    ours = [make() for _ in range(3)]
    again = supervisor_maker(cert, "paper", bound, dm)()  # cached setup: no derivation at all
    ref = make_supervisor(cert, "paper", bound, dm).sup  # type: ignore[arg-type]
    rng = np.random.default_rng(4)
    X0 = secret_starts(cert, 4, seed=2)
    lo, hi = cert.input_box.lower, cert.input_box.upper
    seen: set[str] = set()
    for sup in [*ours, again]:
        assert (sup.c1_check, sup.c2_check) == (ref.c1_check, ref.c2_check)
        assert (sup._est is None) == (ref._est is None)
        assert sup._est is None or np.array_equal(sup._est, ref._est)
        for x0 in X0:
            r = make_supervisor(cert, "paper", bound, dm).sup  # type: ignore[arg-type]
            assert np.array_equal(sup.reset(x0), r.reset(x0))
            x = np.array(x0)
            for _ in range(40):
                u = rng.uniform(1.5 * lo, 1.5 * hi)
                d, e = sup.step(x, u), r.step(x, u)
                assert d.verdict == e.verdict and np.array_equal(d.u, e.u) and np.array_equal(d.uhat, e.uhat)
                seen.add(d.verdict)
                x = cert.A @ x + cert.B @ d.u
    assert "accepted" in seen and len(seen) >= 2
