"""The onnxruntime backend (service/backends.py) gives torch's logits and the engine's answers on
every network of the zoo; the backend setting, `serve --backend`, /readyz and /metrics."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from pydantic import ValidationError
from typer.testing import CliRunner

from policy_store.networks import init_tensors, parse_spec
from policy_store.networks.backends import (
    BackendUnavailableError,
    OnnxStackedPolicies,
    make_stack,
    resolve_backend,
)
from policy_store.networks.stacked import StackedPolicies
from policy_store.store import PolicyStore
from policy_store.zoo import import_zoo
from service.cli import app as cli_app
from service.config import ServiceSettings
from service.engine import Engine
from service.rest import create_app
from service.schema import ActRequest, ActResponse, OtherAgent

ZOO = Path(__file__).resolve().parents[2] / "zoo"
MANIFEST = json.loads((ZOO / "manifest.json").read_text())
TOLERANCE = 1e-5
STACKABLE = ("mlp", "conv_mlp")


def _zoo_networks() -> dict[str, tuple[dict[str, Any], str, list[str]]]:
    """Every distinct (spec, head) of the zoo that stacks: key → (spec, head, refs holding it)."""
    out: dict[str, tuple[dict[str, Any], str, list[str]]] = {}
    for v in MANIFEST["versions"]:
        for head, net in v["spec"]["networks"].items():
            if net["architecture"] not in STACKABLE:
                continue
            shape = "x".join(map(str, v["spec"]["input_shape"]))
            key = f"{net['architecture']}-{shape}-{head}-{net['output']}"
            out.setdefault(key, (v["spec"], head, []))[2].append(v["ref"])
    return out


NETWORKS = _zoo_networks()


@pytest.fixture(scope="module")
def zoo_store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PolicyStore]:
    tmp = tmp_path_factory.mktemp("zoo")
    store = PolicyStore.open(f"sqlite:///{tmp / 'zoo.sqlite'}", str(tmp / "art"), check_schema=False)
    store.upgrade()
    import_zoo(store, ZOO, actor="tester")
    yield store
    store.close()


def test_the_zoo_networks_cover_every_architecture_that_stacks() -> None:
    zoo_architectures = {net["architecture"] for v in MANIFEST["versions"]
                         for net in v["spec"]["networks"].values()}
    covered = {key.split("-")[0] for key in NETWORKS}
    assert covered == zoo_architectures - {"gpl"} == set(STACKABLE)
    assert len(NETWORKS) >= 7  # particle/cooking/foraging policy+value heads, three GI models
    gpl = next(v for v in MANIFEST["versions"] if v["kind"] == "gpl")
    spec = parse_spec(gpl["spec"])
    with pytest.raises(ValueError, match="'gpl' cannot be stacked"):
        OnnxStackedPolicies(spec, [init_tensors(spec)], "q")


@pytest.mark.parametrize("count", [1, 3])
@pytest.mark.parametrize("key", sorted(NETWORKS))
def test_both_backends_give_the_same_logits(zoo_store: PolicyStore, key: str, count: int) -> None:
    raw, head, refs = NETWORKS[key]
    spec = parse_spec(raw)
    tensors = [zoo_store.load(r).tensors for r in refs[:count]]
    for seed in range(count - len(tensors)):  # fewer zoo versions of this spec: random ones
        tensors.append(init_tensors(spec, seed))
    torch_stack = StackedPolicies(spec, tensors, head)
    onnx_stack = make_stack(spec, tensors, head, "onnxruntime")
    assert isinstance(onnx_stack, OnnxStackedPolicies)
    assert (onnx_stack.count, onnx_stack.head, onnx_stack.spec) == (count, head, spec)
    assert onnx_stack.nbytes == torch_stack.nbytes > 0
    rng = np.random.default_rng(count)
    for batch in (1, 5):
        x = torch.from_numpy(rng.uniform(0, 1, (batch, *spec.input_shape)).astype(np.float32))
        want = torch_stack.forward(x)
        got = onnx_stack.forward(x)
        assert got.dtype == torch.float32 and got.is_contiguous()
        assert tuple(got.shape) == (count, batch, spec.networks[head].output)
        assert float((got - want).abs().max()) <= TOLERANCE
        # The same on a flat batch (how the engine passes views), and per policy as a stack of one.
        flat = onnx_stack.forward(x.reshape(batch, -1))
        assert float((flat - want).abs().max()) <= TOLERANCE
        single = OnnxStackedPolicies(spec, tensors[-1:], head).forward(x)
        assert float((single[0] - want[-1]).abs().max()) <= TOLERANCE
        if batch > 1:  # the observations differ, so do the logits: the rows are not one row
            assert not torch.equal(got[:, 0], got[:, 1])


def _request(env: dict[str, Any], goal: str, others: int, seed: int) -> ActRequest:
    rng = np.random.default_rng(seed)

    def view(name: str) -> np.ndarray:
        return rng.uniform(0, 1, env["observation_shapes"][name]).astype(np.float32).reshape(-1)

    steps = env["observation_shapes"]["goal_inference"][0]
    agents = [OtherAgent(f"o{i}", view("interaction"),
                         history=[view("task") for _ in range(steps)] if i % 2 == 0 else None,
                         goal=None if i % 2 == 0 else env["goals"][i % len(env["goals"])])
              for i in range(others)]
    return ActRequest(env=env["name"], goal=goal, observation=view("task"), others=agents,
                      sample=False, explain=True)


def _max_diff(a: ActResponse, b: ActResponse) -> float:
    diffs = [np.abs(np.subtract(a.probs, b.probs)).max(), abs(a.task_weight - b.task_weight),
             np.abs(np.subtract(a.task_probs or [], b.task_probs or [])).max()]
    for oa, ob in zip(a.others, b.others, strict=True):
        assert oa.goal_probs.keys() == ob.goal_probs.keys() and oa.weights.keys() == ob.weights.keys()
        diffs += [max(abs(oa.goal_probs[g] - ob.goal_probs[g]) for g in oa.goal_probs),
                  max((abs(oa.weights[g] - ob.weights[g]) for g in oa.weights), default=0.0)]
        assert a.interaction_probs is not None and b.interaction_probs is not None
        for g, row in a.interaction_probs[oa.id].items():
            diffs.append(np.abs(np.subtract(row, b.interaction_probs[oa.id][g])).max())
    return float(max(diffs))


@pytest.mark.parametrize("others", [1, 4])
@pytest.mark.parametrize("env_name", [e["name"] for e in MANIFEST["environments"]])
def test_both_backends_give_the_same_distributions(zoo_store: PolicyStore, env_name: str,
                                                  others: int) -> None:
    env = next(e for e in MANIFEST["environments"] if e["name"] == env_name)
    engines = {b: Engine(zoo_store, ServiceSettings(backend=b)) for b in ("torch", "onnxruntime")}
    assert {b: e.backend for b, e in engines.items()} == {"torch": "torch", "onnxruntime": "onnxruntime"}
    tasks = {v["goal"] for v in MANIFEST["versions"] if v["env"] == env_name and v["kind"] == "task"}
    goals = sorted(tasks)[:3]
    requests = [_request(env, g, others, seed) for seed, g in enumerate(goals)]
    answers = {b: [e.act(r) for r in requests] for b, e in engines.items()}
    batched = {b: e.act_batch(requests) for b, e in engines.items()}  # B > 1 when steps share nets
    for i in range(len(requests)):
        torch_answer = answers["torch"][i]
        assert len(torch_answer.others) == others
        assert torch_answer.interaction_probs is not None
        assert all(len(goals) >= 1 for goals in torch_answer.interaction_probs.values())
        assert _max_diff(torch_answer, answers["onnxruntime"][i]) <= TOLERANCE
        assert _max_diff(batched["torch"][i], batched["onnxruntime"][i]) <= TOLERANCE
        assert _max_diff(torch_answer, batched["onnxruntime"][i]) <= TOLERANCE
    # The stacks behind the answers are the backend's own.
    inter = {b: e._interaction_set(e.environment(env_name), "production", {}).stack
             for b, e in engines.items()}
    assert isinstance(inter["torch"], StackedPolicies)
    assert isinstance(inter["onnxruntime"], OnnxStackedPolicies)
    assert inter["onnxruntime"].count == inter["torch"].count
    for e in engines.values():
        e.stop()


@pytest.fixture
def no_onnxruntime(monkeypatch: pytest.MonkeyPatch) -> None:
    """onnxruntime as if not installed: importing it raises ImportError."""
    monkeypatch.setitem(sys.modules, "onnxruntime", None)


def test_the_backend_setting_resolves() -> None:
    assert resolve_backend("torch") == "torch"
    assert resolve_backend("onnxruntime") == "onnxruntime"
    assert resolve_backend("auto") == "onnxruntime"  # installed here (the 'compiled' extra)
    with pytest.raises(ValueError, match="unknown backend 'tvm'"):
        resolve_backend("tvm")
    with pytest.raises(ValidationError, match="backend"):
        ServiceSettings(backend="tvm")


def test_the_backend_comes_from_coexist_backend(monkeypatch: pytest.MonkeyPatch,
                                               toy_store: PolicyStore) -> None:
    monkeypatch.setenv("COEXIST_BACKEND", "torch")
    assert ServiceSettings().backend == "torch"
    assert Engine(toy_store).backend == "torch"
    monkeypatch.setenv("COEXIST_BACKEND", "onnxruntime")
    assert Engine(toy_store).backend == "onnxruntime"
    monkeypatch.delenv("COEXIST_BACKEND")
    assert ServiceSettings().backend == "auto"


@pytest.mark.usefixtures("no_onnxruntime")
def test_auto_falls_back_to_torch_without_onnxruntime(toy_store: PolicyStore) -> None:
    assert resolve_backend("auto") == "torch"
    with pytest.raises(BackendUnavailableError, match=r"'compiled' extra.*--backend torch"):
        resolve_backend("onnxruntime")
    engine = Engine(toy_store, ServiceSettings(backend="auto"))
    assert engine.backend == "torch"
    answer = engine.act(ActRequest(env="toy", goal="red", observation=[0.5] * 18, sample=False))
    assert len(answer.probs) == 5 and abs(sum(answer.probs) - 1) < 1e-9
    assert isinstance(engine._single("toy/task/red@1", "policy"), StackedPolicies)
    with pytest.raises(BackendUnavailableError):
        Engine(toy_store, ServiceSettings(backend="onnxruntime"))


def test_the_session_takes_the_torch_threads_setting(toy_store: PolicyStore) -> None:
    engine = Engine(toy_store, ServiceSettings(backend="onnxruntime", torch_threads=2))
    stack = engine._single("toy/task/red@1", "policy")
    assert isinstance(stack, OnnxStackedPolicies)
    options = stack._session.get_session_options()
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (2, 1)
    torch.set_num_threads(1)  # as the other tests run


def test_serve_refuses_a_bad_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    runner = CliRunner()
    result = runner.invoke(cli_app, ["serve", "--backend", "tensorrt"])
    assert result.exit_code == 2
    assert "--backend" in result.output and "tensorrt" in result.output
    monkeypatch.setenv("COEXIST_BACKEND", "tensorrt")
    result = runner.invoke(cli_app, ["serve"])
    assert result.exit_code == 2 and "bad configuration" in result.output


@pytest.mark.usefixtures("no_onnxruntime")
def test_serve_says_onnxruntime_is_not_installed() -> None:
    result = CliRunner().invoke(cli_app, ["serve", "--backend", "onnxruntime"])
    assert result.exit_code == 2
    assert "needs the 'compiled' extra" in result.output


@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_readyz_and_metrics_name_the_backend(toy_store: PolicyStore, backend: str) -> None:
    engine = Engine(toy_store, ServiceSettings(backend=backend))
    with TestClient(create_app(engine)) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 200
        assert ready.json() == {"status": "ready", "backend": backend}
        lines = client.get("/metrics").text.splitlines()
    assert f'coexist_backend_info{{backend="{backend}"}} 1.0' in lines
    assert sum(line.startswith("coexist_backend_info{") for line in lines) == 1
