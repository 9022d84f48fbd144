"""Seed batches: K seeds of one job trained together (``trainer.batched``) against the same seeds
trained one after another by the unbatched trainer (``trainer.ppo.train``), side by side in one
run, one torch thread, one core.

Per environment (particle: an MLP on the flat view, as its plans train it; cooking: the grid
network with its 3×3 convolution), the same task, Table 1's settings and seeds 0-9:

- total env steps/s of 10 seeds batched (K = 10), and of K = 2 and 5, against the 10 seeds one
  after another, and against Stable-Baselines3's PPO on the same task and networks (the harness
  of ``bench_train``) for the seeds it has time for;
- where the time goes, per phase: env steps (the learner environments' ``step``), the rest of
  the rollouts (forwards, sampling, bookkeeping) and the updates;
- the final returns (mean of each seed's last 100 training episodes) batched against unbatched,
  with Welch's t-test: a seed's run must be the same run batched or not, so p > 0.05 is expected;
- the peak RSS of a process training 10 cooking seeds batched.

Run: ``.venv/bin/python -m benchmarks.run seed_batch`` (writes ``benchmarks/results/seed_batch.json``;
``COEXIST_BENCH_ENVS=particle`` runs one environment).
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import time
from typing import Any

from benchmarks.common import clocked, write_result
from trainer.architecture import paper_spec
from trainer.ppo import PPOConfig, train
from trainer.views import task_view

SEEDS = tuple(range(10))
CASES: dict[str, dict[str, Any]] = {
    # the paper's particle budget (200 episodes = 10,000 steps a seed); a speed figure for cooking
    "particle": {"goal": "c2", "episodes": 200, "conv": False, "sb3_seeds": 3},
    "cooking": {"goal": "tomato_lettuce", "episodes": 10, "conv": True, "sb3_seeds": 2},
}
OPTIONS = {"n_agents": 1}


class _TimedEnv:
    """A learner environment that adds up the wall time of its ``step`` and ``reset``."""

    def __init__(self, env: Any, clock: list[float]) -> None:
        self._env, self._clock = env, clock
        self.observation_shape, self.action_count = env.observation_shape, env.action_count

    def reset(self, seed: int | None = None) -> Any:
        t = time.perf_counter()
        try:
            return self._env.reset(seed=seed)
        finally:
            self._clock[0] += time.perf_counter() - t

    def step(self, action: int) -> Any:
        t = time.perf_counter()
        try:
            return self._env.step(action)
        finally:
            self._clock[0] += time.perf_counter() - t


def _views(case: dict[str, Any], count: int, clock: list[float]) -> tuple[list[Any], dict[str, Any]]:
    views = [_TimedEnv(task_view(case["env"], case["goal"], OPTIONS)[0], clock) for _ in range(count)]
    spec = paper_spec("task", views[0].observation_shape, action_count=views[0].action_count,
                      conv=case["conv"])
    return views, spec


def _phases(total: float, env: float, rollout: float, update: float) -> dict[str, float]:
    return {"env_step_share": round(env / total, 3), "rollout_other_share": round((rollout - env) / total, 3),
            "update_share": round(update / total, 3)}


def _batched(case: dict[str, Any], seeds: tuple[int, ...]) -> dict[str, Any]:
    import trainer.batched as batched

    env_clock = [0.0]
    views, spec = _views(case, len(seeds), env_clock)
    with clocked(batched, "_collect") as rollout_clock, clocked(batched, "_update") as update_clock:
        t = time.perf_counter()
        results = batched.train_batched(views, spec, PPOConfig(), episodes=case["episodes"], seeds=seeds)
        wall = time.perf_counter() - t
    steps = sum(r.env_steps for r, _ in results)
    return {"k": len(seeds), "env_steps": steps, "wall_s": round(wall, 2), "steps_per_s": round(steps / wall),
            **_phases(wall, env_clock[0], rollout_clock[0], update_clock[0]),
            "final_returns": [round(r.summary()["final_mean_return"], 3) for r, _ in results]}


def _unbatched(case: dict[str, Any], seeds: tuple[int, ...]) -> dict[str, Any]:
    import trainer.ppo as ppo

    env_clock = [0.0]
    steps, wall, returns = 0, 0.0, []
    with clocked(ppo, "update") as update_clock:
        for seed in seeds:
            views, spec = _views(case, 1, env_clock)
            t = time.perf_counter()
            result = train(views[0], spec, PPOConfig(), episodes=case["episodes"], seed=seed)
            wall += time.perf_counter() - t
            steps += result.env_steps
            returns.append(round(result.summary()["final_mean_return"], 3))
    rollout = wall - update_clock[0]
    return {"k": 1, "env_steps": steps, "wall_s": round(wall, 2), "steps_per_s": round(steps / wall),
            **_phases(wall, env_clock[0], rollout, update_clock[0]), "final_returns": returns}


def _sb3(case: dict[str, Any], steps_per_seed: int) -> dict[str, Any]:
    from benchmarks.bench_train import _run_sb3

    steps, wall = 0, 0.0
    for seed in range(case["sb3_seeds"]):
        t = time.perf_counter()
        _, model = _run_sb3(case["env"], case["goal"], OPTIONS, PPOConfig(), steps_per_seed, seed,
                            case["conv"])
        wall += time.perf_counter() - t
        steps += model.num_timesteps
    return {"seeds": case["sb3_seeds"], "env_steps": steps, "wall_s": round(wall, 2),
            "steps_per_s": round(steps / wall)}


def _peak_rss_of_ten_cooking_seeds() -> int:
    """Peak RSS (kB) of a fresh process training 10 cooking seeds batched."""
    code = ("from benchmarks.bench_seed_batch import CASES, _batched; "
            "_batched(CASES['cooking'] | {'env': 'cooking'}, tuple(range(10)))")
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    subprocess.run([sys.executable, "-c", code], check=True, timeout=3600)
    after = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(after, before)


COOKING_PLAN_SECONDS_PER_SEED = {"task": 21140, "interaction": 6593, "goal_inference": 2.4, "joint": 3938}
"""The job wall times of ``trainer/plans/cooking.toml`` for one seed, summed per kind, each job on
about one core (docs/reports/2026-12-training-sittings.md, "The full plan's cost")."""


def _projection(speedup: float) -> dict[str, Any]:
    """CPU-hours of the cooking plan with 10 seeds: one seed's measured cost, times ten, divided by
    the K = 10 batch's speed-up on a cooking task job measured here (assumed for every PPO kind;
    goal inference is not batched)."""
    per_seed = sum(COOKING_PLAN_SECONDS_PER_SEED.values())
    batched = (per_seed - COOKING_PLAN_SECONDS_PER_SEED["goal_inference"]) / speedup \
        + COOKING_PLAN_SECONDS_PER_SEED["goal_inference"]
    return {"one_seed_cpu_s": COOKING_PLAN_SECONDS_PER_SEED, "speedup_k10_task_job": speedup,
            "ten_seeds_unbatched_cpu_h": round(10 * per_seed / 3600, 1),
            "ten_seeds_batched_cpu_h": round(10 * batched / 3600, 1), "target_cpu_h": 30}


def _welch(a: list[float], b: list[float]) -> dict[str, float]:
    from scipy.stats import ttest_ind

    test = ttest_ind(a, b, equal_var=False)
    return {"batched_mean": round(statistics.fmean(a), 3), "unbatched_mean": round(statistics.fmean(b), 3),
            "t": round(float(test.statistic), 3), "p": round(float(test.pvalue), 4),
            "equal_within_noise": bool(test.pvalue > 0.05)}


def main() -> None:
    import torch

    torch.set_num_threads(1)
    figures: dict[str, Any] = {"settings": {"ppo": PPOConfig().as_dict(), "seeds": list(SEEDS),
                                            "torch_threads": 1, "options": OPTIONS}}
    wanted = os.environ.get("COEXIST_BENCH_ENVS", ",".join(CASES)).split(",")
    for env_name, case in CASES.items():
        if env_name not in wanted:
            continue
        case = case | {"env": env_name}
        reference = _unbatched(case, SEEDS)
        print(env_name, "unbatched", reference, flush=True)
        runs = {}
        for k in (10, 5, 2):
            chunks = [SEEDS[i:i + k] for i in range(0, len(SEEDS), k)]
            parts = [_batched(case, chunk) for chunk in chunks]
            steps, wall = sum(p["env_steps"] for p in parts), sum(p["wall_s"] for p in parts)
            runs[k] = {"k": k, "env_steps": steps, "wall_s": round(wall, 2),
                       "steps_per_s": round(steps / wall),
                       "speedup_vs_unbatched": round(steps / wall / reference["steps_per_s"], 2),
                       "final_returns": [r for p in parts for r in p["final_returns"]],
                       "phases": [{key: p[key] for key in ("k", "env_step_share", "rollout_other_share",
                                                            "update_share")} for p in parts]}
            print(env_name, f"K={k}", runs[k], flush=True)
        sb3 = _sb3(case, reference["env_steps"] // len(SEEDS))
        print(env_name, "sb3", sb3, flush=True)
        figures[env_name] = {
            "goal": case["goal"], "episodes_per_seed": case["episodes"], "unbatched": reference,
            "batched": {str(k): v for k, v in runs.items()}, "sb3": sb3,
            "speedup_k10_vs_unbatched": runs[10]["speedup_vs_unbatched"],
            "speedup_k10_vs_sb3": round(runs[10]["steps_per_s"] / sb3["steps_per_s"], 2),
            "final_return_test": _welch(runs[10]["final_returns"], reference["final_returns"]),
        }
    if "cooking" in wanted:
        figures["cooking_10_seeds_peak_rss_kb"] = _peak_rss_of_ten_cooking_seeds()
        speedup = figures["cooking"]["speedup_k10_vs_unbatched"]
        figures["cooking_plan_10_seeds_cpu_hours"] = _projection(speedup)
    path = write_result("seed_batch", figures)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
