"""Running a plan's jobs as Ray tasks (``coexist train PLAN --ray-address ADDR|local``).

:class:`RayExecutor` has the shape of the other executors in ``trainer.executors`` (``submit`` →
``concurrent.futures.Future``, ``poll_progress``, ``shutdown``), so the scheduler, the dependency
graph and the resume logic are the same ones the local executors use: ``run_plan`` submits a job
only once the jobs it reads have registered their versions.

Where things happen:

- **The task registers its result.** Each Ray task runs :func:`trainer.jobs.run_job`, which opens
  the store named in the job's context, loads its inputs and registers the version, as a local
  worker process does. On a multi-host cluster the store must therefore be reachable from every
  worker: a PostgreSQL URL (not a SQLite file) and an artifact root every host sees (a shared
  filesystem), and the workers need this package installed at the same revision.
- **Curves come back to the driver.** A task draws its PNG in a scratch directory on its own host
  and returns the bytes; the driver writes them into the run's ``--out`` directory, so the
  figures land where the user asked on any cluster.
- **Progress comes back through a small actor** (:class:`_ProgressInbox`) that tasks push to and
  the driver drains every scheduling tick.

Each task asks Ray for one CPU and runs torch single-threaded, as a local worker does. The seeds
of one job (a plan's ``seed_batch``) go as one task (:func:`trainer.jobs.run_batch`), which also
asks for a GPU when the run's device is ``cuda``; so does a single PPO job on ``cuda``.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import replace
from pathlib import Path
from typing import Any

from trainer.jobs import BATCHED_KINDS, JobSpec, RunContext, run_batch, run_job

LOCAL = "local"
"""``--ray-address local``: start a Ray instance on this machine for the run, stop it after."""


class _ProgressInbox:
    """Progress reports from the tasks, held until the driver drains them (a Ray actor)."""

    def __init__(self) -> None:
        self._items: list[tuple[str, dict[str, float]]] = []

    def push(self, job_id: str, stats: dict[str, float]) -> None:
        """One report from a running task."""
        self._items.append((job_id, stats))

    def drain(self) -> list[tuple[str, dict[str, float]]]:
        """Every report since the last drain, oldest first."""
        items, self._items = self._items, []
        return items


def _run_as_task(job: JobSpec, ctx: RunContext, inbox: Any) -> dict[str, Any]:
    """The body of one Ray task: run the job, return its outcome with the curves' PNG bytes."""
    import torch

    torch.set_num_threads(1)

    def report(job_id: str, stats: dict[str, float]) -> None:
        inbox.push.remote(job_id, stats)  # fire and forget: training does not wait on the driver

    with tempfile.TemporaryDirectory(prefix="coexist-ray-") as scratch:
        return _with_png_bytes(run_job(job, replace(ctx, out_dir=scratch), report))


def _run_batch_as_task(jobs: list[JobSpec], ctxs: list[RunContext], inbox: Any) -> list[dict[str, Any]]:
    """The body of one Ray task training the seeds of one job together."""
    import torch

    torch.set_num_threads(1)

    def report(job_id: str, stats: dict[str, float]) -> None:
        inbox.push.remote(job_id, stats)

    with tempfile.TemporaryDirectory(prefix="coexist-ray-") as scratch:
        outcomes = run_batch(jobs, [replace(c, out_dir=scratch) for c in ctxs], report)
        return [_with_png_bytes(o) for o in outcomes]


def _with_png_bytes(outcome: dict[str, Any]) -> dict[str, Any]:
    """The outcome with its curves' PNG as bytes (the scratch directory goes with the task)."""
    png = outcome.pop("png")
    outcome["png_bytes"] = Path(png).read_bytes() if png else None
    outcome["png_name"] = Path(png).name if png else None
    return outcome


def _with_png_written(outcome: dict[str, Any], out_dir: Path) -> dict[str, Any]:
    """The task's outcome with its PNG written into the run's ``--out`` on the driver."""
    outcome = dict(outcome)
    png_bytes, png_name = outcome.pop("png_bytes"), outcome.pop("png_name")
    outcome["png"] = None
    if png_bytes is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / png_name).write_bytes(png_bytes)
        outcome["png"] = str(out_dir / png_name)
    return outcome


def _gpus(jobs: list[JobSpec], ctx: RunContext) -> int:
    """GPUs a task asks Ray for: one for PPO work on a cuda device."""
    return int(ctx.device.startswith("cuda") and any(j.kind in BATCHED_KINDS for j in jobs))


class RayExecutor:
    """Runs each submitted job as a Ray task with one CPU, on a cluster or a local instance.

    ``address`` is a Ray address (``ray://host:10001``, ``host:6379``, ``auto``) or ``"local"``,
    which starts a private instance with ``num_cpus`` CPUs (default: all) and no dashboard. If Ray
    is already initialised in this process (a test, a notebook), that connection is used and left
    open at shutdown.
    """

    def __init__(self, address: str, *, num_cpus: int | None = None) -> None:
        try:
            import ray
        except ImportError as exc:  # the `distributed` extra is optional
            raise RuntimeError("--ray-address needs Ray: pip install 'coexist-policies[distributed]'") \
                from exc
        self._ray = ray
        self._owns_connection = not ray.is_initialized()
        if self._owns_connection:
            if address == LOCAL:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        self._inbox: Any = ray.remote(num_cpus=0)(_ProgressInbox).remote()
        self._task: Any = ray.remote(num_cpus=1, max_retries=0)(_run_as_task)
        self._batch_task: Any = ray.remote(num_cpus=1, max_retries=0)(_run_batch_as_task)
        self._refs: list[Any] = []

    def submit(self, job: JobSpec, ctx: RunContext) -> Future[dict[str, Any]]:
        """Start ``job`` as a Ray task; the future resolves once its version is registered."""
        out_dir = Path(ctx.out_dir).resolve()
        ref = self._task.options(num_gpus=_gpus([job], ctx)).remote(job, ctx, self._inbox)
        return self._follow(ref, lambda outcome: _with_png_written(outcome, out_dir))

    def submit_batch(self, jobs: list[JobSpec], ctxs: list[RunContext]) -> Future[list[dict[str, Any]]]:
        """Start the seeds of one job as one Ray task (``trainer.jobs.run_batch``); the future
        resolves, with one outcome per job, once every seed's version is registered."""
        out_dir = Path(ctxs[0].out_dir).resolve()
        ref = self._batch_task.options(num_gpus=_gpus(jobs, ctxs[0])).remote(jobs, ctxs, self._inbox)
        return self._follow(ref, lambda outcomes: [_with_png_written(o, out_dir) for o in outcomes])

    def _follow(self, ref: Any, finish: Any) -> Future[Any]:
        """A future for the task ``ref``, resolved with ``finish(its result)``."""
        self._refs.append(ref)
        result: Future[Any] = Future()

        def done(task: Future[Any]) -> None:
            try:
                result.set_result(finish(task.result()))
            except BaseException as exc:  # a task's failure is that job's failure, as locally
                result.set_exception(_unwrap(exc))

        ref.future().add_done_callback(done)
        return result

    def poll_progress(self) -> Iterator[tuple[str, dict[str, float]]]:
        """The reports the tasks pushed since the last call."""
        yield from self._ray.get(self._inbox.drain.remote())

    def shutdown(self) -> None:
        """Cancel tasks still running (after an error in the driver), then leave Ray."""
        if self._refs:
            _, running = self._ray.wait(self._refs, num_returns=len(self._refs), timeout=0)
            for ref in running:
                self._ray.cancel(ref, force=True)
        self._refs.clear()
        if self._owns_connection:
            self._ray.shutdown()


def _unwrap(exc: BaseException) -> BaseException:
    """The job's own exception from a Ray task error, so failures read as they do locally."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc
