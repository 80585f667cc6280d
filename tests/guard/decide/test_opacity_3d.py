"""Theorem 3.6 and the witness check for the three-axis certificate (n = 6, m = 3, y = positions).

For the decoupled double integrator C P(k) is a box and the interval hull is exact: its corners are
reached by bang-bang runs from corners of P0 (so the distance is to C P(k) itself); a coupled model
is flagged inexact and stays sound. The live form equals the batch form step by step.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from certificates import load_certificate
from certificates.format import with_changes
from guard.decide.opacity import (
    ReachableOutputs,
    RevelationAudit,
    axis_is_one_output,
    ned_state,
    nonsecret_start_box,
    observed_outputs,
    reference_altitude,
    witness_check,
)
from guard.decide.robust import make_supervisor

CERT3 = load_certificate("quadrotor_3d")
CERT2 = load_certificate("quadrotor_2d")


def _run(cert, x0: np.ndarray, us: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    xs = [np.asarray(x0, dtype=float)]
    for u in us:
        xs.append(cert.A @ xs[-1] + cert.B @ u)
    return np.array(xs)


def test_the_3d_reachable_outputs_are_exact_boxes_attained_at_their_corners() -> None:
    audit = RevelationAudit(CERT3, 60)
    assert audit.exact and audit.polygons == []
    box = nonsecret_start_box(CERT3)
    lo_u, hi_u = CERT3.input_box.lower, CERT3.input_box.upper
    rng = np.random.default_rng(1)
    for k in (1, 7, 30, 60):
        for _ in range(4):
            s = rng.choice([-1.0, 1.0], size=3)  # a corner of C P(k): which side on each axis
            x0 = np.where(np.repeat(s, 2) > 0, box.upper, box.lower)
            u = np.where(s > 0, hi_u, lo_u)
            y = CERT3.C @ _run(CERT3, x0, np.tile(u, (k, 1)))[-1]
            corner = np.where(s > 0, audit.hull_hi[k], audit.hull_lo[k])
            assert np.allclose(y, corner, atol=1e-9)  # reached: the hull is C P(k) itself
            assert audit.distances(k, y[None])[0] <= 1e-12
            out = y + 2.5 * s  # outside: the distance is to the corner
            assert audit.distances(k, out[None])[0] == pytest.approx(2.5 * np.sqrt(3))


def test_live_3d_form_is_the_batch_form() -> None:
    audit = RevelationAudit(CERT3, 120)
    reach = ReachableOutputs(CERT3)
    pts = np.random.default_rng(3).uniform(-40, 40, size=(30, 3))
    for k in range(121):
        assert np.array_equal(reach.distance(pts), audit.distances(k, pts))
        reach.advance()
    assert reach.exact


def test_a_coupled_model_is_flagged_inexact_and_stays_sound() -> None:
    A = np.array(CERT3.A, dtype=float)
    A[0, 2] = 0.01  # north position picks up east position: generators leave the axes
    cert = with_changes(CERT3, **{"model.A": A})
    audit = RevelationAudit(cert, 40)
    assert not audit.exact and RevelationAudit(CERT3, 40).exact
    box = nonsecret_start_box(cert)
    rng = np.random.default_rng(5)
    for _ in range(50):
        x0 = rng.uniform(box.lower, box.upper)
        xs = _run(cert, x0, rng.uniform(cert.input_box.lower, cert.input_box.upper, size=(40, 3)))
        assert not audit.audit(xs)[0][0]


@settings(max_examples=30, deadline=None)
@given(fr=st.lists(st.floats(0, 1), min_size=6, max_size=6),
       us=st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-1.5, 1.5)), min_size=1, max_size=100))
def test_3d_audit_is_sound_for_non_secret_runs(fr: list[float], us: list[tuple[float, float, float]]) -> None:
    box = nonsecret_start_box(CERT3)
    x0 = box.lower + np.array(fr) * (box.upper - box.lower)
    xs = _run(CERT3, x0, np.array(us))
    revealed, first, dmax = RevelationAudit(CERT3, len(us)).audit(xs)
    assert not revealed[0] and first[0] == -1 and dmax[0] <= 1e-9


def test_a_climb_reveals_in_3d_what_the_plane_does_not_see() -> None:
    x0 = np.array([0.3, 0.0, 0.1, 0.0, 0.2, -0.85])  # secret start, climbing at 0.85 m/s
    xs = _run(CERT3, x0, np.tile([0.0, 0.0, -3.0], (40, 1)))  # |a_d| = 3 > 1.5: no guard
    revealed, first, _ = RevelationAudit(CERT3, 40).audit(xs)
    assert revealed[0] and first[0] > 0
    planar = RevelationAudit(CERT2, 40).audit(xs[:, :4])
    assert not planar[0][0]  # horizontally it sits still


def test_witness_of_a_guarded_3d_run_passes_and_tampering_fails() -> None:
    sup = make_supervisor(CERT3, "paper", "auto").sup
    x = np.array([0.4, 0.6, -0.2, -0.5, 0.25, 0.7])  # secret
    xh0 = sup.reset(x)
    rng = np.random.default_rng(0)
    xs, uh = [x], []
    for _ in range(150):
        d = sup.step(x, rng.uniform(-2.5, 2.5, 3).tolist())
        uh.append(d.uhat)
        x = CERT3.A @ x + CERT3.B @ d.u
        xs.append(x)
    X, UH = np.array(xs), np.array(uh)
    res = witness_check(CERT3, X, xh0, UH)
    assert res.ok and res.max_output_distance <= CERT3.delta
    bad = UH.copy()
    bad[40, 2] = 1.6  # |u_hat_d| > 1.5: outside U
    assert not witness_check(CERT3, X, xh0, bad).ok
    moved = X.copy()
    moved[90:, 4] += 2.5  # the altitude alone breaks ||h(x) - h(x_hat)|| <= delta
    r = witness_check(CERT3, moved, xh0, UH)
    assert not r.ok and r.first_violation == 90


def test_outputs_from_what_a_ground_station_receives() -> None:
    x = ned_state(CERT3, [1.0, 2.0, 3.0, 4.0], -12.5, 0.3, 10.0)
    assert x.tolist() == [1.0, 2.0, 3.0, 4.0, -2.5, 0.3]  # p_d = z - z_ref, z_ref = -10
    assert ned_state(CERT2, [1.0, 2.0, 3.0, 4.0], -12.5, 0.3, 10.0).tolist() == [1.0, 2.0, 3.0, 4.0]
    assert observed_outputs(CERT3, 1.0, 3.0, -12.5, 10.0).tolist() == [1.0, 3.0, -2.5]
    assert observed_outputs(CERT2, 1.0, 3.0, -12.5, 10.0).tolist() == [1.0, 3.0]
    assert reference_altitude({"reference_altitude_m": 7.5}) == 7.5
    assert reference_altitude({"options": {"reference_altitude_m": 3}}) == 3.0
    assert reference_altitude({"options": {}}) is None and reference_altitude(None) is None
    for bad in ("10", float("nan"), True):
        with pytest.raises(ValueError):
            reference_altitude({"reference_altitude_m": bad})
    assert axis_is_one_output(np.eye(3)) and not axis_is_one_output(np.array([[1.0], [1.0], [0.0]]))
