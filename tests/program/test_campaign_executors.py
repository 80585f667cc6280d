"""The campaign JSON is the same with every executor, worker count and chunk size; a dead worker
loses only its chunk; per-run results as JSON lines."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from guard.decide.supervisor import VERDICTS
from sim.program.campaign import _guarded_chunk, run_campaign, run_guarded, secret_starts
from sim.program.chunks import DIE_ONCE_ENV, campaign_seeds

BASE: dict[str, Any] = dict(cert_name="quadrotor_2d", agent_name="adversarial", runs=6, steps=40, seed=2,
                            policies=("paper", "central"), quiet=True, loss_timeout=0.5)


def _public(res: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in res.items() if not k.startswith("_") and k != "seconds"}


@pytest.fixture(scope="module")
def reference() -> dict[str, Any]:
    return _public(run_campaign(**BASE, executor="local", chunk_size=6))


def test_chunk_sizes_and_local_processes_with_a_dead_worker_give_the_same_json(
        reference: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert _public(run_campaign(**BASE, executor="local", chunk_size=2)) == reference
    marker = tmp_path / "die"
    marker.write_text("")
    monkeypatch.setenv(DIE_ONCE_ENV, str(marker))
    res = run_campaign(**BASE, executor="processes", workers=2, chunk_size=3)
    assert not marker.exists()  # a worker did die (os._exit) on its chunk, which was run again
    assert _public(res) == reference


def test_a_dask_localcluster_gives_the_same_json_and_retries_a_dead_workers_chunk(
        reference: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("distributed")
    marker = tmp_path / "die"
    marker.write_text("")
    monkeypatch.setenv(DIE_ONCE_ENV, str(marker))  # inherited by the cluster's worker processes
    res = run_campaign(**BASE, executor="dask", workers=2, chunk_size=4)
    assert not marker.exists()
    assert _public(res) == reference
    monkeypatch.delenv(DIE_ONCE_ENV)
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0",
                      host="127.0.0.1", scheduler_port=0) as cluster:  # an existing scheduler, by address
        port = int(cluster.scheduler_address.rsplit(":", 1)[1])
        res = run_campaign(**BASE, executor=f"dask://127.0.0.1:{port}", chunk_size=5)
    assert _public(res) == reference


def _worker_environment(name: str) -> tuple[str | None, str | None]:
    import os

    return os.environ.get(name), os.environ.get("OPENBLAS_NUM_THREADS")


def test_the_localclusters_workers_keep_glibcs_dynamic_mmap_threshold(monkeypatch: pytest.MonkeyPatch) -> None:
    """The Nanny's default MALLOC_TRIM_THRESHOLD_ (which turns the dynamic mmap threshold off) is
    not given to the workers --executor dask starts; the one-thread BLAS limit is. Also when an
    earlier Nanny of this process left it in os.environ, which is as it was afterwards."""
    pytest.importorskip("distributed")
    from sim.program.executors import _dask

    for left in (None, "65536"):
        if left is None:
            monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
        else:
            monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", left)
        got: dict[int, Any] = {}
        _dask(_worker_environment, [("MALLOC_TRIM_THRESHOLD_",)], None, 1, got.__setitem__)
        assert got == {0: (None, "1")}
        assert os.environ.get("MALLOC_TRIM_THRESHOLD_") == left


def test_the_figures_are_the_scalar_campaigns(reference: dict[str, Any]) -> None:
    """Table I's figures from the batched engine equal those of the scalar Supervisor, run by run."""
    from certificates import load_certificate

    cert = load_certificate("quadrotor_2d")
    X0 = secret_starts(cert, BASE["runs"], BASE["seed"])
    seeds = campaign_seeds(BASE["runs"], BASE["seed"]).tolist()
    for key, pol in (("guarded", "paper"), ("guarded_central", "central")):
        arm = run_guarded("quadrotor_2d", "adversarial", pol, X0, seeds, BASE["steps"], workers=1)
        old = arm.summary(True)
        assert {k: reference[key][k] for k in old} == old
    dm = _guarded_chunk(("quadrotor_2d", "adversarial", "paper", X0, seeds, BASE["steps"], None, 0.5))
    total = sum(dm["counts"].values())
    assert reference["guarded_deadman"]["accepted_pct"] == round(100.0 * dm["counts"]["accepted"] / total, 2)
    assert reference["guarded_deadman"]["deadman_rejected_pct"] == round(100.0 * dm["deadman"]["rejected"] / total, 2)


def test_cli_runs_out_jsonl_and_executor_errors(tmp_path: Path) -> None:
    out, rows = tmp_path / "c.json", tmp_path / "runs.jsonl"
    r = subprocess.run([sys.executable, "-m", "sim", "campaign", "--runs", "5", "--steps", "40", "--seed", "1",
                        "--agent", "random", "--witness-policy", "paper", "--quiet", "--chunk-size", "2",
                        "--json", str(out), "--runs-out", str(rows)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    lines = [json.loads(x) for x in rows.read_text().splitlines()]
    assert [(x["arm"], x["run"]) for x in lines] == [(a, i) for i in range(5) for a in ("unguarded", "paper")]
    assert [x["seed"] for x in lines[::2]] == campaign_seeds(5, 1).tolist()
    g = [x for x in lines if x["arm"] == "paper"]
    assert all(sum(x[v] for v in VERDICTS) == 40 for x in g)
    acc = sum(x["accepted"] for x in g)
    assert res["guarded"]["accepted_pct"] == round(100.0 * acc / 200, 2)
    assert all(x["max_hx"] <= 1.0 and x["max_barrier"] <= 0.0 for x in g)
    assert res["unguarded"]["revealed_pct"] == round(100.0 * sum(x["revealed"] for x in lines[::2]) / 5, 2)
    lo, hi = res["guarded"]["ci95"]["accepted_pct"]
    assert lo <= res["guarded"]["accepted_pct"] <= hi and res["guarded"]["ci95"]["runs"] == 5
    for bad, msg in ((["--executor", "yarn"], "--executor"), (["--executor", "dask://nohost"], "dask://HOST:PORT"),
                     (["--chunk-size", "0"], "--chunk-size"),
                     (["--json", str(tmp_path / "no" / "c.json")], "does not exist"),
                     (["--runs-out", str(tmp_path)], "is a folder"),
                     (["--plot", str(tmp_path / "no" / "p.png")], "--plot")):
        r = subprocess.run([sys.executable, "-m", "sim", "campaign", "--runs", "2", "--steps", "3", "--quiet", *bad],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and msg in r.stderr and r.stderr.count("\n") <= 2, (bad, r.stderr)
        assert r.stdout == "", bad  # refused before the campaign ran
    assert not (tmp_path / "no").exists()


def test_runs_out_parquet_holds_the_json_lines_rows_typed(tmp_path: Path) -> None:
    """--runs-out FILE.parquet: the same rows as FILE.jsonl, in the same order, over several chunks,
    with one schema (nulls where an arm has no such figure), read back with pyarrow."""
    pq = pytest.importorskip("pyarrow.parquet")  # the parquet extra (in the test extra)
    common = [sys.executable, "-m", "sim", "campaign", "--runs", "5", "--steps", "40", "--seed", "3",
              "--agent", "adversarial", "--witness-policy", "paper", "--loss-timeout", "0.5", "--quiet",
              "--chunk-size", "2"]
    for extra in ([], ["--guarded-only"]):
        jl, pqf = tmp_path / "r.jsonl", tmp_path / "r.parquet"
        for f in (jl, pqf):
            r = subprocess.run([*common, *extra, "--runs-out", str(f)], capture_output=True, text=True, timeout=300)
            assert r.returncode == 0, r.stderr
        lines = [json.loads(x) for x in jl.read_text().splitlines()]
        table = pq.read_table(pqf)
        assert table.to_pylist() == lines and len(lines) == 5 * (2 if extra else 3)
        types = {f.name: str(f.type) for f in table.schema}
        assert types["accepted"] == "int64" and types["revealed"] == "bool" and types["max_hx"] == "double"
        assert table.column("revealed").null_count == 5 * 2  # the two guarded arms


def test_each_arm_of_a_chunk_is_a_job_and_a_run_is_counted_when_all_its_arms_are_done(
        tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """The jobs are the chunk's arms (the guarded ones first); their results, merged, are the
    whole chunk's, array for array; on two workers a campaign of one chunk still uses both; the
    progress counts runs, each once every arm of it is done, and the per-run rows stay in run order."""
    from sim.program.campaign import _arm_specs, arm_parts, default_chunk, run_specs
    from sim.program.chunks import CampaignSpec, run_chunk

    arms = _arm_specs(("paper", "central"), None, 0.5, False, "sim")
    spec = CampaignSpec("quadrotor_2d", "adversarial", 4, 30, 3, arms, True, 0)
    parts = arm_parts(spec)
    assert [(p.unguarded, [a.name for a in p.arms]) for p in parts] == [
        (False, ["paper"]), (False, ["central"]), (False, ["deadman"]), (True, [])]
    seeds = campaign_seeds(4, 3)
    whole = run_chunk(spec, 0, 4, seeds)
    merged: dict[str, Any] = {}
    for p in parts:
        merged.update(run_chunk(p, 0, 4, seeds).arms)
    assert sorted(merged) == sorted(whole.arms)
    for name, ra in whole.arms.items():
        for field in ("counts", "safe", "opaque", "revealed", "first_reveal", "max_barrier", "max_hx",
                      "deadman_rejected", "fallback_unsafe"):
            a, b = getattr(ra, field), getattr(merged[name], field)
            assert (a is None and b is None) or (a.tobytes() == b.tobytes()), (name, field)
    # Table I on two workers: one chunk, whose two arms are the two workers' jobs; more workers,
    # smaller chunks (a job per worker at least); a large campaign's chunks stay at 1000 runs
    assert default_chunk(300, "local", 2, 2) == 300 == default_chunk(300, "processes", 2, 2)
    assert default_chunk(300, "processes", 2, 3) == 300 and default_chunk(300, "dask", 8, 2) == 75
    assert default_chunk(10**5, "processes", 2, 2) == 1000 and default_chunk(10**5, "dask", 8, 4) == 1000
    rows_local, rows_proc = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    capfd.readouterr()
    tot_local = run_specs([spec], "local", 1, 3, quiet=False, runs_out=str(rows_local))[0]
    err = capfd.readouterr().err
    assert "campaign runs" in err and "4/4" in err and "/16" not in err, err  # not a tty: the last line only
    tot_proc = run_specs([spec], "processes", 2, 1, quiet=True, runs_out=str(rows_proc))[0]
    assert rows_local.read_bytes() == rows_proc.read_bytes()
    lines = [json.loads(x) for x in rows_local.read_text().splitlines()]
    assert [(x["run"], x["arm"]) for x in lines] == [
        (i, a) for i in range(4) for a in ("unguarded", "paper", "central", "deadman")]
    for name in whole.arms:
        assert tot_local[name].counts == tot_proc[name].counts and tot_local[name].runs == 4
