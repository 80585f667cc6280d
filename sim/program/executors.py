"""Where the chunks of a campaign run: this process, local worker processes, or a Dask cluster.

``--executor local`` (default) runs the chunks one after another here; ``processes`` spreads them
over ``--workers`` local processes; ``dask`` starts a Dask LocalCluster of ``--workers`` worker
processes; ``dask://HOST:PORT`` submits them to an existing Dask distributed scheduler (its workers
need safesec installed, the same version). Every executor returns the chunk results in chunk
order, so what is computed from them does not depend on the executor.

Failures: a chunk whose worker dies (killed, out of memory) is run again, up to ``RETRIES`` times;
the chunks already finished are kept. With ``processes`` a dead worker breaks the pool, which is
rebuilt for the unfinished chunks; Dask reschedules the lost task by itself (``retries``).
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from functools import lru_cache
from typing import Any

from certificates.errors import ConfigError

__all__ = ["EXECUTORS", "RETRIES", "limit_blas_threads", "parse_executor", "run_jobs"]

EXECUTORS = ("local", "processes", "dask", "dask://HOST:PORT")
RETRIES = 3
Progress = Callable[[int, int], None]


@lru_cache(maxsize=1)
def limit_blas_threads() -> bool:
    """One BLAS thread in this process: a campaign's products are small (tens of rows), and a
    multi-threaded BLAS on a shared machine spends more on waking threads than on the products
    (a (300, 64) x (64, 64) product measured 11 ms with threads against 0.16 ms without, under
    load). Results do not change (each element is the same dot product). True if it was set."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # for processes started from here
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            libs = sorted({p for p in (ln.split()[-1] for ln in fh if ln.strip()) if "openblas" in p.lower()
                           and ".so" in p})
    except OSError:
        return False
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(1)
                return True
    return False


def parse_executor(text: str) -> tuple[str, str | None]:
    """('local' | 'processes' | 'dask', scheduler address or None); ConfigError otherwise."""
    if text in ("local", "processes", "dask"):
        return text, None
    if text.startswith("dask://"):
        hostport = text[len("dask://"):]
        host, sep, port = hostport.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"--executor {text!r}: expected dask://HOST:PORT")
        return "dask", f"tcp://{host}:{port}"
    raise ConfigError(f"--executor {text!r}: choose local, processes, dask or dask://HOST:PORT")


def _job_sizes(jobs: Sequence[tuple[Any, ...]], size: Callable[[tuple[Any, ...]], int]) -> list[int]:
    return [size(j) for j in jobs]


def run_jobs(
    fn: Callable[..., Any],
    jobs: Sequence[tuple[Any, ...]],
    executor: str = "local",
    workers: int = 1,
    progress: Progress | None = None,
    size: Callable[[tuple[Any, ...]], int] = lambda j: 1,
) -> list[Any]:
    """fn(*job) for every job, results in job order. ``size(job)`` counts a job's runs for the
    progress callback (done, total)."""
    kind, address = parse_executor(executor)
    sizes = _job_sizes(jobs, size)
    total = sum(sizes)
    if kind == "local" or (kind == "processes" and (workers <= 1 or len(jobs) <= 1)):
        limit_blas_threads()
        out = []
        done = 0
        for job, sz in zip(jobs, sizes, strict=True):
            out.append(fn(*job))
            done += sz
            if progress:
                progress(done, total)
        return out
    if kind == "processes":
        return _processes(fn, jobs, workers, progress, sizes, total)
    return _dask(fn, jobs, address, workers, progress, sizes, total)


def _worker_init() -> None:
    limit_blas_threads()


def _processes(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], workers: int, progress: Progress | None,
               sizes: list[int], total: int) -> list[Any]:
    import multiprocessing as mp

    results: dict[int, Any] = {}
    attempts = [0] * len(jobs)
    done = 0
    while len(results) < len(jobs):
        pending = [i for i in range(len(jobs)) if i not in results]
        for i in pending:
            attempts[i] += 1
            if attempts[i] > RETRIES + 1:
                raise ConfigError(f"campaign chunk {i} failed {RETRIES + 1} times (its worker died each time)")
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"),
                                 initializer=_worker_init) as pool:
            futs: dict[Future[Any], int] = {pool.submit(fn, *jobs[i]): i for i in pending}
            broken = False
            while futs and not broken:
                fin, _ = wait(list(futs), return_when=FIRST_COMPLETED)
                for f in fin:
                    i = futs.pop(f)
                    try:
                        results[i] = f.result()
                    except BrokenProcessPool:
                        broken = True  # a worker died: this pool is gone; finished chunks are kept
                        continue
                    done += sizes[i]
                    if progress:
                        progress(done, total)
            if broken:
                # harvest chunks that finished before the pool broke, then rebuild for the rest
                for f, i in list(futs.items()):
                    if f.done() and f.exception() is None:
                        results[i] = f.result()
                        done += sizes[i]
                        if progress:
                            progress(done, total)
    return [results[i] for i in range(len(jobs))]


def _dask(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], address: str | None, workers: int,
          progress: Progress | None, sizes: list[int], total: int) -> list[Any]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as err:
        raise ConfigError("--executor dask needs Dask: pip install 'safesec[cluster]'") from err
    limit_blas_threads()  # also sets OPENBLAS_NUM_THREADS=1 for the LocalCluster's workers
    cluster = None
    try:
        if address is None:
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                                   dashboard_address=None, scheduler_port=0, host="127.0.0.1")
            client = Client(cluster)
        else:
            try:
                client = Client(address, timeout=30)
            except OSError as err:
                raise ConfigError(f"--executor dask://: cannot reach the scheduler at {address}: {err}") from err
        with client:
            futs = [client.submit(fn, *job, key=f"safesec-chunk-{i}-{os.getpid()}-{id(jobs)}", pure=False,
                                  retries=RETRIES) for i, job in enumerate(jobs)]
            index = {f.key: i for i, f in enumerate(futs)}
            results: dict[int, Any] = {}
            done = 0
            for f, res in as_completed(futs, with_results=True):
                i = index[f.key]
                results[i] = res
                done += sizes[i]
                if progress:
                    progress(done, total)
            return [results[i] for i in range(len(jobs))]
    finally:
        if cluster is not None:
            cluster.close()
