"""Running a plan's jobs as Ray tasks (``coexist train PLAN --ray-address ADDR|local``).

:class:`RayExecutor` has the shape of the other executors in ``trainer.plan`` (``submit`` →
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

Each task asks Ray for one CPU and runs torch single-threaded, as a local worker does.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import replace
from pathlib import Path
from typing import Any

from trainer.jobs import JobSpec, RunContext, run_job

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
        outcome = run_job(job, replace(ctx, out_dir=scratch), report)
        png = outcome.pop("png")
        outcome["png_bytes"] = Path(png).read_bytes() if png else None
        outcome["png_name"] = Path(png).name if png else None
    return outcome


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
        self._refs: list[Any] = []

    def submit(self, job: JobSpec, ctx: RunContext) -> Future[dict[str, Any]]:
        """Start ``job`` as a Ray task; the future resolves once its version is registered."""
        out_dir = Path(ctx.out_dir).resolve()
        ref = self._task.remote(job, ctx, self._inbox)
        self._refs.append(ref)
        result: Future[dict[str, Any]] = Future()

        def finish(done: Future[dict[str, Any]]) -> None:
            try:
                outcome = dict(done.result())
                png_bytes, png_name = outcome.pop("png_bytes"), outcome.pop("png_name")
                outcome["png"] = None
                if png_bytes is not None:
                    out_dir.mkdir(parents=True, exist_ok=True)
                    (out_dir / png_name).write_bytes(png_bytes)
                    outcome["png"] = str(out_dir / png_name)
                result.set_result(outcome)
            except BaseException as exc:  # a task's failure is that job's failure, as locally
                result.set_exception(_unwrap(exc))

        ref.future().add_done_callback(finish)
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
