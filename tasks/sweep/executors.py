"""Where the work of a sweep or a dataset runs: this machine, or a Ray cluster.

One small interface serves both commands. A *worker factory* (a picklable callable, e.g. a
``functools.partial`` of a class) builds a worker once per process or actor; the worker's
``run(item)`` turns one item (a sweep's scene, a dataset's image request) into its result. An
executor runs items on such workers and yields ``(item, result)`` pairs as they finish, in any
order. The caller alone writes the results (the records store, the dataset files), so resuming,
unique keys and the refusal of changed settings do not depend on the executor.

* ``LocalExecutor``: in this process (``workers=1``) or a pool of spawned processes.
* ``RayExecutor``: long-lived Ray actors, each holding its own worker (renderers, envs,
  estimators built once). An actor that dies mid-item is restarted and the item re-run on it
  (Ray's actor restarts and task retries); the caller's unique keys make a re-run item count once.
  Ray is an optional dependency (``pip install .[ray]``).
"""

from __future__ import annotations

import logging
import os
import resource
import socket
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing import get_context
from typing import Any, Protocol

from tasks.errors import TasksError

__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "RayExecutor", "available_cpus", "capped_workers", "make_executor"]

logger = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")
#: Environment every worker process needs (headless GL; OpenMP threads that sleep when idle).
WORKER_ENV = {"MUJOCO_GL": "egl", "OMP_WAIT_POLICY": "PASSIVE"}


class Executor(Protocol):
    """Runs items on workers built by a factory; yields (item, result) as each finishes."""

    name: str

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...

    def run(self, items: Sequence[Any]) -> Iterator[tuple[Any, Any]]: ...


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, e.g. a container's share)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def capped_workers(requested: int, per_worker: str) -> int:
    """``requested`` workers, at most one per available CPU (a worker is single-threaded: more only
    multiply the memory). ``per_worker`` says what one costs, for the warning."""
    cpus = available_cpus()
    if requested <= cpus:
        return requested
    logger.warning("--workers %d exceeds the %d CPU(s) available here: using %d, one worker per CPU (%s)",
                   requested, cpus, cpus, per_worker)
    return cpus


def _set_worker_env() -> None:
    for key, value in WORKER_ENV.items():
        os.environ.setdefault(key, value)


# ----------------------------------------------------------------------------- local

_LOCAL_WORKER: Any = None


def _local_init(factory: Callable[[], Any]) -> None:
    global _LOCAL_WORKER
    _set_worker_env()
    _LOCAL_WORKER = factory()


def _local_run(item: Any) -> Any:
    if _LOCAL_WORKER is None:
        raise RuntimeError("executor worker was not initialised")
    return _LOCAL_WORKER.run(item)


class LocalExecutor:
    """This machine: in-process with ``workers <= 1`` (or a single item), else spawned processes
    (torch and the GL contexts do not survive fork), each with its own worker."""

    name = "local"

    def __init__(self, factory: Callable[[], Any], workers: int = 1) -> None:
        self.factory = factory
        self.workers = max(1, int(workers))
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            # a Ctrl-C must not wait for queued items: cancel them, start nothing more
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def run(self, items: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        if self.workers <= 1 or len(items) <= 1:
            _set_worker_env()
            worker = self.factory()
            for item in items:
                yield item, worker.run(item)
            return
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=get_context("spawn"), initializer=_local_init, initargs=(self.factory,)
        )
        pending: dict[Future, Any] = {}
        queue = list(items)
        while queue or pending:
            while queue and len(pending) < 2 * self.workers:
                item = queue.pop(0)
                pending[self._pool.submit(_local_run, item)] = item
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield pending.pop(fut), fut.result()


# ----------------------------------------------------------------------------- ray


class _ActorBody:
    """What a Ray actor holds: one worker, built once from the factory."""

    def __init__(self, factory: Callable[[], Any]) -> None:
        _set_worker_env()
        self.worker = factory()

    def run(self, item: Any) -> Any:
        return self.worker.run(item)

    def usage(self) -> dict[str, Any]:
        """This actor's process: pid and peak resident memory (MiB)."""
        return {"pid": os.getpid(), "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise TasksError(
            "--executor ray needs Ray, an optional dependency: pip install '.[ray]' (or uv sync --extra ray)"
        ) from exc
    return ray


class RayExecutor:
    """Ray actors (``workers`` of them, ``cpus_per_worker`` CPUs and ``memory_mib`` each).

    ``address``: an existing cluster (``ray start --head`` prints it; ``auto`` finds the local
    one); None starts a private local instance with ``workers x cpus_per_worker`` CPUs, stopped
    on exit. ``max_retries``: how often an item is re-run after its actor died (the actor is
    restarted as often)."""

    name = "ray"

    def __init__(
        self,
        factory: Callable[[], Any],
        workers: int = 2,
        address: str | None = None,
        cpus_per_worker: float = 1.0,
        memory_mib: float | None = None,
        max_retries: int = 3,
        in_flight_per_worker: int = 2,
    ) -> None:
        if int(workers) < 1:
            raise TasksError(f"workers={workers!r}: a Ray sweep needs at least one actor")
        self.factory = factory
        self.workers = int(workers)
        self.address = address
        self.cpus_per_worker = float(cpus_per_worker)
        self.memory_mib = memory_mib
        self.max_retries = int(max_retries)
        self.in_flight = max(1, int(in_flight_per_worker))
        self.actors: list[Any] = []
        self._ray: Any = None
        self._started = False

    def __enter__(self) -> RayExecutor:
        ray = self._ray = _import_ray()
        env = dict(WORKER_ENV)
        if ray.is_initialized() and self.address:
            logger.warning("Ray is already initialised in this process; --ray-address %s is not used", self.address)
        try:
            if not ray.is_initialized():
                kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
                if self.address:
                    _check_reachable(self.address)
                    ray.init(address=self.address, runtime_env={"env_vars": env}, **kwargs)
                else:
                    # a private instance on this machine: its servers listen on loopback only, and its
                    # actors import what this process imports (user plug-ins on the driver's path)
                    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
                    ray.init(num_cpus=max(1, round(self.workers * self.cpus_per_worker)), _node_ip_address="127.0.0.1",
                             runtime_env={"env_vars": env}, **kwargs)
                self._started = True
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = self.address or "a local instance"
            raise TasksError(f"could not connect to the Ray cluster at {where}: {exc}; start it with `ray start --head` "
                             "and pass the address it prints (--ray-address), or leave the address out for a local one") from exc
        return self

    def __exit__(self, *exc: object) -> None:
        ray = self._ray
        if ray is None:
            return
        for actor in self.actors:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # noqa: BLE001 - a dead actor or a lost cluster: nothing left to stop
                pass
        self.actors = []
        if self._started:
            ray.shutdown()
            self._started = False

    def _spawn(self) -> list[Any]:
        ray = self._ray
        options: dict[str, Any] = {"num_cpus": self.cpus_per_worker, "max_restarts": self.max_retries,
                                   "max_task_retries": self.max_retries}
        if self.memory_mib:
            options["memory"] = int(self.memory_mib * 1024 * 1024)
        actor_cls = ray.remote(_ActorBody).options(**options)
        # the factory travels by value with each actor's creation task: a restarted actor re-runs
        # that task, which an object-store reference released by the driver would break
        return [actor_cls.remote(self.factory) for _ in range(self.workers)]

    def usage(self) -> list[dict[str, Any]]:
        """Each live actor's pid and peak resident memory (for sizing a cluster)."""
        return list(self._ray.get([a.usage.remote() for a in self.actors])) if self.actors else []

    def run(self, items: Sequence[Any]) -> Iterator[tuple[Any, Any]]:
        if not items:
            return
        ray = self._ray
        if ray is None:
            raise TasksError("use the RayExecutor as a context manager (with RayExecutor(...) as ex: ex.run(items))")
        if not self.actors:
            self.actors = self._spawn()
        queue = list(items)
        pending: dict[Any, tuple[Any, Any]] = {}  # ref -> (item, actor)
        load = {i: 0 for i in range(len(self.actors))}

        def submit() -> None:
            while queue:
                free = [i for i, n in load.items() if n < self.in_flight]
                if not free:
                    return
                i = min(free, key=lambda k: load[k])
                item = queue.pop(0)
                pending[self.actors[i].run.remote(item)] = (item, i)
                load[i] += 1

        submit()
        while pending:
            try:
                done, _ = ray.wait(list(pending), num_returns=1)
            except ray.exceptions.RaySystemError as exc:
                raise TasksError(f"lost the Ray cluster at {self.address or 'the local instance'}: {exc}") from exc
            for ref in done:
                item, i = pending.pop(ref)
                load[i] -= 1
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayActorError as exc:
                    raise TasksError(
                        f"a Ray actor died {self.max_retries + 1} times on one item ({exc.__class__.__name__}); "
                        "the records finished so far are kept: rerun the command to resume"
                    ) from exc
                except ray.exceptions.RaySystemError as exc:
                    raise TasksError(f"lost the Ray cluster at {self.address or 'the local instance'}: {exc}") from exc
                yield item, result
            submit()


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast, naming the address, when a ``host:port`` cluster address does not answer (Ray
    itself waits for minutes). ``auto`` and other symbolic addresses are left to Ray."""
    text = address.removeprefix("ray://")
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise TasksError(
            f"no Ray cluster answers at {address} ({exc}); start one with `ray start --head` on that machine "
            "and pass the address it prints, or leave --ray-address out for a local instance"
        ) from exc


def make_executor(
    name: str, factory: Callable[[], Any], workers: int, ray_address: str | None = None, **ray_options: Any
) -> Executor:
    """The executor called ``name`` (``local`` or ``ray``)."""
    if name == "local":
        if ray_address:
            raise TasksError(f"--ray-address {ray_address} needs --executor ray")
        return LocalExecutor(factory, workers)
    if name == "ray":
        return RayExecutor(factory, workers, address=ray_address, **ray_options)
    raise TasksError(f"--executor {name!r}: choose one of {list(EXECUTORS)}")
