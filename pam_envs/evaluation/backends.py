"""Where a sweep's work runs: here, in a pool of worker processes, or as Ray tasks (:func:`execute`); and the set-up each needs.

The tasks are independent and seeded by themselves, so any order and any
worker give the same results. A pool's workers end with their parent
(:func:`start_worker`); every process does BLAS on one thread
(:func:`limit_blas_threads`); Ray is started, or joined, by :func:`start_ray`.
Training's seeds and searches run on Ray Tune through the same
:func:`start_ray`.
"""

from __future__ import annotations

import functools
import multiprocessing
import multiprocessing.context
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, TypeVar

__all__ = ["BACKENDS", "RAY_RETRIES", "execute", "limit_blas_threads", "start_ray", "start_worker"]

Task = TypeVar("Task")
Result = TypeVar("Result")

BACKENDS = ("local", "ray")
"""Where work runs: ``"local"`` (this process, or a process pool) or ``"ray"``."""
RAY_RETRIES = 3
"""How often Ray runs a task again whose worker died (the tasks are seeded: the same result)."""


def limit_blas_threads() -> None:
    """One BLAS thread in this process: the matrices here are a few dozen wide, so more threads only contend.

    With two busy worker processes a 5x5 ``expm`` took 7.7 ms with two
    OpenBLAS threads against 41 us with one. Called by the scripts' ``main``
    and by every worker process at start, never at import.
    """
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")
    for variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(variable, "1")  # for processes started from this one


def start_worker(parent: int) -> None:
    """A worker process's start: one BLAS thread, Ctrl-C left to the parent, and a watch that ends the worker with its parent.

    A pool's workers otherwise outlive a main process killed by SIGTERM or
    SIGKILL: they wait on the pool's queue forever (orphans of PID 1). The
    watch is a daemon thread that compares the parent PID every half second.

    Parameters
    ----------
    parent : int
        The PID of the process that made the pool.
    """
    limit_blas_threads()
    # Ctrl-C reaches the whole process group; the parent alone handles it (it stops the workers at once).
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGKILL)  # the parent died: no one reads this worker's results

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def start_ray(address: str | None, cpus: int) -> bool:
    """Connect to the Ray cluster at ``address``, or start a local one of ``cpus`` CPUs; False if Ray was running already.

    Workers get this process's ``sys.path`` (so an uninstalled checkout's packages import there as here)
    and one BLAS thread each.

    Parameters
    ----------
    address : str, optional
        ``"auto"``, ``"HOST:PORT"``, or None for a local cluster.
    cpus : int
        The local cluster's CPUs.

    Returns
    -------
    bool
        Whether this call started (or connected) Ray: the caller shuts it down when done.
    """
    import ray

    if ray.is_initialized():
        return False
    variables = {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "runtime_env": {"env_vars": variables}}
    if address is None:
        options["num_cpus"] = cpus
    ray.init(address=address, **options)
    return True


def execute(
    tasks: Sequence[Task],
    work: Callable[[Task], Result],
    *,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
) -> Iterator[Result]:
    """``work(task)`` for every task, yielded as each finishes; stopping the iteration (Ctrl-C) stops the work at once.

    Parameters
    ----------
    tasks : sequence
    work : callable
        Must pickle (a module-level function, or a ``functools.partial`` of one) unless it runs here.
    backend : {"local", "ray"}
        ``"local"``: in this process (``workers`` 1) or a pool of ``workers`` processes; ``"ray"``: one Ray task each
        (retried :data:`RAY_RETRIES` times if its worker dies), on the cluster at ``address`` or a local one of
        ``workers`` CPUs.
    workers : int
    address : str, optional
        A running Ray cluster (``"auto"``, ``"HOST:PORT"``); None starts a local one for the call.

    Yields
    ------
    object
        ``work(task)``, in the order they finish.

    Raises
    ------
    ValueError
        For an unknown backend.
    """
    if backend not in BACKENDS:
        raise ValueError(f"`backend` must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        yield from _ray(tasks, work, workers, address)
        return
    if workers == 1:
        for task in tasks:
            yield work(task)
        return
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(), initializer=start_worker, initargs=(os.getpid(),))
    try:
        for future in as_completed([pool.submit(work, task) for task in tasks]):
            yield future.result()
    except BaseException:
        _stop(pool)
        raise
    pool.shutdown()


def _pool_context() -> multiprocessing.context.BaseContext:
    """How a pool starts its workers: forked, unless JAX is loaded here (an SBX agent checked before the run).

    JAX runs threads, and a fork copies their locks in whatever state they hold: JAX warns that the child "will
    likely" deadlock. Spawned workers start afresh and load their agents themselves. Not ``forkserver``: its workers
    are the server's children, and :func:`start_worker`'s watch would end them at once.
    """
    return multiprocessing.get_context("spawn" if "jax" in sys.modules else "fork")


# Once per worker process: threadpoolctl's scan of the loaded libraries costs milliseconds.
_limit_blas_threads_once = functools.cache(limit_blas_threads)


def _ray_call(work: Callable[[Any], Any], task: Any) -> Any:
    _limit_blas_threads_once()
    return work(task)


def _ray(tasks: Sequence[Task], work: Callable[[Task], Result], workers: int, address: str | None) -> Iterator[Result]:
    """The tasks as Ray tasks, yielded as they finish; the tasks still running are cancelled if the caller stops."""
    import ray

    started = start_ray(address, workers)
    remote = ray.remote(max_retries=RAY_RETRIES)(_ray_call)
    pending = [remote.remote(work, task) for task in tasks]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    except BaseException:
        # A cluster this call started goes down whole in ``ray.shutdown()``. Cancelling its tasks
        # first, with ``force=True``, races with their replies in flight: Ray 2.x's core worker then
        # aborts the driver ("Tried to complete task that was not pending", task_manager.cc).
        # On someone else's cluster the queued tasks are dropped and the running ones interrupted.
        if not started:
            for reference in pending:
                ray.cancel(reference, force=False)
        raise
    finally:
        if started:
            ray.shutdown()


def _stop(pool: ProcessPoolExecutor) -> None:
    """End a pool now (Ctrl-C, an error): drop its queued jobs and kill its workers, whatever they are running.

    ``shutdown(cancel_futures=True)`` alone waits for the episodes already
    running and for those already in the call queue: seconds or minutes.
    """
    processes = list(getattr(pool, "_processes", {}).values())  # Python 3.14's terminate_workers() does this
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.kill()
    for process in processes:
        process.join(timeout=5)
