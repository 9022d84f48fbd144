"""REST ``/v1/act`` on loopback, side by side with a minimal FastAPI endpoint, in one run.

Issue 5's target: p50 within 1.3× of a minimal FastAPI endpoint taking the same payload and
doing nothing (``benchmarks/minimal_rest.py``). Also: p99, throughput at 16 concurrent clients,
and the batch endpoint's observations per second. The cooking case: 1 focal agent, 3 others
with histories (the GI model runs), the right room's 4 interaction goals.
Run: ``.venv/bin/python -m benchmarks.run rest``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import orjson
import torch

from benchmarks.common import percentiles, write_result
from benchmarks.fixtures import COOKING_RIGHT_GOALS, build_store, case_request
from service.client import request_to_json
from service.engine import Engine
from service.process import free_port
from service.rest.fastparse import parse_act
from service.schema import ActRequest, OtherAgent

REPO = Path(__file__).resolve().parents[1]
SEQUENTIAL = 600
CONCURRENT_CLIENTS = 16
LOAD_SECONDS = 5.0


def _start(cmd: list[str], env: dict[str, str], ready_url: str) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"{cmd} exited: {proc.stderr.read().decode() if proc.stderr else ''}")
        try:
            if httpx.get(ready_url, timeout=1).status_code < 500:
                return proc
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"{cmd} did not come up")
        time.sleep(0.1)


def _sequential(client: httpx.Client, url: str, body: bytes, n: int) -> list[float]:
    headers = {"content-type": "application/json"}
    for _ in range(20):
        r = client.post(url, content=body, headers=headers)
        assert r.status_code == 200, r.text[:500]
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        r = client.post(url, content=body, headers=headers)
        out.append(time.perf_counter() - t0)
        assert r.status_code == 200, r.text
    return out


def _load(url: str, body: bytes) -> dict[str, Any]:
    samples: list[float] = []
    lock = threading.Lock()
    stop = time.monotonic() + LOAD_SECONDS
    errors = [0]

    def client_loop() -> None:
        with httpx.Client() as c:
            mine = []
            while time.monotonic() < stop:
                t0 = time.perf_counter()
                r = c.post(url, content=body, headers={"content-type": "application/json"})
                mine.append(time.perf_counter() - t0)
                if r.status_code != 200:
                    errors[0] += 1
            with lock:
                samples.extend(mine)

    threads = [threading.Thread(target=client_loop) for _ in range(CONCURRENT_CLIENTS)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    return {"clients": CONCURRENT_CLIENTS, "requests_per_s": len(samples) / elapsed,
            "errors": errors[0], **percentiles(samples)}


def _case(env_name: str, others: int, history: bool, goals: tuple[str, ...] | None,
          with_load: bool) -> dict[str, Any]:
    from benchmarks.common import time_each

    with tempfile.TemporaryDirectory() as tmp:
        store = build_store(Path(tmp), env_name, goals)
        req = case_request(env_name, others, history=history, as_lists=True)
        if not history and others:  # the goals are known: no GI model, a smaller payload
            known = store.get_environment(env_name).goals[0]
            req = ActRequest(req.env, req.goal, req.observation,
                             [OtherAgent(o.id, o.observation, goal=known) for o in req.others],
                             sample=True, seed=0)
        body = orjson.dumps(request_to_json(req))
        # The engine's own time on the request as the server's engine gets it: parsed from this
        # very body (float32 arrays), so that what is left of the total is the adapter's.
        parsed_req = parse_act(body)
        assert parsed_req is not None
        engine = Engine(store)
        engine.act(parsed_req)
        engine_p50 = percentiles(time_each(lambda: engine.act(parsed_req), 500))
        store.close()
        batch_body = orjson.dumps({"requests": [request_to_json(req)] * 64})
        env = {**os.environ, "COEXIST_DATABASE_URL": f"sqlite:///{tmp}/bench.sqlite",
               "COEXIST_ARTIFACT_ROOT": f"{tmp}/artifacts", "PYTHONPATH": str(REPO),
               "COEXIST_MAX_BODY_BYTES": str(64 * 2**20)}
        coexist_port, minimal_port = free_port(), free_port()
        server = _start([sys.executable, "-m", "service.cli", "serve", "--rest-port", str(coexist_port),
                         "--grpc-port", "0", "--log-level", "warning"], env,
                        f"http://127.0.0.1:{coexist_port}/readyz")
        minimal = _start([sys.executable, "-m", "uvicorn", "benchmarks.minimal_rest:app", "--port",
                          str(minimal_port), "--log-level", "warning", "--no-access-log"], env,
                         f"http://127.0.0.1:{minimal_port}/docs")
        try:
            act = f"http://127.0.0.1:{coexist_port}/v1/act"
            raw = f"http://127.0.0.1:{minimal_port}/raw"
            parsed = f"http://127.0.0.1:{minimal_port}/parsed"
            rounds: dict[str, list[float]] = {"coexist": [], "minimal_raw": [], "minimal_parsed": []}
            with httpx.Client() as client:
                for _ in range(3):  # interleaved: noise hits all three alike
                    rounds["coexist"] += _sequential(client, act, body, SEQUENTIAL // 3)
                    rounds["minimal_raw"] += _sequential(client, raw, body, SEQUENTIAL // 3)
                    rounds["minimal_parsed"] += _sequential(client, parsed, body, SEQUENTIAL // 3)
                batch = _sequential(client, f"{act}/batch", batch_body, 30)
            figures: dict[str, Any] = {k: percentiles(v) for k, v in rounds.items()}
            figures["engine_in_process"] = engine_p50
            c, r, p = (figures[k]["p50_ms"] for k in ("coexist", "minimal_raw", "minimal_parsed"))
            e = engine_p50["p50_ms"]
            figures["ratio_p50_vs_minimal_raw"] = c / r
            figures["ratio_p50_vs_minimal_parsed"] = c / p
            figures["ratio_p50_without_engine_vs_minimal_parsed"] = (c - e) / p
            figures["ratio_p50_without_engine_vs_minimal_raw"] = (c - e) / r
            if with_load:
                figures["load_16_clients"] = _load(act, body)
                figures["load_16_clients_minimal_parsed"] = _load(parsed, body)
            b = percentiles(batch)
            figures["batch_64"] = {**b, "observations_per_s": 64 / (b["p50_ms"] / 1e3)}
            figures["payload_bytes"] = len(body)
        finally:
            for proc in (server, minimal):
                proc.terminate()
                proc.wait(timeout=30)
    return figures


def main() -> None:
    torch.set_num_threads(1)
    figures = {
        "cooking_3_others_histories": _case("cooking", 3, True, COOKING_RIGHT_GOALS, with_load=True),
        "foraging_1_other_known_goal": _case("foraging", 1, False, None, with_load=False),
    }
    write_result("rest", figures, target={"ratio_p50_vs_minimal_max": 1.3}, cases={
        "cooking_3_others_histories": "1 focal, 3 others with histories (GI runs), 4 interaction goals",
        "foraging_1_other_known_goal": "1 focal, 1 other whose goal is known: 512 floats of payload"})
    for name, f in figures.items():
        c, r, p, e = (f["coexist"]["p50_ms"], f["minimal_raw"]["p50_ms"], f["minimal_parsed"]["p50_ms"],
                      f["engine_in_process"]["p50_ms"])
        print(f"{name}: /v1/act p50 {c:.3f} ms p99 {f['coexist']['p99_ms']:.3f} | minimal raw {r:.3f}, "
              f"parsed {p:.3f} | ratio {c / r:.2f} / {c / p:.2f} | engine alone {e:.3f} ms | "
              f"without engine {(c - e) / r:.2f} / {(c - e) / p:.2f} | "
              f"batch of 64: {f['batch_64']['observations_per_s']:.0f} obs/s")
        if "load_16_clients" in f:
            load = f["load_16_clients"]
            minimal_rps = f["load_16_clients_minimal_parsed"]["requests_per_s"]
            print(f"  16 clients: {load['requests_per_s']:.0f} req/s (minimal parsed {minimal_rps:.0f}), "
                  f"p99 {load['p99_ms']:.2f} ms")


if __name__ == "__main__":
    main()
