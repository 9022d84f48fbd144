"""Seed-batched PPO: a seed's run does not depend on the seeds batched with it, it is the
unbatched trainer's run up to float rounding, and each seed keeps its own restart rule."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from policy_store.networks import parse_spec
from policy_store.store import PolicyStore
from tests.trainer.helpers import RULE, SMALL, SPEC, Coin
from trainer.architecture import paper_spec
from trainer.batched import StackedAdam, StackedNetworks, clip_per_seed, masked_ppo_loss, train_batched
from trainer.executors import InlineExecutor
from trainer.plan import PlanError, batches, parse_plan
from trainer.ppo import PPOConfig, init_network, ppo_loss, train
from trainer.restarts import train_with_restarts
from trainer.runner import run_plan
from trainer.views import task_view

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "trainer" / "plans" / "tiny.toml"
# One update each: 10-step episodes, a 100-step rollout, a budget of 10 episodes.
ONE_UPDATE = PPOConfig(rollout_steps=100, buffer_size=200, update_epochs=3, minibatch_size=32,
                       entropy_anneal_steps=10)
CASES = {  # env, goal, options: an MLP (particle) and a convolution (cooking)
    "particle": ("particle", "c2", {"max_steps": 10}),
    "cooking": ("cooking", "tomato_lettuce", {"max_steps": 10}),
}


def _views(case: str, count: int) -> tuple[list[Any], dict[str, Any]]:
    env, goal, options = CASES[case]
    views = [task_view(env, goal, options)[0] for _ in range(count)]
    spec = paper_spec("task", views[0].observation_shape, action_count=views[0].action_count)
    return views, spec


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_seed_trains_the_same_alone_and_among_ten(case: str) -> None:
    views, spec = _views(case, 11)
    alone = train_batched(views[:1], spec, ONE_UPDATE, episodes=10, seeds=[3])[0][0]
    among = train_batched(views[1:], spec, ONE_UPDATE, episodes=10, seeds=list(range(10)))
    assert [len(r.updates) for r, _ in among] == [1] * 10
    three = among[3][0]
    assert three.episodes.returns == alone.episodes.returns
    for name, tensor in alone.tensors().items():
        np.testing.assert_allclose(three.tensors()[name], tensor, rtol=0, atol=1e-6, err_msg=name)
    # ... and the update did move the weights, differently for each seed
    start = init_network(parse_spec(spec), 3).state_dict_for_artifact()
    moved = max(float(np.abs(alone.tensors()[n] - t.numpy()).max()) for n, t in start.items())
    assert moved > 1e-3
    assert not np.allclose(among[4][0].tensors()["policy.output.weight"],
                           three.tensors()["policy.output.weight"])


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_batched_seed_is_the_unbatched_trainers_run(case: str) -> None:
    views, spec = _views(case, 3)
    batched = train_batched(views[:2], spec, ONE_UPDATE, episodes=10, seeds=[5, 6])[1][0]
    plain = train(views[2], spec, ONE_UPDATE, episodes=10, seed=6)
    assert batched.episodes.returns == plain.episodes.returns
    assert batched.env_steps == plain.env_steps
    for name, tensor in plain.tensors().items():
        np.testing.assert_allclose(batched.tensors()[name], tensor, rtol=0, atol=2e-5, err_msg=name)
    for key in ("pg_loss", "v_loss", "entropy"):
        assert batched.updates[0][key] == pytest.approx(plain.updates[0][key], rel=1e-4, abs=1e-6)


def test_the_masked_loss_is_each_seeds_ppo_loss() -> None:
    gen = torch.Generator().manual_seed(0)
    k, b, a = 3, 7, 5
    logits, values = torch.randn(k, b, a, generator=gen), torch.randn(k, b, generator=gen)
    actions = torch.randint(0, a, (k, b), generator=gen)
    old, adv, ret = (torch.randn(k, b, generator=gen) for _ in range(3))
    sizes = [7, 4, 1]  # a full minibatch, a short last one, a single sample (no normalisation)
    mask = torch.arange(b)[None, :] < torch.tensor(sizes)[:, None]
    coefs = torch.tensor([0.1, 0.05, 0.001])
    config = PPOConfig()
    got = masked_ppo_loss(logits, values, actions, old, adv, ret, mask, config, coefs)
    for i, n in enumerate(sizes):
        want = ppo_loss(logits[i, :n], values[i, :n], actions[i, :n], old[i, :n], adv[i, :n], ret[i, :n],
                        config, float(coefs[i]))
        for g, w in zip(got, want, strict=True):
            assert float(g[i]) == pytest.approx(float(w), rel=1e-5, abs=1e-7)


def test_stacked_adam_and_clipping_are_torchs_per_seed_and_skip_inactive_seeds() -> None:
    spec = parse_spec(paper_spec("task", (6,), action_count=3, hidden=(4,)))
    modules = [init_network(spec, s) for s in (0, 1)]
    nets = StackedNetworks(spec, modules)
    adam = StackedAdam(nets.flat, lr=1e-2, eps=1e-5, weight_decay=1e-4)
    reference = init_network(spec, 0)
    ref_opt = torch.optim.Adam(reference.parameters(), lr=1e-2, eps=1e-5, weight_decay=1e-4)
    frozen = nets.flat[1].detach().clone()
    obs = torch.randn(2, 5, 6, generator=torch.Generator().manual_seed(1))
    for _ in range(4):
        out = nets.forward(obs)
        loss = (out["policy"] ** 2).sum((1, 2)) + out["value"].sum((1, 2))
        nets.zero_grad()
        nets.backward(loss.sum())
        clip_per_seed(nets.flat, 0.3)
        adam.step(torch.tensor([True, False]))
        ref_out = reference(obs[0])
        ref_loss = (ref_out["policy"] ** 2).sum() + ref_out["value"].sum()
        ref_opt.zero_grad()
        ref_loss.backward()
        torch.nn.utils.clip_grad_norm_(reference.parameters(), 0.3)
        ref_opt.step()
    for name, tensor in reference.state_dict_for_artifact().items():
        torch.testing.assert_close(nets.param(name)[0].detach(), tensor, rtol=0, atol=1e-6)
    assert torch.equal(nets.flat[1].detach(), frozen)  # never stepped
    assert adam.steps() == [4, 0]


def test_the_stacked_numpy_forward_is_the_modules_forward() -> None:
    spec = parse_spec(paper_spec("task", (4, 3, 5), action_count=6))
    modules = [init_network(spec, s) for s in (2, 9)]
    nets = StackedNetworks(spec, modules)
    obs = np.random.default_rng(0).uniform(0, 1, (2, 4, 3, 5)).astype(np.float32)
    with torch.no_grad():
        stacked = nets.forward(torch.from_numpy(obs)[:, None])
        for i, module in enumerate(modules):
            want = module(torch.from_numpy(obs[i:i + 1]))
            for name in ("policy", "value"):
                np.testing.assert_allclose(nets.numpy_forward(name, obs)[i], want[name][0].numpy(),
                                           rtol=1e-5, atol=1e-6)
                np.testing.assert_allclose(stacked[name][i, 0].numpy(), want[name][0].numpy(),
                                           rtol=1e-5, atol=1e-6)
    back = nets.module_of(1)
    for name, tensor in modules[1].state_dict_for_artifact().items():
        assert torch.equal(back.state_dict_for_artifact()[name], tensor)


def test_each_seed_keeps_its_own_restart_rule() -> None:
    # seed 0 fails its first attempt, seed 1 never fails, seed 2 fails all three
    batched = train_batched([Coin(unlucky={0, 2, 1002, 2002}) for _ in range(3)], SPEC, SMALL,
                            episodes=300, seeds=[0, 1, 2], rule=RULE)
    for (result, attempts), seed in zip(batched, (0, 1, 2), strict=True):
        plain, plain_attempts = train_with_restarts(Coin(unlucky={0, 2, 1002, 2002}), SPEC, SMALL,
                                                    episodes=300, seed=seed, rule=RULE)
        assert [(a["seed"], a["episodes"], a["abandoned"]) for a in attempts] == \
            [(a["seed"], a["episodes"], a["abandoned"]) for a in plain_attempts]
        assert result.episodes.completed == plain.episodes.completed
        for name, tensor in plain.tensors().items():
            np.testing.assert_allclose(result.tensors()[name], tensor, rtol=0, atol=1e-4, err_msg=name)
    assert [len(a) for _, a in batched] == [2, 1, 3]


def test_bad_batches_are_refused() -> None:
    views, spec = _views("particle", 2)
    with pytest.raises(ValueError, match="one learner environment per seed"):
        train_batched(views, spec, ONE_UPDATE, episodes=10, seeds=[0])
    with pytest.raises(ValueError, match="seeds must differ"):
        train_batched(views, spec, ONE_UPDATE, episodes=10, seeds=[1, 1])



# -- in a plan ----------------------------------------------------------------------------------


def _metadata(url: str, tmp_path: Path, trained: dict[str, str], job: str) -> list[dict[str, Any]]:
    store = PolicyStore.open(url, str(tmp_path / "artifacts"))
    try:
        return [store.get_version(trained[f"{job}/seed{s}"]).metadata for s in (0, 1, 2)]
    finally:
        store.close()


def _three_seeds(tmp_path: Path, batch: int) -> tuple[Any, str]:
    raw = tomllib.loads(TINY.read_text())
    raw |= {"seeds": [0, 1, 2], "seed_batch": batch}
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = PolicyStore.open(url, str(tmp_path / "artifacts"), check_schema=False)
    store.upgrade()
    store.close()
    return parse_plan(raw), url


def test_a_plans_seeds_train_batched_and_each_registers_its_own_version(tmp_path: Path) -> None:
    plan, url = _three_seeds(tmp_path, 3)
    groups = batches(plan, list(plan.jobs))
    sizes = {g[0].id.rsplit("/", 1)[0]: len(g) for g in groups}
    assert sizes["task/a0"] == sizes["task/e4"] == sizes["interaction/a0"] == sizes["joint/e4+a0"] == 3
    assert sizes["goal_inference"] == 1  # trains a seed at a time
    events: list[tuple[str, str, Any]] = []
    progress: list[str] = []
    report = run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                      executor=InlineExecutor(lambda job, stats: progress.append(job)),
                      out_dir=tmp_path / "run",
                      on_event=lambda job, event, details: events.append((job, event, details)))
    assert report.ok and len(report.trained) == len(plan.jobs) == 15
    store = PolicyStore.open(url, str(tmp_path / "artifacts"))
    try:
        for seed in (0, 1, 2):
            version = store.get_version(report.trained[f"interaction/a0/seed{seed}"])
            assert version.metadata["seed"] == seed
            assert version.metadata["seed_batch"] == {"seeds": [0, 1, 2], "size": 3, "device": "cpu"}
            # its partner is its own seed's task policy
            assert list(version.trained_against) == [report.trained[f"task/a0/seed{seed}"]]
        digests = {store.get_version(report.trained[f"task/a0/seed{s}"]).digest for s in (0, 1, 2)}
        assert len(digests) == 3
    finally:
        store.close()
    started = [d["seed_batch"] for job, e, d in events if e == "started" and job.startswith("task/")]
    assert started == [3] * 6
    joint = [store_meta for store_meta in _metadata(url, tmp_path, report.trained, "joint/e4+a0")]
    assert [m["seed_batch"]["size"] for m in joint] == [3, 3, 3]
    assert all(m["training_cost"]["combination"] == ["e4", "a0"] for m in joint)
    assert "task/e4/seed2" in progress and "interaction/a0/seed1" in progress  # each seed reports
    # run again: every seed is in the store and nothing trains
    again = run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                     executor=InlineExecutor(), out_dir=tmp_path / "run")
    assert not again.trained and len(again.skipped) == 15


def test_dry_run_shows_the_batches(tmp_path: Path) -> None:
    import subprocess
    import sys

    plan_file = tmp_path / "three.toml"
    plan_file.write_text(TINY.read_text().replace("seeds = [0]", "seeds = [0, 1, 2]\nseed_batch = 2"))
    _, url = _three_seeds(tmp_path, 2)
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(plan_file),
           "--database-url", url, "--artifact-root", str(tmp_path / "artifacts"), "--dry-run"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = {line.split()[0]: line for line in out.stdout.splitlines() if "/seed" in line}
    assert "seeds 0,1 together" in lines["task/a0/seed0"] and "seeds 0,1 together" in lines["task/a0/seed1"]
    assert "together" not in lines["task/a0/seed2"]  # the third seed: a batch of one
    assert "together" not in lines["goal_inference/seed0"]


@pytest.mark.parametrize("bad", [0, -1, True, "3"])
def test_a_bad_seed_batch_is_refused(bad: Any) -> None:
    raw = tomllib.loads(TINY.read_text()) | {"seed_batch": bad}
    with pytest.raises(PlanError, match="seed_batch must be a positive integer"):
        parse_plan(raw)


# -- the device -----------------------------------------------------------------------------------


def test_the_torch_rollout_forward_is_the_numpy_one() -> None:
    # what a GPU batch runs for its rollouts, checked on the CPU against the numpy path
    for case in sorted(CASES):
        views, spec = _views(case, 3)
        parsed = parse_spec(spec)
        modules = [init_network(parsed, s) for s in (0, 1, 2)]
        numpy_nets = StackedNetworks(parsed, modules)
        torch_nets = StackedNetworks(parsed, modules, rollouts="torch")
        obs = np.stack([np.asarray(v.reset(seed=i), dtype=np.float32) for i, v in enumerate(views)])
        for name in ("policy", "value"):
            np.testing.assert_allclose(torch_nets.numpy_forward(name, obs),
                                       numpy_nets.numpy_forward(name, obs), rtol=0, atol=1e-5)
        assert torch_nets.value_of(1, obs[1]) == pytest.approx(numpy_nets.value_of(1, obs[1]), abs=1e-5)
    with pytest.raises(ValueError, match="rollouts must be"):
        StackedNetworks(parsed, modules, rollouts="jax")


def test_a_device_that_is_not_here_is_refused_with_a_message(tmp_path: Path) -> None:
    import subprocess
    import sys

    from trainer.batched import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    for bad in ("gpu", "cuda:x", "", 3):
        with pytest.raises(ValueError, match="device must be 'cpu', 'cuda' or 'cuda:N'"):
            resolve_device(bad)  # type: ignore[arg-type]
    with pytest.raises(PlanError, match="device must be"):
        parse_plan(tomllib.loads(TINY.read_text()) | {"device": "tpu"})
    if torch.cuda.is_available():
        return
    with pytest.raises(ValueError, match="torch sees no CUDA device"):
        resolve_device("cuda")
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train", str(TINY),
           "--database-url", f"sqlite:///{tmp_path}/s.sqlite", "--device", "cuda"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "torch sees no CUDA device" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "s.sqlite").exists()


@pytest.mark.skipif(not torch.cuda.is_available(),
                    reason="no CUDA device here: the GPU batch is checked where one is")
def test_a_gpu_batch_trains_what_the_cpu_batch_trains() -> None:
    for case in sorted(CASES):
        views, spec = _views(case, 6)
        cpu = train_batched(views[:3], spec, ONE_UPDATE, episodes=10, seeds=[0, 1, 2])
        gpu = train_batched(views[3:], spec, ONE_UPDATE, episodes=10, seeds=[0, 1, 2], device="cuda")
        for (a, _), (b, _) in zip(cpu, gpu, strict=True):
            for name, tensor in a.tensors().items():
                np.testing.assert_allclose(b.tensors()[name], tensor, rtol=0, atol=1e-4, err_msg=name)
