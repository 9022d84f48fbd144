"""The registry API: every route against no token, a bad one, one without the scope, and the right one;
uploads, downloads, compare-and-set, deprecation and the audit trail."""

from __future__ import annotations

import hashlib
import json
import pickle
import re
import threading
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from policy_store.store import PolicyStore
from service.engine import Engine
from service.rest import create_app, registry_models
from tests.policy_store.helpers import TOY_ENV, toy_spec, toy_weights

ACT = {"env": "toy", "goal": "red", "observation": [0.1] * 18, "sample": False}


@pytest.fixture
def api(engine: Engine, toy_store: PolicyStore) -> Iterator[tuple[TestClient, dict[str, str]]]:
    tokens = {scope: toy_store.create_token(f"t-{scope}", [scope], actor="admin")[1]
              for scope in ("infer", "read", "write", "admin")}
    with TestClient(create_app(engine, require_infer_token=True)) as client:
        yield client, tokens


def _h(secret: str) -> dict[str, str]:
    return {"authorization": f"Bearer {secret}"}


def _upload_parts(kind: str = "task", seed: int = 5, **fields: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    files = {"weights": ("w.safetensors", fields.pop("weights", toy_weights(kind, seed))),
             "spec": ("spec.json", json.dumps(fields.pop("spec", toy_spec(kind))))}
    data = {"env": "toy", "kind": kind, "goal": "red", **fields}
    return data, files


ROUTES = [
    # (method, path, json body or None, the least scope that may call it, status on success)
    ("POST", "/v1/act", ACT, "infer", 200),
    ("POST", "/v1/act/batch", {"requests": [ACT]}, "infer", 200),
    ("GET", "/v1/environments", None, "read", 200),
    ("GET", "/v1/environments/toy", None, "read", 200),
    ("POST", "/v1/environments", dict(TOY_ENV, name="toy2"), "admin", 201),
    ("GET", "/v1/policies", None, "read", 200),
    ("GET", "/v1/versions?env=toy&limit=2", None, "read", 200),
    ("GET", "/v1/versions/toy/task/red@1", None, "read", 200),
    ("GET", "/v1/versions/toy/task/red@1/artifact", None, "read", 200),
    ("POST", "/v1/versions/toy/task/red@2/deprecate", {"reason": "test"}, "write", 200),
    ("GET", "/v1/policies/toy/task/red/aliases", None, "read", 200),
    ("GET", "/v1/policies/toy/task/red/aliases/production/history", None, "read", 200),
    ("PUT", "/v1/policies/toy/task/blue/aliases/staging", {"version": 1}, "write", 200),
    ("DELETE", "/v1/policies/toy/task/green/aliases/production", None, "write", 204),
    ("GET", "/v1/audit?limit=5", None, "read", 200),
    ("GET", "/v1/tokens", None, "admin", 200),
    ("POST", "/v1/tokens", {"name": "new-one", "scopes": ["read"]}, "admin", 201),
    ("DELETE", "/v1/tokens/t-infer", None, "admin", 204),
]
WEAKER = {"infer": "read", "read": "infer", "write": "read", "admin": "write"}


@pytest.mark.parametrize(("method", "path", "body", "scope", "ok"), ROUTES,
                         ids=[f"{m} {p}" for m, p, *_ in ROUTES])
def test_each_route_and_scope(api: tuple[TestClient, dict[str, str]], method: str, path: str,
                              body: Any, scope: str, ok: int) -> None:
    client, tokens = api

    def call(headers: dict[str, str]) -> Any:
        return client.request(method, path, json=body, headers=headers)

    for headers in ({}, _h("cx_not-a-token"), {"authorization": "Basic abc"}):
        r = call(headers)
        assert r.status_code == 401, r.text
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["detail"] == "a valid bearer token is required"  # no hint which part failed
        assert r.headers["www-authenticate"].startswith("Bearer")
    r = call(_h(tokens[WEAKER[scope]]))
    assert r.status_code == 403 and f"lacks the {scope!r} scope" in r.json()["detail"]
    r = call(_h(tokens[scope]))
    assert r.status_code == ok, r.text
    # The answer has exactly the shape the route's response model declares in the OpenAPI (its
    # models forbid unknown keys); every registry route that answers JSON declares one.
    model = _response_model(client, method, path, ok)
    if path.startswith("/v1/act") or ok == 204 or path.endswith("/artifact"):
        assert model is None
    else:
        assert model is not None, f"{method} {path} declares no response model"
        model.model_validate(r.json())


def _response_model(client: TestClient, method: str, path: str, status: int) -> Any:
    """The registry response model the OpenAPI names for ``method path``'s ``status`` answer."""
    concrete = path.split("?")[0]
    paths = client.get("/openapi.json").json()["paths"]
    templates = [t for t in paths if method.lower() in paths[t]
                 and re.fullmatch(re.sub(r"\\{[^}]+\\}", ".+", re.escape(t)), concrete)]
    assert templates, f"no route for {method} {path}"
    template = max(templates, key=lambda t: len(re.sub(r"{[^}]+}", "", t)))  # the most literal
    answer = paths[template][method.lower()]["responses"].get(str(status), {})
    ref = answer.get("content", {}).get("application/json", {}).get("schema", {}).get("$ref")
    return getattr(registry_models, ref.rsplit("/", 1)[1], None) if ref else None


def test_the_registry_openapi_is_typed(api: tuple[TestClient, dict[str, str]]) -> None:
    client, _ = api
    paths = client.get("/openapi.json").json()["paths"]
    version = paths["/v1/versions/{ref}"]["get"]["responses"]["200"]["content"]["application/json"]
    assert version["schema"] == {"$ref": "#/components/schemas/VersionOut"}
    listing = paths["/v1/versions"]["get"]["responses"]["200"]["content"]["application/json"]
    assert listing["schema"] == {"$ref": "#/components/schemas/VersionsPageOut"}


def test_upload_inspect_download_and_idempotency(api: tuple[TestClient, dict[str, str]],
                                                  toy_store: PolicyStore) -> None:
    client, tokens = api
    weights = toy_weights("task", 77)
    data, files = _upload_parts(weights=weights, metadata=json.dumps({"seed": 77}),
                                expected_sha256=hashlib.sha256(weights).hexdigest(), alias="canary")
    r = client.post("/v1/versions", data=data, files=files, headers=_h(tokens["write"]))
    assert r.status_code == 201, r.text
    v = r.json()
    assert v["ref"] == "toy/task/red@3" and v["digest"] == hashlib.sha256(weights).hexdigest()
    assert v["registered_by"] == "token:t-write" and v["metadata"] == {"seed": 77}
    assert v["aliases"] == ["canary"]
    shown = client.get("/v1/versions/toy/task/red@3", headers=_h(tokens["read"])).json()
    assert shown["size_bytes"] == len(weights)
    down = client.get("/v1/versions/toy/task/red@3/artifact", headers=_h(tokens["read"]))
    assert down.content == weights and down.headers["x-coexist-sha256"] == v["digest"]
    again = client.post("/v1/versions", data={**data, "idempotent": "true"}, files=files,
                        headers=_h(tokens["write"]))
    assert again.json()["number"] == 3  # the same digest returns the existing version
    assert len(toy_store.list_versions(env="toy", kind="task", goal="red").items) == 3


@pytest.mark.parametrize(
    ("changes", "status", "field", "detail"),
    [
        ({"env": "nowhere"}, 404, None, "unknown environment 'nowhere'"),
        ({"goal": "mauve"}, 422, "goal", "unknown goal 'mauve'"),
        ({"spec": {**toy_spec(), "input_shape": [2, 4, 4]}}, 422, "spec.input_shape", "does not match"),
        ({"weights": toy_weights("task", 1)[:-9]}, 422, "weights", "truncated"),
        ({"weights": pickle.dumps({"a": 1})}, 422, "weights", "pickle"),
        ({"weights": toy_weights("goal_inference", 1)}, 422, "weights", "do not match the spec"),
        ({"expected_sha256": "0" * 64}, 422, "expected_sha256", "differs"),
        ({"metadata": "{not json"}, 422, "metadata", "not valid JSON"),
        ({"surprise": "x"}, 422, "surprise", "unknown upload field"),
    ],
)
def test_bad_uploads_write_nothing(api: tuple[TestClient, dict[str, str]], toy_store: PolicyStore,
                                   changes: dict[str, Any], status: int, field: str | None,
                                   detail: str) -> None:
    client, tokens = api
    before = (len(toy_store.list_versions(limit=1000).items), sorted(toy_store.artifacts.digests()))
    data, files = _upload_parts(**changes)
    r = client.post("/v1/versions", data=data, files=files, headers=_h(tokens["write"]))
    assert r.status_code == status, r.text
    assert detail in r.json()["detail"]
    if field is not None:
        assert r.json()["field"] == field
    assert (len(toy_store.list_versions(limit=1000).items), sorted(toy_store.artifacts.digests())) == before


def test_compare_and_set_and_two_operators_promoting_at_once(
    api: tuple[TestClient, dict[str, str]], toy_store: PolicyStore
) -> None:
    client, tokens = api
    path = "/v1/policies/toy/task/red/aliases/production"
    assert client.put(path, json={"version": 2, "expected_version": 1},
                      headers=_h(tokens["write"])).status_code == 200
    stale = client.put(path, json={"version": 1, "expected_version": 1}, headers=_h(tokens["write"]))
    assert stale.status_code == 409 and "points at version 2" in stale.json()["detail"]
    op2 = toy_store.create_token("op2", ["write"], actor="admin")[1]
    results: list[int] = []
    barrier = threading.Barrier(2)

    def promote(secret: str, target: int) -> None:
        barrier.wait()
        results.append(client.put(path, json={"version": target, "expected_version": 2},
                                  headers=_h(secret)).status_code)

    threads = [threading.Thread(target=promote, args=(s, 1)) for s in (tokens["write"], op2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == [200, 409]
    history = client.get(f"{path}/history", headers=_h(tokens["read"])).json()["items"]
    actions = [(e["action"], e["actor"]) for e in history]
    assert actions[:2] == [("alias.set", "tester"), ("alias.set", "token:t-write")]
    assert sorted(a for a, _ in actions[2:]) == ["alias.set", "alias.set_rejected", "alias.set_rejected"]
    assert {actor for _, actor in actions[2:]} >= {"token:t-write", "token:op2"}


def test_a_deprecated_version_is_never_served_through_its_alias(
    api: tuple[TestClient, dict[str, str]]
) -> None:
    client, tokens = api
    r = client.post("/v1/versions/toy/task/red@1/deprecate", json={"reason": "bad"},
                    headers=_h(tokens["write"]))
    assert r.status_code == 200 and r.json()["deprecated"]
    app_engine: Engine = client.app.state.engine  # type: ignore[attr-defined]
    app_engine.poll_once()
    act = client.post("/v1/act", json=ACT, headers=_h(tokens["infer"]))
    assert act.status_code == 409 and "deprecated" in act.json()["detail"]
    pinned = client.post("/v1/act", json={**ACT, "versions": {"task": 1}}, headers=_h(tokens["infer"]))
    assert pinned.status_code == 200  # an exact pin still loads it
    assert client.put("/v1/policies/toy/task/red/aliases/production", json={"version": 1},
                      headers=_h(tokens["write"])).status_code == 409


def test_revocation_takes_effect_at_once_on_registry_routes(api: tuple[TestClient, dict[str, str]]) -> None:
    client, tokens = api
    assert client.get("/v1/environments", headers=_h(tokens["read"])).status_code == 200
    assert client.delete("/v1/tokens/t-read", headers=_h(tokens["admin"])).status_code == 204
    assert client.get("/v1/environments", headers=_h(tokens["read"])).status_code == 401
    created = client.post("/v1/tokens", json={"name": "fresh", "scopes": ["read"]},
                          headers=_h(tokens["admin"])).json()
    assert created["token"].startswith("cx_")
    assert client.get("/v1/environments", headers=_h(created["token"])).status_code == 200
    listed = client.get("/v1/tokens", headers=_h(tokens["admin"])).json()["items"]
    assert all("token" not in t and "token_hash" not in t for t in listed)


def test_infer_is_open_on_loopback_by_default(engine: Engine) -> None:
    with TestClient(create_app(engine)) as client:
        assert client.post("/v1/act", json=ACT).status_code == 200
        assert client.get("/v1/environments").status_code == 401  # reads still need a token
