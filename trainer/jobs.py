"""One plan job, start to finish: load its inputs from the store, train, register the result.

A job is described by a plain, picklable :class:`JobSpec` so that any executor (a local process
pool, the calling process, later a Ray cluster) can run :func:`run_job` wherever it likes; the
store is the only thing jobs share. What each kind writes into the store is listed in
``docs/training.md``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from policy_store.artifacts import encode_safetensors
from policy_store.networks.numpy_forward import FastNetwork
from policy_store.store import LoadedPolicy, PolicyStore
from trainer import curves, envs
from trainer.architecture import paper_spec
from trainer.calibration import CalibrationConfig, calibrate_critic
from trainer.checkpoint import Checkpoint
from trainer.goal_inference import GIConfig, record_episodes, train_goal_inference
from trainer.joint import joint_cost, joint_view, parse_combination, train_joint
from trainer.ppo import PPOConfig, TrainResult
from trainer.restarts import RestartRule, train_with_restarts
from trainer.views import goal_sampler, interaction_view, observation_shape, task_view

Report = Callable[[str, dict[str, float]], None]
"""Progress: (job id, figures such as episodes, steps_per_s, mean_return)."""


@dataclass(frozen=True)
class JobSpec:
    """Everything a job needs, as plain data."""

    id: str
    kind: str
    """task | goal_inference | interaction | joint | gpl."""
    env: str
    goal: str
    seed: int
    episodes: int
    fingerprint: str
    plan: str
    env_options: dict[str, Any] = field(default_factory=dict)
    ppo: dict[str, Any] = field(default_factory=dict)
    network: dict[str, Any] = field(default_factory=dict)
    fit: dict[str, Any] = field(default_factory=dict)
    """Goal inference: GIConfig's fields, plus ``stride`` of the recording."""
    needs: tuple[str, ...] = ()
    """Goals whose task policies this job reads (their versions come in ``RunContext.inputs``)."""
    gpl: dict[str, Any] = field(default_factory=dict)
    """GPL jobs: ``trainer.gpl.GPLConfig`` overrides."""
    restart: dict[str, Any] = field(default_factory=dict)
    """PPO jobs: ``trainer.restarts.RestartRule`` fields; empty: one run."""
    critic_calibration: dict[str, Any] | None = None
    """Interaction jobs: ``trainer.calibration.CalibrationConfig`` fields; None: no calibration."""

    @property
    def env_steps(self) -> int:
        """A GPL job's budget in env steps (its ``gpl.env_steps``); 0: the budget is ``episodes``."""
        return int(self.gpl.get("env_steps") or 0) if self.kind == "gpl" else 0


@dataclass(frozen=True)
class RunContext:
    """Where a job runs against and what it was given."""

    database_url: str
    artifact_root: str | None
    out_dir: str
    code_revision: str
    actor: str
    aliases: tuple[str, ...] = ()
    """The aliases the job's version takes (``trainer.runner.version_aliases``)."""
    inputs: dict[str, str] = field(default_factory=dict)
    """Goal → exact task-policy ref (``env/task/goal@N``) of every goal the job needs."""
    checkpoint_dir: str | None = None
    """Where PPO jobs (task, interaction, joint) save their state (``trainer.checkpoint.Checkpoint``);
    None: never."""
    checkpoint_every_s: float = 300.0
    """Seconds between a job's saves."""
    device: str = "cpu"
    """Where PPO jobs train their networks (``trainer.batched``: cuda trains there)."""


def _spec_for(job: JobSpec) -> dict[str, Any]:
    env = envs.make(job.env)
    spec = env.spec()
    shape = observation_shape(job.env, job.kind)
    conv = job.network.get("conv")
    hidden = tuple(job.network.get("hidden", (64, 64)))
    return paper_spec(job.kind, shape, action_count=spec.action_count, goal_count=len(spec.goals),
                      conv=conv, hidden=hidden)


def _load_inputs(store: PolicyStore, ctx: RunContext) -> dict[str, LoadedPolicy]:
    return {goal: store.load(ref) for goal, ref in ctx.inputs.items()}


def _ppo_metadata(result: TrainResult) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "summary": result.summary(),
        "curves": curves.ppo_curves(result.episodes.returns, result.episodes.completed, result.updates),
    }
    if result.resumed:  # bit-identical only when every save came from this code revision
        meta["resumed_from_checkpoint"] = result.resumed
    return meta


def checkpoint_for(job: JobSpec, checkpoint_dir: str | Path, every_s: float = 300.0,
                   writer: str = "") -> Checkpoint:
    """The job's checkpoint file, named by its id and fingerprint (a changed job starts afresh)."""
    path = Path(checkpoint_dir) / f"{_safe_name(job.id)}-{job.fingerprint}.checkpoint.safetensors"
    return Checkpoint(path, every_s, tag=job.fingerprint, writer=writer)


def _checkpoint(job: JobSpec, ctx: RunContext) -> Checkpoint | None:
    if ctx.checkpoint_dir is None:
        return None
    return checkpoint_for(job, ctx.checkpoint_dir, ctx.checkpoint_every_s, ctx.code_revision)


def _train_ppo_job(job: JobSpec, partners: dict[str, FastNetwork], inputs: dict[str, LoadedPolicy],
                   spec: dict[str, Any], progress: Callable[[dict[str, float]], None],
                   checkpoint: Checkpoint | None = None) -> tuple[TrainResult, dict[str, Any]]:
    """A task, interaction or joint job; ``partners`` are ``inputs`` on the fast path (the
    calibration refits a partner from its stored tensors)."""
    config = PPOConfig.from_dict(job.ppo)
    rule = RestartRule.from_dict(job.restart) if job.restart else None
    extra: dict[str, Any] = {}
    if job.kind in ("task", "interaction"):
        view, extra = _learner_view(job, inputs, partners)
        result, attempts = train_with_restarts(view, spec, config, episodes=job.episodes,
                                               seed=job.seed, rule=rule, progress=progress,
                                               checkpoint=checkpoint)
        if rule is not None:
            extra |= _restart_metadata(rule, attempts)
    else:
        result, cost = train_joint(job.env, job.goal, partners, spec, config, options=job.env_options,
                                   episodes=job.episodes, seed=job.seed, progress=progress,
                                   checkpoint=checkpoint)
        extra["training_cost"] = cost
    extra["hyperparameters"] = config.as_dict()
    return result, extra


def _learner_view(job: JobSpec, inputs: dict[str, LoadedPolicy],
                  partners: dict[str, FastNetwork] | None = None) -> tuple[Any, dict[str, Any]]:
    """A task or interaction job's learner environment, and what it adds to the metadata (the
    learner's agent; the partner critic's calibration)."""
    if job.kind == "task":
        view, agent = task_view(job.env, job.goal, job.env_options)
        return view, {"learner_agent": agent}
    extra: dict[str, Any] = {}
    loaded = inputs[job.goal]
    partner = (partners or {}).get(job.goal) or FastNetwork(loaded.spec, loaded.tensors)
    if job.critic_calibration is not None:
        partner, extra["critic_calibration"] = calibrate_critic(
            job.env, job.goal, loaded.spec, loaded.tensors, job.env_options,
            CalibrationConfig.from_dict(job.critic_calibration), job.seed)
    return interaction_view(job.env, job.goal, partner, job.env_options, job.seed), extra


def _restart_metadata(rule: RestartRule, attempts: list[dict[str, Any]]) -> dict[str, Any]:
    return {"restart": {"rule": vars(rule), "attempts": attempts},
            "training_cost": {
                "attempts": len(attempts),
                "env_steps": sum(a["env_steps"] for a in attempts),
                "wall_time_s": round(sum(a["wall_time_s"] for a in attempts), 3),
                "episodes": sum(a["episodes"] for a in attempts),
            }}


def _train_gi_job(job: JobSpec, policies: dict[str, FastNetwork], spec: dict[str, Any],
                  report: Report) -> tuple[dict[str, Any], dict[str, Any]]:
    fit = dict(job.fit)
    stride = int(fit.pop("stride", 1))
    config = GIConfig.from_dict(fit)
    options = dict(job.env_options) | {"n_agents": int(job.env_options.get("n_agents", 2))}
    env = envs.make(job.env, **options)
    data = record_episodes(env, policies, job.episodes, job.seed, stride=stride,
                           reset_options=goal_sampler({}, among=set(policies))(env))
    report(job.id, {"episodes": float(job.episodes)})
    result = train_goal_inference(data, spec, config, job.seed)
    meta = {
        "summary": {"samples": len(data), "validation_accuracy": result.validation_accuracy,
                    "chance": result.chance, "wall_time_s": round(result.wall_time_s, 3)},
        "accuracy_by_time": result.accuracy_by_time,
        "curves": {"accuracy_by_time": result.accuracy_by_time, "chance": result.chance,
                   "loss": [round(v, 5) for v in result.loss_curve]},
        "hyperparameters": {**vars(config), "stride": stride},
    }
    return result.tensors(), meta


def _train_gpl_job(job: JobSpec, partners: dict[str, FastNetwork],
                   progress: Callable[[dict[str, float]], None]) -> tuple[dict[str, Any], dict[str, Any],
                                                                        dict[str, Any]]:
    """GPL beside teammates running the goal's task policy; (spec, tensors, metadata)."""
    from trainer.gpl import GPLConfig, train_gpl

    config = GPLConfig.from_dict(job.gpl)
    result = train_gpl(partners[job.goal], config, env_options=job.env_options, episodes=job.episodes,
                       seed=job.seed, progress=progress)
    ep_x, ep_return = curves.downsample(result.returns)
    _, ep_completed = curves.downsample([float(c) for c in result.completed])
    _, ep_agents = curves.downsample(result.team_sizes)
    keys = ("env_steps", "episodes", "q_loss", "model_loss", "model_accuracy", "mean_q", "epsilon")
    every = max(1, len(result.updates) // 200)
    updates = result.updates[::every]
    summary = result.summary()
    meta = {
        "summary": summary,
        "curves": {"episode": ep_x, "episode_return": ep_return, "episode_completion": ep_completed,
                   "episode_agents_present": ep_agents,
                   "greedy": {"env_steps": [e["env_steps"] for e in result.evaluations],
                              "return": [round(e["greedy_return"], 4) for e in result.evaluations]},
                   "updates": {k: [u.get(k) for u in updates] for k in keys}},
        "hyperparameters": config.as_dict(),
        "training_cost": {"wall_time_s": summary["wall_time_s"], "env_steps": result.env_steps,
                          "episodes": len(result.returns), "updates": len(result.updates),
                          "max_agents_in_training": config.max_agents,
                          "mean_agents_present": round(float(sum(result.team_sizes))
                                                       / max(1, len(result.team_sizes)), 3)},
    }
    return result.spec, result.tensors(), meta


def find_existing(store: Any, job: JobSpec) -> str | None:
    """The ref of a version this job already produced (same plan, job and fingerprint), if any."""
    kind = job.kind
    goal = None if kind == "goal_inference" else job.goal
    token: str | None = None
    while True:
        page = store.list_versions(env=job.env, kind=kind, goal=goal, limit=200, page_token=token)
        for version in page.items:
            plan = version.metadata.get("plan", {})
            if plan.get("fingerprint") == job.fingerprint and plan.get("name") == job.plan \
                    and not version.deprecated:
                return str(version.ref)
        token = page.next_token
        if token is None:
            return None


def _safe_name(job_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", job_id)


def run_job(job: JobSpec, ctx: RunContext, report: Report) -> dict[str, Any]:
    """Train ``job``, register it, draw its curves; returns ``{"ref", "summary", "png"}``.

    The store is asked again first: when another run (another process, machine or Ray task on
    the same store) registered this job since the plan was read, its version is returned with
    ``"reused": True`` and nothing is trained.
    """
    if ctx.device != "cpu" and job.kind in BATCHED_KINDS:  # the stacked trainer runs on a GPU
        return run_batch([job], [ctx], report)[0]
    store = PolicyStore.open(ctx.database_url, ctx.artifact_root)
    try:
        existing = find_existing(store, job)
        if existing is not None:
            summary = store.get_version(existing).metadata.get("summary", {})
            return {"ref": existing, "summary": summary, "png": None, "reused": True}
        inputs = _load_inputs(store, ctx)
        networks = {goal: FastNetwork(p.spec, p.tensors) for goal, p in inputs.items()}

        def progress(stats: dict[str, float]) -> None:
            report(job.id, stats)

        if job.kind == "gpl":
            spec, tensors, meta = _train_gpl_job(job, networks, progress)
        elif job.kind == "goal_inference":
            spec = _spec_for(job)
            tensors, meta = _train_gi_job(job, networks, spec, report)
        else:
            spec = _spec_for(job)
            result, meta = _train_ppo_job(job, networks, inputs, spec, progress, _checkpoint(job, ctx))
            meta |= _ppo_metadata(result)
            tensors = result.tensors()
        return _register(store, job, ctx, spec, tensors, meta)
    finally:
        store.close()


def _register(store: PolicyStore, job: JobSpec, ctx: RunContext, spec: dict[str, Any],
              tensors: dict[str, Any], meta: dict[str, Any]) -> dict[str, Any]:
    """Register a job's trained tensors with its metadata, draw its curves; ``run_job``'s result."""
    meta = meta | {
        "plan": {"name": job.plan, "job": job.id, "fingerprint": job.fingerprint},
        "seed": job.seed,
        "budget": {"episodes": job.episodes} | ({"env_steps": job.env_steps} if job.env_steps else {}),
        "env_options": job.env_options,
        "env_revision": envs.make(job.env).spec().revision,
        "code_revision": ctx.code_revision,
        "trainer": "coexist.trainer/1",
    }
    version = store.register(
        job.env, job.kind, "" if job.kind == "goal_inference" else job.goal,
        encode_safetensors(tensors), spec, actor=ctx.actor, metadata=_json_safe(meta),
        trained_against=sorted(ctx.inputs.values()),
        aliases=list(ctx.aliases),
    )
    png_path = Path(ctx.out_dir) / f"{_safe_name(job.id)}.png"
    png = curves.draw(meta["curves"], f"{version.ref} ({job.id})", png_path)
    return {"ref": version.ref, "summary": meta["summary"], "png": str(png) if png else None}


# ---------------------------------------------------------------------------------------------
# Seed batches: the seeds of one job trained together (trainer.batched)

BATCHED_KINDS = ("task", "interaction", "joint")
"""The job kinds whose seeds train as one batch; the others run a seed at a time."""


def batch_key(job: JobSpec) -> str | None:
    """What a job shares with the other seeds of its batch (None: it trains alone): everything
    but its seed and its inputs, which are its own seed's task policies."""
    if job.kind not in BATCHED_KINDS:
        return None
    return json.dumps([job.plan, job.kind, job.env, job.goal, job.episodes, job.env_options, job.ppo,
                       job.network, job.restart, job.critic_calibration], sort_keys=True, default=str)


def run_batch(jobs: list[JobSpec], ctxs: list[RunContext], report: Report) -> list[dict[str, Any]]:
    """Train the seeds ``jobs`` of one job together and register each as its own version;
    ``run_job``'s result per job, in order. A seed already in the store is reused, not trained."""
    if len(jobs) != len(ctxs) or len({batch_key(j) for j in jobs}) != 1 or batch_key(jobs[0]) is None:
        raise ValueError("a batch is the seeds of one task, interaction or joint job, each with its "
                         "context")
    from trainer.batched import train_batched

    store = PolicyStore.open(ctxs[0].database_url, ctxs[0].artifact_root)
    try:
        outcomes: dict[int, dict[str, Any]] = {}
        todo: list[int] = []
        for i, job in enumerate(jobs):
            existing = find_existing(store, job)
            if existing is None:
                todo.append(i)
            else:
                summary = store.get_version(existing).metadata.get("summary", {})
                outcomes[i] = {"ref": existing, "summary": summary, "png": None, "reused": True}
        if todo:
            first = jobs[todo[0]]
            spec = _spec_for(first)
            config = PPOConfig.from_dict(first.ppo)
            rule = RestartRule.from_dict(first.restart) if first.restart else None
            views, extras = [], []
            for i in todo:
                view, extra = _batch_view(jobs[i], _load_inputs(store, ctxs[i]))
                views.append(view)
                extras.append(extra)

            def progress(index: int, stats: dict[str, float]) -> None:
                report(jobs[todo[index]].id, stats)

            trained = train_batched(views, spec, config, episodes=first.episodes,
                                    seeds=[jobs[i].seed for i in todo], rule=rule, progress=progress,
                                    checkpoints=[_checkpoint(jobs[i], ctxs[i]) for i in todo],
                                    device=ctxs[0].device)
            batch = {"seeds": [jobs[i].seed for i in todo], "size": len(todo), "device": ctxs[0].device}
            for i, extra, (result, attempts) in zip(todo, extras, trained, strict=True):
                meta = extra | _ppo_metadata(result) | {"hyperparameters": config.as_dict(),
                                                        "seed_batch": batch}
                if rule is not None:
                    meta |= _restart_metadata(rule, attempts)
                if jobs[i].kind == "joint":
                    meta["training_cost"] = joint_cost(jobs[i].env, jobs[i].goal, result)
                outcomes[i] = _register(store, jobs[i], ctxs[i], spec, result.tensors(), meta)
    finally:
        store.close()
    return [outcomes[i] for i in range(len(jobs))]


def _batch_view(job: JobSpec, inputs: dict[str, LoadedPolicy]) -> tuple[Any, dict[str, Any]]:
    """One seed's learner environment in a batch, and what it adds to the metadata."""
    if job.kind != "joint":
        return _learner_view(job, inputs)
    partners = {goal: FastNetwork(p.spec, p.tensors) for goal, p in inputs.items()}
    return joint_view(job.env, parse_combination(job.goal), partners, job.env_options, job.seed), {}


def _json_safe(value: Any) -> Any:
    """NaN and infinities become null (JSON has neither)."""
    if isinstance(value, float):
        return None if value != value or value in (float("inf"), float("-inf")) else value
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value
