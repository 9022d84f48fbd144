"""The training report's evaluation on the tiny plan: every job found, figures reproducible."""

from __future__ import annotations

import json
from pathlib import Path

from experiments.evaluate_training import evaluate_plan, main
from policy_store.store import PolicyStore
from trainer.executors import InlineExecutor
from trainer.plan import load_plan
from trainer.runner import run_plan

TINY = Path(__file__).resolve().parents[2] / "trainer" / "plans" / "tiny.toml"


def test_the_tiny_plans_policies_are_evaluated_reproducibly(tmp_path: Path) -> None:
    url, artifacts = f"sqlite:///{tmp_path}/s.sqlite", str(tmp_path / "artifacts")
    store = PolicyStore.open(url, artifacts, check_schema=False)
    store.upgrade()
    plan = load_plan(TINY)
    assert run_plan(plan, database_url=url, artifact_root=artifacts, executor=InlineExecutor(),
                    out_dir=tmp_path / "run").ok

    figures = evaluate_plan(plan, store, episodes=4)
    assert figures["missing"] == []
    assert set(figures["task"]) == {"a0", "e4"} and set(figures["interaction"]) == {"a0"}
    for result in figures["task"].values():
        for mode in ("sampled", "greedy"):
            assert result[mode]["mean_length"] == 10  # tiny's max_steps: particle episodes run to the limit
            assert 0.0 <= result[mode]["completion_rate"] <= 1.0
            assert "subgoals_at_end" not in result[mode]  # particle has no sub-goals
    helped = figures["interaction"]["a0"]
    assert helped["partner"] == "particle/task/a0@1"
    assert helped["return_gain"] == helped["helped"]["mean_return"] - helped["alone"]["mean_return"]
    random = helped["random_helper"]  # the floor: a helper acting uniformly at random
    assert random["mean_length"] == 10 and random["mean_return"] != helped["alone"]["mean_return"]
    assert figures["aggregate"]["partner_completion_random_helper"] == random["completion_rate"]
    assert len(figures["goal_inference"]["accuracy_by_time"]) == 10
    assert set(figures["wall_time_s_by_kind"]) == {"task", "goal_inference", "interaction", "joint"}
    assert figures["joint"]["e4+a0"]["training_cost"]["env_steps"] == 100
    assert evaluate_plan(plan, store, episodes=4) == figures  # seeded: the same figures again
    store.close()

    out = tmp_path / "eval.json"
    main([str(TINY), "--database-url", url, "--artifact-root", artifacts, "--episodes", "4",
          "--out", str(out)])
    assert json.loads(out.read_text())["aggregate"] == figures["aggregate"]


def test_a_jobs_cost_counts_its_abandoned_attempts_and_its_critic_calibration() -> None:
    from types import SimpleNamespace

    from experiments.evaluate_training import _cost

    summary = {"wall_time_s": 100.0, "env_steps": 1000, "final_mean_return": 1.0,
               "final_completion_rate": 0.9}
    plain = _cost(SimpleNamespace(metadata={"summary": summary}))
    assert plain["wall_time_s"] == 100.0 and plain["env_steps"] == 1000 and "attempts" not in plain
    restarted = _cost(SimpleNamespace(metadata={
        "summary": summary, "restart": {"attempts": [{}, {}]},
        "training_cost": {"attempts": 2, "wall_time_s": 160.0, "env_steps": 1600}}))
    assert restarted == plain | {"attempts": 2, "wall_time_s": 160.0, "env_steps": 1600,
                                      "kept_attempt_wall_time_s": 100.0}
    calibrated = _cost(SimpleNamespace(metadata={"summary": summary,
                                                 "critic_calibration": {"wall_time_s": 21.5}}))
    assert calibrated["wall_time_s"] == 121.5 and calibrated["critic_calibration_s"] == 21.5


def test_cooking_episodes_report_how_far_they_got() -> None:
    import numpy as np

    from experiments.evaluate_training import _run_episodes
    from trainer.views import task_view

    view, _ = task_view("cooking", "bread_tomato", {"max_steps": 60})
    coin = np.random.default_rng(3)
    result = _run_episodes(view, lambda obs: int(coin.integers(5)), 12)
    ends = result["subgoals_at_end"]
    assert sum(ends.values()) == 12 and all(0 <= int(k) <= 5 for k in ends)
    assert result["completion_rate"] == ends.get("5", 0) / 12  # 5 = four nodes and the delivery
    assert len(ends) > 1  # random play ends at different stages


def test_the_task_weight_blending_would_give_is_measured_along_the_policys_own_episodes(
        tmp_path: Path) -> None:
    import numpy as np

    from experiments.evaluate_training import _network, _run_episodes, evaluate_task
    from policy_store.artifacts import encode_safetensors
    from policy_store.networks import init_tensors, parse_spec
    from policy_store.networks.numpy_forward import PolicyActor
    from trainer import envs
    from trainer.architecture import paper_spec
    from trainer.views import task_view

    store = PolicyStore.open(f"sqlite:///{tmp_path}/s.sqlite", str(tmp_path / "art"), check_schema=False)
    store.upgrade()
    spec_env = envs.make("particle").spec()
    store.register_environment(spec_env.name, {k: list(v) for k, v in spec_env.observation_shapes.items()},
                               spec_env.action_count, spec_env.goals, spec_env.options, actor="t")
    spec = paper_spec("task", spec_env.observation_shapes["task"], action_count=5, goal_count=35,
                      conv=False, hidden=(16,))
    tensors = init_tensors(parse_spec(spec), 3)
    uniform = {k: v * 0.0 for k, v in tensors.items()}  # all-zero logits: H = log|A|, w_t = 0
    decisive = {k: v * 8.0 for k, v in tensors.items()}
    job = load_plan(TINY).job("task/a0/seed0")
    refs = [str(store.register("particle", "task", "a0", encode_safetensors(t), spec, actor="t").ref)
            for t in (uniform, decisive)]
    flat, sure = (evaluate_task(store, job, ref, 3) for ref in refs)
    assert flat["sampled"]["mean_task_weight"] == flat["greedy"]["mean_task_weight"] == 0.0
    assert sure["sampled"]["mean_task_weight"] > 0.3
    # Measuring the weight does not change the episodes: the same figures as the actor alone.
    view, _ = task_view(job.env, job.goal, job.env_options)
    actor = PolicyActor(_network(store, refs[1]), np.random.default_rng([job.seed, 7]))
    alone = _run_episodes(view, actor, 3)
    assert {k: v for k, v in sure["sampled"].items() if k != "mean_task_weight"} == alone
    store.close()
