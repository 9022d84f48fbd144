"""Checkpoints: a run stopped mid-way resumes from its last save and ends with the same weights,
bit for bit, as the run that was never stopped; restarts resume in the attempt they were in."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from policy_store.networks import paper_spec
from tests.trainer.test_restart import RULE, SPEC, Coin
from trainer.ppo import Checkpoint, PPOConfig, TrainResult, train, train_with_restarts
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
    from trainer.fast import FastNetwork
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
    assert ckpt.path.exists() and len(ckpt.load()["history"]) == 3  # saved after updates 1–3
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
    assert ckpt.load()["attempt"] == 1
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
    from trainer.plan import InlineExecutor, load_plan, run_plan

    root = Path(__file__).resolve().parents[2]
    url = f"sqlite:///{tmp_path}/s.sqlite"
    store = PolicyStore.open(url, str(tmp_path / "artifacts"), check_schema=False)
    store.upgrade()
    store.close()
    saved: list[Path] = []
    real_save = Checkpoint.save

    def spy(self: Checkpoint, state: dict[str, Any]) -> None:
        real_save(self, state)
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
    assert list((tmp_path / "ckpt").iterdir()) == []  # removed when the job ended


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
    marker = ckpt.load()
    assert marker["attempt"] == 1 and "runner" not in marker and marker["attempts"][0]["abandoned"]
    ticks: list[dict[str, float]] = []
    resumed, again = train_with_restarts(Coin(unlucky={0}), SPEC, SMALL, episodes=300, seed=0,
                                         rule=RULE, checkpoint=ckpt, progress=ticks.append)
    _same(resumed, whole)
    assert {t["attempt"] for t in ticks} == {2.0} and len(ticks) == len(whole.updates)
    def untimed(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]

    assert untimed(again) == untimed(attempts)  # attempt 1's record came through the marker
