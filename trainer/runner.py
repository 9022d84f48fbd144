"""Running a training plan against a store: what is done, what is left, and the run itself.

:func:`plan_status` says, per job of a plan (:mod:`trainer.plan`), whether the store already
holds its result (its fingerprint is in a version's metadata), whether it would run, or what it
waits for; :func:`run_plan` runs what is left, inputs before their users, on an executor
(:mod:`trainer.executors`), and reports what it trained, skipped and why anything failed. Each
version records the trainer's git commit (:func:`code_revision`).
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from trainer.config import SEED_ALIAS
from trainer.executors import Executor
from trainer.jobs import JobSpec, RunContext, find_existing
from trainer.plan import Plan, PlanError, batches, select_jobs


@dataclass
class PlanReport:
    """What a run did with each job."""

    trained: dict[str, str] = field(default_factory=dict)
    """Job id → the version it registered."""
    skipped: dict[str, str] = field(default_factory=dict)
    """Job id → the version already in the store from an earlier run."""
    failed: dict[str, str] = field(default_factory=dict)
    """Job id → why it failed (or which input failed)."""
    summaries: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Every job has a version."""
        return not self.failed


def code_revision() -> str:
    """The trainer's git commit, with ``-dirty`` when the work tree has changes; else "unknown"."""
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("-dirty" if dirty else "")


def register_environment(store: Any, env_name: str, actor: str) -> None:
    """Declare the environment with its default interface, unless it is already declared."""
    from policy_store.errors import NotFoundError

    try:
        store.get_environment(env_name)
        return
    except NotFoundError:
        pass
    from trainer.env_check import ContractError, registrable_spec

    try:
        spec = registrable_spec(env_name)
    except ContractError as exc:
        raise PlanError(str(exc)) from None
    store.register_environment(spec["name"], spec["observation_shapes"], spec["action_count"],
                               spec["goals"], spec["options"], actor=actor)


def plan_status(plan: Plan, store: Any, only: Sequence[str] | None = None,
                checkpoint_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """Each job's state against ``store``: ``done`` (with its ref), ``to run``, ``not selected``
    (``only`` leaves it out) or ``blocked`` (an input is neither in the store nor to run). With
    ``checkpoint_dir``, a job to run that has a save there says where it resumes (``checkpoint``:
    ``Checkpoint.progress``)."""
    from trainer.jobs import checkpoint_for

    selected = select_jobs(plan, only) if only else {j.id for j in plan.jobs}
    refs = {job.id: find_existing(store, job) for job in plan.jobs}
    rows, will_exist = [], {j for j, r in refs.items() if r is not None}
    for job in plan.jobs:  # dependency order: inputs come first
        row: dict[str, Any] = {"job": job.id, "episodes": job.episodes, "ref": refs[job.id]}
        if refs[job.id] is not None:
            row["state"] = "done"
        elif job.id not in selected:
            row["state"] = "not selected"
        else:
            missing = [d for d in plan.depends.get(job.id, ()) if d not in will_exist]
            row["state"] = "blocked" if missing else "to run"
            if missing:
                row["waits_for"] = missing
            else:
                will_exist.add(job.id)
            saved = checkpoint_for(job, checkpoint_dir).progress() if checkpoint_dir else None
            if saved is not None:
                row["checkpoint"] = saved
        rows.append(row)
    to_run = [plan.job(r["job"]) for r in rows if r["state"] == "to run"]
    by_id = {r["job"]: r for r in rows}
    for number, group in enumerate(batches(plan, to_run), 1):
        if len(group) > 1:
            for job in group:
                by_id[job.id]["batch"] = {"number": number, "seeds": [j.seed for j in group]}
    return rows


ProgressHook = Callable[[str, str, dict[str, Any]], None]
"""(job id, event: skipped | started | progress | finished | failed, details)."""


def version_aliases(plan: Plan, job: JobSpec) -> tuple[str, ...]:
    """The aliases a job's version takes: its seed's, ``seed-<s>``, and for the plan's first seed,
    the one the zoo ships, the plan's ``alias`` too. Moving the plan's alias with every seed would
    leave ``production`` on whichever seed registered last (seeds train in any order, over several
    ``--only`` runs)."""
    seed_alias = SEED_ALIAS.format(job.seed)
    if plan.alias and job.seed == plan.seeds[0]:
        return (seed_alias, plan.alias)
    return (seed_alias,)


def run_plan(
    plan: Plan,
    *,
    database_url: str,
    artifact_root: str | None,
    executor: Executor,
    out_dir: str | Path,
    actor: str = "trainer",
    on_event: ProgressHook | None = None,
    only: Sequence[str] | None = None,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every_s: float = 300.0,
    device: str | None = None,
) -> PlanReport:
    """Run every job of ``plan`` whose result is not in the store yet, inputs before their users.

    With ``only`` (globs on job ids, :func:`select_jobs`), just the matching jobs run: a long plan
    split over machines or several runs. Their inputs must be in the store or selected too; a job
    whose input is neither fails with that said, and nothing else is trained for it.

    With ``checkpoint_dir``, PPO jobs (task, interaction, joint) save their state there every
    ``checkpoint_every_s`` seconds, and a job stopped mid-way resumes from its last save.

    ``device`` (default: the plan's) is where PPO jobs train their networks.
    """
    from policy_store.store import PolicyStore

    notify: ProgressHook = on_event or (lambda job_id, event, details: None)
    report = PlanReport()
    store = PolicyStore.open(database_url, artifact_root)
    try:
        register_environment(store, plan.env, actor)
        status = plan_status(plan, store, only)
    finally:
        store.close()

    done: dict[str, str] = {}
    pending: list[JobSpec] = []
    for row in status:
        job_id = row["job"]
        if row["state"] == "done":
            done[job_id] = report.skipped[job_id] = row["ref"]
            notify(job_id, "skipped", {"ref": row["ref"]})
        elif row["state"] == "to run":
            pending.append(plan.job(job_id))
        elif row["state"] == "blocked":  # only with ``only``: an input nothing will provide
            report.failed[job_id] = (f"its input {', '.join(row['waits_for'])} is not in the store "
                                     "and is not trained by this run (--only)")
            notify(job_id, "failed", {"error": report.failed[job_id]})
    base = RunContext(database_url, artifact_root, str(out_dir), code_revision(), actor,
                      checkpoint_dir=None if checkpoint_dir is None else str(checkpoint_dir),
                      checkpoint_every_s=checkpoint_every_s, device=device or plan.device)
    # The seeds of one job go together when the executor can (``submit_batch``); a group is
    # submitted once every job of it is ready, which the seeds of a job are at the same time.
    batching = hasattr(executor, "submit_batch")
    groups = batches(plan, pending) if batching else [[job] for job in pending]
    running: dict[Future[Any], list[JobSpec]] = {}
    try:
        while groups or running:
            for group in list(groups):
                deps = {job.id: plan.depends.get(job.id, ()) for job in group}
                broken = [job for job in group if any(d in report.failed for d in deps[job.id])]
                if broken:
                    groups.remove(group)
                    for job in broken:
                        failed_inputs = ", ".join(d for d in deps[job.id] if d in report.failed)
                        report.failed[job.id] = f"an input failed: {failed_inputs}"
                        notify(job.id, "failed", {"error": report.failed[job.id]})
                    rest = [job for job in group if job not in broken]
                    if rest:
                        groups.append(rest)
                elif all(d in done for job in group for d in deps[job.id]):
                    groups.remove(group)
                    ctxs = [replace(base, inputs={plan.job(d).goal: done[d] for d in deps[job.id]},
                                    aliases=version_aliases(plan, job))
                            for job in group]
                    for job in group:
                        notify(job.id, "started", {"episodes": job.episodes, "seed_batch": len(group)})
                    future = (executor.submit(group[0], ctxs[0]) if len(group) == 1
                              else executor.submit_batch(group, ctxs))  # type: ignore[attr-defined]
                    running[future] = group
            if not running:
                continue
            finished, _ = wait(list(running), timeout=0.25, return_when=FIRST_COMPLETED)
            for job_id, stats in executor.poll_progress():
                notify(job_id, "progress", stats)
            for future in finished:
                group = running.pop(future)
                try:
                    result = future.result()
                except Exception as exc:
                    for job in group:
                        report.failed[job.id] = f"{type(exc).__name__}: {exc}"
                        notify(job.id, "failed", {"error": report.failed[job.id]})
                    continue
                for job, outcome in zip(group, result if len(group) > 1 else [result], strict=True):
                    done[job.id] = outcome["ref"]
                    if outcome.get("reused"):  # another run registered it after this one started
                        report.skipped[job.id] = outcome["ref"]
                        notify(job.id, "skipped", {"ref": outcome["ref"]})
                        continue
                    report.trained[job.id] = outcome["ref"]
                    report.summaries[job.id] = outcome["summary"]
                    notify(job.id, "finished", outcome)
    finally:
        executor.shutdown()
    return report
