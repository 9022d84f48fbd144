"""Training speed and quality: coexist's PPO against Stable-Baselines3's PPO, side by side in one run.

The same task (a particle goal area with one agent; a cooking recipe alone in the kitchen), the same
networks (separate policy and value nets, two 64-unit tanh layers; plus one 3×3, 16-channel
convolution on cooking), Table 1's hyperparameters (SB3 gets the entropy coefficient annealed per
episode by a callback, its weight decay through the optimiser's kwargs), one torch thread each, the
same env-step budget. Figures: env steps/s over the whole training run (rollouts and updates), and
on particle the mean return of the trained policy over 100 evaluation episodes (stochastic actions,
the same evaluation seeds for both), for 3 seeds (the issue's figure) and for 10 seeds (a check that
the comparison is not seed noise). "Within noise" is judged by the difference of the seed means
against its standard error.

What is matched, and why it matters for the comparison:

- The entropy coefficient of an update is the schedule's value at the *start* of its rollout in
  coexist; SB3's callback sets the same value at each rollout start (``_on_rollout_start``), not
  after every step (which gave SB3 the value at the rollout's end).
- SB3 collects whole rollouts of ``n_steps``: it takes 10,240 steps where coexist's 200 episodes are
  10,000 (both make 5 updates); both counts are recorded and the speed is each one's own.
- Everything else already agrees: advantages standardised per minibatch, no value clipping, the
  value loss a plain mean square with c1 = 0.25, orthogonal initialisation (√2 trunk, 0.01 policy
  head, 1 value head), raw observations, time-limit truncation bootstrapped with ``γ·V(s_T)``, a
  smaller last minibatch (2048 = 20 × 100 + 48), Adam eps 1e-5 with L2 weight decay.
- Evaluation: 20 episodes per seed had a standard error of ~0.3 on a seed's mean (start positions
  vary a lot), as large as the gap it was meant to measure; 100 episodes, the same for both.

Run: ``.venv/bin/python -m benchmarks.run train`` (writes ``benchmarks/results/train.json``).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

import trainer.ppo as ppo
from benchmarks.common import clocked, write_result
from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork, sample_action
from trainer.architecture import paper_spec
from trainer.independent import sb3_model, sb3_schedule, task_gym
from trainer.ppo import PPOConfig, train
from trainer.views import task_view

SEEDS = (0, 1, 2)
CHECK_SEEDS = tuple(range(10))
PARTICLE_GOAL = "c2"
PARTICLE_EPISODES = 200  # the paper's budget per particle task (§3.5): 10,000 env steps
COOKING_GOAL = "tomato_lettuce"
COOKING_EPISODES = 25  # up to 400 steps each: a speed figure only, far from a learning budget
EVAL_EPISODES = 100


def _gym_env(env_name: str, goal: str, options: dict[str, Any]) -> Any:
    """The learner's view as a gymnasium env, for SB3 (trainer.independent's wrapper)."""
    view, _ = task_view(env_name, goal, options)
    return task_gym(view)


def _run_sb3(env_name: str, goal: str, options: dict[str, Any], config: PPOConfig, steps: int,
             seed: int, conv: bool) -> tuple[float, Any]:
    env = _gym_env(env_name, goal, options)
    model = sb3_model(env, config, seed, conv)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=sb3_schedule(model, env, config))
    return model.num_timesteps / (time.perf_counter() - start), model


def _evaluate(env_name: str, goal: str, options: dict[str, Any], act: Any) -> tuple[float, float]:
    """Mean return over the evaluation episodes and its standard error."""
    view, _ = task_view(env_name, goal, options)
    rng = np.random.default_rng(1234)
    returns = []
    for episode in range(EVAL_EPISODES):
        obs = view.reset(seed=10_000 + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = view.step(act(obs, rng))
            total += reward
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns)), float(np.std(returns, ddof=1) / np.sqrt(len(returns)))


def _compare(env_name: str, goal: str, options: dict[str, Any], episodes: int, conv: bool,
             seeds: tuple[int, ...], quality: bool) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    config = PPOConfig()
    rows = []
    for seed in seeds:
        view, _ = task_view(env_name, goal, options)
        spec = paper_spec("task", view.observation_shape, action_count=view.action_count, conv=conv)
        with clocked(ppo, "update") as update_time:
            result = train(view, spec, config, episodes=episodes, seed=seed)
        ours_sps = result.env_steps / result.wall_time_s
        update_share = update_time[0] / result.wall_time_s
        sb3_sps, model = _run_sb3(env_name, goal, options, config, result.env_steps, seed, conv)
        row: dict[str, Any] = {"seed": seed, "env_steps": result.env_steps,
                               "sb3_env_steps": model.num_timesteps,
                               "coexist_steps_per_s": round(ours_sps), "sb3_steps_per_s": round(sb3_sps),
                               "speedup": round(ours_sps / sb3_sps, 2),
                               "coexist_update_share": round(update_share, 3)}
        if quality:
            fast = FastNetwork(parse_spec(spec), result.tensors())
            ours = _evaluate(env_name, goal, options,
                             lambda o, rng, f=fast: sample_action(f.logits(o), rng)[0])
            theirs = _evaluate(env_name, goal, options,
                               lambda o, _, m=model: int(m.predict(o, deterministic=False)[0]))
            row["coexist_eval_return"], row["coexist_eval_return_se"] = round(ours[0], 3), round(ours[1], 3)
            row["sb3_eval_return"], row["sb3_eval_return_se"] = round(theirs[0], 3), round(theirs[1], 3)
        rows.append(row)
        print(row, flush=True)
    out: dict[str, Any] = {"goal": goal, "episodes_per_seed": episodes, "seeds": list(seeds), "runs": rows}
    for key in ("speedup", "coexist_steps_per_s", "sb3_steps_per_s", "coexist_update_share"):
        out[f"{key}_median"] = statistics.median(r[key] for r in rows)
    if quality and len(rows) > 1:
        for who in ("coexist", "sb3"):
            values = [r[f"{who}_eval_return"] for r in rows]
            out[f"{who}_eval_return_mean"] = round(statistics.fmean(values), 3)
            out[f"{who}_eval_return_stdev"] = round(statistics.stdev(values), 3)
        # The seed means' difference against its standard error (Welch): within noise if above −2 SE.
        diff = out["coexist_eval_return_mean"] - out["sb3_eval_return_mean"]
        n = len(rows)
        se = (out["coexist_eval_return_stdev"] ** 2 / n + out["sb3_eval_return_stdev"] ** 2 / n) ** 0.5
        out["return_difference"] = round(diff, 3)
        out["return_difference_se"] = round(se, 3)
        out["return_at_least_sb3_within_noise"] = bool(diff >= -2 * se)
    return out


def main() -> None:
    figures = {
        "settings": {"ppo": PPOConfig().as_dict(), "network": "separate policy/value nets, 64-64 tanh",
                     "torch_threads": 1},
        "particle": _compare("particle", PARTICLE_GOAL, {"n_agents": 1}, PARTICLE_EPISODES, False, SEEDS,
                             quality=True),
        "particle_10_seeds": _compare("particle", PARTICLE_GOAL, {"n_agents": 1}, PARTICLE_EPISODES, False,
                                      CHECK_SEEDS, quality=True),
        "cooking": _compare("cooking", COOKING_GOAL, {"n_agents": 1}, COOKING_EPISODES, True, SEEDS,
                            quality=False),
    }
    path = write_result("train", figures)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
