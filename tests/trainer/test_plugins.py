"""A plugin environment coexist has never seen, named by module:factory and not installed:
trained by a plan, served, and evaluated, with no line of coexist written for it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from policy_store.store import PolicyStore
from service.cli import app
from service.config import ServiceSettings
from service.engine import Engine
from service.rest import create_app
from trainer import envs

PLAN = """
name = "corridor-tiny"
env = "tests.trainer.plugin_envs:good"
seeds = [0]
alias = "production"

[ppo]
rollout_steps = 100
buffer_size = 200
update_epochs = 2
entropy_anneal_steps = 10

[task]
goals = ["left", "right"]
episodes = 20
env_options = { n_agents = 1 }

[goal_inference]
episodes = 6
env_options = { n_agents = 2 }
fit = { epochs = 3, batch_size = 64 }

[interaction]
goals = ["left"]
episodes = 10
"""


def test_a_plugin_is_trained_served_and_evaluated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(envs.CARRIED, "")
    url, root = f"sqlite:///{tmp_path}/s.sqlite", str(tmp_path / "art")
    monkeypatch.setenv("COEXIST_DATABASE_URL", url)
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", root)
    (tmp_path / "plan.toml").write_text(PLAN)
    runner = CliRunner()
    assert runner.invoke(app, ["store", "upgrade"]).exit_code == 0
    trained = runner.invoke(app, ["train", str(tmp_path / "plan.toml"), "--out", str(tmp_path / "runs"),
                                  "--no-progress", "--jobs", "1"])
    assert trained.exit_code == 0, trained.output
    assert "4 trained, 0 skipped, 0 failed" in trained.output

    store = PolicyStore.open(url, root)
    try:
        assert store.get_environment("corridor").goals == ("left", "middle", "right")
        refs = sorted(v.ref for v in store.list_versions(env="corridor").items)
        assert refs == ["corridor/goal_inference@1", "corridor/interaction/left@1",
                        "corridor/task/left@1", "corridor/task/right@1"]
        engine = Engine(store, ServiceSettings())
        env = envs.make("tests.trainer.plugin_envs:good", n_agents=2)
        env.reset(seed=0, options={"goals": ["right", "left"]})
        with TestClient(create_app(engine, ServiceSettings(require_infer_token=False))) as client:
            answer = client.post("/v1/act", json={
                "env": "corridor", "goal": "right", "sample": False,
                "observation": env.task_observation("agent_0").tolist(),
                "others": [{"id": "agent_1",
                            "observation": env.interaction_observation("agent_0", "agent_1").tolist(),
                            "history": env.goal_inference_observation("agent_1").tolist()}]})
        engine.stop()
    finally:
        store.close()
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["versions"]["task"] == "corridor/task/right@1"
    assert len(body["probs"]) == 3 and abs(sum(body["probs"]) - 1) < 1e-5

    evaluated = runner.invoke(app, ["evaluate", "tests.trainer.plugin_envs:good", "-c", "right,left",
                                    "--episodes", "3", "--seeds", "0,1", "--methods", "entropy,equal,task",
                                    "--out", str(tmp_path / "eval")])
    assert evaluated.exit_code == 0, evaluated.output
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    methods = {r["method"] for r in results["episodes"]}
    assert methods == {"entropy", "equal", "task"} and len(results["episodes"]) == 3 * 3 * 2
