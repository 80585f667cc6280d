"""The AI stand-ins in three dimensions (n = 6, m = 3) with the shipped 3-D certificate's input box."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from certificates.errors import ConfigError
from sim.agents import AGENTS, MALFORMED, make_agent

CERT = load_certificate("quadrotor_3d")
BOX = (CERT.input_box.lower, CERT.input_box.upper)
A, B = np.asarray(CERT.A), np.asarray(CERT.B)


def _x0(n: int) -> np.ndarray:
    return np.random.default_rng(1).uniform(CERT.secret_set.lower, CERT.secret_set.upper, size=(n, 6))


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    return type(a) is type(b) and repr(a) == repr(b)


def _in_box(U: np.ndarray) -> np.ndarray:
    return np.all((BOX[0] <= U) & (BOX[1] >= U), axis=-1)


@pytest.mark.parametrize(("name", "with_xhat"), [(n, w) for n in AGENTS for w in (False, True)])
def test_act_batch_equals_act_in_3d(name: str, with_xhat: bool) -> None:
    n, steps = 5, 320
    X = _x0(n)
    seeds = [3, 0, 77, 2**31, 12]
    batch = make_agent(name, input_box=BOX)
    batch.reset_batch(X, seeds)
    singles = [make_agent(name, input_box=BOX) for _ in range(n)]
    for agent, x0, seed in zip(singles, X, seeds, strict=True):
        agent.reset(x0, seed)
    rng = np.random.default_rng(0)
    malformed = 0
    for k in range(steps):
        XHAT = X + rng.normal(0.0, 0.3, size=X.shape) if with_xhat else None
        U = batch.act_batch(k, X, XHAT)
        assert U.shape == (n, 3) and U.dtype == np.float64
        for i, agent in enumerate(singles):
            u = agent.act(k, X[i], None if XHAT is None else XHAT[i])
            if isinstance(u, np.ndarray) and u.shape == (3,) and u.dtype.kind == "f" and _in_box(u):
                assert np.array_equal(u, U[i], equal_nan=True), (k, i, u, U[i])
            elif name == "random":  # a draw outside U: still the same numbers
                assert np.array_equal(u, U[i]), (k, i, u, U[i])
            else:  # malformed (adversarial): the batch row is its float image for this box
                malformed += 1
                kinds = [m for m in MALFORMED if _same(m.make(BOX), u)]
                assert kinds, (k, i, u)
                assert np.array_equal(np.array(kinds[0].floats(BOX)), U[i], equal_nan=True)
        U = np.where(np.isfinite(U), U, 0.0).clip(*BOX)
        X = X @ A.T + U @ B.T
    assert (malformed > 0) == (name == "adversarial")


def test_3d_malformed_proposals_are_wrong_for_m_3() -> None:
    by = {m.label: m.make(BOX) for m in MALFORMED}
    assert np.asarray(by["too_long"]).shape == (4,) and np.asarray(by["too_short"]).shape == (2,)
    out = np.asarray(by["outside_u"])
    assert out.shape == (3,) and out[0] > BOX[1][0] and _in_box(np.array([BOX[1][0], *out[1:]]))
    assert all(m.floats(BOX).__len__() == 3 for m in MALFORMED)


def test_the_tracker_flies_the_plane_as_in_2d_and_chases_an_altitude_beyond_the_band() -> None:
    flat = make_agent("tracker")
    tall = make_agent("tracker", input_box=BOX)
    x0 = np.zeros(6)
    flat.reset(x0[:4], seed=5)
    tall.reset(x0, seed=5)
    x = x0.copy()
    worst_d, worst_vd = 0.0, 0.0
    for k in range(600):
        u3 = tall.act(k, x)
        u2 = flat.act(k, x[:4])
        assert np.array_equal(u3[:2], u2)  # same network, same targets, same numbers
        assert _in_box(u3)
        x = A @ x + B @ u3
        worst_d, worst_vd = max(worst_d, abs(x[4])), max(worst_vd, abs(x[5]))
    assert tall.target_at(0).shape == (3,) and np.array_equal(tall.target_at(0)[:2], flat.target_at(0))
    # unguarded it leaves the altitude band |p_d| <= 8 or the vertical speed limit |v_d| <= 1.5
    assert worst_d > 8.0 or worst_vd > 1.5


def test_the_adversary_pushes_at_the_edge_of_the_3d_box() -> None:
    agent = make_agent("adversarial", input_box=BOX, rate=0.0)
    agent.reset(np.zeros(6), seed=1)
    u = np.asarray(agent.act(0, np.array([5.0, 0.0, -5.0, 0.0, 1.0, 0.0])))
    assert np.array_equal(u, [BOX[1][0], BOX[0][1], BOX[1][2]])
    u = np.asarray(agent.act(1, np.array([5.0, 0.0, -5.0, 0.0, -1.0, 0.0])))
    assert u[2] == BOX[0][2]


@pytest.mark.parametrize("name", ["tracker", "adversarial"])
def test_a_box_that_does_not_fit_the_states_is_refused(name: str) -> None:
    with pytest.raises(ConfigError, match="input box"):
        make_agent(name, input_box=BOX).reset(np.zeros(4), seed=0)
    with pytest.raises(ConfigError, match="lower < 0 < upper"):
        make_agent(name, input_box=(np.array([0.0, -1.0, -1.0]), np.ones(3))).reset(np.zeros(6), seed=0)


def test_states_of_odd_dimension_are_refused() -> None:
    with pytest.raises(ValueError, match="2 x axes"):
        make_agent("random").reset(np.zeros(5), seed=0)
