"""Where a study's trials run: in this process, on every local core (joblib with loky), or on a
Dask distributed cluster; the caller's code is the same for all three.

Optional (``pip install -e '.[study]'``): joblib and dask are imported only when a map needs
them, so neither the daemon's processes nor the client verbs load them.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterable
from typing import TypeVar

__all__ = ["SCHEDULER_ENV", "describe_executor", "map_trials"]

T = TypeVar("T")
R = TypeVar("R")

# Dask's own variable for the scheduler's address: set, it sends every map to that cluster.
SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"


def _missing(what: str, exc: ImportError) -> ImportError:
    return ImportError(
        f"{what} needs the study extra: pip install 'rigd[study]' (or -e '.[study]'): {exc}"
    )


def _address(scheduler: str | None) -> str | None:
    return scheduler or os.environ.get(SCHEDULER_ENV) or None


def describe_executor(
    workers: int | None = None, scheduler: str | None = None, items: int | None = None
) -> str:
    """Where :func:`map_trials` with these arguments (and ``items`` items) runs, in words."""
    address = _address(scheduler)
    if address:
        return f"dask cluster at {address}"
    if workers == 1 or (items is not None and items <= 1):
        return "serial (this process)"
    n = workers if workers and workers > 0 else os.cpu_count() or 1
    if items is not None:
        n = min(n, items)
    return f"{n} local worker process(es) (joblib/loky)"


def map_trials(
    fn: Callable[[T], R],
    items: Iterable[T],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[R]:
    """``[fn(x) for x in items]``, in input order, wherever the arguments say:

    - ``scheduler`` (or ``$DASK_SCHEDULER_ADDRESS``): the Dask distributed cluster at that
      address (``tcp://host:8786``), each item a task;
    - else ``workers == 1``: here, one after the other;
    - else joblib's loky processes, ``workers`` of them (None or -1: every local core).

    ``fn`` and the items must pickle (a module-level function, or a ``functools.partial`` of
    one with picklable arguments). ``progress(done, total)`` is called as results come in.
    The first exception a trial raises is raised here.
    """
    todo = list(items)
    total = len(todo)
    address = _address(scheduler)
    if progress is not None:
        progress(0, total)
    if address:
        return _map_dask(fn, todo, address, progress)
    if workers == 1 or total <= 1:
        out = []
        for k, x in enumerate(todo, 1):
            out.append(fn(x))
            if progress is not None:
                progress(k, total)
        return out
    return _map_joblib(fn, todo, workers, progress)


def _map_joblib(
    fn: Callable[[T], R],
    todo: list[T],
    workers: int | None,
    progress: Callable[[int, int], None] | None,
) -> list[R]:
    try:
        from joblib import Parallel, delayed
    except ImportError as exc:
        raise _missing("running trials in parallel", exc) from None
    n_jobs = -1 if workers is None or workers <= 0 else min(workers, len(todo))
    run = Parallel(n_jobs=n_jobs, backend="loky", return_as="generator")
    out = []
    for k, r in enumerate(run(delayed(fn)(x) for x in todo), 1):
        out.append(r)
        if progress is not None:
            progress(k, len(todo))
    return out


def _map_dask(
    fn: Callable[[T], R],
    todo: list[T],
    address: str,
    progress: Callable[[int, int], None] | None,
) -> list[R]:
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise _missing("a Dask scheduler", exc) from None

    # A client per map, closed after it: a cluster may go away between two maps (a
    # LocalCluster closed, a scheduler restarted), and a kept client would try to reconnect.
    with Client(address, set_as_default=False) as client:
        # Consecutive items in chunks, about four per worker thread: a task costs the scheduler
        # milliseconds, as much as a short trial, and four a thread still balance the load.
        threads = sum(client.nthreads().values()) or 1
        size = max(1, len(todo) // (4 * threads))
        chunks = [todo[i : i + size] for i in range(0, len(todo), size)]
        # pure=False: equal chunks are still separate trials (their rows are wanted twice).
        futures = client.map(functools.partial(_run_chunk, fn), chunks, pure=False)
        if progress is not None:
            sizes = {f.key: len(c) for f, c in zip(futures, chunks, strict=True)}
            done = 0
            for f in as_completed(futures, loop=client.loop):
                done += sizes[f.key]
                progress(done, len(todo))
        return [r for part in client.gather(futures) for r in part]


def _run_chunk(fn: Callable[[T], R], items: list[T]) -> list[R]:
    return [fn(x) for x in items]
