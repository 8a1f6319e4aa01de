"""Executors: where a sweep's work items run. The driver (``tasks.sweep.run``) hands an executor
the items and appends what comes back to the records store; plan, store and summary never know
which executor ran.

An executor is a context manager with ``run(items) -> Iterator[(item, records, logs)]``
yielding each item's results as it finishes (in any order). ``LocalExecutor`` runs them in this
process (1 worker) or in a pool of spawned processes.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing import get_context
from typing import Any, Protocol

from tasks.sweep.config import SweepConfig
from tasks.sweep.plan import WorkItem
from tasks.sweep.worker import worker_init, worker_run

__all__ = ["Executor", "LocalExecutor", "ItemResult"]

#: One finished work item: (item, records, rerun log items per sensor cell).
ItemResult = tuple[WorkItem, list[dict[str, Any]], list[Any]]


class Executor(Protocol):
    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...

    def run(self, items: Sequence[WorkItem]) -> Iterator[ItemResult]: ...


class LocalExecutor:
    """This machine: in-process with ``workers <= 1`` (or a single item), else spawned processes
    (torch and the GL contexts do not survive fork), each with its own ``InstanceRunner``."""

    def __init__(self, config: SweepConfig, pool: Sequence[str], workers: int) -> None:
        self.config = config
        self.pool = list(pool)
        self.workers = max(1, int(workers))
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._executor is not None:
            # a Ctrl-C must not wait for queued items: cancel them, finish nothing more
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def run(self, items: Sequence[WorkItem]) -> Iterator[ItemResult]:
        if self.workers <= 1 or len(items) <= 1:
            worker_init(self.config, self.pool)
            for item in items:
                yield (item, *worker_run(item))
            return
        self._executor = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=get_context("spawn"), initializer=worker_init,
            initargs=(self.config, self.pool),
        )
        pending: dict[Future, WorkItem] = {}
        queue = list(items)
        while queue or pending:
            while queue and len(pending) < 2 * self.workers:
                item = queue.pop(0)
                pending[self._executor.submit(worker_run, item)] = item
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                item = pending.pop(fut)
                yield (item, *fut.result())
