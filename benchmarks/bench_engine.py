"""The engine in process vs a straightforward loop over policy modules vs one raw stacked forward,
on each backend of the stacked forwards (torch and onnxruntime, service/backends.py).

For the cooking case (1 focal agent, 3 others, the right room's 4 goals) and the particle case
(4 others, 35 goals), per backend: the engine's step against the per-module torch loop (targets:
at least 6× in cooking, 30× in particle) and against the raw stacked forward of the same backend
and weights (target: at most 1.25×). Also: the resident memory with 200 policies loaded, per
backend. One intra-op thread, as the service runs. Run: ``.venv/bin/python -m benchmarks.run engine``.
"""

from __future__ import annotations

import gc
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import percentiles, time_each, write_result
from benchmarks.fixtures import COOKING_RIGHT_GOALS, build_store, case_request
from policy_store.entities import PolicyId, PolicyKind
from policy_store.store import PolicyStore
from service.blending import blend_log, log_softmax
from service.config import ServiceSettings
from service.engine import Engine
from service.schema import ActRequest

REPEAT = 300
BACKENDS = ("torch", "onnxruntime")
TARGETS = {"speedup_vs_loop_min": {"cooking": 6.0, "particle": 30.0}, "ratio_to_raw_stacked_max": 1.25}


def _loop_baseline(store: PolicyStore, req: ActRequest, goals: tuple[str, ...]) -> Any:
    """Each policy module called on its own: task, GI per other, interaction per goal × other."""
    env = store.get_environment(req.env)
    # Only the heads a step needs (a task policy's critic is not evaluated).
    task = store.load(f"{req.env}/task/{req.goal}:production").build_module().nets["policy"]
    gi = store.load(PolicyId(req.env, PolicyKind.GOAL_INFERENCE).name + ":production").build_module()
    gi = gi.nets["goal"]
    inter = [store.load(f"{req.env}/interaction/{g}:production").build_module().nets["policy"]
             for g in goals]
    covered = [env.goals.index(g) for g in goals]
    obs = torch.tensor(np.asarray(req.observation, dtype=np.float32))[None]
    views = [torch.tensor(np.asarray(o.observation, dtype=np.float32))[None] for o in req.others]
    hist = [torch.tensor(np.concatenate(o.history), dtype=torch.float32)[None]  # type: ignore[arg-type]
            for o in req.others]

    @torch.inference_mode()
    def run() -> np.ndarray:
        task_logp = log_softmax(task(obs)[0].double().numpy())
        gp = np.stack([np.exp(log_softmax(gi(h)[0].double().numpy())) for h in hist])
        inter_logp = np.stack([[log_softmax(m(v)[0].double().numpy()) for m in inter] for v in views])
        return blend_log(task_logp, inter_logp, gp[:, covered]).probs

    return run


def _raw_stacked(engine: Engine, req: ActRequest) -> Any:
    """Only the tensor work the engine does: task, GI and the interaction stack, one call each."""
    engine.act(req)  # load everything
    env = engine.environment(req.env)
    task = engine._single(f"{req.env}/task/{req.goal}@1", "policy")
    gi = engine._single(f"{req.env}/goal_inference@1", "goal")
    iset = engine._interaction_set(env, "production", {})
    obs = torch.tensor(np.asarray(req.observation, dtype=np.float32))[None]
    views = torch.tensor(np.stack([np.asarray(o.observation, dtype=np.float32) for o in req.others]))
    hist = torch.tensor(np.stack([np.concatenate(o.history) for o in req.others]),  # type: ignore[arg-type]
                        dtype=torch.float32)
    assert iset.stack is not None

    def run() -> None:
        task.forward_shared(obs)
        gi.forward_shared(hist)
        iset.stack.forward_shared(views)  # type: ignore[union-attr]

    return run


def _case(env_name: str, others: int, goals: tuple[str, ...] | None) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        store = build_store(Path(tmp), env_name, goals)
        engines = {b: Engine(store, ServiceSettings(backend=b)) for b in BACKENDS}
        req = case_request(env_name, others, history=True)
        env_goals = goals or engines["torch"].environment(env_name).goals
        loop = _loop_baseline(store, req, tuple(env_goals))
        raws = {b: _raw_stacked(e, req) for b, e in engines.items()}
        for engine in engines.values():
            np.testing.assert_allclose(loop(), engine.act(req).probs, atol=1e-5)  # same answer
        timed: dict[str, Any] = {"loop": loop}
        for b in BACKENDS:
            timed[f"engine_{b}"] = (lambda e: lambda: e.act(req))(engines[b])
            timed[f"raw_stacked_{b}"] = raws[b]
        rounds: dict[str, list[float]] = {k: [] for k in timed}
        for _ in range(3):  # interleaved, so machine noise hits them all alike
            for name, run in timed.items():
                rounds[name] += time_each(run, REPEAT // 3)
        store.close()
    p50 = {k: percentiles(v) for k, v in rounds.items()}
    lp = p50["loop"]["p50_ms"]
    figures: dict[str, Any] = {"loop": p50["loop"], "interaction_modules": others * len(env_goals)}
    for b in BACKENDS:
        e, r = p50[f"engine_{b}"]["p50_ms"], p50[f"raw_stacked_{b}"]["p50_ms"]
        figures[b] = {"engine": p50[f"engine_{b}"], "raw_stacked": p50[f"raw_stacked_{b}"],
                      "speedup_vs_loop": lp / e, "ratio_to_raw_stacked": e / r,
                      # The most an engine on this backend could gain over the loop: the forward
                      # passes alone, nothing else.
                      "raw_stacked_speedup_vs_loop": lp / r}
    return figures


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def _memory_child(tmp: str, queue: Any, backend: str) -> None:
    """In a fresh process: RSS with the engine up, then with 200 particle task policies loaded."""
    from service.schema import ActRequest as Req

    torch.set_num_threads(1)
    store = PolicyStore.open(f"sqlite:///{tmp}/mem.sqlite", f"{tmp}/mem-art")
    engine = Engine(store, ServiceSettings(backend=backend))
    obs = np.zeros(400, dtype=np.float32)
    engine.act(Req("mem", "g0", obs))  # imports, first load, torch warmed up
    gc.collect()
    before = _rss_kb()
    for i in range(200):
        engine.act(Req("mem", f"g{i}", obs))
    gc.collect()
    queue.put({"rss_before_kb": before, "rss_after_kb": _rss_kb(),
               "cache_bytes_mb": engine.loaded_bytes / 2**20, "cache_entries": engine.loaded_items})
    store.close()


def _memory_200(tmp: Path) -> dict[str, Any]:
    """Resident memory of a serving process with 200 particle-sized task policies loaded, per
    backend (each in a fresh process)."""
    import multiprocessing as mp

    from policy_store.artifacts import encode_safetensors
    from policy_store.networks import init_tensors, parameter_count, parse_spec
    from trainer.architecture import paper_spec

    store = PolicyStore.open(f"sqlite:///{tmp / 'mem.sqlite'}", str(tmp / "mem-art"), check_schema=False)
    store.upgrade()
    store.register_environment("mem", {"task": [4, 10, 10], "interaction": [4, 10, 10],
                                       "goal_inference": [3, 4, 10, 10]}, 5,
                               [f"g{i}" for i in range(200)], actor="bench")
    spec = paper_spec("task", [400], action_count=5)
    for i in range(200):
        store.register("mem", "task", f"g{i}", encode_safetensors(init_tensors(parse_spec(spec), i)),
                       spec, actor="bench", aliases=["production"])
    store.close()
    ctx = mp.get_context("spawn")
    figures: dict[str, Any] = {"policies": 200, "parameters_each": parameter_count(parse_spec(spec))}
    for backend in BACKENDS:
        queue = ctx.Queue()
        child = ctx.Process(target=_memory_child, args=(str(tmp), queue, backend))
        child.start()
        out = queue.get(timeout=300)
        child.join()
        out["rss_growth_mb"] = (out["rss_after_kb"] - out["rss_before_kb"]) / 1024
        figures[backend] = out
    return figures


def main() -> None:
    torch.set_num_threads(1)
    figures = {
        "cooking_3_others_4_goals": _case("cooking", 3, COOKING_RIGHT_GOALS),
        "particle_4_others_35_goals": _case("particle", 4, None),
    }
    with tempfile.TemporaryDirectory() as tmp:
        figures["memory_200_policies"] = _memory_200(Path(tmp))
    write_result("engine", figures, targets=TARGETS)
    for name, f in figures.items():
        if "loop" not in f:
            continue
        print(f"{name}: loop {f['loop']['p50_ms']:.3f} ms")
        for b in BACKENDS:
            g = f[b]
            print(f"  {b}: engine p50 {g['engine']['p50_ms']:.3f} ms ({g['speedup_vs_loop']:.1f}× the "
                  f"loop), raw stacked {g['raw_stacked']['p50_ms']:.3f} ms (engine/raw "
                  f"{g['ratio_to_raw_stacked']:.2f}; raw alone {g['raw_stacked_speedup_vs_loop']:.1f}× "
                  "the loop)")
    for b in BACKENDS:
        m = figures["memory_200_policies"][b]
        print(f"200 policies loaded, {b}: RSS {m['rss_after_kb'] / 1024:.0f} MB "
              f"(+{m['rss_growth_mb']:.0f} MB; cache {m['cache_bytes_mb']:.0f} MB)")


if __name__ == "__main__":
    main()
