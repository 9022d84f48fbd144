"""Training speed and quality: coexist's PPO against Stable-Baselines3's PPO, side by side in one run.

The same task (a particle goal area with one agent; a cooking recipe alone in the kitchen), the same
networks (separate policy and value nets, two 64-unit tanh layers; plus one 3×3, 16-channel
convolution on cooking), Table 1's hyperparameters (SB3 gets the entropy coefficient annealed per
episode by a callback, its weight decay through the optimiser's kwargs), one torch thread each, the
same env-step budget. Figures: env steps/s over the whole training run (rollouts and updates), and
on particle the mean return of the trained policy over 20 evaluation episodes (stochastic actions,
the same evaluation seeds for both), for 3 seeds.

Run: ``.venv/bin/python -m benchmarks.run train`` (writes ``benchmarks/results/train.json``).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from benchmarks.common import write_result
from policy_store.networks import paper_spec, parse_spec
from trainer.fast import FastNetwork, sample_action
from trainer.ppo import PPOConfig, train
from trainer.views import task_view

SEEDS = (0, 1, 2)
PARTICLE_GOAL = "c2"
PARTICLE_EPISODES = 200  # the paper's budget per particle task (§3.5): 10,000 env steps
COOKING_GOAL = "tomato_lettuce"
COOKING_EPISODES = 25  # up to 400 steps each: a speed figure only, far from a learning budget
EVAL_EPISODES = 20


def _gym_env(env_name: str, goal: str, options: dict[str, Any]) -> Any:
    """The learner's view as a gymnasium env, for SB3."""
    import gymnasium

    view, _ = task_view(env_name, goal, options)

    class LearnerGym(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(0.0, np.inf, view.observation_shape, np.float32)
        action_space = gymnasium.spaces.Discrete(view.action_count)

        def __init__(self) -> None:
            self.episodes = 0

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
            return view.reset(seed=seed).copy(), {}

        def step(self, action: Any) -> Any:
            obs, reward, terminated, truncated, info = view.step(int(action))
            if terminated or truncated:
                self.episodes += 1
            return obs.copy(), reward, terminated, truncated, info

    return LearnerGym()


def _sb3_model(env: Any, config: PPOConfig, seed: int, conv: bool) -> Any:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class Conv3x3(BaseFeaturesExtractor):
        """One 3×3 'same' convolution, 16 channels, tanh, flattened: the paper's grid layer."""

        def __init__(self, space: Any) -> None:
            c, h, w = space.shape
            super().__init__(space, features_dim=16 * h * w)
            self.conv = torch.nn.Conv2d(c, 16, 3, padding=1)

        def forward(self, x: Any) -> Any:
            return torch.tanh(self.conv(x)).flatten(1)

    from stable_baselines3.common.torch_layers import FlattenExtractor

    policy_kwargs: dict[str, Any] = {
        "net_arch": {"pi": [64, 64], "vf": [64, 64]},
        "activation_fn": torch.nn.Tanh,
        "share_features_extractor": False,
        "features_extractor_class": Conv3x3 if conv else FlattenExtractor,
        "optimizer_kwargs": {"weight_decay": config.weight_decay, "eps": 1e-5},
    }
    return PPO("MlpPolicy", env, learning_rate=config.learning_rate, n_steps=config.rollout_steps,
               batch_size=config.minibatch_size, n_epochs=config.update_epochs, gamma=config.gamma,
               gae_lambda=config.gae_lambda, clip_range=config.clip_coef, ent_coef=config.entropy_start,
               vf_coef=config.value_coef, max_grad_norm=config.max_grad_norm, policy_kwargs=policy_kwargs,
               seed=seed, device="cpu", verbose=0)


def _run_sb3(env_name: str, goal: str, options: dict[str, Any], config: PPOConfig, steps: int,
             seed: int, conv: bool) -> tuple[float, Any]:
    from stable_baselines3.common.callbacks import BaseCallback

    env = _gym_env(env_name, goal, options)
    model = _sb3_model(env, config, seed, conv)

    class AnnealEntropy(BaseCallback):
        def _on_step(self) -> bool:
            model.ent_coef = config.entropy_coefficient(env.episodes, self.num_timesteps, 0)
            return True

    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=AnnealEntropy())
    return steps / (time.perf_counter() - start), model


def _evaluate(env_name: str, goal: str, options: dict[str, Any], act: Any) -> float:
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
    return float(np.mean(returns))


def _compare(env_name: str, goal: str, options: dict[str, Any], episodes: int, conv: bool,
             seeds: tuple[int, ...], quality: bool) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    config = PPOConfig()
    rows = []
    for seed in seeds:
        view, _ = task_view(env_name, goal, options)
        spec = paper_spec("task", view.observation_shape, action_count=view.action_count, conv=conv)
        result = train(view, spec, config, episodes=episodes, seed=seed)
        ours_sps = result.env_steps / result.wall_time_s
        sb3_sps, model = _run_sb3(env_name, goal, options, config, result.env_steps, seed, conv)
        row: dict[str, Any] = {"seed": seed, "env_steps": result.env_steps,
                               "coexist_steps_per_s": round(ours_sps), "sb3_steps_per_s": round(sb3_sps),
                               "speedup": round(ours_sps / sb3_sps, 2)}
        if quality:
            fast = FastNetwork(parse_spec(spec), result.tensors())
            row["coexist_eval_return"] = round(_evaluate(
                env_name, goal, options, lambda o, rng, f=fast: sample_action(f.logits(o), rng)[0]), 3)
            row["sb3_eval_return"] = round(_evaluate(
                env_name, goal, options, lambda o, _, m=model: int(m.predict(o, deterministic=False)[0])), 3)
        rows.append(row)
        print(row, flush=True)
    out: dict[str, Any] = {"goal": goal, "episodes_per_seed": episodes, "seeds": list(seeds), "runs": rows}
    for key in ("speedup", "coexist_steps_per_s", "sb3_steps_per_s"):
        out[f"{key}_median"] = statistics.median(r[key] for r in rows)
    if quality:
        for who in ("coexist", "sb3"):
            values = [r[f"{who}_eval_return"] for r in rows]
            out[f"{who}_eval_return_mean"] = round(statistics.fmean(values), 3)
            out[f"{who}_eval_return_stdev"] = round(statistics.stdev(values), 3) if len(values) > 1 else 0.0
    return out


def main() -> None:
    figures = {
        "settings": {"ppo": PPOConfig().as_dict(), "network": "separate policy/value nets, 64-64 tanh",
                     "torch_threads": 1},
        "particle": _compare("particle", PARTICLE_GOAL, {"n_agents": 1}, PARTICLE_EPISODES, False, SEEDS,
                             quality=True),
        "cooking": _compare("cooking", COOKING_GOAL, {"n_agents": 1}, COOKING_EPISODES, True, SEEDS[:1],
                            quality=False),
    }
    path = write_result("train", figures)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
