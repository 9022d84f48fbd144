"""GPL-Q training speed (trainer/gpl/) on the paper's foraging (8×8, 400 steps) by team size.

For teams of 1 to 5 agents, fixed for the measurement (nobody enters or leaves, so every step
has that many), it records:

- **training env steps/s**: ``train_gpl`` with the foraging plan's learning settings (16 parallel
  episodes, a gradient step every 4), teammates running the zoo's foraging task policy;
- **where a step's time goes**, per step of all 16 episodes: the network's forward (the learner's
  and the target's), one gradient step on a 4-step window spread over its 4 steps, the 16 envs'
  steps, and the teammates' actions, both as one batched forward (what training does) and one
  call per teammate (what it did before), side by side in the same run.

GPL's cost per step is per agent pair (the pairwise utilities and the agent model's messages are
``n × n``), so the forward and update columns show how it grows with the team. Issue 21 asks for
the env steps/s at 3 and 5 agents; the plan's budget in env steps over them is the CPU time a seed
costs. Writes ``benchmarks/results/gpl.json``.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import time_each, write_result

TEAM_SIZES = (1, 2, 3, 4, 5)
TRAIN_STEPS = 8_000
"""Env steps of each training measurement (500 steps of the 16 parallel episodes)."""
PARTS_REPEAT = 40
ZOO = Path(__file__).resolve().parents[1] / "zoo"


def _task_policy() -> Any:
    from safetensors.numpy import load_file

    from policy_store.networks import parse_spec
    from policy_store.networks.numpy_forward import FastNetwork

    manifest = json.loads((ZOO / "manifest.json").read_text())
    v = next(v for v in manifest["versions"] if v["env"] == "foraging" and v["kind"] == "task")
    weights = load_file(str(ZOO / "artifacts" / f"{v['digest']}.safetensors"))
    return FastNetwork(parse_spec(v["spec"]), weights)


def _config(agents: int, **extra: Any) -> Any:
    from trainer.gpl import GPLConfig

    return GPLConfig(max_agents=agents, min_agents=agents, leave_probability=0.0, enter_probability=0.0,
                     parallel_envs=16, update_every=4, **extra)


def _median_ms(fn: Any, repeat: int = PARTS_REPEAT) -> float:
    return round(statistics.median(time_each(fn, repeat, warmup=1)) * 1e3, 3)


def _parts(agents: int, task: Any) -> dict[str, float]:
    """Milliseconds per step of the 16 parallel episodes, by part."""
    from policy_store.networks import parse_spec
    from policy_store.networks.numpy_forward import PolicyActor
    from trainer.gpl import GPLNetwork, OpenForaging, gpl_spec, joint_q, teammate_actions
    from trainer.gpl.learn import _update, _Window

    config = _config(agents)
    p = config.parallel_envs
    worlds = [OpenForaging.for_config(config, {}, np.random.default_rng([0, k])) for k in range(p)]
    views = np.zeros((p, agents, *worlds[0].view_shape), dtype=np.float32)
    masks = np.zeros((p, agents), dtype=bool)
    for k, w in enumerate(worlds):
        views[k], masks[k] = w.reset(k)
    net = GPLNetwork(parse_spec(gpl_spec(worlds[0].view_shape, 6, config)))
    target = GPLNetwork(parse_spec(gpl_spec(worlds[0].view_shape, 6, config)))
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    obs, mask = torch.from_numpy(views), torch.from_numpy(masks)
    rng = np.random.default_rng(0)

    def forward() -> None:
        with torch.no_grad():
            target(obs, mask, target.initial_state(p, agents))
        net(obs, mask, net.initial_state(p, agents))

    def update() -> None:
        window, state = _Window(), net.initial_state(p, agents)
        actions = torch.from_numpy(rng.integers(6, size=(p, agents)))
        for _ in range(config.update_every):
            out, state = net(obs, mask, state)
            window.preds.append(joint_q(out.individual, out.factors, actions, mask))
            window.targets.append(torch.zeros(p))
            window.ces.append((out.model_logits.sum() * 0.0, 1))
        _update(net, target, optimizer, config, window)

    def env_steps() -> None:
        for w in worlds:
            _, _, terminated, truncated = w.step(rng.integers(6, size=agents))
            if terminated or truncated:
                w.reset(int(rng.integers(1 << 30)))

    actors = PolicyActor(task, np.random.default_rng(1))

    def teammates_one_by_one() -> None:
        for k in range(p):
            for s in range(1, agents):
                actors(views[k, s])

    def teammates_batched() -> None:
        teammate_actions(task, views, masks, rng)

    # The update covers update_every steps: its share of one step is a quarter of it.
    return {"forward_ms": _median_ms(forward),
            "update_ms_per_step": round(_median_ms(update, 12) / config.update_every, 3),
            "env_ms": _median_ms(env_steps),
            "teammates_batched_ms": _median_ms(teammates_batched),
            "teammates_one_by_one_ms": _median_ms(teammates_one_by_one)}


def _train_speed(agents: int, task: Any) -> float:
    from trainer.gpl import train_gpl

    result = train_gpl(task, _config(agents, env_steps=TRAIN_STEPS, gamma=0.99, learning_rate=2.5e-4,
                                     target_tau=0.001),
                       env_options={}, seed=0)
    return round(result.env_steps / result.wall_time_s, 1)


def main() -> None:
    torch.set_num_threads(1)
    task = _task_policy()
    rows = []
    for agents in TEAM_SIZES:
        row: dict[str, Any] = {"agents": agents, "pairs": agents * (agents - 1)}
        row["train_env_steps_per_s"] = _train_speed(agents, task)
        row.update(_parts(agents, task))
        if agents > 1:
            row["teammates_batched_speedup"] = round(row["teammates_one_by_one_ms"]
                                                     / max(row["teammates_batched_ms"], 1e-6), 2)
        rows.append(row)
        print(f"   {agents} agents: {row}", flush=True)
    by = {r["agents"]: r for r in rows}
    figures = {"team_sizes": rows,
               "train_env_steps_per_s_3_agents": by[3]["train_env_steps_per_s"],
               "train_env_steps_per_s_5_agents": by[5]["train_env_steps_per_s"],
               "cpu_hours_per_million_env_steps_5_agents":
                   round(1e6 / by[5]["train_env_steps_per_s"] / 3600, 3)}
    path = write_result("gpl", figures, settings={"parallel_envs": 16, "update_every": 4,
                                                  "train_env_steps": TRAIN_STEPS, "torch_threads": 1})
    print(f"   wrote {path}")


if __name__ == "__main__":
    main()
