"""The Ray executor: the tiny plan through a local Ray instance registers what the local executor
does, its seeds trained as batches (one Ray task per batch) and its goal inference a seed a task."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from policy_store.store import PolicyStore
from trainer.executors import InlineExecutor
from trainer.plan import parse_plan
from trainer.runner import run_plan

ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "trainer" / "plans" / "tiny.toml"


@pytest.fixture
def no_ray_left() -> Iterator[None]:
    """Whatever happens in the test, no Ray instance outlives it."""
    yield
    if ray.is_initialized():
        ray.shutdown()


def _store(root: Path) -> tuple[str, PolicyStore]:
    url = f"sqlite:///{root}/s.sqlite"
    store = PolicyStore.open(url, str(root / "artifacts"), check_schema=False)
    store.upgrade()
    return url, store


def _registered(store: PolicyStore) -> dict[str, tuple[str, tuple[str, ...]]]:
    """Ref → (weights digest, lineage) of every version in the store."""
    return {v.ref: (v.digest, v.trained_against) for v in store.list_versions(limit=100).items}


@pytest.mark.slow
def test_tiny_plan_through_local_ray_registers_the_same_results(tmp_path: Path, no_ray_left: None) -> None:
    import tomllib

    from trainer.ray_executor import LOCAL, RayExecutor

    plan = parse_plan(tomllib.loads(TINY.read_text()) | {"seeds": [0, 1], "seed_batch": 2})
    (tmp_path / "inline").mkdir()
    (tmp_path / "ray").mkdir()
    inline_url, inline_store = _store(tmp_path / "inline")
    inline = run_plan(plan, database_url=inline_url, artifact_root=str(tmp_path / "inline" / "artifacts"),
                      executor=InlineExecutor(), out_dir=tmp_path / "inline" / "run")

    url, store = _store(tmp_path / "ray")
    events: list[tuple[str, str]] = []
    batch_sizes: dict[str, int] = {}

    def on_event(job_id: str, event: str, details: dict[str, Any]) -> None:
        events.append((job_id, event))
        if event == "started":
            batch_sizes[job_id] = details.get("seed_batch", 1)

    executor = RayExecutor(LOCAL, num_cpus=2)
    assert ray.is_initialized()
    report = run_plan(plan, database_url=url, artifact_root=str(tmp_path / "ray" / "artifacts"),
                      executor=executor, out_dir=tmp_path / "ray" / "run", on_event=on_event)
    assert not ray.is_initialized()  # the executor started Ray, so its shutdown stopped it

    assert report.ok and inline.ok
    assert report.trained == inline.trained  # same jobs, same refs
    assert _registered(store) == _registered(inline_store)  # same seeds: bit-identical weights, lineage
    assert {j for j, e in events if e == "progress"} >= {"task/a0/seed0", "task/e4/seed1"}
    assert batch_sizes["task/a0/seed1"] == batch_sizes["joint/e4+a0/seed0"] == 2  # one task each
    assert batch_sizes["goal_inference/seed1"] == 1
    started = [j for j, e in events if e == "started"]
    finished = [j for j, e in events if e == "finished"]
    # The graph is respected: the interaction job starts only after its task policy is registered.
    assert finished.index("task/a0/seed0") < started.index("interaction/a0/seed0")
    for seed in (0, 1):  # written by the driver, from a batch task's bytes
        assert (tmp_path / "ray" / "run" / f"task_a0_seed{seed}.png").stat().st_size > 1000
    store.close()
    inline_store.close()
