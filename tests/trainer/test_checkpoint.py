"""Checkpoints: a run stopped mid-way resumes from its last save and ends with the same weights,
bit for bit, as the run that was never stopped; restarts resume in the attempt they were in."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.trainer.helpers import RULE, SPEC, Coin
from trainer.architecture import paper_spec
from trainer.checkpoint import Checkpoint
from trainer.ppo import PPOConfig, TrainResult, train
from trainer.restarts import train_with_restarts
from trainer.views import interaction_view, task_view

SMALL = PPOConfig(rollout_steps=64, buffer_size=128, update_epochs=2, minibatch_size=32,
                  entropy_anneal_steps=20)


class Stop(Exception):
    """The machine going away."""


def _stop_after(updates: int) -> Any:
    seen = {"n": 0}

    def progress(stats: dict[str, float]) -> None:
        if "episodes" in stats and not stats.get("abandoned"):
            seen["n"] += 1
            if seen["n"] == updates:
                raise Stop

    return progress


def _same(a: TrainResult, b: TrainResult) -> None:
    assert a.episodes.returns == b.episodes.returns and a.env_steps == b.env_steps
    assert [u["entropy_coef"] for u in a.updates] == [u["entropy_coef"] for u in b.updates]
    for name, tensor in a.tensors().items():
        np.testing.assert_array_equal(tensor, b.tensors()[name])


def _particle_views(kind: str) -> Any:
    if kind == "task":
        return task_view("particle", "a0", {"n_agents": 1, "max_steps": 10})[0]
    from policy_store.networks import init_tensors, parse_spec
    from policy_store.networks.numpy_forward import FastNetwork
    from trainer.joint import joint_view

    spec = parse_spec(paper_spec("task", (4, 10, 10), action_count=5, hidden=(16, 16)))
    partner = FastNetwork(spec, init_tensors(spec, 3))
    if kind == "joint":
        return joint_view("particle", ["a0", "e4"], {"e4": partner}, {"max_steps": 10}, 0)
    return interaction_view("particle", "a0", partner, {"max_steps": 10}, seed=0)


@pytest.mark.parametrize("kind", ["task", "interaction", "joint"])
def test_a_stopped_run_resumes_to_the_same_weights(kind: str, tmp_path: Path) -> None:
    spec = paper_spec("task", (4, 10, 10), action_count=5, hidden=(16, 16))
    whole = train(_particle_views(kind), spec, SMALL, episodes=60, seed=2)
    ckpt = Checkpoint(tmp_path / "job.ckpt", every_s=0.0, tag="fp", writer="rev-a")
    with pytest.raises(Stop):
        train(_particle_views(kind), spec, SMALL, episodes=60, seed=2, checkpoint=ckpt,
              progress=_stop_after(4))
    assert ckpt.path.exists() and len(ckpt.load().state["history"]) == 3  # saved after updates 1–3
    ticks: list[dict[str, float]] = []
    resumed = train(_particle_views(kind), spec, SMALL, episodes=60, seed=2, checkpoint=ckpt,
                    progress=ticks.append)
    _same(resumed, whole)
    assert len(ticks) == len(whole.updates) - 3  # it went on from update 3, not from scratch
    episode = int(whole.updates[2]["episodes"])
    assert resumed.resumed == [{"episode": episode, "env_steps": int(whole.updates[2]["env_steps"]),
                                "saved_by": "rev-a"}] and whole.resumed == []
    assert not ckpt.path.exists()  # removed once the run ended
    assert resumed.wall_time_s > 0


def test_a_file_of_another_job_or_seed_is_not_resumed(tmp_path: Path) -> None:
    spec = paper_spec("task", (4, 10, 10), action_count=5, hidden=(16, 16))
    whole = train(_particle_views("task"), spec, SMALL, episodes=40, seed=2)
    other = Checkpoint(tmp_path / "job.ckpt", every_s=0.0, tag="another job")
    with pytest.raises(Stop):
        train(_particle_views("task"), spec, SMALL, episodes=40, seed=2, checkpoint=other,
              progress=_stop_after(2))
    mine = Checkpoint(tmp_path / "job.ckpt", every_s=0.0, tag="fp")
    assert mine.load() is None
    ticks: list[dict[str, float]] = []
    _same(train(_particle_views("task"), spec, SMALL, episodes=40, seed=2, checkpoint=mine,
                progress=ticks.append), whole)
    assert len(ticks) == len(whole.updates)  # from scratch
    with pytest.raises(Stop):
        train(_particle_views("task"), spec, SMALL, episodes=40, seed=5, checkpoint=mine,
              progress=_stop_after(2))
    ticks.clear()
    _same(train(_particle_views("task"), spec, SMALL, episodes=40, seed=2, checkpoint=mine,
                progress=ticks.append), whole)
    assert len(ticks) == len(whole.updates)  # seed 5's save is not seed 2's run


def test_restarts_resume_in_the_attempt_they_were_in(tmp_path: Path) -> None:
    whole, attempts = train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0,
                                          rule=RULE)
    ckpt = Checkpoint(tmp_path / "job.ckpt", every_s=0.0, tag="fp")
    # Attempt 1 is abandoned after its 2nd update (128 episodes); stop during attempt 2.
    with pytest.raises(Stop):
        train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0, rule=RULE,
                            checkpoint=ckpt, progress=_stop_after(4))
    assert ckpt.load().state["attempt"] == 1
    ticks: list[dict[str, float]] = []
    resumed, again = train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0,
                                         rule=RULE, checkpoint=ckpt, progress=ticks.append)
    assert {t["attempt"] for t in ticks} == {2.0}  # attempt 1 was not run again
    assert len(ticks) == len(whole.updates) - 1  # nor attempt 2's first update
    _same(resumed, whole)
    assert [(a["seed"], a["episodes"], a["abandoned"]) for a in again] == \
        [(a["seed"], a["episodes"], a["abandoned"]) for a in attempts]
    assert not ckpt.path.exists()


def test_plan_jobs_save_beside_the_run_and_clear_up(tmp_path: Path) -> None:
    from policy_store.store import PolicyStore
    from trainer.executors import InlineExecutor
    from trainer.plan import load_plan
    from trainer.runner import run_plan

    root = Path(__file__).resolve().parents[2]
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = PolicyStore.open(url, str(tmp_path / "artifacts"), check_schema=False)
    store.upgrade()
    store.close()
    saved: list[Path] = []
    real_save = Checkpoint.save

    def spy(self: Checkpoint, state: dict[str, Any], tensors: Any = None) -> None:
        real_save(self, state, tensors)
        saved.append(self.path)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Checkpoint, "save", spy)
        report = run_plan(load_plan(root / "trainer" / "plans" / "tiny.toml"), database_url=url,
                          artifact_root=str(tmp_path / "artifacts"), executor=InlineExecutor(),
                          out_dir=tmp_path / "run", only=["task/a0/*"],
                          checkpoint_dir=tmp_path / "ckpt", checkpoint_every_s=0.0)
    assert report.ok and saved
    assert {p.parent for p in saved} == {tmp_path / "ckpt"}
    assert saved[0].name.startswith("task_a0_seed0-")  # the job id, then its fingerprint
    assert saved[0].name.endswith(".checkpoint.safetensors")
    assert list((tmp_path / "ckpt").iterdir()) == []  # removed when the job ended


def test_a_plans_seed_batch_saves_a_checkpoint_per_seed(tmp_path: Path) -> None:
    import tomllib

    from policy_store.store import PolicyStore
    from trainer.executors import InlineExecutor
    from trainer.plan import parse_plan
    from trainer.runner import run_plan

    root = Path(__file__).resolve().parents[2]
    raw = tomllib.loads((root / "trainer" / "plans" / "tiny.toml").read_text())
    plan = parse_plan(raw | {"seeds": [0, 1, 2], "seed_batch": 3})
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = PolicyStore.open(url, str(tmp_path / "artifacts"), check_schema=False)
    store.upgrade()
    store.close()
    saved: set[str] = set()
    real_save = Checkpoint.save

    def spy(self: Checkpoint, state: dict[str, Any], tensors: Any = None) -> None:
        real_save(self, state, tensors)
        saved.add(self.path.name.split("-")[0])

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Checkpoint, "save", spy)
        report = run_plan(plan, database_url=url, artifact_root=str(tmp_path / "artifacts"),
                          executor=InlineExecutor(), out_dir=tmp_path / "run", only=["task/a0/*"],
                          checkpoint_dir=tmp_path / "ckpt", checkpoint_every_s=0.0)
    assert report.ok and len(report.trained) == 3
    assert saved == {"task_a0_seed0", "task_a0_seed1", "task_a0_seed2"}
    assert list((tmp_path / "ckpt").iterdir()) == []


def test_the_cli_refuses_a_negative_interval(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, "-c", "from service.cli import main; main()", "train",
           str(root / "trainer" / "plans" / "tiny.toml"), "--database-url",
           f"sqlite:///{tmp_path}/s.sqlite", "--checkpoint-every", "-5"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "--checkpoint-every must be 0 (off)" in done.stderr


def test_a_stop_between_two_attempts_resumes_at_the_next_attempt(tmp_path: Path) -> None:
    whole, attempts = train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0,
                                          rule=RULE)
    ckpt = Checkpoint(tmp_path / "job.ckpt", every_s=0.0, tag="fp")
    with pytest.raises(Stop):  # in attempt 2's first update, before its first save
        train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0, rule=RULE,
                            checkpoint=ckpt, progress=_stop_after(3))
    marker = ckpt.load().state
    assert marker["attempt"] == 1 and "runner" not in marker and marker["attempts"][0]["abandoned"]
    ticks: list[dict[str, float]] = []
    resumed, again = train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0,
                                         rule=RULE, checkpoint=ckpt, progress=ticks.append)
    _same(resumed, whole)
    assert {t["attempt"] for t in ticks} == {2.0} and len(ticks) == len(whole.updates)
    def untimed(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]

    assert untimed(again) == untimed(attempts)  # attempt 1's record came through the marker


# -- the file -----------------------------------------------------------------------------------


def test_a_checkpoint_is_safetensors_with_its_state_in_the_header(tmp_path: Path) -> None:
    import json

    import torch

    from trainer.checkpoint import FORMAT

    ckpt = Checkpoint(tmp_path / "job.checkpoint.safetensors", every_s=0.0, tag="fp", writer="rev")
    spec = paper_spec("task", (4, 10, 10), action_count=5, hidden=(16, 16))
    with pytest.raises(Stop):
        train(_particle_views("interaction"), spec, SMALL, episodes=60, seed=2, checkpoint=ckpt,
              progress=_stop_after(2))
    data = ckpt.path.read_bytes()
    header = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])  # safetensors' layout
    tensors = {k: v["dtype"] for k, v in header.items() if k != "__metadata__"}
    assert tensors["generator"] == "U8" and tensors["module.nets.policy.output.weight"] == "F32"
    assert {"observation", "optimizer.0.exp_avg", "optimizer.0.step"} <= set(tensors)
    state = json.loads(header["__metadata__"]["coexist.checkpoint"])
    assert state["format"] == FORMAT and state["tag"] == "fp" and state["writer"] == "rev"
    # the env's streams: the task env's, the view's goal sampler's, the partner's action sampler's
    streams = state["runner"]["env_streams"]
    assert all(s["kind"] == "numpy" for s in streams.values()) and len(streams) >= 3
    saved = ckpt.load()
    assert saved is not None and saved.tensors["generator"].dtype == torch.uint8


def test_a_pickle_or_a_foreign_file_is_refused_not_loaded(tmp_path: Path) -> None:
    import pickle

    from safetensors.numpy import save_file

    from trainer.checkpoint import CheckpointError

    path = tmp_path / "job.checkpoint.safetensors"
    ckpt = Checkpoint(path, tag="fp")

    class Boom:
        def __reduce__(self) -> Any:
            return (pytest.fail, ("a pickle was loaded",))

    path.write_bytes(pickle.dumps({"tag": "fp", "boom": Boom()}))
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        ckpt.load()
    assert "not a checkpoint" in ckpt.progress()["error"]  # a status line, not a crash
    save_file({"x": np.zeros(2, dtype=np.float32)}, str(path))  # safetensors, but no state
    with pytest.raises(CheckpointError, match="without a checkpoint's state"):
        ckpt.load()
    save_file({"x": np.zeros(2, dtype=np.float32)}, str(path),
              metadata={"coexist.checkpoint": '{"format": "coexist.checkpoint/1", "tag": "fp"}'})
    with pytest.raises(CheckpointError, match=r"format 'coexist\.checkpoint/1'"):
        ckpt.load()


@pytest.mark.parametrize("env", ["cooking", "foraging"])
def test_runs_on_the_grid_envs_resume_to_the_same_weights(env: str, tmp_path: Path) -> None:
    goal = {"cooking": "tomato_lettuce", "foraging": "collect_food"}[env]
    view = task_view(env, goal, {"max_steps": 12})[0]
    spec = paper_spec("task", view.observation_shape, action_count=view.action_count)
    config = PPOConfig(rollout_steps=40, buffer_size=80, update_epochs=1, minibatch_size=40,
                       entropy_anneal_steps=20)
    whole = train(task_view(env, goal, {"max_steps": 12})[0], spec, config, episodes=16, seed=4)
    ckpt = Checkpoint(tmp_path / "job.checkpoint.safetensors", every_s=0.0, tag="fp")
    with pytest.raises(Stop):
        train(task_view(env, goal, {"max_steps": 12})[0], spec, config, episodes=16, seed=4,
              checkpoint=ckpt, progress=_stop_after(2))
    _same(train(task_view(env, goal, {"max_steps": 12})[0], spec, config, episodes=16, seed=4,
                checkpoint=ckpt), whole)


class Counting(Coin):
    """A reset that depends on how many episodes came before: not resumable from random streams."""

    def __init__(self) -> None:
        super().__init__(set())
        self.episodes = 0

    def reset(self, seed: int | None = None) -> np.ndarray:
        super().reset(seed)
        self.episodes += 1
        return np.array([1.0, float(self.episodes)], dtype=np.float32)


def test_an_env_that_does_not_come_back_from_its_streams_is_said_not_resumed(tmp_path: Path) -> None:
    from trainer.checkpoint import CheckpointError

    ckpt = Checkpoint(tmp_path / "job.checkpoint.safetensors", every_s=0.0, tag="fp")
    with pytest.raises(Stop):
        train(Counting(), SPEC, SMALL, episodes=300, seed=0, checkpoint=ckpt, progress=_stop_after(2))
    with pytest.raises(CheckpointError, match="does not come back to the saved episode"):
        train(Counting(), SPEC, SMALL, episodes=300, seed=0, checkpoint=ckpt)
    assert ckpt.path.exists()  # kept: nothing is lost by a refused resume


# -- seed batches: a checkpoint per seed ----------------------------------------------------------


def _stop_batch_after(seed_index: int, updates: int) -> Any:
    seen = {"n": 0}

    def progress(index: int, stats: dict[str, float]) -> None:
        if index == seed_index:
            seen["n"] += 1
            if seen["n"] == updates:
                raise Stop

    return progress


def _same_batch(a: list[Any], b: list[Any]) -> None:
    for (ra, aa), (rb, ab) in zip(a, b, strict=True):
        _same(ra, rb)
        assert [(x["seed"], x["episodes"], x["abandoned"]) for x in aa] == \
            [(x["seed"], x["episodes"], x["abandoned"]) for x in ab]


@pytest.mark.parametrize("kind", ["task", "interaction", "joint"])
def test_a_stopped_batch_resumes_each_seed_to_the_same_weights(kind: str, tmp_path: Path) -> None:
    from trainer.batched import train_batched

    spec = paper_spec("task", (4, 10, 10), action_count=5, hidden=(16, 16))
    seeds = [0, 1, 2]
    whole = train_batched([_particle_views(kind) for _ in seeds], spec, SMALL, episodes=60, seeds=seeds)
    saves = [Checkpoint(tmp_path / f"seed{s}.checkpoint.safetensors", every_s=0.0, tag=f"fp{s}",
                        writer="rev-a") for s in seeds]
    with pytest.raises(Stop):
        train_batched([_particle_views(kind) for _ in seeds], spec, SMALL, episodes=60, seeds=seeds,
                      checkpoints=saves, progress=_stop_batch_after(1, 4))
    assert all(len(s.load().state["history"]) == 3 for s in saves)  # each saved after update 3
    saves[2].remove()  # one seed lost its file: it alone starts afresh
    ticks: list[int] = []
    resumed = train_batched([_particle_views(kind) for _ in seeds], spec, SMALL, episodes=60,
                            seeds=seeds, checkpoints=saves, progress=lambda i, s: ticks.append(i))
    _same_batch(resumed, whole)
    assert ticks.count(0) == len(whole[0][0].updates) - 3 and ticks.count(2) == len(whole[2][0].updates)
    assert resumed[0][0].resumed[0]["saved_by"] == "rev-a" and resumed[2][0].resumed == []
    assert not any(s.path.exists() for s in saves)  # removed once every seed finished


def test_a_stopped_batch_resumes_each_seeds_restarts(tmp_path: Path) -> None:
    from trainer.batched import train_batched

    unlucky = {0, 2, 1002, 2002}  # seed 0 fails once, seed 1 never, seed 2 in every attempt
    whole = train_batched([Coin(unlucky) for _ in range(3)], SPEC, SMALL, episodes=300,
                          seeds=[0, 1, 2], rule=RULE)
    for stop in (2, 3, 5):  # in attempt 1, right after seed 2's first restart, in attempt 2
        saves = [Checkpoint(tmp_path / f"{stop}-seed{s}.checkpoint.safetensors", every_s=0.0, tag="fp")
                 for s in range(3)]
        with pytest.raises(Stop):
            train_batched([Coin(unlucky) for _ in range(3)], SPEC, SMALL, episodes=300, seeds=[0, 1, 2],
                          rule=RULE, checkpoints=saves, progress=_stop_batch_after(2, stop))
        resumed = train_batched([Coin(unlucky) for _ in range(3)], SPEC, SMALL, episodes=300,
                                seeds=[0, 1, 2], rule=RULE, checkpoints=saves)
        _same_batch(resumed, whole)
