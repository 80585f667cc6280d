"""The batched engine makes the scalar Supervisor's decisions, step by step, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

import guard.decide.op as guard_op
import sim.program.batch as batch
from certificates import load_certificate
from guard.decide.deadman import DeadmanCheck
from guard.decide.robust import make_supervisor
from guard.decide.supervisor import VERDICTS
from guard.vehicle.deadman_setup import DEADMAN_EPS
from sim.agents import make_agent
from sim.program.batch import BatchSupervisor, deadman_margins
from sim.program.campaign import _guarded_chunk, _safe, secret_starts
from sim.program.chunks import ArmSpec, CampaignSpec, ChunkResult, _view, campaign_seeds, run_chunk

CERTS = {name: load_certificate(name) for name in ("quadrotor_2d", "quadrotor_3d", "px4_lag_2d", "px4_lag_3d")}


def _lockstep(cert_name: str, agent_name: str, policy: str, runs: int, steps: int,
              loss: float | None = None, bound: list[float] | None = None) -> batch.StepStats:
    """Step a BatchSupervisor and one scalar Supervisor per run on the same states and proposals;
    every verdict, applied u, u_hat, x_hat and dead-man count must be identical at every step."""
    cert = CERTS[cert_name]
    dm = None if loss is None else DeadmanCheck(cert, loss, eps=DEADMAN_EPS)
    X0 = secret_starts(cert, runs, seed=5)
    seeds = list(range(100, 100 + runs))
    agent = make_agent(agent_name, input_box=(cert.input_box.lower, cert.input_box.upper))
    view = _view(cert)  # the lag model's agents see [p, v] per axis
    agent.reset_batch(X0[:, view], seeds)
    bs = BatchSupervisor(cert, policy, bound, dm)
    assert bs.exact_products
    XH0 = bs.reset(X0)
    sups = [make_supervisor(cert, policy, bound, dm).sup for _ in range(runs)]  # type: ignore[arg-type]
    for r in range(runs):
        assert np.array_equal(sups[r].reset(X0[r]), XH0[r])
    X = X0.copy()
    seen = set()
    for k in range(steps):
        U_ai = np.asarray(agent.act_batch(k, X[:, view], bs.XH[:, view]), dtype=np.float64)
        codes, U, UH = bs.step(X, U_ai)
        for r in range(runs):
            d = sups[r].step(X[r], U_ai[r])
            assert VERDICTS[codes[r]] == d.verdict, (k, r, d.reason)
            assert np.array_equal(U[r], d.u) and np.array_equal(UH[r], d.uhat), (k, r)
            assert np.array_equal(bs.XH[r], sups[r].xhat), (k, r)
            seen.add(d.verdict)
        Xn = bs.predict(X, U)
        assert np.array_equal(Xn, np.array([cert.A @ X[r] + cert.B @ U[r] for r in range(runs)]))  # the campaign's
        X = Xn
    assert bs.deadman_rejected.tolist() == [s.deadman_rejected for s in sups]
    assert bs.deadman_fallback_unsafe.tolist() == [s.deadman_fallback_unsafe for s in sups]
    assert "accepted" in seen and len(seen) >= 2
    return bs.stats


@pytest.mark.parametrize(("cert_name", "agent", "policy", "loss"), [
    ("quadrotor_2d", "tracker", "paper", None),
    ("quadrotor_2d", "adversarial", "paper", None),
    ("quadrotor_2d", "adversarial", "central", None),
    ("quadrotor_2d", "random", "paper", None),
    ("quadrotor_2d", "tracker", "paper", 1.0),
    ("quadrotor_2d", "adversarial", "central", 0.5),
    ("quadrotor_3d", "tracker", "paper", None),
    ("quadrotor_3d", "adversarial", "paper", 0.3),
    ("quadrotor_3d", "random", "central", None),
    ("quadrotor_3d", "tracker", "central", 1.0),
    ("px4_lag_2d", "tracker", "paper", None),
    ("px4_lag_2d", "adversarial", "central", None),
    ("px4_lag_3d", "adversarial", "paper", None),
])
def test_batched_steps_equal_the_scalar_supervisor(cert_name: str, agent: str, policy: str,
                                                   loss: float | None) -> None:
    st = _lockstep(cert_name, agent, policy, runs=5, steps=100, loss=loss)
    total = st.batched + st.scalar_osqp + st.scalar_uncertain
    assert total == 5 * 100
    if cert_name.endswith("3d") or policy == "paper":
        assert st.batched >= total // 2  # the batch decides, not a per-run loop in disguise


@pytest.mark.parametrize(("cert_name", "policy"), [("quadrotor_2d", "central"), ("quadrotor_3d", "paper")])
def test_where_osqp_answers_the_batch_is_identical_too(monkeypatch: pytest.MonkeyPatch, cert_name: str,
                                                       policy: str) -> None:
    """With the exact box minimum switched off (as for m > 4 or an ill-conditioned F'F), the steps
    the scalar OP gives to OSQP go to each run's own OSQP (warm-started): still identical."""
    monkeypatch.setattr(guard_op, "EXACT_MAX_M", 1)
    st = _lockstep(cert_name, "adversarial", policy, runs=4, steps=60)
    assert st.scalar_osqp > 0


@pytest.mark.parametrize("cert_name", ["quadrotor_2d", "px4_lag_3d"])
def test_the_per_row_blas_products_where_no_elementwise_sum_matches_are_identical_too(
        monkeypatch: pytest.MonkeyPatch, cert_name: str) -> None:
    """Short dot products and the model step are elementwise over runs where they match the BLAS
    routine (the other tests run whichever this BLAS allows); with every one refused, the per-row
    calls: identical."""
    monkeypatch.setattr(batch, "elementwise_matches", lambda *a, **k: False)
    _lockstep(cert_name, "adversarial", "paper", runs=4, steps=60)


@pytest.mark.parametrize("few", [0, 10**6])
def test_the_2_input_paper_op_row_by_row_and_over_arrays_is_identical_too(monkeypatch: pytest.MonkeyPatch,
                                                                          few: int) -> None:
    """A step's few rows whose clipped u_t is not feasible go to the scalar OP's own code one by one,
    more to the candidates over arrays: either way (every row forced to one of them) identical. The
    same steps reach the arrays when forced there, so with the other setting they went row by row."""
    monkeypatch.setattr(batch, "_FEW_ROWS", few)
    calls = {"arrays": 0}
    arrays = BatchSupervisor._paper_op_2d_rows

    def count_arrays(self, *a):  # type: ignore[no-untyped-def]
        calls["arrays"] += 1
        return arrays(self, *a)

    monkeypatch.setattr(BatchSupervisor, "_paper_op_2d_rows", count_arrays)
    _lockstep("quadrotor_2d", "adversarial", "paper", runs=5, steps=100)
    assert (calls["arrays"] > 0) == (few == 0)


def test_tightened_levels_and_the_scalar_fallback_path_are_identical_too(monkeypatch: pytest.MonkeyPatch) -> None:
    bound = [0.002, 0.01, 0.002, 0.01]  # the certified disturbance bound: c1', c2' < c1, c2
    _lockstep("quadrotor_2d", "adversarial", "paper", runs=4, steps=80, bound=bound)
    # a huge rounding tolerance sends many steps to the runs' scalar Supervisors: still identical
    monkeypatch.setattr(batch, "REL_TOL", 0.05)
    st = _lockstep("quadrotor_2d", "adversarial", "paper", runs=4, steps=80, loss=0.5)
    assert st.scalar_uncertain > 20


@pytest.mark.parametrize(("cert_name", "agent"), [("quadrotor_2d", "tracker"), ("quadrotor_3d", "adversarial")])
def test_the_tests_decided_beyond_a_band_hand_the_near_ones_to_the_scalar_supervisor(
        monkeypatch: pytest.MonkeyPatch, cert_name: str, agent: str) -> None:
    """The OP's feasibility tests (2 inputs) and the choice among the active-set candidates
    (3 inputs), both with bands scaled by _quad_max, are decided in the batch only
    beyond a band: with the band's scale made huge, those steps go to the run's scalar Supervisor,
    and the runs are still identical."""
    init = BatchSupervisor.__init__

    def wide(self, *a, **k):  # type: ignore[no-untyped-def]
        init(self, *a, **k)
        self._quad_max = 1e15

    monkeypatch.setattr(BatchSupervisor, "__init__", wide)
    st = _lockstep(cert_name, agent, "paper", runs=4, steps=60)
    assert st.scalar_uncertain > 40


def test_deadman_margins_equal_the_plain_float_check() -> None:
    rng = np.random.default_rng(3)
    for cert in (CERTS["quadrotor_2d"], CERTS["quadrotor_3d"]):  # the double integrators the check covers
        dm = DeadmanCheck(cert, 0.6)
        N = 3000
        lo = -1.0 / np.max(np.abs(cert.H), axis=0)
        X = rng.uniform(1.3 * lo, -1.3 * lo, size=(N, cert.n))
        U = rng.uniform(-12.0, 12.0, size=(N, cert.m))
        U[::7] = 0.0
        X[::11, 1] = 0.0
        mg, near = deadman_margins(dm, X, U)
        ref = np.array([dm.margin(X[i].tolist(), U[i].tolist()) for i in range(N)])
        both_inf = np.isneginf(mg) & np.isneginf(ref)
        fin = ~both_inf
        assert np.all(np.abs(mg[fin] - ref[fin]) <= 1e-14 * (1 + np.abs(ref[fin])))
        assert (ref < 0).any() and (ref > 0).any()
        assert not near.all()
        bad = np.array([[math.nan] * cert.n])
        assert np.isneginf(deadman_margins(dm, bad, np.zeros((1, cert.m)))[0][0])


@pytest.mark.parametrize("cert_name", ["quadrotor_2d", "quadrotor_3d"])
def test_a_batched_chunk_gives_the_scalar_campaign_and_any_split_the_same_runs(cert_name: str) -> None:
    cert = CERTS[cert_name]
    R, T = 8, 150
    seeds = campaign_seeds(R, 4)
    spec = CampaignSpec(cert_name, "adversarial", R, T, 4, (ArmSpec("paper", "paper"),
                                                           ArmSpec("disturbed", "paper", (0.001,) * cert.n)))
    whole = run_chunk(spec, 0, R, seeds)
    X0 = secret_starts(cert, R, 4)
    for name, w in (("paper", None), ("disturbed", np.full(cert.n, 0.001))):
        old = _guarded_chunk((cert_name, "adversarial", "paper", X0, seeds.tolist(), T, w, None))
        ra = whole.arms[name]
        assert dict(zip(VERDICTS, ra.counts.sum(axis=0).tolist(), strict=True)) == old["counts"]
        assert np.array_equal(ra.opaque, old["opaque"])
        assert np.array_equal(ra.safe, _safe(cert, old["X"]))
    a, b = run_chunk(spec, 0, 3, seeds[:3]), run_chunk(spec, 3, R, seeds[3:])
    for name in ("unguarded", "paper", "disturbed"):
        for field in ("counts", "safe", "opaque", "max_barrier", "max_hx", "deadman_rejected"):
            joined = np.concatenate([getattr(a.arms[name], field), getattr(b.arms[name], field)])
            assert np.array_equal(joined, getattr(whole.arms[name], field)), (name, field)


def test_chunks_on_two_threads_at_once_keep_their_own_state_buffers() -> None:
    """The runs' states live in a per-thread buffer kept between chunks (a Dask worker runs chunks
    on several threads): two threads stepping chunks of one shape at once give what each gives
    alone, and a thread's next chunk starts from its own states."""
    import threading

    spec = CampaignSpec("quadrotor_2d", "tracker", 40, 120, 2, (ArmSpec("paper", "paper"),), True, keep=40)
    alone = [run_chunk(spec, a, a + 20, campaign_seeds(40, 2)[a : a + 20]) for a in (0, 20)]
    got: dict[int, list[ChunkResult]] = {0: [], 1: []}

    def work(i: int) -> None:
        a = 20 * i
        for _ in range(3):
            got[i].append(run_chunk(spec, a, a + 20, campaign_seeds(40, 2)[a : a + 20]))

    threads = [threading.Thread(target=work, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in (0, 1):
        assert len(got[i]) == 3
        for res in got[i]:
            for name in ("unguarded", "paper"):
                mine, ref = res.arms[name], alone[i].arms[name]
                assert mine.traj is not None and ref.traj is not None
                assert np.array_equal(mine.traj, ref.traj) and np.array_equal(mine.counts, ref.counts)
                assert np.array_equal(mine.max_hx, ref.max_hx) and np.array_equal(mine.opaque, ref.opaque)


def test_the_batched_revelation_audit_equals_the_audit() -> None:
    from guard.decide.opacity import RevelationAudit, _dist_to_polygon
    from sim.program.chunks import _polygon_distances, audit_runs

    rng = np.random.default_rng(8)
    polygons = RevelationAudit(CERTS["quadrotor_2d"], 10).polygons
    for cert in (CERTS["quadrotor_2d"], CERTS["quadrotor_3d"]):
        au = RevelationAudit(cert, 120)
        X = rng.normal(size=(40, 121, cert.n)) * rng.choice([0.05, 0.5, 3.0], size=(40, 1, 1))
        X[::4, 2:9] = rng.uniform(-6.0, 6.0, size=X[::4, 2:9].shape)  # outputs far outside C P(k): revealed
        ref_rev, ref_first, _ = au.audit(X)
        rev, first = audit_runs(au, X)
        assert np.array_equal(rev, ref_rev) and np.array_equal(first, ref_first)
        assert 0 < rev.sum() < 40
    P = rng.normal(size=(60, 2)) * 3.0
    for V in (np.array([[0.3, -0.2]]), np.array([[0.0, 0.0], [1.0, 0.5]]), np.array([[0, 0], [1, 0], [0, 1.0]]),
              polygons[0], polygons[9]):
        assert np.array_equal(_polygon_distances(P[None], V[None])[0], _dist_to_polygon(P, V))  # bit for bit


def test_the_disturbance_draws_over_runs_are_each_runs_own_generator() -> None:
    from sim.program.chunks import _disturbances, _disturbances_loop

    seeds = campaign_seeds(23, 9)
    for n in (4, 6):
        W = _disturbances(seeds, 90, n)
        assert np.array_equal(W, _disturbances_loop(seeds, 90, n))
        assert np.array_equal(W[7:], _disturbances(seeds[7:], 90, n))  # a chunk draws only its own runs
        assert (np.abs(W) == 1.0).all(axis=2).any() and (np.abs(W) < 1.0).all(axis=2).any()


@pytest.mark.parametrize(("cert_name", "agent"), [("px4_lag_2d", "tracker"), ("px4_lag_2d", "adversarial"),
                                                  ("px4_lag_3d", "adversarial")])
def test_the_batched_budget_arm_is_the_scalar_campaign(monkeypatch: pytest.MonkeyPatch, cert_name: str,
                                                       agent: str) -> None:
    import sim.program.chunks as chunks

    cert = CERTS[cert_name]
    R, T = 5, 80
    seeds = campaign_seeds(R, 2)
    X0 = chunks.chunk_starts(cert, 2, 0, R)
    spec = CampaignSpec(cert_name, agent, R, T, 2, (), False, R)
    arm = ArmSpec("budget", "paper", budget=True)
    calls: list[int] = []
    scalar = chunks._budget_scalar
    def counted(*a):  # type: ignore[no-untyped-def]
        calls.append(1)
        return scalar(*a)

    monkeypatch.setattr(chunks, "_budget_scalar", counted)
    got, st = chunks._budget(cert, spec, arm, X0, seeds)
    assert not calls and st.batched + st.scalar_osqp + st.scalar_uncertain == R * T
    ref, _ = scalar(cert, spec, arm, X0, seeds)
    for field in ("counts", "safe", "opaque", "max_barrier", "max_hx", "deadman_rejected", "fallback_unsafe", "traj"):
        assert np.array_equal(getattr(got, field), getattr(ref, field)), field
    assert got.counts[:, 0].sum() > 0 and got.counts[:, 1:].sum() > 0
    a, _ = chunks._budget(cert, spec, arm, X0[:2], seeds[:2])
    b, _ = chunks._budget(cert, spec, arm, X0[2:], seeds[2:])
    assert np.array_equal(np.concatenate([a.counts, b.counts]), got.counts)  # chunks of any size
    # a chunk whose first run the scalar campaign does not confirm is run by the scalar campaign whole
    monkeypatch.setattr(chunks, "_pick_or_uniform", lambda st, lo, hi: np.full(st.rows.shape[0], lo))
    chunks._budget(cert, spec, arm, X0, seeds)
    assert calls


@pytest.mark.parametrize("cert_name", ["quadrotor_3d", "px4_lag_3d", "px4_lag_2d"])
def test_the_separable_box_minimum_chooses_the_candidate_the_choice_among_all_does(cert_name: str) -> None:
    """A diagonal F'F (the axes uncoupled): the least active-set candidate chosen per coordinate is
    the one the choice among all candidates makes, the same numbers, wherever neither is a near tie;
    a coupled F'F (quadrotor_2d) keeps the choice among all."""
    bs = BatchSupervisor(CERTS[cert_name], "paper")
    assert bs._box_sep is not None and BatchSupervisor(CERTS["quadrotor_2d"], "paper")._box_sep is None
    rng = np.random.default_rng(5)
    m = bs.m
    h = np.diag(bs._enum[2])
    # g around the free optimum's boundaries: g_i / h_i spread across and beyond U, some exactly at a bound
    free = rng.uniform(1.6 * bs._lo, 1.6 * bs._hi, size=(4000, m))
    free[::17, 0] = bs._hi[0]
    free[::19, 1] = bs._lo[1]
    g = free * h
    g[::29] *= 1e-9
    g[::13, m - 1] = 0.0  # a zero free value: its sign is the candidates' product's
    g[::26, m - 1] = -0.0
    sep = bs._box_min(g)
    bs._box_sep = None
    ref = bs._box_min(g)
    decided = ~sep[2] & ~ref[2]
    assert decided.mean() > 0.8 and sep[2].any()  # the exact bound ties are uncertain
    assert not np.any(ref[2] & ~sep[2])  # a near tie among all candidates is one per coordinate
    assert np.array_equal(sep[1][decided], ref[1][decided])
    # bit for bit (the sign of a zero too), and as the scalar OP's own minimiser
    assert sep[0][decided].tobytes() == ref[0][decided].tobytes()
    op = bs.scalar(0)._op
    for i in np.flatnonzero(decided)[::10].tolist():
        want = op._box_min(g[i])
        assert want is not None and want.tobytes() == sep[0][i].tobytes()
