"""coexist `serve` beside Ray Serve, the system a user would otherwise pick, on the same blended step.

Three variants serve the same step with the same weights (the zoo, imported into a temporary
SQLite store), and the same HTTP client drives each: the same JSON body (coexist's `/v1/act`
body), the same keep-alive HTTP/1.1 client loops (httpx, one connection per client), the same
number of requests; every variant answers the same JSON.

1. ``ray_serve_engine``: a Ray Serve deployment hosting coexist's own :class:`service.engine.Engine`
   — it parses the body as coexist's REST adapter does and answers ``ActResponse.to_dict()`` —
   so the difference to coexist is the serving layer alone. Configured as a Ray Serve user would
   on this machine: ``num_replicas`` = the machine's cores, the default ``max_ongoing_requests``,
   the HTTP proxy on 127.0.0.1, ``ray.init(num_cpus=cores, include_dashboard=False)``.
2. ``ray_serve_loop``: the same deployment running what a user without coexist's engine would
   write (:class:`ModuleLoop`): each policy module loaded from the store and called one by one —
   the task policy, the goal-inference model per other agent, the interaction policy per goal ×
   other — then the entropy blending of :func:`service.blending.blend_log`.
3. ``coexist``: `coexist serve` in a subprocess, on loopback.

Both Ray deployments parse and encode with orjson, as coexist does, so no variant is slower for
its JSON library. Cases: particle with 2 others (35 goals each) and cooking with 3 others and
the right room's 4 interaction goals, every other agent sending a history (the GI model runs).
Measured per variant: p50/p99 with one client (sequential) and req/s and p99 at 16 and 64
concurrent clients. Each system runs alone on the machine: coexist before and after Ray Serve
(A-B-A, so a drift of the machine's load shows, and its figures pool the two runs), Ray Serve
started for its two variants and shut down after, even on failure.

Run: ``.venv/bin/python -m benchmarks.run vs_ray_serve`` (writes benchmarks/results/vs_ray_serve.json).
Without Ray (the ``distributed`` extra) it says so and skips.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
import torch

from benchmarks.bench_rest import _sequential
from benchmarks.common import percentiles, write_result
from benchmarks.fixtures import case_request
from policy_store.entities import PolicyId, PolicyKind
from policy_store.errors import NotFoundError
from policy_store.store import PolicyStore
from service.blending import Mode, blend_log, log_softmax
from service.client import request_to_json

REPO = Path(__file__).resolve().parents[1]
CORES = os.cpu_count() or 1
SEQUENTIAL = int(os.environ.get("COEXIST_BENCH_VS_RAY_SEQUENTIAL", "150"))
"""Timed sequential requests per variant and case (one client)."""
LOAD_REQUESTS = int(os.environ.get("COEXIST_BENCH_VS_RAY_REQUESTS", "256"))
"""Timed requests per variant, case and concurrency level, shared out among the clients."""
LOAD_DEADLINE_S = float(os.environ.get("COEXIST_BENCH_VS_RAY_DEADLINE_S", "25"))
"""A concurrency level's clients stop early past this (a machine so busy the figure would take
minutes); the figure then says how many requests it holds and that the deadline cut it."""
LEVELS = (16, 64)
CASES: dict[str, tuple[str, int]] = {
    "particle_2_others": ("particle", 2),
    "cooking_3_others_4_goals": ("cooking", 3),
}
RAY_NICENESS = "RAY_worker_niceness"  # read by Ray's raylet when it starts (the niceness of its workers)
TARGETS = {
    "p50_1_client_ray_engine_over_coexist_min": 12.0,
    "rps_16_clients_coexist_over_ray_engine_min": 20.0,
    "cooking_p50_ray_loop_over_coexist_min": 30.0,
}


def zoo_store(root: Path) -> PolicyStore:
    """A migrated SQLite store under ``root`` holding the zoo (``zoo/``: the trained policies)."""
    from policy_store.zoo import import_zoo

    store = PolicyStore.open(f"sqlite:///{root / 'bench.sqlite'}", str(root / "artifacts"),
                             check_schema=False)
    store.upgrade()
    import_zoo(store, REPO / "zoo", actor="bench")
    return store


def case_body(case: str) -> bytes:
    """The `/v1/act` body of a case: random observations, every other agent with a history."""
    env_name, others = CASES[case]
    return orjson.dumps(request_to_json(case_request(env_name, others, history=True, as_lists=True)))


# -- the per-module loop ------------------------------------------------------------------------


@dataclass
class _EnvModules:
    goals: tuple[str, ...]
    actions: int
    task: dict[str, tuple[Any, str]]  # goal → (torch module of the policy head, version), on first use
    interaction: dict[str, Any]  # covered goal → torch module, in the environment's goal order
    interaction_refs: dict[str, str]
    covered: list[int]  # indices of the covered goals in the environment's goal order
    skipped: list[str]
    gi: Any
    gi_ref: str | None


def _tensor(values: Any) -> torch.Tensor:
    return torch.from_numpy(np.asarray(values, dtype=np.float32).reshape(1, -1))


def _logp(module: Any, x: torch.Tensor) -> np.ndarray:
    return log_softmax(module(x)[0].double().numpy())


def choose(probs: list[float], sample: bool, seed: int | None) -> int:
    """The action: the engine's rule (one draw of ``random.Random(seed)``), so answers compare."""
    if not sample:
        return max(range(len(probs)), key=probs.__getitem__)
    threshold = random.Random(seed).random() * sum(probs)  # seed None: seeded from the OS
    total = 0.0
    for action, p in enumerate(probs):
        total += p
        if total > threshold:
            return action
    return len(probs) - 1


class ModuleLoop:
    """What a user without coexist's engine would write: every policy module loaded from the store
    (under an alias) and, at each step, called one at a time — the task policy, the goal-inference
    model for each other agent that sends a history, each interaction policy for each other agent
    — then the paper's blending (:func:`service.blending.blend_log`). It answers coexist's JSON."""

    def __init__(self, store: PolicyStore, envs: Iterable[str], alias: str = "production") -> None:
        self._store, self._alias = store, alias
        self._envs: dict[str, _EnvModules] = {}
        for name in envs:
            env = store.get_environment(name)
            inter, inter_refs = self._load_all(store, name, PolicyKind.INTERACTION, env.goals, alias)
            gi, gi_ref = None, None
            with contextlib.suppress(NotFoundError):
                loaded = store.load(f"{PolicyId(name, PolicyKind.GOAL_INFERENCE).name}:{alias}")
                gi, gi_ref = loaded.build_module().nets["goal"], loaded.version.ref
            self._envs[name] = _EnvModules(
                goals=tuple(env.goals), actions=env.action_count, task={},
                interaction=inter, interaction_refs=inter_refs,
                covered=[env.goals.index(g) for g in inter],
                skipped=[g for g in env.goals if g not in inter], gi=gi, gi_ref=gi_ref)

    @staticmethod
    def _load_all(store: PolicyStore, env: str, kind: PolicyKind, goals: Iterable[str], alias: str
                  ) -> tuple[dict[str, Any], dict[str, str]]:
        modules, refs = {}, {}
        for goal in goals:
            try:
                loaded = store.load(f"{PolicyId(env, kind, goal).name}:{alias}")
            except NotFoundError:
                continue
            modules[goal] = loaded.build_module().nets["policy"]
            refs[goal] = loaded.version.ref
        return modules, refs

    def _task(self, env: str, goal: str) -> tuple[Any, str]:
        m = self._envs[env]
        if goal not in m.task:
            loaded = self._store.load(f"{PolicyId(env, PolicyKind.TASK, goal).name}:{self._alias}")
            m.task[goal] = (loaded.build_module().nets["policy"], loaded.version.ref)
        return m.task[goal]

    def step(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """One `/v1/act` body (parsed JSON) → the answer's JSON object."""
        m = self._envs[data["env"]]
        mode = Mode(data.get("mode", "entropy"))
        others = data.get("others") or []
        task, task_ref = self._task(data["env"], data["goal"])
        versions: dict[str, Any] = {"task": task_ref}
        goal_probs = np.zeros((len(others), len(m.goals)))
        use_interaction = bool(others) and mode is not Mode.TASK
        with torch.inference_mode():
            task_logp = _logp(task, _tensor(data["observation"]))
            for i, o in enumerate(others):
                if o.get("history") is not None:
                    goal_probs[i] = np.exp(_logp(m.gi, _tensor(o["history"])))
                    versions["goal_inference"] = m.gi_ref
                elif o.get("goal") is not None:
                    goal_probs[i, m.goals.index(o["goal"])] = 1.0
                else:
                    row = [float(o["goal_probs"].get(g, 0.0)) for g in m.goals]
                    goal_probs[i] = np.asarray(row) / math.fsum(row)
            if use_interaction:
                versions["interaction"] = dict(m.interaction_refs)
                views = [_tensor(o["observation"]) for o in others]
                inter_logp = np.stack([[_logp(net, v) for net in m.interaction.values()] for v in views])
            else:
                inter_logp = np.zeros((0, 0, m.actions))
        covered = list(m.interaction) if use_interaction else []
        blended = blend_log(task_logp, inter_logp,
                            goal_probs[:, m.covered] if use_interaction else np.zeros((0, 0)), mode)
        probs = blended.probs.tolist()
        weights = blended.interaction_weights.tolist() if use_interaction else [[] for _ in others]
        out: dict[str, Any] = {
            "probs": probs,
            "action": choose(probs, bool(data.get("sample", True)), data.get("seed")),
            "task_weight": float(blended.task_weight),
            "others": [{"id": o["id"], "goal_probs": dict(zip(m.goals, gp, strict=True)),
                        "weights": dict(zip(covered, w, strict=True))}
                       for o, gp, w in zip(others, goal_probs.tolist(), weights, strict=True)],
            "versions": versions,
        }
        if use_interaction and m.skipped:
            out["skipped_goals"] = list(m.skipped)
        return out


# -- the Ray Serve deployments (classes imported by the replicas) -------------------------------


class EngineReplica:
    """A Ray Serve replica hosting coexist's engine: the body parsed as coexist's REST adapter
    parses it, the engine's answer encoded as it encodes it."""

    def __init__(self, database_url: str, artifact_root: str) -> None:
        from service.config import ServiceSettings
        from service.engine import Engine

        self.store = PolicyStore.open(database_url, artifact_root)
        self.engine = Engine(self.store, ServiceSettings())
        self.engine.start()  # follows alias moves, as `coexist serve` does

    async def __call__(self, request: Any) -> Any:
        from starlette.responses import Response

        from service.rest.models import ActRequestIn

        body = await request.body()
        req = ActRequestIn.model_validate_json(body).to_request()
        return Response(orjson.dumps(self.engine.act(req).to_dict()), media_type="application/json")


class LoopReplica:
    """A Ray Serve replica running the per-module loop (:class:`ModuleLoop`)."""

    def __init__(self, database_url: str, artifact_root: str, envs: list[str]) -> None:
        torch.set_num_threads(1)  # as coexist runs: one intra-op thread
        self.store = PolicyStore.open(database_url, artifact_root)
        self.loop = ModuleLoop(self.store, envs)

    async def __call__(self, request: Any) -> Any:
        from starlette.responses import Response

        data = orjson.loads(await request.body())
        return Response(orjson.dumps(self.loop.step(data)), media_type="application/json")


@contextlib.contextmanager
def _ray_serve(port: int) -> Iterator[Any]:
    """A private Ray instance with Serve's HTTP proxy on 127.0.0.1:port; both shut down after."""
    import ray
    from ray import serve

    # Ray starts its workers at niceness 15; on this shared machine that would put Serve's proxy
    # and replicas behind the training job (nice 10) while `coexist serve` runs at 0. Its workers
    # start at 0 here, as coexist does, so neither is favoured.
    before = os.environ.get(RAY_NICENESS)
    os.environ[RAY_NICENESS] = "0"
    try:
        ray.init(num_cpus=CORES, include_dashboard=False, log_to_driver=False)
    finally:
        if before is None:
            os.environ.pop(RAY_NICENESS, None)
        else:
            os.environ[RAY_NICENESS] = before
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        yield serve
    finally:
        try:
            serve.shutdown()
        finally:
            ray.shutdown()


def _deploy(serve: Any, name: str, cls: type, *args: Any) -> None:
    app = serve.deployment(cls, name=name, num_replicas=CORES).bind(*args)
    serve.run(app, name=name, route_prefix="/v1/act")


# -- the client ---------------------------------------------------------------------------------


def _post(client: httpx.Client, url: str, body: bytes) -> dict[str, Any]:
    r = client.post(url, content=body, headers={"content-type": "application/json"})
    if r.status_code != 200:
        raise RuntimeError(f"{url}: {r.status_code} {r.text[:500]}")
    out: dict[str, Any] = r.json()
    return out


def _wait_answering(url: str, body: bytes, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with httpx.Client(timeout=30) as c:
                _post(c, url, body)
            return
        except (httpx.HTTPError, RuntimeError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


@dataclass
class _Run:
    """What one concurrency level's clients measured."""

    samples: list[float]
    elapsed_s: float
    errors: int
    cut_by_deadline: bool


def _load(url: str, body: bytes, clients: int, total: int) -> _Run:
    """``total`` requests from ``clients`` threads, each on its own keep-alive connection; all
    start together once each has made one request (and stop early past LOAD_DEADLINE_S)."""
    per_client = max(1, total // clients)
    cut = [False]
    samples: list[float] = []
    errors = [0]
    lock = threading.Lock()
    start = threading.Barrier(clients + 1)
    headers = {"content-type": "application/json"}

    def client_loop() -> None:
        mine: list[float] = []
        with httpx.Client(timeout=120) as c:
            try:
                c.post(url, content=body, headers=headers)
            except httpx.HTTPError:
                with lock:
                    errors[0] += 1
            start.wait()
            deadline = time.monotonic() + LOAD_DEADLINE_S
            for _ in range(per_client):
                if time.monotonic() > deadline:
                    cut[0] = True
                    break
                t0 = time.perf_counter()
                try:
                    ok = c.post(url, content=body, headers=headers).status_code == 200
                except httpx.HTTPError:
                    ok = False
                mine.append(time.perf_counter() - t0)
                if not ok:
                    with lock:
                        errors[0] += 1
        with lock:
            samples.extend(mine)

    threads = [threading.Thread(target=client_loop) for _ in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    return _Run(samples, time.perf_counter() - t0, errors[0], cut[0])


def _summary(runs: list[_Run], clients: int) -> dict[str, Any]:
    """Throughput and latency of one or more runs of a level, pooled."""
    samples = [x for r in runs for x in r.samples]
    return {"clients": clients, "requests": len(samples),
            "requests_per_s": len(samples) / sum(r.elapsed_s for r in runs),
            "errors": sum(r.errors for r in runs), "cut_by_deadline": any(r.cut_by_deadline for r in runs),
            **percentiles(samples)}


def _same_answer(reference: dict[str, Any], other: dict[str, Any]) -> float:
    """The largest difference of the blended probabilities; raises if the answers differ otherwise."""
    if other["action"] != reference["action"] or set(other) != set(reference) \
            or other["versions"] != reference["versions"]:
        raise RuntimeError(f"the answers differ: {reference} vs {other}")
    return float(np.max(np.abs(np.asarray(reference["probs"]) - np.asarray(other["probs"]))))


def _measure(url: str, bodies: dict[str, bytes]) -> dict[str, dict[str, Any]]:
    """Every case against one variant: its answer, the one-client samples, each level's run."""
    out: dict[str, dict[str, Any]] = {}
    with httpx.Client(timeout=60) as client:
        for case, body in bodies.items():
            out[case] = {"answer": _post(client, url, body),
                         "sequential": _sequential(client, url, body, SEQUENTIAL)}
            for n in LEVELS:
                out[case][f"clients_{n}"] = _load(url, body, n, LOAD_REQUESTS)
    return out


def _variant(runs: list[dict[str, Any]]) -> dict[str, Any]:
    return {"sequential": percentiles([x for r in runs for x in r["sequential"]]),
            **{f"clients_{n}": _summary([r[f"clients_{n}"] for r in runs], n) for n in LEVELS}}


def _coexist(url: str, root: str, tmp: Path, run: str, bodies: dict[str, bytes]
             ) -> dict[str, dict[str, Any]]:
    """`coexist serve` up, every case measured, down again."""
    from service.process import free_port, spawn_serve, stop, wait_ready

    rest = free_port()
    with (tmp / f"serve-{run}.log").open("wb") as log:
        server = spawn_serve(rest, 0, env={"COEXIST_DATABASE_URL": url, "COEXIST_ARTIFACT_ROOT": root},
                             stdout=log, stderr=log)
    try:
        wait_ready(f"http://127.0.0.1:{rest}", server, timeout=90)
        measured = _measure(f"http://127.0.0.1:{rest}/v1/act", bodies)
    finally:
        stop(server)
    for case, m in measured.items():
        print(f"   {case}: coexist ({run}) p50 {percentiles(m['sequential'])['p50_ms']:.2f} ms, "
              f"16 clients {_summary([m['clients_16']], 16)['requests_per_s']:.0f} req/s", flush=True)
    return measured


def _ray(url: str, root: str, bodies: dict[str, bytes]) -> dict[str, dict[str, dict[str, Any]]]:
    """Both Ray Serve variants, one after the other, every case; Ray shut down after."""
    from service.process import free_port

    port = free_port()
    ray_url = f"http://127.0.0.1:{port}/v1/act"
    out = {}
    with _ray_serve(port) as serve:
        for name, cls, args in (("ray_serve_engine", EngineReplica, (url, root)),
                                ("ray_serve_loop", LoopReplica,
                                 (url, root, [env for env, _ in CASES.values()]))):
            _deploy(serve, name, cls, *args)
            _wait_answering(ray_url, next(iter(bodies.values())))
            out[name] = _measure(ray_url, bodies)
            serve.delete(name)
            for case, m in out[name].items():
                print(f"   {case}: {name} p50 {percentiles(m['sequential'])['p50_ms']:.2f} ms, "
                      f"16 clients {_summary([m['clients_16']], 16)['requests_per_s']:.0f} req/s", flush=True)
    return out


def _ratios(figures: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for case in CASES:
        f = figures[case]
        c, e, lp = f["coexist"], f["ray_serve_engine"], f["ray_serve_loop"]
        out[case] = {
            "p50_1_client_ray_engine_over_coexist": e["sequential"]["p50_ms"] / c["sequential"]["p50_ms"],
            "p99_1_client_ray_engine_over_coexist": e["sequential"]["p99_ms"] / c["sequential"]["p99_ms"],
            "p50_1_client_ray_loop_over_coexist": lp["sequential"]["p50_ms"] / c["sequential"]["p50_ms"],
            "p50_1_client_ray_loop_over_ray_engine": lp["sequential"]["p50_ms"] / e["sequential"]["p50_ms"],
            **{f"rps_{n}_clients_coexist_over_ray_engine":
               c[f"clients_{n}"]["requests_per_s"] / e[f"clients_{n}"]["requests_per_s"] for n in LEVELS},
            **{f"rps_{n}_clients_coexist_over_ray_loop":
               c[f"clients_{n}"]["requests_per_s"] / lp[f"clients_{n}"]["requests_per_s"] for n in LEVELS},
            **{f"p99_{n}_clients_ray_engine_over_coexist":
               e[f"clients_{n}"]["p99_ms"] / c[f"clients_{n}"]["p99_ms"] for n in LEVELS},
        }
    cooking = out["cooking_3_others_4_goals"]
    out["targets"] = {
        "p50_1_client_ray_engine_over_coexist": {
            "target_min": TARGETS["p50_1_client_ray_engine_over_coexist_min"],
            **{case: out[case]["p50_1_client_ray_engine_over_coexist"] for case in CASES}},
        "rps_16_clients_coexist_over_ray_engine": {
            "target_min": TARGETS["rps_16_clients_coexist_over_ray_engine_min"],
            **{case: out[case]["rps_16_clients_coexist_over_ray_engine"] for case in CASES}},
        "cooking_p50_ray_loop_over_coexist": {
            "target_min": TARGETS["cooking_p50_ray_loop_over_coexist_min"],
            "cooking_3_others_4_goals": cooking["p50_1_client_ray_loop_over_coexist"]},
    }
    for t in out["targets"].values():
        t["met"] = all(v >= t["target_min"] for k, v in t.items() if k in CASES)
    return out


def main() -> None:
    try:
        import ray
        from ray import serve  # noqa: F401  (the extra's Serve part)
    except ImportError as exc:
        print(f"   Ray Serve is not importable ({exc}): install the 'distributed' extra; skipped")
        return
    import tempfile

    torch.set_num_threads(1)
    load_before = os.getloadavg()
    started = time.perf_counter()
    bodies = {case: case_body(case) for case in CASES}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        zoo_store(tmp).close()
        url, root = f"sqlite:///{tmp / 'bench.sqlite'}", str(tmp / "artifacts")
        # coexist before and after Ray Serve (A-B-A), each system alone on the machine: Ray's
        # processes idle beside coexist measured 3.3 → 5.8 ms on coexist's particle p50 here.
        before = _coexist(url, root, tmp, "before Ray", bodies)
        print(f"   Ray {ray.__version__}: Serve with {CORES} replicas, the engine, then the per-module "
              "loop", flush=True)
        ray_runs = _ray(url, root, bodies)
        after = _coexist(url, root, tmp, "after Ray", bodies)
    figures: dict[str, Any] = {}
    for case, body in bodies.items():
        f: dict[str, Any] = {"payload_bytes": len(body), "others": CASES[case][1]}
        f["coexist"] = _variant([before[case], after[case]])
        f["coexist"]["runs"] = {
            run: {"sequential_p50_ms": percentiles(m[case]["sequential"])["p50_ms"],
                  **{f"clients_{n}_requests_per_s": _summary([m[case][f"clients_{n}"]], n)["requests_per_s"]
                     for n in LEVELS}}
            for run, m in (("before_ray", before), ("after_ray", after))}
        f["max_probs_difference_to_coexist"] = {}
        for name, runs in ray_runs.items():
            f[name] = _variant([runs[case]])
            f["max_probs_difference_to_coexist"][name] = _same_answer(before[case]["answer"],
                                                                      runs[case]["answer"])
        figures[case] = f
    figures["ratios"] = _ratios(figures)
    write_result(
        "vs_ray_serve", figures,
        ray_version=ray.__version__,
        seconds=round(time.perf_counter() - started, 1),
        load_average_before_after=[round(x, 2) for x in (*load_before, *os.getloadavg())],
        note=f"a shared machine: {CORES} cores, one busy with a training job throughout; every variant, "
             "its clients and Ray's own processes share them. coexist is measured before and after "
             "Ray Serve (each system alone on the machine), its figures pool the two runs (`runs` "
             "gives each); Ray's workers run at niceness 0 like coexist (Ray's default is 15)",
        variants={
            "coexist": "`coexist serve` (subprocess, loopback, default settings), POST /v1/act",
            "ray_serve_engine": f"Ray Serve, {CORES} replicas (num_replicas = cores), default "
                                "max_ongoing_requests, each hosting service.engine.Engine; body parsed and "
                                "answer encoded as coexist's REST adapter does (orjson)",
            "ray_serve_loop": f"Ray Serve, {CORES} replicas, each running the per-module loop "
                              "(benchmarks/bench_vs_ray_serve.py ModuleLoop: one forward per module, "
                              "service.blending.blend_log); orjson in and out",
        },
        cases={"particle_2_others": "1 focal, 2 others with histories (GI runs), 35 interaction goals",
               "cooking_3_others_4_goals": "1 focal, 3 others with histories (GI runs), the right room's "
                                           "4 interaction goals (the zoo's)"},
        client=f"httpx keep-alive HTTP/1.1, one connection per client thread; one client: {SEQUENTIAL} "
               f"timed requests after 20 untimed; {LOAD_REQUESTS} timed requests per concurrency level "
               f"shared among the clients, each client stopping after {LOAD_DEADLINE_S:.0f} s",
        targets=TARGETS)
    for case in CASES:
        f, r = figures[case], figures["ratios"][case]
        print(f"{case}: p50 coexist {f['coexist']['sequential']['p50_ms']:.2f} ms, Ray engine "
              f"{f['ray_serve_engine']['sequential']['p50_ms']:.2f} ms "
              f"({r['p50_1_client_ray_engine_over_coexist']:.1f}×), Ray loop "
              f"{f['ray_serve_loop']['sequential']['p50_ms']:.2f} ms "
              f"({r['p50_1_client_ray_loop_over_coexist']:.1f}×) | 16 clients: coexist "
              f"{f['coexist']['clients_16']['requests_per_s']:.0f} req/s, Ray engine "
              f"{f['ray_serve_engine']['clients_16']['requests_per_s']:.0f} "
              f"({r['rps_16_clients_coexist_over_ray_engine']:.1f}×), Ray loop "
              f"{f['ray_serve_loop']['clients_16']['requests_per_s']:.0f} req/s")


if __name__ == "__main__":
    main()
