"""Where a plan's jobs run: the seam for running elsewhere.

Anything with ``submit(job, ctx) -> Future``, ``poll_progress()`` and ``shutdown()`` can run a
plan's graph (:class:`Executor`): :class:`InlineExecutor` in this process, :class:`LocalExecutor`
in a process pool, ``trainer.ray_executor.RayExecutor`` as Ray tasks on a cluster. One that also
has ``submit_batch(jobs, ctxs)`` trains the seeds of one job together (``trainer.batched``).
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Protocol

from trainer.jobs import JobSpec, Report, RunContext, run_batch, run_job


class Executor(Protocol):
    """Runs jobs somewhere; the scheduler only submits and waits on the futures."""

    def submit(self, job: JobSpec, ctx: RunContext) -> Future[dict[str, Any]]:
        """Start ``job``; the future resolves to ``run_job``'s result."""
        ...

    def poll_progress(self) -> Iterator[tuple[str, dict[str, float]]]:
        """Progress reports that arrived since the last call."""
        ...

    def shutdown(self) -> None:
        """Stop accepting jobs and release the workers."""
        ...


class InlineExecutor:
    """Runs each job in the calling process, synchronously (``--jobs 1``, tests, debugging)."""

    def __init__(self, report: Report | None = None) -> None:
        self._report: Report = report or (lambda job_id, stats: None)

    def submit(self, job: JobSpec, ctx: RunContext) -> Future[dict[str, Any]]:
        """Run the job now; its outcome (or its exception) is in the returned future."""
        future: Future[dict[str, Any]] = Future()
        try:
            future.set_result(run_job(job, ctx, self._report))
        except Exception as exc:
            future.set_exception(exc)
        return future

    def submit_batch(self, jobs: list[JobSpec], ctxs: list[RunContext]) -> Future[list[dict[str, Any]]]:
        """Run the seeds of one job together now (``trainer.jobs.run_batch``)."""
        future: Future[list[dict[str, Any]]] = Future()
        try:
            future.set_result(run_batch(jobs, ctxs, self._report))
        except Exception as exc:
            future.set_exception(exc)
        return future

    def poll_progress(self) -> Iterator[tuple[str, dict[str, float]]]:
        """Inline jobs report straight to the callback."""
        return iter(())

    def shutdown(self) -> None:
        """Nothing to release."""


_PROGRESS_QUEUE: Any = None


def _worker_init(progress_queue: Any, parent: int) -> None:
    global _PROGRESS_QUEUE
    # ``parent`` comes from the parent itself: by the time this runs (after seconds of imports to
    # unpickle it), a killed parent's worker already has another.
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True,
                     name="exit-with-parent").start()
    _PROGRESS_QUEUE = progress_queue
    import torch

    torch.set_num_threads(1)


def _exit_with_parent(parent: int, every_s: float = 0.5) -> None:
    """End this worker once the `coexist train` that started it is gone. A run stopped by a
    signal to its main process alone (``kill PID``, a service manager) otherwise left its workers
    training on, orphaned, writing checkpoints and versions that a rerun would race with."""
    while os.getppid() == parent:
        time.sleep(every_s)
    os._exit(1)


def _queue_report(job_id: str, stats: dict[str, float]) -> None:
    if _PROGRESS_QUEUE is not None:
        _PROGRESS_QUEUE.put((job_id, stats))


def _run_in_worker(job: JobSpec, ctx: RunContext) -> dict[str, Any]:
    return run_job(job, ctx, _queue_report)


def _run_batch_in_worker(jobs: list[JobSpec], ctxs: list[RunContext]) -> list[dict[str, Any]]:
    return run_batch(jobs, ctxs, _queue_report)


class LocalExecutor:
    """A pool of ``workers`` processes on this machine (spawned: no forked torch state)."""

    def __init__(self, workers: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._queue = context.Queue()
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                         initializer=_worker_init, initargs=(self._queue, os.getpid()))

    def submit(self, job: JobSpec, ctx: RunContext) -> Future[dict[str, Any]]:
        """Queue the job on the pool."""
        return self._pool.submit(_run_in_worker, job, ctx)

    def submit_batch(self, jobs: list[JobSpec], ctxs: list[RunContext]) -> Future[list[dict[str, Any]]]:
        """Queue the seeds of one job on the pool, as one process's work."""
        return self._pool.submit(_run_batch_in_worker, jobs, ctxs)

    def poll_progress(self) -> Iterator[tuple[str, dict[str, float]]]:
        """Drain the workers' progress reports."""
        while True:
            try:
                yield self._queue.get_nowait()
            except queue.Empty:
                return

    def shutdown(self) -> None:
        """Wait for running jobs, then stop the workers."""
        self._pool.shutdown(wait=True, cancel_futures=True)


def default_workers() -> int:
    """One job per core."""
    return max(1, os.cpu_count() or 1)
