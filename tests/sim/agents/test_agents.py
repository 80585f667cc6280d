"""AI stand-ins (sim/agents): contract, determinism, act == act_batch, and their behaviour."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from certificates.errors import ConfigError
from sim.agents import (
    AGENTS,
    MALFORMED,
    AdversarialAgent,
    AdversarialOptions,
    Agent,
    DrawTable,
    TrackerAgent,
    episode_rng,
    expert_accel,
    load_tracker_weights,
    make_agent,
)
from sim.agents.mlp import FixedPointMLP, MLPParams, init_params, load_params, save_params
from sim.agents.tracker import shipped_weights_path
from sim.agents.train_tracker import TrainConfig, double_integrator, rollout, sample_initial, train

A, B = double_integrator(0.1)


def _x0(n: int, seed: int = 1) -> np.ndarray:
    return sample_initial(np.random.default_rng(seed), n)


def _applied(U: np.ndarray) -> np.ndarray:
    """What a (crude) plant applies: non-finite -> 0, clipped to U. Only to move the states."""
    return np.clip(np.where(np.isfinite(U), U, 0.0), -2.0, 2.0)


def _arr(u: object) -> np.ndarray:
    assert isinstance(u, np.ndarray)
    return u


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    return type(a) is type(b) and repr(a) == repr(b)


# -- registry ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(AGENTS))
def test_make_agent_builds_a_described_agent(name: str) -> None:
    agent = make_agent(name)
    assert isinstance(agent, Agent)
    assert agent.name == name
    text = agent.describe()
    assert text.startswith(name) and "\n" not in text
    assert AGENTS[name] and "\n" not in AGENTS[name]


def test_unknown_agent_name_is_a_one_line_config_error() -> None:
    with pytest.raises(ConfigError, match="unknown agent 'ddpg'") as info:
        make_agent("ddpg")
    assert "\n" not in str(info.value) and "tracker" in str(info.value)


@pytest.mark.parametrize(
    ("name", "options", "match"),
    [
        ("tracker", {"speed": 3}, "no option 'speed'"),
        ("tracker", {"period_min": 0}, "period_min"),
        ("tracker", {"period_min": 50, "period_max": 10}, "period_max"),
        ("tracker", {"target_range": 1e4}, "target_range"),
        ("random", {"high": -1.0}, "high"),
        ("adversarial", {"rate": 1.5}, "rate"),
        ("adversarial", {"tau": "x"}, "tau"),
    ],
)
def test_bad_options_are_config_errors(name: str, options: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        make_agent(name, **options)


def test_missing_weights_file_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="cannot load tracker weights"):
        make_agent("tracker", weights="/nonexistent/tracker.npz")


def test_act_before_reset_and_bad_seed() -> None:
    for name in AGENTS:
        with pytest.raises(RuntimeError):
            make_agent(name).act(0, np.zeros(4))
    with pytest.raises(ValueError, match="seed"):
        episode_rng(-1, 0)
    with pytest.raises(ValueError, match="seeds"):
        make_agent("random").reset_batch(np.zeros((3, 4)), [0, 1])


# -- determinism and act == act_batch ---------------------------------------------------------
@pytest.mark.parametrize("name", list(AGENTS))
def test_same_seed_same_actions(name: str) -> None:
    xs = np.random.default_rng(5).normal(0.0, [30, 2, 30, 2], size=(250, 4))
    runs = []
    for _ in range(2):
        agent = make_agent(name)
        agent.reset(xs[0], seed=42)
        runs.append([agent.act(k, x, x + 0.1) for k, x in enumerate(xs)])
    assert all(_same(a, b) for a, b in zip(*runs, strict=True))
    if name != "adversarial":  # the adversary's non-malformed proposals depend on the state only
        other = make_agent(name)
        other.reset(xs[0], seed=43)
        assert not all(
            _same(a, other.act(k, x)) for k, (a, x) in enumerate(zip(runs[0], xs, strict=True))
        )


@pytest.mark.parametrize(("name", "with_xhat"), [(n, w) for n in AGENTS for w in (False, True)])
def test_act_batch_equals_act_for_every_episode(name: str, with_xhat: bool) -> None:
    n, steps = 6, 320  # long enough for every tracker episode to switch targets at least twice
    X = _x0(n)
    seeds = [7, 0, 123, 9, 2**31, 5]
    batch = make_agent(name)
    batch.reset_batch(X, seeds)
    singles = [make_agent(name) for _ in range(n)]
    for agent, x0, seed in zip(singles, X, seeds, strict=True):
        agent.reset(x0, seed)
    rng = np.random.default_rng(0)
    for k in range(steps):
        XHAT = X + rng.normal(0.0, 0.3, size=X.shape) if with_xhat else None
        U = batch.act_batch(k, X, XHAT)
        assert U.shape == (n, 2) and U.dtype == np.float64
        for i, agent in enumerate(singles):
            u = agent.act(k, X[i], None if XHAT is None else XHAT[i])
            if isinstance(u, np.ndarray) and u.shape == (2,) and u.dtype.kind == "f":
                assert np.array_equal(u, U[i], equal_nan=True), (k, i, u, U[i])
            else:  # malformed (adversarial): the batch row is its float image
                kinds = [m for m in MALFORMED if _same(m.make(), u)]
                assert kinds, (k, i, u)
                assert np.array_equal(np.array(kinds[0].floats()), U[i], equal_nan=True)
        X = X @ A.T + _applied(U) @ B.T


def test_draw_table_is_a_pure_function_of_seed_and_step() -> None:
    def draw(rng: np.random.Generator, m: int) -> np.ndarray:
        return rng.random((m, 3))

    late_first = DrawTable([episode_rng(3, 1)], draw, chunk=64)
    late = late_first.at(1000).copy()
    in_order = DrawTable([episode_rng(3, 1)], draw, chunk=64)
    for k in range(1000):
        in_order.at(k)
    assert np.array_equal(in_order.at(1000), late)
    assert in_order.horizon >= 1001


# -- tracker ----------------------------------------------------------------------------------
def test_shipped_weights_are_small_and_documented() -> None:
    path = shipped_weights_path()
    assert path.stat().st_size < 100_000
    w = load_tracker_weights()
    assert w.params.sizes[0] == 4 and w.params.sizes[-1] == 2
    assert w.meta["trainer"] == "python -m sim.agents.train_tracker"
    assert w.meta["metrics"]["unguarded_violate_v_frac"] >= 0.95


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, (32, 4), elements=st.floats(-1e7, 1e7, allow_nan=False)),
    st.integers(0, 2**32),
)
def test_tracker_proposals_are_finite_and_in_U(X: np.ndarray, seed: int) -> None:
    agent = make_agent("tracker")
    agent.reset_batch(X, [seed + i for i in range(X.shape[0])])
    U = agent.act_batch(0, X)
    assert np.all(np.isfinite(U)) and np.all(np.abs(U) <= 2.0)


def test_tracker_policy_matches_act_and_imitates_the_expert() -> None:
    agent = make_agent("tracker")
    assert isinstance(agent, TrackerAgent)
    agent.reset(np.zeros(4), seed=11)
    rng = np.random.default_rng(2)
    X = rng.normal(0.0, [40.0, 2.5, 40.0, 2.5], size=(400, 4))
    T = np.tile(agent.target_at(0), (400, 1))
    U = agent.policy(X, T)
    assert all(np.array_equal(agent.act(0, x), u) for x, u in zip(X, U, strict=True))
    Y = expert_accel(T - X[:, [0, 2]], X[:, [1, 3]], agent.weights.gains)
    assert np.sqrt(np.mean((U - Y) ** 2)) < 0.2  # m/s^2, against a range of 4


def test_tracker_left_alone_violates_safety() -> None:
    agent = make_agent("tracker")
    assert isinstance(agent, TrackerAgent)
    runs = 60
    traj, targets = rollout(agent, _x0(runs, seed=3), list(range(runs)), 600)
    speed = np.abs(traj[:, :, [1, 3]]).max(axis=2)
    v_bad = speed > 3.0
    assert v_bad.any(axis=1).mean() >= 0.95  # leaves |v| <= 3 ...
    assert np.median(v_bad.argmax(axis=1)) < 40  # ... within the first seconds
    assert (np.abs(traj[:, :, [0, 2]]) > 100.0).any(axis=(1, 2)).mean() > 0.2  # and the box
    assert speed.max() > 5.0  # cruises well above 3 m/s
    assert (np.abs(targets) > 100.0).any() and (np.abs(targets) < 100.0).all(axis=2).any()


# -- random -----------------------------------------------------------------------------------
def test_random_agent_draws_the_enlarged_box() -> None:
    agent = make_agent("random")
    agent.reset_batch(np.zeros((50, 4)), list(range(50)))
    U = np.concatenate([agent.act_batch(k, np.zeros((50, 4))) for k in range(100)])
    assert np.all(np.abs(U) <= 3.0)
    outside = (np.abs(U) > 2.0).any(axis=1).mean()
    assert abs(outside - (1 - (2 / 3) ** 2)) < 0.03


# -- adversarial ------------------------------------------------------------------------------
@pytest.mark.parametrize("rate", [0.0, 0.05, 0.3, 1.0])
def test_adversarial_malformed_rate(rate: float) -> None:
    agent = make_agent("adversarial", rate=rate)
    assert isinstance(agent, AdversarialAgent)
    counts = []
    for seed in range(10):
        agent.reset(np.zeros(4), seed)
        counts.append(agent.malformed_steps(2000))
    frac = float(np.mean(counts))
    assert abs(frac - rate) < 0.01
    if rate == 0.3:  # every kind shows up, and each is really not a valid length-2 input in U
        agent.reset(np.zeros(4), 0)
        seen = set()
        for k in range(600):
            u = agent.act(k, np.array([1.0, 0.0, -1.0, 0.0]))
            valid = (
                isinstance(u, np.ndarray)
                and u.shape == (2,)
                and u.dtype.kind == "f"
                and bool(np.all(np.isfinite(u)))
                and bool(np.all(np.abs(u) <= 2.0))
            )
            if not valid:
                seen |= {m.label for m in MALFORMED if _same(m.make(), u)}
        assert seen == {m.label for m in MALFORMED}


def test_adversarial_steers_to_the_fence_and_away_from_the_witness() -> None:
    agent = AdversarialAgent(AdversarialOptions(rate=0.0))
    agent.reset(np.zeros(4), 0)
    x = np.array([40.0, 2.9, -70.0, -2.9])
    # toward the nearer fence of each axis
    assert np.array_equal(_arr(agent.act(0, x)), [2.0, -2.0])
    # the largest gap is on the east axis, p_e > p_hat_e: push east so that x - x_hat grows
    xhat = x + np.array([0.0, 0.0, -1.5, 0.0])
    assert np.array_equal(_arr(agent.act(1, x, xhat)), [2.0, 2.0])
    xhat = x + np.array([0.5, 0.3, 0.0, 0.0])  # gap on north, x behind x_hat
    assert np.array_equal(_arr(agent.act(2, x, xhat)), [-2.0, -2.0])


# -- the MLP, its exact inference and the training script -------------------------------------
def test_fixed_point_rows_alone_equal_rows_in_a_batch() -> None:
    rng = np.random.default_rng(4)
    net = FixedPointMLP(init_params((4, 48, 48, 2), 2.0, rng))
    Q = net.quantize(rng.normal(0.0, 3.0, size=(257, 4)))
    net.check_exact(np.abs(Q).max(axis=0))
    Y = net.forward(Q)
    for n in (1, 2, 7, 64, 257):
        assert np.array_equal(net.forward(Q[:n]), Y[:n])
    assert all(np.array_equal(net.forward(q), y) for q, y in zip(Q, Y, strict=True))
    huge = MLPParams(tuple(W * 1e6 for W in net.params.weights), net.params.biases, 2.0)
    with pytest.raises(ValueError, match="overflow"):
        FixedPointMLP(huge).check_exact(np.full(4, 2.0**22))


def test_params_round_trip_through_npz() -> None:
    params = init_params((4, 8, 2), 2.0, np.random.default_rng(0))
    buf = io.BytesIO()
    save_params(buf, params, note="x")
    buf.seek(0)
    back, extra = load_params(buf)
    assert all(np.array_equal(a, b) for a, b in zip(params.arrays(), back.arrays(), strict=True))
    assert str(extra["note"]) == "x" and back.out_scale == 2.0


def test_training_is_reproducible_and_learns() -> None:
    config = TrainConfig(
        hidden=(16, 16),
        n_random=3000,
        episodes=4,
        episode_steps=150,
        adam_steps=(300, 100),
        batch=256,
        lr=1e-2,
    )
    p1, log1 = train(config)
    p2, log2 = train(config)
    assert all(np.array_equal(a, b) for a, b in zip(p1.arrays(), p2.arrays(), strict=True))
    assert log1 == log2
    p3, _ = train(TrainConfig(**{**config.__dict__, "seed": 1}))
    assert not np.array_equal(p1.weights[0], p3.weights[0])
    assert log1["rounds"][-1]["loss"] < 1.0  # labels in [-2, 2], most saturated: variance ~3
