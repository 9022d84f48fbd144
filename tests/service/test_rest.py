"""The REST adapter: the engine's answers over HTTP, and problem+json for every bad input."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.engine import Engine
from service.rest import create_app
from service.schema import ActRequest, OtherAgent

OBS = 18


def _obs(seed: int, n: int = OBS) -> list[float]:
    return np.random.default_rng(seed).uniform(0, 1, n).round(4).tolist()


def _body(**changes: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "env": "toy", "goal": "red", "observation": _obs(0), "sample": False,
        "others": [{"id": "a", "observation": _obs(1), "goal_probs": {"red": 0.2, "blue": 0.8}},
                   {"id": "b", "observation": _obs(2), "history": [_obs(3), _obs(4), _obs(5)]}],
    }
    body.update(changes)
    return body


@pytest.fixture
def client(engine: Engine) -> Iterator[TestClient]:
    with TestClient(create_app(engine)) as c:
        yield c


def test_act_over_http_equals_the_engine(client: TestClient, engine: Engine) -> None:
    r = client.post("/v1/act", json=_body(explain=True))
    assert r.status_code == 200, r.text
    got = r.json()
    b = _body()
    want = engine.act(ActRequest(
        env="toy", goal="red", observation=b["observation"], sample=False, explain=True,
        others=[OtherAgent("a", b["others"][0]["observation"], goal_probs={"red": 0.2, "blue": 0.8}),
                OtherAgent("b", b["others"][1]["observation"], history=b["others"][1]["history"])]))
    np.testing.assert_allclose(got["probs"], want.probs, atol=1e-7)
    assert got["action"] == want.action
    assert got["versions"] == want.versions
    assert got["others"][0]["weights"] == pytest.approx(want.others[0].weights)
    assert set(got["interaction_probs"]) == {"a", "b"}


def test_batch_answers_in_order_and_names_a_bad_index(client: TestClient) -> None:
    one = client.post("/v1/act", json=_body(goal="blue")).json()
    r = client.post("/v1/act/batch", json={"requests": [_body(), _body(goal="blue")]})
    assert r.status_code == 200
    responses = r.json()["responses"]
    assert [x["versions"]["task"] for x in responses] == ["toy/task/red@1", "toy/task/blue@1"]
    assert responses[1]["probs"] == pytest.approx(one["probs"])
    bad = client.post("/v1/act/batch", json={"requests": [_body(), _body(goal="mauve")]})
    assert bad.status_code == 422
    assert bad.headers["content-type"] == "application/problem+json"
    assert bad.json()["field"] == "requests[1].goal"
    too_many = client.post("/v1/act/batch", json={"requests": [_body()] * 257})
    assert too_many.status_code == 422 and too_many.json()["field"] == "requests"


@pytest.mark.parametrize(
    ("body", "status", "field", "detail"),
    [
        (_body(env="nowhere"), 404, "env", "unknown environment 'nowhere'"),
        (_body(goal="purple"), 422, "goal", "unknown goal 'purple'"),
        (_body(observation=[0.0] * 5), 422, "observation", "expected 18 values"),
        (_body(observation=["a"] * 18), 422, "observation[0]", "valid number"),
        (_body(mode="greedy"), 422, "mode", "unknown mode"),
        (_body(alias="canary"), 404, "goal", "under alias 'canary'"),
        (_body(versions={"task": 42}), 404, "versions", "toy/task/red@42"),
        (_body(others=[{"id": "a", "observation": _obs(1), "goal": "red"}] * 2), 422,
         "others[1].id", "duplicate id"),
        (_body(others=[{"id": f"x{i}", "observation": _obs(1), "goal": "red"} for i in range(17)]),
         422, "others", "at most 16"),
        (_body(others=[{"id": "a", "observation": _obs(1)}]), 422, "others[0]", "exactly one"),
        (_body(others=[{"id": "a", "observation": _obs(1), "history": [_obs(1)]}]), 422,
         "others[0].history", "last 3"),
        (_body(others=[{"id": "a", "observation": _obs(1), "goal_probs": {"red": 0.7}}]), 422,
         "others[0].goal_probs", "sum to 0.7"),
        (_body(others=[{"id": "a", "observation": _obs(1),
                        "goal_probs": {"red": -1.0, "blue": 2.0}}]), 422, "others[0].goal_probs", "≥ 0"),
        (_body(unexpected=1), 422, "unexpected", "Extra inputs"),
        ({"goal": "red", "observation": _obs(0)}, 422, "env", "Field required"),
    ],
)
def test_bad_input_is_a_problem_naming_the_field(
    client: TestClient, body: dict[str, Any], status: int, field: str, detail: str
) -> None:
    r = client.post("/v1/act", json=body)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == status and problem["field"] == field
    assert detail in problem["detail"]
    assert set(problem) == {"type", "title", "status", "detail", "field"}


def test_nan_infinity_malformed_json_and_oversized_bodies(client: TestClient) -> None:
    text = json.dumps(_body(others=[])).replace("0.", "NaN, 0.", 1)
    nan_body = json.dumps({**_body(others=[]), "observation": [0.0] * 17}).replace("]", ", NaN]", 1)
    r = client.post("/v1/act", content=nan_body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"].startswith("observation")
    inf_body = json.dumps({**_body(others=[]), "observation": [1e400] + [0.0] * 17})
    r = client.post("/v1/act", content=inf_body, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"].startswith("observation")
    r = client.post("/v1/act", content=text[:-7], headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["title"] == "Malformed JSON"
    big = b'{"env": "toy", "observation": [' + b"0.0," * 1_200_000 + b"0.0]}"
    r = client.post("/v1/act", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"

    def chunks() -> Iterator[bytes]:
        yield b'{"env": "toy", "observation": ['
        for _ in range(1200):
            yield b"0.0," * 1000
        yield b"0.0]}"

    r = client.post("/v1/act", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert client.post("/v1/act", json=_body()).status_code == 200  # still serving


def test_health_readiness_metrics_and_docs(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").status_code == 200
    client.post("/v1/act", json=_body())
    client.post("/v1/act", json=_body(goal="purple"))
    text = client.get("/metrics").text
    assert 'coexist_requests_total{route="/v1/act",status="200"} 1.0' in text
    assert 'coexist_requests_total{route="/v1/act",status="422"} 1.0' in text
    assert "coexist_request_seconds_bucket" in text
    assert "coexist_loaded_bytes" in text
    spec = client.get("/openapi.json").json()
    schema = spec["paths"]["/v1/act"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert schema == {"$ref": "#/components/schemas/ActRequestIn"}
    assert "OtherAgentIn" in spec["components"]["schemas"]
    assert client.get("/docs").status_code == 200
    missing = client.get("/v1/nothing")
    assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"
    assert client.get("/v1/act").status_code == 405


@pytest.mark.parametrize(("change", "field"), [
    ({"env": "x\u0000"}, "env"),
    ({"env": "toy\u0007"}, "env"),
    ({"versions": {"task": 1099511627776}}, "versions.task"),
    ({"versions": {"task": 18446744073709551616}}, "versions.task"),
    ({"versions": {"interaction": {"red": 2**31}}}, "versions.interaction.red"),
    ({"alias": "prod\u0000"}, "alias"),
])
def test_values_no_database_holds_are_422_on_every_backend_and_readiness_holds(
    database_url: str, tmp_path: Any, change: dict[str, Any], field: str
) -> None:
    from policy_store.store import PolicyStore
    from service.config import ServiceSettings
    from tests.service.helpers import populate

    store = PolicyStore.open(database_url, str(tmp_path / "art"), check_schema=False)
    store.upgrade()
    populate(store)
    engine = Engine(store, ServiceSettings(reload_interval_s=0.05))
    try:
        with TestClient(create_app(engine)) as c:
            for _ in range(3):
                r = c.post("/v1/act", json=_body(**change))
                assert r.status_code == 422, r.text
                assert r.json()["field"] == field
                assert c.get("/readyz").status_code == 200  # bad input is not an outage
            assert c.post("/v1/act", json=_body()).status_code == 200
    finally:
        engine.stop()
        store.close()


def test_an_outage_or_a_bad_artifact_tells_the_client_an_incident_not_the_internals(
    toy_store: Any, tmp_path: Any, caplog: pytest.LogCaptureFixture
) -> None:
    pytest.importorskip("psycopg")
    from pathlib import Path

    from policy_store.store import PolicyStore
    from service.config import ServiceSettings

    # a PostgreSQL store nothing listens for: the driver's message names the host and the port
    down = PolicyStore.open("postgresql+psycopg://postgres@127.0.0.1:9/coexist", str(tmp_path / "a"),
                            check_schema=False)
    engine = Engine(down, ServiceSettings(reload_interval_s=60))
    try:
        with TestClient(create_app(engine)) as c, caplog.at_level("ERROR", logger="coexist.service"):
            bodies = [c.post("/v1/act", json=_body()) for _ in range(3)]
    finally:
        engine.stop()
        down.close()
    for r in bodies:
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        assert "127.0.0.1" not in r.text and ":9" not in r.text
        assert "the policy store is unavailable" in r.json()["detail"]
    incident = bodies[0].json()["detail"].rsplit(" ", 1)[1]
    logged = [rec.getMessage() for rec in caplog.records]
    assert len(logged) == 1 and incident in logged[0] and "127.0.0.1" in logged[0]  # rate-limited

    # a lost blob: the client is not told where the artifacts live
    ref = toy_store.get_version("toy/task/blue@1")
    root = Path(toy_store.artifacts.describe())
    (root / "sha256" / ref.digest[:2] / ref.digest).unlink()
    engine = Engine(toy_store, ServiceSettings(reload_interval_s=60))
    try:
        with TestClient(create_app(engine)) as c, caplog.at_level("ERROR", logger="coexist.service"):
            r = c.post("/v1/act", json=_body(goal="blue", others=[]))
    finally:
        engine.stop()
    assert r.status_code == 503 and str(root) not in r.text and ref.digest not in r.text
    assert "a policy artifact failed verification" in r.json()["detail"]
    assert any(str(root) in rec.getMessage() for rec in caplog.records)


@pytest.mark.parametrize(("change", "field"), [
    ({"observation": ["0.5"] * OBS}, "observation[0]"),
    ({"observation": [True] * OBS}, "observation[0]"),
    ({"seed": "7"}, "seed"),
    ({"seed": True}, "seed"),
    ({"seed": -1, "sample": False}, "seed"),  # checked when greedy too
    ({"sample": 1}, "sample"),
    ({"others": [{"id": "a", "observation": _obs(1), "goal": 3}]}, "others[0].goal"),
])
def test_types_are_strict_as_documented(client: TestClient, change: dict[str, Any], field: str) -> None:
    r = client.post("/v1/act", json=_body(**change))
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field
    batch = client.post("/v1/act/batch", json={"requests": [_body(), _body(**change)]})
    assert batch.status_code == 422 and batch.json()["field"] == f"requests[1].{field}"


def test_a_body_not_declared_json_is_415(client: TestClient) -> None:
    raw = json.dumps(_body()).encode()
    form = "application/x-www-form-urlencoded"
    for headers in ({"content-type": "text/plain"}, {}, {"content-type": form}):
        for route in ("/v1/act", "/v1/act/batch"):
            r = client.post(route, content=raw, headers=headers)
            assert r.status_code == 415, (route, headers, r.text)
            assert r.headers["content-type"] == "application/problem+json"
            assert r.json()["field"] == "content-type"
    ok = client.post("/v1/act", content=raw, headers={"content-type": "application/json; charset=utf-8"})
    assert ok.status_code == 200


def test_every_route_has_the_body_limit(client: TestClient, engine: Engine) -> None:
    _, secret = engine.store.create_token("limits-writer", ["write"], actor="op")
    auth = {"authorization": f"Bearer {secret}", "content-type": "application/json"}
    route = "/v1/policies/toy/task/red/aliases/limits"
    pad = b"x" * (5 * 1024 * 1024)  # over the 4 MiB default
    r = client.put(route, content=b'{"version": 1, "pad": "' + pad + b'"}', headers=auth)
    assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it arrives
        yield b'{"version": 1, "pad": "'
        for _ in range(500):
            yield b"x" * 10_000
        yield b'"}'

    r = client.put(route, content=chunks(), headers=auth)
    assert r.status_code == 413, r.text
    assert [a for a in engine.store.list_aliases() if a.name == "limits"] == []  # nothing written
    assert client.put(route, json={"version": 1}, headers=auth).status_code == 200
    assert client.get("/healthz").status_code == 200


def test_while_draining_answers_close_their_connection(client: TestClient) -> None:
    assert client.post("/v1/act", json=_body()).headers.get("connection") != "close"
    client.app.state.draining = True  # type: ignore[attr-defined]
    r = client.post("/v1/act", json=_body())
    assert r.status_code == 200 and r.headers["connection"] == "close"
