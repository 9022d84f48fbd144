"""Training plans: a TOML file per environment describing what to train, turned into a job graph
and run — jobs in parallel up to the cores, each registering its result in the store.

The graph follows the paper's §3.5: task policies first; the goal-inference data and model, the
interaction policies and the joint baseline read task policies, so they wait for them. Every job
has a *fingerprint* (a hash of the plan's name, the job and every setting that shapes its result,
including its inputs' fingerprints); a job whose fingerprint is already in the store's metadata is
skipped and its version reused, which is how an interrupted plan resumes. The format is documented
in ``docs/training.md``; ``trainer/plans/`` holds the plans shipped with the package, and
``experiments/plans/`` the plans of experiments (not shipped).

Executors are the seam for running elsewhere: anything with ``submit(job, ctx) -> Future`` and
``shutdown()`` can run the graph (:class:`InlineExecutor` in this process, :class:`LocalExecutor`
in a process pool; ``trainer.ray_executor.RayExecutor`` as Ray tasks on a cluster).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import multiprocessing
import os
import queue
import subprocess
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

from trainer.config import check_device_name
from trainer.jobs import JobSpec, Report, RunContext, find_existing, run_batch, run_job

KINDS = ("task", "goal_inference", "interaction", "joint", "gpl")
_SECTION_KEYS = {
    "task": {"goals", "episodes", "goal_episodes", "env_options", "ppo", "restart"},
    "goal_inference": {"episodes", "env_options", "fit", "goals"},
    "interaction": {"goals", "episodes", "goal_episodes", "env_options", "ppo", "restart",
                    "critic_calibration"},
    "joint": {"goals", "episodes", "goal_episodes", "env_options", "ppo"},
    "gpl": {"goals", "episodes", "env_options", "gpl"},
}
_TOP_KEYS = {"name", "env", "seeds", "seed_batch", "device", "alias", "ppo", "network", "env_options",
             *KINDS}


class PlanError(ValueError):
    """A plan file that cannot be run; the message names the key."""


# ---------------------------------------------------------------------------------------------
# The plan file


@dataclass(frozen=True)
class Plan:
    """A parsed plan: its jobs in dependency order."""

    name: str
    env: str
    seeds: tuple[int, ...]
    alias: str | None
    jobs: tuple[JobSpec, ...]
    depends: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """Job id → ids of the jobs it waits for."""
    seed_batch: int = 1
    """At most this many seeds of one task, interaction or joint job train together in one process
    (``trainer.batched``); 1: a seed at a time."""
    device: str = "cpu"
    """Where PPO jobs' networks train: ``cpu``, or ``cuda``/``cuda:N`` (``trainer.batched``)."""

    def job(self, job_id: str) -> JobSpec:
        """The job named ``job_id``."""
        return next(j for j in self.jobs if j.id == job_id)


def _fingerprint(payload: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _goals(section: dict[str, Any], all_goals: tuple[str, ...], where: str) -> list[str]:
    goals = section.get("goals", "all")
    if goals == "all":
        return list(all_goals)
    if not isinstance(goals, list) or not all(isinstance(g, str) for g in goals) or not goals:
        raise PlanError(f"{where}.goals must be \"all\" or a non-empty list of goal names")
    return goals


def _episodes(section: dict[str, Any], where: str, goal: str = "") -> int:
    """The section's ``episodes``, or its ``goal_episodes`` entry for ``goal`` when it has one."""
    per_goal = section.get("goal_episodes", {})
    if goal in per_goal:
        value, key = per_goal[goal], f"goal_episodes.{goal}"
    else:
        value, key = section.get("episodes"), "episodes"
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise PlanError(f"{where}.{key} must be a positive integer, got {value!r}")
    return value


def _check_goal_episodes(section: dict[str, Any], goals: list[str], where: str) -> None:
    """``goal_episodes`` is a table over goals the section trains."""
    per_goal = section.get("goal_episodes", {})
    if not isinstance(per_goal, dict):
        raise PlanError(f"{where}.goal_episodes must be a table of goal = episodes")
    unknown = sorted(set(per_goal) - set(goals))
    if unknown:
        raise PlanError(f"{where}.goal_episodes: {unknown} not among the section's goals {goals}")


def _checked_table(section: dict[str, Any], key: str, where: str, config: Any) -> tuple[dict[str, Any], Any]:
    """The section's ``key`` table and ``config.from_dict`` of it; a PlanError names the key."""
    table = _table(section, key, where)
    try:
        return table, config.from_dict(table)
    except (TypeError, ValueError) as exc:
        raise PlanError(f"{where}.{key}: {exc}") from None


def _restart(section: dict[str, Any], where: str, episodes: int) -> dict[str, Any]:
    """The section's ``restart`` table, checked as a ``RestartRule`` against the job's budget."""
    from trainer.ppo import RestartRule

    if not _table(section, "restart", where):  # absent or empty: one run
        return {}
    table, rule = _checked_table(section, "restart", where, RestartRule)
    if rule.by_episode >= episodes:
        raise PlanError(f"{where}.restart.by_episode ({rule.by_episode}) must be below the job's "
                        f"budget of {episodes} episodes")
    return table


def _calibration(section: dict[str, Any], where: str) -> dict[str, Any] | None:
    """The section's ``critic_calibration`` table (``{}``: the defaults), None when absent."""
    from trainer.calibration import CalibrationConfig

    if "critic_calibration" not in section:
        return None
    return _checked_table(section, "critic_calibration", where, CalibrationConfig)[0]


def _table(raw: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise PlanError(f"{where}.{key} must be a table")
    return dict(value)


def parse_plan(raw: dict[str, Any], *, source: str = "plan") -> Plan:
    """A plan from its parsed TOML; a PlanError names the first thing wrong."""
    from trainer import envs
    from trainer.jobs import JobSpec
    from trainer.ppo import PPOConfig
    from trainer.views import learner_agent

    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise PlanError(f"{source}: unknown key(s) {unknown}; known: {sorted(_TOP_KEYS)}")
    for key in ("name", "env"):
        if not isinstance(raw.get(key), str) or not raw[key]:
            raise PlanError(f"{source}: '{key}' must be a non-empty string")
    name = raw["name"]
    try:  # a registered name, or module:factory (then the store knows it by its spec's name)
        env_name = envs.resolve(raw["env"])
        probe = envs.make(env_name)
        probe_spec = probe.spec()
        env_goals, env_revision = tuple(probe.goals), probe_spec.revision
        task_shape = tuple(probe_spec.observation_shapes["task"])
    except ValueError as exc:
        raise PlanError(f"{source}: env: {exc}") from None
    seeds = raw.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise PlanError(f"{source}: seeds must be a non-empty list of integers")
    seed_batch = raw.get("seed_batch", 1)
    if isinstance(seed_batch, bool) or not isinstance(seed_batch, int) or seed_batch < 1:
        raise PlanError(f"{source}: seed_batch must be a positive integer (seeds trained together), "
                        f"got {seed_batch!r}")
    alias = raw.get("alias")
    if alias is not None and not isinstance(alias, str):
        raise PlanError(f"{source}: alias must be a string")
    if "task" not in raw:
        raise PlanError(f"{source}: a plan needs a [task] section (everything else reads task policies)")
    base_ppo = _table(raw, "ppo", source)
    network = _table(raw, "network", source)
    # the paper (§3.5): a convolution first on grids, FC only on particle; flat views: FC
    network.setdefault("conv", len(task_shape) == 3 and env_name != "particle")
    base_options = _table(raw, "env_options", source)

    sections: dict[str, dict[str, Any]] = {}
    for kind in KINDS:
        if kind in raw:
            section = raw[kind]
            if not isinstance(section, dict):
                raise PlanError(f"{source}: [{kind}] must be a table")
            extra = sorted(set(section) - _SECTION_KEYS[kind])
            if extra:
                raise PlanError(f"{source}: unknown key(s) {extra} in [{kind}]")
            sections[kind] = section

    jobs: list[JobSpec] = []
    depends: dict[str, tuple[str, ...]] = {}
    for seed in seeds:
        task_ids: dict[str, JobSpec] = {}

        def add(kind: str, goal: str, section: dict[str, Any], needs: list[str], *, seed: int = seed,
                task_ids: dict[str, JobSpec] = task_ids) -> JobSpec:
            where = f"{source}: [{kind}]"
            ppo = base_ppo | _table(section, "ppo", where) if kind not in ("goal_inference", "gpl") else {}
            if ppo:
                try:
                    PPOConfig.from_dict(ppo)
                except (TypeError, ValueError) as exc:
                    raise PlanError(f"{where}.ppo: {exc}") from None
            missing = [g for g in needs if g not in task_ids]
            if missing:
                raise PlanError(f"{where}: needs task policies for {missing}, which [task] does not train")
            job_id = f"{kind}/{goal}/seed{seed}" if goal else f"{kind}/seed{seed}"
            options = base_options | _table(section, "env_options", where)
            fit = _table(section, "fit", where) if kind == "goal_inference" else {}
            gpl = _gpl_settings(section, where) if kind == "gpl" else {}
            # GPL's budget may be in env steps alone (its gpl.env_steps); then no episode count.
            steps_only = bool(gpl.get("env_steps")) and "episodes" not in section
            episodes = 0 if steps_only else _episodes(section, where, goal)
            inputs = {g: task_ids[g].fingerprint for g in needs}
            payload = {"plan": name, "env": env_name, "job": job_id, "episodes": episodes,
                       "options": options, "ppo": ppo, "network": network, "fit": fit, "inputs": inputs}
            if kind == "gpl":  # only here: the other kinds' fingerprints stay as they were
                payload["gpl"] = gpl
            if env_revision > 1:  # an env's revision 1 keeps the fingerprints from before revisions
                payload["env_revision"] = env_revision
            calibration = _calibration(section, where) if kind == "interaction" else None
            if calibration is not None:  # likewise: only plans that calibrate get a new fingerprint
                payload["critic_calibration"] = calibration
            # Not in the fingerprint: the rule keeps a first attempt bit-identical to the run
            # without it, so a version trained without the rule is the same job's result.
            restart = _restart(section, where, episodes)
            fingerprint = _fingerprint(payload)
            job = JobSpec(job_id, kind, env_name, goal, seed, episodes, fingerprint, name, options, ppo,
                          network, fit, tuple(needs), gpl, restart, calibration)
            jobs.append(job)
            depends[job_id] = tuple(task_ids[g].id for g in needs)
            return job

        task_goals = _goals(sections["task"], env_goals, f"{source}: [task]")
        _check_goal_episodes(sections["task"], task_goals, f"{source}: [task]")
        for goal in task_goals:
            if goal not in env_goals:
                raise PlanError(f"{source}: [task].goals: unknown goal {goal!r} of {env_name!r}")
            try:
                learner_agent(env_name, goal)
            except ValueError as exc:
                raise PlanError(f"{source}: [task]: {exc}") from None
            task_ids[goal] = add("task", goal, sections["task"], [])
        if "goal_inference" in sections:
            gi = sections["goal_inference"]
            add("goal_inference", "", gi, _goals(gi, tuple(task_ids), f"{source}: [goal_inference]"))
        if "interaction" in sections:
            inter_goals = _goals(sections["interaction"], tuple(task_ids), f"{source}: [interaction]")
            _check_goal_episodes(sections["interaction"], inter_goals, f"{source}: [interaction]")
            for goal in inter_goals:
                add("interaction", goal, sections["interaction"], [goal])
        if "joint" in sections:
            from trainer.joint import parse_combination

            combos = sections["joint"].get("goals")
            if not isinstance(combos, list) or not combos:
                raise PlanError(f"{source}: [joint].goals must list goal combinations like \"g0+g1\"")
            _check_goal_episodes(sections["joint"], combos, f"{source}: [joint]")
            for combo in combos:
                try:
                    parts = parse_combination(combo)
                except (ValueError, AttributeError) as exc:
                    raise PlanError(f"{source}: [joint].goals: {exc}") from None
                add("joint", combo, sections["joint"], sorted(set(parts[1:])))
        if "gpl" in sections:
            if env_name != "foraging":
                raise PlanError(f"{source}: [gpl] trains on foraging only (its open-team world), "
                                f"not {env_name!r}")
            for goal in _goals(sections["gpl"], tuple(task_ids), f"{source}: [gpl]"):
                if goal not in task_ids:
                    raise PlanError(f"{source}: [gpl]: needs task policies for {[goal]}, "
                                    "which [task] does not train")
                add("gpl", goal, sections["gpl"], [goal])  # teammates run this goal's task policy
    device = raw.get("device", "cpu")
    try:
        check_device_name(device)
    except ValueError as exc:
        raise PlanError(f"{source}: {exc}") from None
    return Plan(name, env_name, tuple(seeds), alias, tuple(jobs), depends, seed_batch, device)


def _gpl_settings(section: dict[str, Any], where: str) -> dict[str, Any]:
    from trainer.gpl import GPLConfig

    return _checked_table(section, "gpl", where, GPLConfig)[0]


def select_jobs(plan: Plan, patterns: Sequence[str]) -> set[str]:
    """The ids of the jobs matching any of ``patterns`` (shell globs on job ids, e.g.
    ``task/bread_*``); a pattern matching no job is a PlanError naming the ids there are."""
    selected: set[str] = set()
    for pattern in patterns:
        hits = {j.id for j in plan.jobs if fnmatch.fnmatchcase(j.id, pattern)}
        if not hits:
            raise PlanError(f"--only {pattern!r} matches no job of plan {plan.name!r}; its jobs: "
                            f"{', '.join(j.id for j in plan.jobs)}")
        selected |= hits
    return selected


def load_plan(path: str | Path) -> Plan:
    """Read and parse a plan file."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as exc:
        raise PlanError(f"cannot read plan {str(p)!r}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PlanError(f"{p}: not valid TOML: {exc}") from None
    return parse_plan(raw, source=str(p))


# ---------------------------------------------------------------------------------------------
# Executors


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


# ---------------------------------------------------------------------------------------------
# Running a plan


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


def batches(plan: Plan, jobs: Sequence[JobSpec]) -> list[list[JobSpec]]:
    """``jobs`` grouped as they train: the seeds of one task, interaction or joint job together, at most
    ``plan.seed_batch`` a group (``trainer.jobs.batch_key``); every other job alone. In the
    order of each group's first job."""
    from trainer.jobs import batch_key

    groups: dict[str, list[list[JobSpec]]] = {}
    out: list[list[JobSpec]] = []
    for job in jobs:
        key = batch_key(job) if plan.seed_batch > 1 else None
        if key is None:
            out.append([job])
            continue
        chunks = groups.setdefault(key, [])
        if not chunks or len(chunks[-1]) >= plan.seed_batch:
            chunks.append([])
            out.append(chunks[-1])
        chunks[-1].append(job)
    return out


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
    base = RunContext(database_url, artifact_root, str(out_dir), code_revision(), actor, plan.alias,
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
                    ctxs = [replace(base, inputs={plan.job(d).goal: done[d] for d in deps[job.id]})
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


def default_workers() -> int:
    """One job per core."""
    return max(1, os.cpu_count() or 1)
