"""Opacity: witness check of guarded runs and the Theorem 3.6 audit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from certificates import load_certificate
from guard import Supervisor
from guard.decide.opacity import RevelationAudit, witness_check, zonogon_vertices

CERT = load_certificate("quadrotor_2d")
AUDIT = RevelationAudit(CERT, 200)


def _guarded_run(x0: np.ndarray, steps: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sup = Supervisor(CERT)
    xh0 = sup.reset(x0)
    x, xs, uh = x0, [x0], []
    for _ in range(steps):
        d = sup.step(x, [2.0, -2.0])
        x = CERT.A @ x + CERT.B @ d.u
        xs.append(x)
        uh.append(d.uhat)
    return np.array(xs), xh0, np.array(uh)


def test_witness_of_a_guarded_run_passes_and_tampering_fails() -> None:
    xs, xh0, uh = _guarded_run(np.array([0.5, 0.85, -0.3, -0.85]))
    assert witness_check(CERT, xs, xh0, uh).ok
    bad = uh.copy()
    bad[10, 0] = 2.5
    assert "outside U" in witness_check(CERT, xs, xh0, bad).reason
    assert "X0" in witness_check(CERT, xs, np.array([0.1, 0, 0, 0]), uh).reason  # start in Xs
    moved = xs.copy()
    moved[50, 0] += 5.0
    res = witness_check(CERT, moved, xh0, uh)
    assert not res.ok and res.first_violation == 50
    nan = xs.copy()
    nan[3, 1] = np.nan
    assert not witness_check(CERT, nan, xh0, uh).ok


@settings(max_examples=40, deadline=None)
@given(
    fr=st.lists(st.floats(0, 1), min_size=4, max_size=4),
    us=st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=1, max_size=200),
)
def test_audit_is_sound_for_non_secret_runs(fr, us) -> None:  # type: ignore[no-untyped-def]
    """A run that starts outside the secret set can never be 'revealed' (P(k) is an over-approximation)."""
    b = CERT.initial_set[0]
    x = b.lower + (b.upper - b.lower) * np.asarray(fr)
    xs = [x]
    for u in us:
        x = CERT.A @ x + CERT.B @ np.asarray(u)
        xs.append(x)
    revealed, _, _ = AUDIT.audit(np.array(xs))
    assert not revealed[0]


def test_audit_reveals_a_fast_secret_start() -> None:
    """Like the paper's Fig. 6: moving away at 0.85 m/s and accelerating fully reveals the secret."""
    x = np.array([0.5, 0.85, 0.0, 0.0])
    xs = [x]
    for _ in range(60):
        x = CERT.A @ x + CERT.B @ np.array([2.0, 0.0])
        xs.append(x)
    revealed, first, dmax = AUDIT.audit(np.array(xs))
    assert revealed[0]
    assert 10 <= first[0] <= 30
    assert dmax[0] > CERT.delta


def test_zonogon_is_exact_for_the_decoupled_model() -> None:
    for k in (0, 1, 7, 50, 200):
        V = AUDIT.polygons[k]
        lo, hi = AUDIT.hull_lo[k], AUDIT.hull_hi[k]
        assert np.allclose(V.min(axis=0), lo) and np.allclose(V.max(axis=0), hi)
        # axis-aligned generators: the zonogon is the box itself
        pts = np.array([[lo[0], lo[1]], [hi[0], hi[1]], [(lo[0] + hi[0]) / 2, hi[1] + 1.0]])
        d = AUDIT.distances(k, pts)
        assert d[0] == pytest.approx(0.0, abs=1e-9) and d[1] == pytest.approx(0.0, abs=1e-9)
        assert d[2] == pytest.approx(1.0, rel=1e-9)


def test_zonogon_vertices_of_skew_generators() -> None:
    V = zonogon_vertices(np.zeros(2), [np.array([1.0, 0.0]), np.array([1.0, 1.0])])
    assert V.shape == (4, 2)
    assert np.allclose(sorted(map(tuple, V)), sorted([(-2, -1), (0, -1), (2, 1), (0, 1)]))
