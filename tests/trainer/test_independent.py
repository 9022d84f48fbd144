"""Partners trained by an independent method (Stable-Baselines3's PPO), in coexist's format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import particle_seed_store

from policy_store.networks import parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from trainer.architecture import paper_spec
from trainer.independent import (
    PARTNER_ALIAS,
    main,
    plan_settings,
    sb3_model,
    sb3_tensors,
    task_gym,
    train_partners,
)
from trainer.ppo import PPOConfig
from trainer.views import task_view


@pytest.mark.parametrize(("env_name", "goal", "conv"), [("particle", "e4", False),
                                                        ("foraging", "collect_food", True)])
def test_sb3_weights_map_onto_the_paper_network_with_equal_logits(env_name: str, goal: str,
                                                                   conv: bool) -> None:
    view, _ = task_view(env_name, goal, {"n_agents": 1})
    model = sb3_model(task_gym(view), PPOConfig(), seed=3, conv=conv)
    spec = paper_spec("task", view.observation_shape, action_count=view.action_count, conv=conv)
    ours = FastNetwork(parse_spec(spec), sb3_tensors(model))
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs = view.reset(seed=int(rng.integers(1000)))
        for _ in range(int(rng.integers(1, 6))):
            obs, *_ = view.step(int(rng.integers(view.action_count)))
        with torch.no_grad():
            theirs = model.policy.get_distribution(torch.from_numpy(obs[None])).distribution.logits[0]
            value = model.policy.predict_values(torch.from_numpy(obs[None]))[0, 0]
        mine = ours.logits(obs)
        # SB3's logits are normalised (log-probabilities); coexist's are raw: compare the softmax.
        np.testing.assert_allclose(np.exp(mine - np.logaddexp.reduce(mine)), np.exp(theirs.numpy()),
                                   atol=1e-5)
        assert ours.value(obs) == pytest.approx(float(value), abs=1e-5)


def test_partners_are_registered_with_the_stores_network_and_aliased_sb3(tmp_path: Path) -> None:
    store = particle_seed_store(tmp_path, (0,), (("a0", "e4"),))
    refs = train_partners(store, "particle", ["e4"], episodes=3, seed=1)
    version = store.resolve("particle/task/e4", PARTNER_ALIAS)
    assert refs == [version.ref] and version.metadata["independent"] is True
    assert version.metadata["trainer"].startswith("stable-baselines3 ")
    assert version.metadata["summary"]["episodes"] == 3 and version.metadata["summary"]["env_steps"] == 150
    seed0 = store.list_versions(env="particle", kind="task", goal="e4").items[0]
    # The architecture of the plan's task policies (an MLP on particle's grid view, where the
    # default would be a convolution), with the paper's 64-64 layers.
    assert version.spec["networks"]["policy"]["architecture"] == seed0.spec["networks"]["policy"][
        "architecture"] == "mlp"
    assert version.spec["networks"]["policy"]["hidden"] == [64, 64]
    with pytest.raises(ValueError, match="no environment 'cooking'"):
        train_partners(store, "cooking", ["tomato_lettuce"], episodes=1, seed=0)
    store.close()


def test_a_plan_gives_the_partners_its_task_options_budget_and_ppo_settings(tmp_path: Path) -> None:
    # Foraging's task policies learn under the plan's food levels; a partner trained without them
    # would learn another game.
    options, config, episodes = plan_settings("trainer/plans/foraging.toml", "foraging", ["collect_food"])
    assert options == {"food_levels": "team", "n_agents": 1} and episodes == 1000
    assert config == PPOConfig()
    plan = tmp_path / "p.toml"
    plan.write_text('name = "p"\nenv = "particle"\nseeds = [0]\n[task]\ngoals = ["a0", "e4"]\n'
                    'episodes = 7\ngoal_episodes = { e4 = 9 }\nppo = { learning_rate = 0.001 }\n')
    options, config, episodes = plan_settings(str(plan), "particle", ["a0"])
    assert episodes == 7 and config is not None and config.learning_rate == 0.001
    assert plan_settings(None, "particle", ["a0"]) == (None, None, 200)
    with pytest.raises(ValueError, match="different settings"):
        plan_settings(str(plan), "particle", ["a0", "e4"])
    with pytest.raises(ValueError, match="trains 'particle', not 'foraging'"):
        plan_settings(str(plan), "foraging", ["a0"])
    with pytest.raises(ValueError, match=r"no task job for \['zz'\]"):
        plan_settings(str(plan), "particle", ["zz"])


def test_the_cli_refuses_a_plan_of_another_environment_without_touching_the_store(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("COEXIST_DATABASE_URL", f"sqlite:///{tmp_path / 'store.db'}")
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", str(tmp_path / "artifacts"))
    for argv, why in ((["particle", "a0", "--plan", "trainer/plans/foraging.toml"], "not 'particle'"),
                      (["foraging", "collect_food", "--episodes", "0"], "must be positive")):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2 and why in capsys.readouterr().err
    assert not (tmp_path / "store.db").exists()
