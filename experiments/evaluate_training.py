"""A small evaluation of what a plan trained (the figures of the training sittings' report).

The report is ``docs/reports/2026-12-training-sittings.md``.

Not the batch-evaluation client (that is ``coexist evaluate``, another piece of work): this reads a
plan's versions from the store — the same ones a rerun of the plan would skip to — and measures

- **task policies**: completion rate and mean return in single-agent episodes (the task view the
  policy was trained on), actions sampled as the blend uses them, and with the most probable action,
  and the mean task weight w_t entropy blending would give the policy along those episodes;
- **goal inference**: the accuracy by tenth of normalised episode time kept with the model;
- **interaction policies**: the partner's completion rate and return when ``agent_0`` runs the
  interaction policy for the partner's goal, against the same episodes (same seeds, same partner
  draws) with ``agent_0`` standing still — "the partner alone" — and acting uniformly at random
  — "a random helper", the floor a learnt helper should clear;
- **cost**: each job's wall time and env steps from its version's metadata, abandoned restart
  attempts and the critic calibration included.

Run: ``python -m experiments.evaluate_training PLAN --database-url URL --artifact-root DIR --out JSON``.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from policy_store.networks.numpy_forward import FastNetwork, PolicyActor
from policy_store.store import PolicyStore
from service.blending import log_softmax, normalized_entropy
from trainer.jobs import JobSpec, find_existing
from trainer.plan import Plan, load_plan
from trainer.single_agent import NEUTRAL_ACTION, SingleAgentView, TaskReward
from trainer.views import goal_sampler, task_view

EVAL_SEED = 50_000
"""Evaluation episodes use seeds from here on: none of them was a training episode's seed."""


def _network(store: PolicyStore, ref: str) -> FastNetwork:
    loaded = store.load(ref)
    return FastNetwork(loaded.spec, loaded.tensors)


def _run_episodes(view: SingleAgentView, act: Callable[[np.ndarray], int], episodes: int) -> dict[str, Any]:
    """Completion rate, mean return and mean length of ``episodes`` episodes of ``view``; where the
    env reports sub-goals (cooking), how many episodes ended with how many of them done."""
    returns, completed, lengths = [], [], []
    ends: dict[str, int] = {}
    for episode in range(episodes):
        obs = view.reset(seed=EVAL_SEED + episode)
        total, steps, done = 0.0, 0, False
        info: dict[str, Any] = {}
        while not done:
            obs, reward, terminated, truncated, info = view.step(act(obs))
            total += reward
            steps += 1
            done = terminated or truncated
        returns.append(total)
        completed.append(bool(info.get("completed", False)))
        lengths.append(steps)
        if "subgoals_done" in info:
            ends[str(info["subgoals_done"])] = ends.get(str(info["subgoals_done"]), 0) + 1
    out: dict[str, Any] = {
        "completion_rate": float(np.mean(completed)), "mean_return": float(np.mean(returns)),
        "return_se": float(np.std(returns, ddof=1) / np.sqrt(episodes)) if episodes > 1 else 0.0,
        "mean_length": float(np.mean(lengths))}
    if ends:
        out["subgoals_at_end"] = dict(sorted(ends.items(), key=lambda kv: int(kv[0])))
    return out


def evaluate_task(store: PolicyStore, job: JobSpec, ref: str, episodes: int) -> dict[str, Any]:
    """A task policy alone in its task view: sampled and most-probable actions. With each, the
    mean task weight w_t = 1 − H(π_t)/log|A| that entropy blending would give it along those
    episodes (``mean_task_weight``): near 1, the interaction policies get little of a step."""
    policy = _network(store, ref)
    out: dict[str, Any] = {"ref": ref}
    for mode, greedy in (("sampled", False), ("greedy", True)):
        view, _ = task_view(job.env, job.goal, job.env_options)
        actor = PolicyActor(policy, np.random.default_rng([job.seed, 7]), greedy=greedy)
        weights: list[float] = []

        def act(obs: np.ndarray, actor: PolicyActor = actor, weights: list[float] = weights) -> int:
            weights.append(1.0 - float(normalized_entropy(log_softmax(policy.logits(obs)))))
            return actor(obs)

        out[mode] = _run_episodes(view, act, episodes)
        out[mode]["mean_task_weight"] = round(float(np.mean(weights)), 4)
    return out


def _partner_view(job: JobSpec, partner: FastNetwork) -> SingleAgentView:
    """``agent_0`` beside ``agent_1`` pursuing the job's goal with its task policy; the reward
    reported is the partner's own (its task reward), its completion the partner's."""
    from trainer import envs

    opts = {k: v for k, v in job.env_options.items() if k != "goals"}
    opts["n_agents"] = max(int(opts.get("n_agents", 2)), 2)
    env = envs.make(job.env, **opts)
    partners = {"agent_1": PolicyActor(partner, np.random.default_rng([job.seed, 11]))}
    return SingleAgentView(env, TaskReward("agent_1"), learner="agent_0", paired_with="agent_1",
                           partners=partners, reset_options=goal_sampler({"agent_1": job.goal})(env))


def evaluate_interaction(store: PolicyStore, job: JobSpec, ref: str, task_ref: str,
                         episodes: int) -> dict[str, Any]:
    """The partner's completion and return with the interaction policy helping, and alone."""
    helper = _network(store, ref)
    partner = _network(store, task_ref)
    rng = np.random.default_rng([job.seed, 13])
    helped = _run_episodes(_partner_view(job, partner), PolicyActor(helper, rng), episodes)
    alone = _run_episodes(_partner_view(job, partner), lambda obs: NEUTRAL_ACTION, episodes)
    coin = np.random.default_rng([job.seed, 17])
    view = _partner_view(job, partner)
    random = _run_episodes(view, lambda obs: int(coin.integers(view.action_count)), episodes)
    return {"ref": ref, "partner": task_ref, "helped": helped, "alone": alone, "random_helper": random,
            "completion_gain": helped["completion_rate"] - alone["completion_rate"],
            "return_gain": helped["mean_return"] - alone["mean_return"]}


def _cost(version: Any) -> dict[str, Any]:
    """What the job cost: its wall time and env steps, with every restart attempt
    (``trainer.restarts.RestartRule``) and the critic calibration (``trainer.calibration``) counted."""
    meta = version.metadata
    summary = meta.get("summary", {})
    cost = {"wall_time_s": summary.get("wall_time_s"), "env_steps": summary.get("env_steps"),
            "train_final_mean_return": summary.get("final_mean_return"),
            "train_final_completion_rate": summary.get("final_completion_rate")}
    if "restart" in meta:
        total = meta.get("training_cost", {})
        cost |= {"attempts": total.get("attempts"), "wall_time_s": total.get("wall_time_s"),
                 "env_steps": total.get("env_steps"), "kept_attempt_wall_time_s": summary.get("wall_time_s")}
    calibration = meta.get("critic_calibration")
    if calibration and isinstance(cost["wall_time_s"], int | float):
        cost["critic_calibration_s"] = calibration.get("wall_time_s", 0.0)
        cost["wall_time_s"] = round(cost["wall_time_s"] + cost["critic_calibration_s"], 3)
    return cost


def _mean(values: list[float]) -> float | None:
    return round(statistics.fmean(values), 4) if values else None


def evaluate_plan(plan: Plan, store: PolicyStore, episodes: int) -> dict[str, Any]:
    """Every trained job of ``plan`` found in ``store``, evaluated; aggregates per kind."""
    refs = {job.id: find_existing(store, job) for job in plan.jobs}
    out: dict[str, Any] = {"plan": plan.name, "env": plan.env, "episodes_per_policy": episodes,
                           "missing": sorted(j for j, r in refs.items() if r is None),
                           "task": {}, "interaction": {}, "goal_inference": {}, "joint": {}, "cost": {}}
    for job in plan.jobs:
        ref = refs[job.id]
        if ref is None:
            continue
        version = store.get_version(ref)
        out["cost"][job.id] = _cost(version)
        if job.kind == "task":
            out["task"][job.goal] = evaluate_task(store, job, ref, episodes)
        elif job.kind == "interaction":
            task_ref = refs[plan.depends[job.id][0]]
            if task_ref is not None:
                out["interaction"][job.goal] = evaluate_interaction(store, job, ref, task_ref, episodes)
        elif job.kind == "goal_inference":
            meta, summary = version.metadata, version.metadata.get("summary", {})
            out["goal_inference"] = {"ref": ref, "accuracy_by_time": meta.get("accuracy_by_time"),
                                     "chance": summary.get("chance"),
                                     "validation_accuracy": summary.get("validation_accuracy")}
        else:
            out["joint"][job.goal] = {"ref": ref, **_cost(version),
                                      "training_cost": version.metadata.get("training_cost")}
    tasks, helps = out["task"].values(), out["interaction"].values()
    out["aggregate"] = {
        "task_completion_sampled": _mean([t["sampled"]["completion_rate"] for t in tasks]),
        "task_completion_greedy": _mean([t["greedy"]["completion_rate"] for t in tasks]),
        "task_return_sampled": _mean([t["sampled"]["mean_return"] for t in tasks]),
        "partner_completion_helped": _mean([h["helped"]["completion_rate"] for h in helps]),
        "partner_completion_alone": _mean([h["alone"]["completion_rate"] for h in helps]),
        "partner_return_helped": _mean([h["helped"]["mean_return"] for h in helps]),
        "partner_return_alone": _mean([h["alone"]["mean_return"] for h in helps]),
        "partner_completion_random_helper": _mean([h["random_helper"]["completion_rate"] for h in helps]),
        "interaction_policies_raising_partner_return": sum(h["return_gain"] > 0 for h in helps),
        "interaction_policies": len(out["interaction"]),
    }
    by_kind: dict[str, float] = {}
    for job_id, cost in out["cost"].items():
        kind = job_id.split("/", 1)[0]
        by_kind[kind] = by_kind.get(kind, 0.0) + float(cost["wall_time_s"] or 0.0)
    out["wall_time_s_by_kind"] = {k: round(v, 1) for k, v in by_kind.items()}
    return out


def main(argv: list[str] | None = None) -> None:
    """Evaluate a plan's trained versions and write the figures as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("plan", type=Path)
    parser.add_argument("--database-url", required=True)
    parser.add_argument("--artifact-root", required=True)
    parser.add_argument("--episodes", type=int, default=50, help="Evaluation episodes per policy.")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    store = PolicyStore.open(args.database_url, args.artifact_root)
    try:
        figures = evaluate_plan(load_plan(args.plan), store, args.episodes)
    finally:
        store.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=1) + "\n")
    print(json.dumps(figures["aggregate"], indent=1))
    print(json.dumps(figures["wall_time_s_by_kind"]))


if __name__ == "__main__":
    main()
