"""Spawned worker processes for environment work.

Spawn, never fork: a forked child of a process that created a MuJoCo renderer hangs, and one that used deltalake
panics (../shared/FACTS.md). Each worker builds its own environments and renderers. This is a local pool for one
machine; scaling out to a cluster goes through Prefect's task runners (prefect-dask), not through this module.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from veritas_core.runtime_env import apply_project_env


def _init_worker(then: Callable[[], None] | None = None) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    apply_project_env()
    if then is not None:
        then()


def spawn_pool(workers: int, *, initializer: Callable[[], None] | None = None) -> ProcessPoolExecutor:
    """`workers` spawned processes with the project's environment; `initializer` (importable at module level)
    runs in each after it."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(initializer,))  # fmt: skip


def map_in_workers[T](fn: Callable[..., T], jobs: Iterable[tuple[Any, ...]], workers: int,
                      on_done: Callable[[int, T], None] | None = None) -> list[T]:  # fmt: skip
    """fn(*job) for every job, in `workers` spawned processes (0 = in this process); results in job order.
    `on_done(index, result)` is called in this process as each job finishes, in finishing order. `fn` must be
    importable at module level so that a spawned process can find it."""
    jobs = list(jobs)
    if workers == 0:
        results = []
        for index, job in enumerate(jobs):
            results.append(fn(*job))
            if on_done:
                on_done(index, results[-1])
        return results
    with spawn_pool(min(workers, max(len(jobs), 1))) as pool:
        futures = {pool.submit(fn, *job): index for index, job in enumerate(jobs)}
        if on_done:
            for future in as_completed(futures):
                on_done(futures[future], future.result())
        return [f.result() for f in futures]
