"""The table-driven hidden activation of a batch gives np.tanh's integers."""

from __future__ import annotations

import numpy as np
import pytest

from sim.agents import mlp
from sim.agents.tracker import TrackerAgent


def test_quant_tanh_equals_rint_of_np_tanh_everywhere() -> None:
    q = mlp.QuantTanh()
    assert q.ok and q.margin > q.bound
    rng = np.random.default_rng(11)
    zu = 2.0 ** -(mlp.ACT_BITS + mlp.WEIGHT_BITS)
    for scale in (0.01, 0.5, 2.0, 7.0, 30.0):
        z = np.rint(rng.normal(size=200_000) * scale / zu)
        assert np.array_equal(q(z), np.rint(np.tanh(z * zu) * 2.0**mlp.ACT_BITS))
    # values whose scaled tanh lies near a half-integer: the exact fallback decides them
    k = rng.integers(-2**18, 2**18, size=5000) + 0.5
    z = np.rint(np.arctanh(k / 2.0**18) / zu) + rng.integers(-3, 4, size=5000)
    assert np.array_equal(q(z), np.rint(np.tanh(z * zu) * 2.0**mlp.ACT_BITS))
    special = np.array([np.inf, -np.inf, 1e300, -1e300, 0.0, 8.0 / zu, -8.0 / zu, 2.0**52, -(2.0**52)])
    assert np.array_equal(q(special), np.rint(np.tanh(special * zu) * 2.0**mlp.ACT_BITS))
    assert np.isnan(q(np.array([np.nan]))[0])
    # a layer fed by activations: finite, bounded pre-activations, no clipping first (beyond the table too)
    z = np.rint(np.concatenate([rng.uniform(-1000.0, 1000.0, 100_000), rng.uniform(-9.0, 9.0, 100_000)]) / zu)
    exact = np.rint(np.tanh(z * zu) * 2.0**mlp.ACT_BITS)
    assert np.array_equal(q.from_table_units(q.table_units(z), bounded=True), exact)


@pytest.mark.parametrize("path", mlp.BATCH_ACTIVATIONS)
@pytest.mark.parametrize("R", [400, 1300])
def test_a_batch_equals_each_row_alone_by_either_activation(monkeypatch, R: int, path: str) -> None:  # type: ignore[no-untyped-def]
    """400 x 64 hidden values: above QTANH_MIN_SIZE, so the batch's activation (np.tanh or the
    table, whichever this machine runs faster; here each in turn); 1300 x 64: above BLOCK_VALUES
    too, so in blocks of rows."""
    net = TrackerAgent()._net
    net.set_batch_path(path)
    rng = np.random.default_rng(12)
    assert R * 64 >= mlp.QTANH_MIN_SIZE and (R * 64 > mlp.BLOCK_VALUES) == (R > 512)
    Q = np.rint(rng.uniform(-16.0, 16.0, (R, 4)) * net.act_unit)
    C = net.b[0] + np.rint(rng.uniform(-3.0, 3.0, (R, net.b[0].shape[0])) / net.z_unit)
    fast = net.forward(Q, C)
    rows = np.array([net.forward(Q[i], C[i]) for i in range(R)])  # one row: np.tanh itself
    assert np.array_equal(fast, rows)
    # inputs within the bounds check_exact was given (the tracker's clipped features and targets):
    # the first layer is not clipped into the table either, the same integers; a NaN stays NaN
    assert net._checked_inputs
    assert np.array_equal(net.forward(Q, C, net.offset_table(C), within_checked=True), fast)
    Qn = Q.copy()
    Qn[3, 1] = np.nan
    out = net.forward(Qn, C, net.offset_table(C), within_checked=True)
    assert np.isnan(out[3]).all() and np.array_equal(np.delete(out, 3, axis=0), np.delete(fast, 3, axis=0))
    monkeypatch.setattr(mlp, "QTANH_MIN_SIZE", 10**9)
    assert np.array_equal(net.forward(Q, C), fast)


@pytest.mark.parametrize("dim", [4, 6])
def test_batch_targets_past_the_first_drawn_segments_and_backwards_equal_each_episode(dim: int) -> None:
    """The batch enters its runs' next segments over runs at once from the first drawn ones; past
    those (here beyond 16 segments) and on a step back it asks each run's schedule: the same targets
    and proposals as each episode alone."""
    rng = np.random.default_rng(13)
    R = 5
    X0 = rng.uniform(-50.0, 50.0, size=(R, dim))
    seeds = [3, 17, 99, 1234, 5]
    batch = TrackerAgent()
    batch.reset_batch(X0, seeds)
    singles = [TrackerAgent() for _ in range(R)]
    for a, x0, s in zip(singles, X0, seeds, strict=True):
        a.reset(x0, s)
    steps = [*range(0, 2600, 7), 40, 41, 2599, 10]  # past 16 segments of >= 100 steps, then back
    for k in steps:
        X = rng.uniform(-120.0, 120.0, size=(R, dim))
        U = batch.act_batch(k, X)
        assert np.array_equal(batch.targets_at(k), np.array([a.target_at(k) for a in singles]))
        assert np.array_equal(U, np.array([a.act(k, X[i]) for i, a in enumerate(singles)])), k


def test_the_batch_activation_is_measured_once_and_fixed_per_network(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The choice is one of the two, made once per process; a network keeps the path its offsets
    were given in, and a table that failed its start-up check is never chosen."""
    choice = mlp.batch_activation()
    assert choice in mlp.BATCH_ACTIVATIONS and mlp.batch_activation() == choice
    net = TrackerAgent()._net
    C = np.zeros((3, net.b[0].shape[0])) + 2.0**30
    monkeypatch.setattr(mlp, "_BATCH_ACTIVATION", "table")
    assert net.batch_path == "table"
    assert np.array_equal(net.offset_table(C), mlp._QTANH.table_units(C))
    monkeypatch.setattr(mlp, "_BATCH_ACTIVATION", "tanh")
    assert net.batch_path == "table"  # fixed on first use
    assert TrackerAgent()._net.offset_table(C)[0, 0] == 2.0**30 * net.z_unit
    with pytest.raises(ValueError, match="batch activation"):
        net.set_batch_path("fast")
    monkeypatch.setattr(mlp, "_BATCH_ACTIVATION", None)
    monkeypatch.setattr(mlp._QTANH, "ok", False)
    assert mlp.batch_activation() == "tanh"
    with pytest.raises(ValueError, match="table only if checked"):
        net.set_batch_path("table")


@pytest.mark.parametrize("dim", [4, 6])
def test_batch_stepping_on_one_step_at_a_time_equals_each_episode(dim: int) -> None:
    """Step after step within the drawn segments the batch enters only the runs whose next segment
    starts then (offsets computed a window ahead); a jump, a step back or a step past the drawn
    segments goes the general way. Proposals and targets equal each episode's throughout."""
    rng = np.random.default_rng(14)
    R = 40
    X0 = rng.uniform(-50.0, 50.0, size=(R, dim))
    seeds = list(range(100, 100 + R))
    batch = TrackerAgent()
    batch.reset_batch(X0, seeds)
    singles = [TrackerAgent() for _ in range(R)]
    for a, x0, s in zip(singles, X0, seeds, strict=True):
        a.reset(x0, s)
    steps = [*range(0, 420), 200, *range(201, 260), 1590, *range(1591, 1700), *range(3, 140)]
    for n, k in enumerate(steps):
        X = rng.uniform(-120.0, 120.0, size=(R, dim))
        U = batch.act_batch(k, X)
        assert np.array_equal(U, np.array([a.act(k, X[i]) for i, a in enumerate(singles)])), k
        if n % 37 == 0:
            assert np.array_equal(batch.targets_at(k), np.array([a.target_at(k) for a in singles])), k
