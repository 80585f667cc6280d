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


def run_jobs(
    fn: Callable[..., Any],
    jobs: Sequence[tuple[Any, ...]],
    executor: str = "local",
    workers: int = 1,
    consume: Callable[[int, Any], None] | None = None,
) -> list[Any]:
    """fn(*job) for every job. ``consume(i, result)`` is called as each job finishes (in any order;
    the result is then not kept) and the list returned is empty; without it the results are returned
    in job order."""
    kind, address = parse_executor(executor)
    kept: dict[int, Any] = {}

    def deliver(i: int, res: Any) -> None:
        if consume is None:
            kept[i] = res
        else:
            consume(i, res)

    if kind == "local" or (kind == "processes" and (workers <= 1 or len(jobs) <= 1)):
        limit_blas_threads()
        for i, job in enumerate(jobs):
            deliver(i, fn(*job))
    elif kind == "processes":
        _processes(fn, jobs, workers, deliver)
    else:
        _dask(fn, jobs, address, workers, deliver)
    return [kept[i] for i in range(len(jobs))] if consume is None else []


def _worker_init() -> None:
    limit_blas_threads()


def _processes(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], workers: int,
               deliver: Callable[[int, Any], None]) -> None:
    import multiprocessing as mp

    finished: set[int] = set()
    attempts = [0] * len(jobs)
    while len(finished) < len(jobs):
        pending = [i for i in range(len(jobs)) if i not in finished]
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"),
                                 initializer=_worker_init) as pool:
            futs: dict[Future[Any], int] = {}
            for i in pending:
                attempts[i] += 1  # counted when submitted (or refused): later chunks of a broken pool are not
                if attempts[i] > RETRIES + 1:
                    raise ConfigError(f"campaign chunk {i} failed {RETRIES + 1} times (its worker died each time)")
                try:
                    futs[pool.submit(fn, *jobs[i])] = i
                except BrokenProcessPool:  # a worker of this pool died before every chunk was submitted
                    break
            while futs:
                fin, _ = wait(list(futs), return_when=FIRST_COMPLETED)
                broken = False
                for f in fin:
                    i = futs.pop(f)
                    try:
                        res = f.result()
                    except BrokenProcessPool:
                        broken = True  # a worker died: this pool is gone; finished chunks are kept
                        continue
                    finished.add(i)
                    deliver(i, res)
                if broken:
                    for f, i in list(futs.items()):
                        if f.done() and not f.cancelled() and f.exception() is None:
                            finished.add(i)
                            deliver(i, f.result())
                    break  # rebuild the pool for the chunks not finished


TRIM_ENV = "MALLOC_TRIM_THRESHOLD_"

#: The Dask configuration of the LocalCluster's workers (``--executor dask``). The Nanny's default
#: environment sets MALLOC_TRIM_THRESHOLD_, and setting it turns off glibc's dynamic mmap threshold:
#: every array of 128 kB or more is then mapped and unmapped afresh (zeroed pages faulted in on each
#: use), which cost a chunk's worker about as much system time as half its user time. The workers
#: get the Nanny's thread limits without it.
LOCAL_WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
}


def _dask(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], address: str | None, workers: int,
          deliver: Callable[[int, Any], None]) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as err:
        raise ConfigError("--executor dask needs Dask: pip install 'safesec[cluster]'") from err
    limit_blas_threads()  # also sets OPENBLAS_NUM_THREADS=1 for the LocalCluster's workers
    # ":0": the scheduler's HTTP server on a free port (None would still try the default 8787)
    cluster = None
    # A Nanny writes its pre-spawn environment into this process' own os.environ before it spawns a
    # worker (distributed/nanny.py), so a LocalCluster started here before with Dask's defaults
    # left MALLOC_TRIM_THRESHOLD_ behind for every later spawn: kept out while our cluster lives
    # (a Nanny restarting a dead worker spawns again), put back after.
    trim = os.environ.pop(TRIM_ENV, None) if address is None else None
    try:
        if address is None:
            import dask

            # Our own workers: no statistical profiler (it samples every thread's stack every 10 ms,
            # taking the GIL from the chunk's thread each time) and a slower event-loop tick
            # (the Nanny hands this configuration to each worker process).
            with dask.config.set(LOCAL_WORKER_CONFIG):
                cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                                       dashboard_address=":0", scheduler_port=0, host="127.0.0.1")
            client = Client(cluster)
        else:
            try:
                client = Client(address, timeout=30)
            except OSError as err:
                raise ConfigError(f"--executor dask://: cannot reach the scheduler at {address}: {err}") from err
        with client:
            tag = f"{os.getpid()}-{id(jobs)}"
            futs = [client.submit(fn, *job, key=f"safesec-chunk-{tag}-{i}", pure=False, retries=RETRIES)
                    for i, job in enumerate(jobs)]
            index = {f.key: i for i, f in enumerate(futs)}
            for f, res in as_completed(futs, with_results=True):
                deliver(index[f.key], res)
                f.release()
    finally:
        if cluster is not None:
            cluster.close()
        if trim is not None:
            os.environ[TRIM_ENV] = trim
