"""Training plans: a TOML file per environment describing what to train, turned into a job graph
and run — jobs in parallel up to the cores, each registering its result in the store.

The graph follows the paper's §3.5: task policies first; the goal-inference data and model, the
interaction policies and the joint baseline read task policies, so they wait for them. Every job
has a *fingerprint* (a hash of the plan's name, the job and every setting that shapes its result,
including its inputs' fingerprints); a job whose fingerprint is already in the store's metadata is
skipped and its version reused, which is how an interrupted plan resumes. The format is documented
in ``docs/training.md``; ``trainer/plans/`` holds the plans shipped with the package, and
``experiments/plans/`` the plans of experiments (not shipped).

This module is the plan file and its job graph (:func:`parse_plan`, :func:`select_jobs`,
:func:`batches`); :mod:`trainer.runner` runs a plan against a store (:func:`~trainer.runner.run_plan`,
:func:`~trainer.runner.plan_status`) on one of the executors of :mod:`trainer.executors`.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.config import check_device_name
from trainer.jobs import JobSpec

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
    from trainer.restarts import RestartRule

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
