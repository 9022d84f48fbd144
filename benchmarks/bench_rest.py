"""REST ``/v1/act`` on loopback, side by side with a minimal FastAPI endpoint, in one run.

Issue 5's target: p50 within 1.3× of a minimal FastAPI endpoint taking the same payload and
doing nothing (``benchmarks/minimal_rest.py``). Also: p99, throughput at 16 concurrent clients,
and the batch endpoint's observations per second. The cooking case: 1 focal agent, 3 others
with histories (the GI model runs), the right room's 4 interaction goals.

Binary tensors (``application/octet-stream``, docs/service.md "Binary tensors") beside JSON, on
the same server in the same rounds: their p50 against the engine alone in this process (target
≤ 1.5×), and the batch endpoint's observations per second against the engine's ``act_batch`` in
this process (target ≥ 0.6). The observations here are random floats, so they travel as FP32;
``payload_bytes_binary_one_hot`` is the size of the same request with 0/1 grids (UINT8).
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
from service.client import encode_act, encode_batch, request_to_json
from service.engine import Engine
from service.process import free_port
from service.rest.models import ActRequestIn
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


JSON = {"content-type": "application/json"}


def _sequential(client: httpx.Client, url: str, body: bytes, n: int,
                headers: dict[str, str] = JSON) -> list[float]:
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
        # very body, so that what is left of the total is the adapter's.
        parsed_req = ActRequestIn.model_validate_json(body).to_request()
        engine = Engine(store)
        engine.act(parsed_req)
        # Timed in the same rounds as the servers (below): what the machine's load does to one, it
        # does to the other.
        engine_samples: list[float] = []
        engine_batch_samples: list[float] = []
        batch_body = orjson.dumps({"requests": [request_to_json(req)] * 64})
        binary_body, binary_headers = encode_act(req)
        binary_batch, binary_batch_headers = encode_batch([req] * 64)
        grids = ActRequest(req.env, req.goal, [float(x > 0.5) for x in req.observation],
                           [OtherAgent(o.id, [float(x > 0.5) for x in o.observation], goal=o.goal,
                                       goal_probs=o.goal_probs,
                                       history=None if o.history is None else
                                       [[float(x > 0.5) for x in h] for h in o.history])
                            for o in req.others], sample=True, seed=0)
        one_hot_bytes = len(encode_act(grids)[0])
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
            engine.act_batch([parsed_req] * 64)
            act = f"http://127.0.0.1:{coexist_port}/v1/act"
            raw = f"http://127.0.0.1:{minimal_port}/raw"
            parsed = f"http://127.0.0.1:{minimal_port}/parsed"
            rounds: dict[str, list[float]] = {"coexist": [], "coexist_binary": [], "minimal_raw": [],
                                              "minimal_parsed": []}
            with httpx.Client() as client:
                for _ in range(3):  # interleaved: noise hits all four alike
                    rounds["coexist"] += _sequential(client, act, body, SEQUENTIAL // 3)
                    rounds["coexist_binary"] += _sequential(client, act, binary_body, SEQUENTIAL // 3,
                                                            binary_headers)
                    rounds["minimal_raw"] += _sequential(client, raw, body, SEQUENTIAL // 3)
                    rounds["minimal_parsed"] += _sequential(client, parsed, body, SEQUENTIAL // 3)
                    engine_samples += time_each(lambda: engine.act(parsed_req), SEQUENTIAL // 3)
                batch, batch_binary, batch_raw = [], [], []
                for _ in range(3):
                    batch += _sequential(client, f"{act}/batch", batch_body, 10)
                    batch_binary += _sequential(client, f"{act}/batch", binary_batch, 10,
                                                binary_batch_headers)
                    # the same bytes to the do-nothing endpoint: what carrying them costs
                    batch_raw += _sequential(client, raw, binary_batch, 10, binary_batch_headers)
                    engine_batch_samples += time_each(lambda: engine.act_batch([parsed_req] * 64), 10,
                                                      warmup=1)
            engine_p50 = percentiles(engine_samples)
            engine_batch = percentiles(engine_batch_samples)
            figures: dict[str, Any] = {k: percentiles(v) for k, v in rounds.items()}
            figures["engine_in_process"] = engine_p50
            figures["binary_ratio_p50_vs_engine"] = figures["coexist_binary"]["p50_ms"] / engine_p50["p50_ms"]
            figures["json_ratio_p50_vs_engine"] = figures["coexist"]["p50_ms"] / engine_p50["p50_ms"]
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
            bb = percentiles(batch_binary)
            figures["batch_64_binary"] = {**bb, "observations_per_s": 64 / (bb["p50_ms"] / 1e3)}
            figures["batch_64_binary_to_minimal_raw"] = percentiles(batch_raw)
            figures["engine_batch_64_in_process"] = {
                **engine_batch, "observations_per_s": 64 / (engine_batch["p50_ms"] / 1e3)}
            figures["batch_binary_vs_engine_batch"] = (
                figures["batch_64_binary"]["observations_per_s"]
                / figures["engine_batch_64_in_process"]["observations_per_s"])
            figures["payload_bytes"] = len(body)
            figures["payload_bytes_binary"] = len(binary_body)
            figures["payload_bytes_binary_one_hot"] = one_hot_bytes
        finally:
            for proc in (server, minimal):
                proc.terminate()
                proc.wait(timeout=30)
            engine.stop()
            store.close()
    return figures


def main() -> None:
    torch.set_num_threads(1)
    figures = {
        "cooking_3_others_histories": _case("cooking", 3, True, COOKING_RIGHT_GOALS, with_load=True),
        "foraging_1_other_known_goal": _case("foraging", 1, False, None, with_load=False),
    }
    write_result("rest", figures, target={"ratio_p50_vs_minimal_max": 1.3,
                                          "binary_ratio_p50_vs_engine_max": 1.5,
                                          "batch_binary_vs_engine_batch_min": 0.6}, cases={
        "cooking_3_others_histories": "1 focal, 3 others with histories (GI runs), 4 interaction goals",
        "foraging_1_other_known_goal": "1 focal, 1 other whose goal is known: 512 floats of payload"})
    for name, f in figures.items():
        c, r, p, e = (f["coexist"]["p50_ms"], f["minimal_raw"]["p50_ms"], f["minimal_parsed"]["p50_ms"],
                      f["engine_in_process"]["p50_ms"])
        print(f"{name}: /v1/act p50 {c:.3f} ms p99 {f['coexist']['p99_ms']:.3f} | minimal raw {r:.3f}, "
              f"parsed {p:.3f} | ratio {c / r:.2f} / {c / p:.2f} | engine alone {e:.3f} ms | "
              f"without engine {(c - e) / r:.2f} / {(c - e) / p:.2f} | "
              f"batch of 64: {f['batch_64']['observations_per_s']:.0f} obs/s")
        print(f"  binary: /v1/act p50 {f['coexist_binary']['p50_ms']:.3f} ms p99 "
              f"{f['coexist_binary']['p99_ms']:.3f} = {f['binary_ratio_p50_vs_engine']:.2f}× the engine "
              f"alone (JSON {f['json_ratio_p50_vs_engine']:.2f}×) | batch of 64: "
              f"{f['batch_64_binary']['observations_per_s']:.0f} obs/s = "
              f"{f['batch_binary_vs_engine_batch']:.2f}× the engine's act_batch "
              f"({f['engine_batch_64_in_process']['observations_per_s']:.0f}; its bytes alone to the "
              f"do-nothing endpoint {f['batch_64_binary_to_minimal_raw']['p50_ms']:.1f} ms) | payload "
              f"{f['payload_bytes_binary']} B ({f['payload_bytes_binary_one_hot']} as 0/1 grids) "
              f"against {f['payload_bytes']} B of JSON")
        if "load_16_clients" in f:
            load = f["load_16_clients"]
            minimal_rps = f["load_16_clients_minimal_parsed"]["requests_per_s"]
            print(f"  16 clients: {load['requests_per_s']:.0f} req/s (minimal parsed {minimal_rps:.0f}), "
                  f"p99 {load['p99_ms']:.2f} ms")


if __name__ == "__main__":
    main()
