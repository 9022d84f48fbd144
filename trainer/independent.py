"""Partners trained by an independent method: Stable-Baselines3's PPO (the paper's §3.5).

The paper tests the blended agent "in coexistence with agents trained on their given task with an
independent method". :func:`train_partners` trains a task policy per goal with SB3's PPO — same
view, same budget (episodes) and Table 1's hyperparameters, SB3's own code for everything else —
and registers each in the store as a version of ``env/task/<goal>`` in coexist's network format,
aliased :data:`PARTNER_ALIAS`, its metadata saying who trained it. Nothing of coexist's trainer
touches these weights; evaluation reaches them with ``partner_alias="sb3"``.

The network is the one the store's task policies of that goal have (or ``paper_spec``'s default):
SB3's ``MlpPolicy`` with separate 64-64 tanh networks, behind a 3×3 16-channel tanh convolution
for ``conv_mlp`` specs, is the paper's network, so its weights map one to one onto coexist's
tensors (:func:`sb3_tensors`; a test holds the logits equal).

Run: ``python -m trainer.independent ENV GOAL [GOAL ...] --episodes N --seed S`` with the store in
``COEXIST_DATABASE_URL``/``COEXIST_ARTIFACT_ROOT``.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from policy_store.artifacts import encode_safetensors
from policy_store.store import PolicyStore
from trainer import envs
from trainer.architecture import paper_spec
from trainer.ppo import PPOConfig
from trainer.views import task_view

PARTNER_ALIAS = "sb3"
"""The alias of the independently trained task policies."""


def task_gym(view: Any) -> Any:
    """A coexist task view as a gymnasium env, counting finished episodes."""
    import gymnasium

    class TaskGym(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, view.observation_shape, np.float32)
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

    return TaskGym()


def sb3_model(env: Any, config: PPOConfig, seed: int, conv: bool) -> Any:
    """SB3's PPO with the paper's networks (separate 64-64 tanh policy and value, a 3×3 16-channel
    convolution first with ``conv``) and Table 1's hyperparameters."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor

    class Conv3x3(BaseFeaturesExtractor):
        """One 3×3 'same' convolution, 16 channels, tanh, flattened: the paper's grid layer."""

        def __init__(self, space: Any) -> None:
            c, h, w = space.shape
            super().__init__(space, features_dim=16 * h * w)
            self.conv = torch.nn.Conv2d(c, 16, 3, padding=1)

        def forward(self, x: Any) -> Any:
            return torch.tanh(self.conv(x)).flatten(1)

    kwargs: dict[str, Any] = {
        "net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.Tanh,
        "share_features_extractor": False, "features_extractor_class": Conv3x3 if conv else FlattenExtractor,
        "optimizer_kwargs": {"weight_decay": config.weight_decay, "eps": 1e-5}}
    return PPO("MlpPolicy", env, learning_rate=config.learning_rate, n_steps=config.rollout_steps,
               batch_size=config.minibatch_size, n_epochs=config.update_epochs, gamma=config.gamma,
               gae_lambda=config.gae_lambda, clip_range=config.clip_coef, ent_coef=config.entropy_start,
               vf_coef=config.value_coef, max_grad_norm=config.max_grad_norm, policy_kwargs=kwargs,
               seed=seed, device="cpu", verbose=0)


def sb3_schedule(model: Any, env: Any, config: PPOConfig, episodes: int | None = None) -> Any:
    """An SB3 callback that sets coexist's entropy coefficient as each rollout starts (the coming
    update's value) and, with ``episodes``, stops once ``env`` (:func:`task_gym`) has finished
    that many episodes."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Schedule(BaseCallback):
        def _on_rollout_start(self) -> None:
            updates = model._n_updates // max(model.n_epochs, 1)
            model.ent_coef = config.entropy_coefficient(env.episodes, self.num_timesteps, updates)

        def _on_step(self) -> bool:
            return episodes is None or bool(env.episodes < episodes)

    return Schedule()


def sb3_tensors(model: Any) -> dict[str, np.ndarray]:
    """An SB3 MlpPolicy's weights as ``paper_spec``'s task network tensors."""
    sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.policy.state_dict().items()}
    out = {}
    for ours, theirs in (("policy", "policy_net"), ("value", "value_net")):
        for layer, index in ((0, 0), (1, 2)):  # Linear, Tanh, Linear, Tanh
            for part in ("weight", "bias"):
                out[f"{ours}.hidden.{layer}.{part}"] = sd[f"mlp_extractor.{theirs}.{index}.{part}"]
    for part in ("weight", "bias"):
        out[f"policy.output.{part}"] = sd[f"action_net.{part}"]
        out[f"value.output.{part}"] = sd[f"value_net.{part}"]
        if f"pi_features_extractor.conv.{part}" in sd:
            out[f"policy.conv.{part}"] = sd[f"pi_features_extractor.conv.{part}"]
            out[f"value.conv.{part}"] = sd[f"vf_features_extractor.conv.{part}"]
    return out


def train_partner(env_name: str, goal: str, *, episodes: int, seed: int, conv: bool | None = None,
                  options: dict[str, Any] | None = None, config: PPOConfig | None = None
                  ) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, Any]]:
    """SB3 PPO on ``goal``'s task view for ``episodes`` episodes: the spec, tensors and metadata.
    ``conv``: a convolution first (None: ``paper_spec``'s default, for grid views)."""
    import stable_baselines3

    ppo = config or PPOConfig()
    view, _ = task_view(env_name, goal, dict(options or {"n_agents": 1}))
    spec = paper_spec("task", view.observation_shape, action_count=view.action_count, conv=conv)
    use_conv = spec["networks"]["policy"]["architecture"] == "conv_mlp"
    env = task_gym(view)
    model = sb3_model(env, ppo, seed, use_conv)
    start = time.perf_counter()
    model.learn(total_timesteps=10**9, callback=sb3_schedule(model, env, ppo, episodes))
    wall = time.perf_counter() - start
    meta = {"trainer": f"stable-baselines3 {stable_baselines3.__version__}", "independent": True,
            "sb3_seed": seed, "budget": {"episodes": episodes},
            "env_options": dict(options or {"n_agents": 1}),
            "summary": {"wall_time_s": round(wall, 3), "env_steps": int(model.num_timesteps),
                        "episodes": env.episodes},
            "hyperparameters": ppo.as_dict()}
    return spec, sb3_tensors(model), meta


def train_partners(store: PolicyStore, env_name: str, goals: list[str], *, episodes: int, seed: int,
                   actor: str = "independent", options: dict[str, Any] | None = None,
                   config: PPOConfig | None = None) -> list[str]:
    """Train and register an SB3 task policy per goal, aliased ``sb3``, with the network of the
    store's task policies for that goal (``paper_spec``'s default where there are none); their refs.
    ``options``: the task view's environment options (None: one agent alone)."""
    from policy_store.errors import NotFoundError

    refs = []
    for goal in goals:
        conv = None
        existing = store.list_versions(env=env_name, kind="task", goal=goal, limit=1).items
        if existing:
            conv = existing[0].spec["networks"]["policy"]["architecture"] == "conv_mlp"
        else:
            try:
                store.get_environment(env_name)
            except NotFoundError:
                raise ValueError(f"the store has no environment {env_name!r}") from None
        spec, tensors, meta = train_partner(env_name, goal, episodes=episodes, seed=seed, conv=conv,
                                            options=options, config=config)
        meta["env_revision"] = envs.make(env_name).spec().revision
        version = store.register(env_name, "task", goal, encode_safetensors(tensors), spec, actor=actor,
                                 metadata=meta, aliases=[PARTNER_ALIAS])
        refs.append(version.ref)
    return refs


def plan_settings(plan_path: str | None, env_name: str, goals: list[str]
                  ) -> tuple[dict[str, Any] | None, PPOConfig | None, int]:
    """The task view's options, PPO settings and episode budget a plan's ``[task]`` gives
    ``goals`` (None, None, 200 without a plan). The goals must share them: one run per call."""
    if plan_path is None:
        return None, None, 200
    from trainer.plan import PlanError, load_plan

    try:
        plan = load_plan(plan_path)
    except (OSError, PlanError) as exc:
        raise ValueError(str(exc)) from None
    if plan.env != env_name:
        raise ValueError(f"{plan_path} trains {plan.env!r}, not {env_name!r}")
    jobs = {j.goal: j for j in plan.jobs if j.kind == "task" and j.seed == plan.jobs[0].seed}
    unknown = [g for g in goals if g not in jobs]
    if unknown:
        raise ValueError(f"{plan_path} has no task job for {unknown} (its goals: {sorted(jobs)})")
    settings = {(json.dumps(jobs[g].env_options, sort_keys=True), json.dumps(jobs[g].ppo, sort_keys=True),
                 jobs[g].episodes) for g in goals}
    if len(settings) > 1:
        raise ValueError(f"{plan_path} trains {goals} with different settings: one goal per call")
    job = jobs[goals[0]]
    return dict(job.env_options), PPOConfig.from_dict(dict(job.ppo)), job.episodes


def main(argv: list[str] | None = None) -> None:
    """Train independent partners into the store named by the environment."""
    import torch

    from policy_store.config import StoreSettings

    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("env")
    parser.add_argument("goals", nargs="+")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per goal (default: the plan's task budget, else 200)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plan", default=None,
                        help="a plan file: train each goal as its [task] section does (environment "
                             "options, budget, PPO settings)")
    args = parser.parse_args(argv)
    try:
        options, config, episodes = plan_settings(args.plan, args.env, args.goals)
    except ValueError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    if args.episodes is not None:
        episodes = args.episodes
    if episodes < 1:
        parser.exit(2, f"{parser.prog}: error: --episodes must be positive, got {episodes}\n")
    torch.set_num_threads(1)
    settings = StoreSettings()
    store = PolicyStore.open(settings.database_url, str(settings.artifact_root))
    try:
        for ref in train_partners(store, args.env, args.goals, episodes=episodes, seed=args.seed,
                                  options=options, config=config):
            print(ref)
    finally:
        store.close()


if __name__ == "__main__":
    main()
