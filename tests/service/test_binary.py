"""Binary tensors on REST (service/rest/binary.py, service.client.encode_act): the same requests,
the same answers and the same errors as JSON, and a 422 naming the tensor for a bad framing."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest
import uvicorn
from fastapi.testclient import TestClient

from policy_store.store import PolicyStore
from policy_store.zoo import import_zoo
from service.client import NotEncodable, RestClient, encode_act, encode_batch, request_to_json
from service.config import ServiceSettings
from service.engine import Engine
from service.errors import NotFoundError, ServiceCallError
from service.process import free_port
from service.rest import create_app
from service.rest.binary import parse_act, parse_batch
from service.schema import ActRequest, OtherAgent
from tests.service.helpers import BAD_REQUESTS, assert_same_request, toy_obs, toy_request

LENGTH = "Inference-Header-Content-Length"
ZOO = Path(__file__).resolve().parents[2] / "zoo"


@pytest.fixture
def client(engine: Engine) -> Iterator[TestClient]:
    with TestClient(create_app(engine)) as c:
        yield c


def _split(body: bytes, headers: dict[str, str]) -> tuple[dict[str, Any], list[bytes]]:
    """An encoded body back into its header and its tensors' bytes (to break them on purpose)."""
    n = int(headers[LENGTH])
    header, blobs, at = orjson.loads(body[:n]), [], n
    for spec in header["inputs"]:
        size = spec["parameters"]["binary_data_size"]
        blobs.append(body[at:at + size])
        at += size
    assert at == len(body)
    return header, blobs


def _join(header: dict[str, Any], blobs: list[bytes], length: int | None = None
          ) -> tuple[bytes, dict[str, str]]:
    """A body written by hand, as the docs describe it."""
    text = orjson.dumps(header)
    return text + b"".join(blobs), {"content-type": "application/octet-stream",
                                    LENGTH: str(len(text) if length is None else length)}


def _tensor(name: str, values: Any, datatype: str = "FP32") -> tuple[dict[str, Any], bytes]:
    dtype = {"FP32": "<f4", "FP64": "<f8", "FP16": "<f2", "UINT8": "u1"}[datatype]
    arr = np.asarray(values, dtype=dtype)
    return ({"name": name, "datatype": datatype, "shape": list(arr.shape),
             "parameters": {"binary_data_size": arr.nbytes}}, arr.tobytes())


def test_the_parser_reads_what_the_encoder_wrote_over_the_body_itself() -> None:
    req = toy_request(seed=3, alias="staging", mode="equal", explain=True,
                      versions={"task": 2, "interaction": {"red": 1}, "goal_inference": 1})
    body, headers = encode_act(req)
    buf = bytearray(body)
    got = parse_act(buf, headers[LENGTH])
    assert_same_request(got, req)
    assert int(headers[LENGTH]) % 8 == 0  # the header is padded: FP32 tensors start aligned
    flat = np.frombuffer(buf, np.uint8)
    for arr in (got.observation, got.others[0].observation, got.others[1].history):
        assert np.shares_memory(arr, flat) and arr.flags.aligned and arr.flags.writeable  # no copy
    assert got.others[1].history.shape == (3, 18)
    batch, batch_headers = encode_batch([req, toy_request(goal="blue", others=[])])
    parsed = parse_batch(bytearray(batch), batch_headers[LENGTH])
    assert len(parsed) == 2 and parsed[1].goal == "blue" and parsed[1].others == []
    assert_same_request(parsed[0], req)
    empty_body, empty_headers = encode_batch([])
    assert parse_batch(empty_body, empty_headers[LENGTH]) == []
    by_hand, hand_headers = _join({"inputs": []}, [])
    assert parse_batch(by_hand, hand_headers[LENGTH]) == []


def test_one_hot_grids_travel_as_uint8_and_answer_as_fp32_fp64_and_fp16_do(client: TestClient) -> None:
    rng = np.random.default_rng(4)
    grid = [rng.integers(0, 2, 18).astype(np.float32) for _ in range(5)]
    req = ActRequest("toy", "red", grid[0], [OtherAgent("a", grid[1], history=grid[2:5])], seed=9)
    small, small_headers = encode_act(req)
    wide, wide_headers = encode_act(req, compact=False)
    small_blobs, wide_blobs = _split(small, small_headers)[1], _split(wide, wide_headers)[1]
    assert {s["datatype"] for s in _split(small, small_headers)[0]["inputs"]} == {"UINT8"}
    assert {s["datatype"] for s in _split(wide, wide_headers)[0]["inputs"]} == {"FP32"}
    assert 4 * sum(map(len, small_blobs)) == sum(map(len, wide_blobs)) == 4 * 18 * 5
    answers = [client.post("/v1/act", content=body, headers=h).json()
               for body, h in ((small, small_headers), (wide, wide_headers))]
    for datatype in ("FP64", "FP16"):  # written by hand: the encoder sends FP32 and UINT8 only
        specs, blobs = zip(*[_tensor("observation", grid[0], datatype),
                             _tensor("others[0].observation", grid[1], datatype),
                             _tensor("others[0].history", np.stack(grid[2:5]), datatype)], strict=True)
        params = {"env": "toy", "goal": "red", "seed": 9, "others[0].id": "a"}
        body, h = _join({"parameters": params, "inputs": list(specs)}, list(blobs))
        answers.append(client.post("/v1/act", content=body, headers=h).json())
    assert "probs" in answers[0]
    assert all(a == answers[0] for a in answers[1:])  # probabilities, action, weights: identical
    assert answers[0] == client.post("/v1/act", json=request_to_json(req)).json()


@pytest.fixture(scope="module")
def zoo_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, PolicyStore]]:
    """The zoo's trained policies of every environment, served."""
    root = tmp_path_factory.mktemp("zoo")
    store = PolicyStore.open(f"sqlite:///{root / 'zoo.sqlite'}", str(root / "art"), check_schema=False)
    store.upgrade()
    import_zoo(store, ZOO, actor="tester")
    engine = Engine(store, ServiceSettings(reload_interval_s=60))
    try:
        with TestClient(create_app(engine)) as c:
            yield c, store
    finally:
        engine.stop()
        store.close()


def _zoo_request(store: PolicyStore, env: str, seed: int, one_hot: bool) -> ActRequest:
    spec = store.get_environment(env)
    shapes, goals = spec.observation_shapes, list(spec.goals)
    rng = np.random.default_rng(seed)

    def view(*shape: int) -> np.ndarray:
        if one_hot:
            return rng.integers(0, 2, shape).astype(np.float32)
        return rng.uniform(-1, 1, shape).astype(np.float32)

    size, steps = int(np.prod(shapes["task"])), shapes["goal_inference"][0]
    inter = int(np.prod(shapes["interaction"]))
    others = [OtherAgent("h", view(inter), history=view(steps, int(np.prod(shapes["goal_inference"][1:])))),
              OtherAgent("k", view(inter), goal=goals[-1]),
              OtherAgent("p", view(inter), goal_probs={g: 1 / min(2, len(goals)) for g in goals[:2]})]
    return ActRequest(env, goals[0], view(size), others, seed=seed, explain=True)


@pytest.mark.parametrize("env", ["cooking", "particle", "foraging"])
def test_binary_and_json_answer_alike_for_every_zoo_environment(
        zoo_client: tuple[TestClient, PolicyStore], env: str) -> None:
    client, store = zoo_client
    for seed, one_hot in ((1, False), (2, True)):
        req = _zoo_request(store, env, seed, one_hot)
        body, headers = encode_act(req)
        kinds = {s["datatype"] for s in _split(body, headers)[0]["inputs"]}
        assert kinds == ({"UINT8"} if one_hot else {"FP32"})
        as_json = client.post("/v1/act", json=request_to_json(req))
        as_binary = client.post("/v1/act", content=body, headers=headers)
        assert as_json.status_code == as_binary.status_code == 200, as_binary.text
        got, want = as_binary.json(), as_json.json()
        assert got["probs"] == want["probs"] and got == want
        assert set(got["interaction_probs"]) == {"h", "k", "p"}
        assert "goal_inference" in got["versions"]  # the history went through the GI model


def test_the_batch_endpoint_in_binary(zoo_client: tuple[TestClient, PolicyStore]) -> None:
    client, store = zoo_client
    reqs = [_zoo_request(store, env, i, i % 2 == 0)
            for i, env in enumerate(["cooking", "particle", "foraging", "cooking"])]
    body, headers = encode_batch(reqs)
    got = client.post("/v1/act/batch", content=body, headers=headers)
    want = client.post("/v1/act/batch", json={"requests": [request_to_json(r) for r in reqs]})
    assert got.status_code == want.status_code == 200, got.text
    assert got.json() == want.json() and len(got.json()["responses"]) == 4
    bad = list(reqs)
    bad[2] = ActRequest("foraging", "nowhere", reqs[2].observation)
    r = client.post("/v1/act/batch", content=encode_batch(bad)[0], headers=encode_batch(bad)[1])
    assert r.status_code == 422 and r.json()["field"] == "requests[2].goal"
    header, blobs = _split(*encode_batch(reqs[:2]))
    for spec in header["inputs"]:  # renumber requests[1] as requests[2]: requests[1] is missing
        spec["name"] = spec["name"].replace("requests[1].", "requests[2].")
    header["parameters"] = {k.replace("requests[1].", "requests[2]."): v
                            for k, v in header["parameters"].items()}
    r = client.post("/v1/act/batch", content=_join(header, blobs)[0], headers=_join(header, blobs)[1])
    assert r.status_code == 422 and r.json()["field"] == "requests[1]"
    single, single_headers = encode_act(reqs[0])
    r = client.post("/v1/act/batch", content=single, headers=single_headers)
    assert r.status_code == 422 and r.json()["field"] == "env"  # a batch's names are requests[i].…
    r = client.post("/v1/act", content=body, headers=headers)
    assert r.status_code == 422 and r.json()["field"] == "requests[0].env"


@pytest.mark.parametrize(("changes", "error", "field", "message"), BAD_REQUESTS)
def test_the_engines_errors_are_the_json_paths(
        client: TestClient, changes: dict[str, object], error: type[Exception], field: str, message: str
) -> None:
    req = toy_request(**changes)
    try:
        body, headers = encode_act(req)
    except NotEncodable:  # strings for numbers, ragged histories, unknown pins: JSON carries them
        assert field in ("observation", "others[0].history[2]", "versions")
        return
    r = client.post("/v1/act", content=body, headers=headers)
    assert r.status_code == (404 if error is NotFoundError else 422), r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["field"] == field and message in r.json()["detail"]
    if "NaN" in message:
        return  # JSON has no NaN to send
    as_json = client.post("/v1/act", json=request_to_json(req)).json()
    assert (as_json["field"], as_json["detail"]) == (r.json()["field"], r.json()["detail"])


Break = Callable[[dict[str, Any], list[bytes]], Any]


def _input(header: dict[str, Any], name: str) -> dict[str, Any]:
    return next(s for s in header["inputs"] if s["name"] == name)


def _drop(header: dict[str, Any], blobs: list[bytes], name: str) -> None:
    k = [s["name"] for s in header["inputs"]].index(name)
    del header["inputs"][k], blobs[k]


def _add(header: dict[str, Any], blobs: list[bytes], name: str, values: Any, datatype: str = "FP32") -> None:
    spec, blob = _tensor(name, values, datatype)
    header["inputs"].append(spec)
    blobs.append(blob)


BAD_FRAMINGS: list[tuple[str, Break, str, str]] = [
    ("byte count", lambda h, b: _input(h, "others[0].observation")["parameters"].update(binary_data_size=76),
     "others[0].observation", "binary_data_size is 76"),
    ("shape and size disagree", lambda h, b: _input(h, "observation").update(shape=[17]),
     "observation", "shape [17] of FP32 is 68 bytes"),
    ("negative shape", lambda h, b: _input(h, "observation").update(shape=[-18]), "observation", "shape"),
    ("unknown datatype", lambda h, b: _input(h, "others[1].history").update(datatype="BF16"),
     "others[1].history", "datatype 'BF16'"),
    ("no binary_data_size", lambda h, b: _input(h, "observation").pop("parameters"),
     "observation", "binary_data_size"),
    ("a tensor parameter of its own", lambda h, b: _input(h, "observation")["parameters"].update(x=1),
     "observation", "must be exactly"),
    ("inline data", lambda h, b: _input(h, "observation").update(data=[0.0] * 18), "observation",
     "data is not read"),
    ("a missing tensor", lambda h, b: _drop(h, b, "others[0].observation"),
     "others[0].observation", "a required tensor is missing"),
    ("the focal observation missing", lambda h, b: _drop(h, b, "observation"),
     "observation", "a required tensor is missing"),
    ("an extra tensor", lambda h, b: _add(h, b, "others[0].colour", toy_obs(9)),
     "others[0].colour", "not a tensor"),
    ("a tensor twice", lambda h, b: _add(h, b, "observation", toy_obs(9)), "observation", "given twice"),
    ("an unnamed tensor", lambda h, b: h["inputs"].insert(0, {"datatype": "FP32"}), "inputs[0]",
     "with a name"),
    ("a gap in the others", lambda h, b: _add(h, b, "others[3].observation", toy_obs(9)),
     "others[2].id", "without gaps"),
    ("a tensor past the body's end", lambda h, b: b.__setitem__(-1, b[-1][:-8]),
     "others[1].history", "run past the body's end"),
    ("bytes after the last tensor", lambda h, b: b.append(b"\0" * 4), "inputs", "4 bytes more"),
    ("a batch name in /v1/act", lambda h, b: h["parameters"].update({"requests[0].env": "toy"}),
     "requests[0].env", "prefixes names in /v1/act/batch only"),
    ("an unknown parameter", lambda h, b: h["parameters"].update(colour="red"), "colour", "not a parameter"),
    ("a tensor as a parameter", lambda h, b: h["parameters"].update(observation=1.0), "observation",
     "as a tensor"),
    ("a string seed", lambda h, b: h["parameters"].update(seed="7"), "seed", "an integer"),
    ("a boolean seed", lambda h, b: h["parameters"].update(seed=True), "seed", "an integer"),
    ("a number for sample", lambda h, b: h["parameters"].update(sample=1), "sample", "a boolean"),
    ("a number for an id", lambda h, b: h["parameters"].update({"others[0].id": 3}), "others[0].id",
     "a string"),
    ("a string probability", lambda h, b: h["parameters"].update({"others[0].goal_probs.red": "0.2"}),
     "others[0].goal_probs.red", "a number"),
    ("a pin that is not a number", lambda h, b: h["parameters"].update({"versions.task": 1.5}),
     "versions.task", "an integer"),
    ("an unknown pin", lambda h, b: h["parameters"].update({"versions.critic": 1}), "versions.critic",
     "not a parameter"),
    ("no env", lambda h, b: h["parameters"].pop("env"), "env", "required"),
    ("no id", lambda h, b: h["parameters"].pop("others[1].id"), "others[1].id", "required"),
    ("outputs asked for", lambda h, b: h.update(outputs=[{"name": "probs"}]), "outputs", "answers are JSON"),
    ("parameters not an object", lambda h, b: h.update(parameters=[]), "parameters", "an object"),
    ("inputs not a list", lambda h, b: h.update(inputs={}), "inputs", "a list"),
]


@pytest.mark.parametrize(("what", "breaks", "field", "detail"), BAD_FRAMINGS,
                         ids=[c[0] for c in BAD_FRAMINGS])
def test_a_bad_framing_is_a_422_naming_the_tensor(
        client: TestClient, what: str, breaks: Break, field: str, detail: str) -> None:
    header, blobs = _split(*encode_act(toy_request()))
    breaks(header, blobs)
    body, headers = _join(header, blobs)
    r = client.post("/v1/act", content=body, headers=headers)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["field"] == field and detail in problem["detail"], problem
    assert set(problem) == {"type", "title", "status", "detail", "field"}


def test_a_bad_header_length_or_header_is_a_422_naming_it(client: TestClient) -> None:
    body, headers = encode_act(toy_request())
    n = int(headers[LENGTH])
    cases: list[tuple[bytes, str | None, str]] = [
        (body, None, "needs the Inference-Header-Content-Length"),
        (body, str(len(body) + 1), "not a byte count within"),
        (body, "12abc", "not a byte count"),
        (body, "-5", "not a byte count"),
        (body, "9" * 5000, "not a byte count"),  # beyond what int() reads from a string
        (body, str(n - 12), "are not JSON"),  # cut inside the JSON
        (b"[1, 2]" + body[n:], "6", "must be a JSON object"),
    ]
    for content, length, detail in cases:
        sent = {"content-type": "application/octet-stream"} | ({LENGTH: length} if length else {})
        for route in ("/v1/act", "/v1/act/batch"):
            r = client.post(route, content=content, headers=sent)
            assert r.status_code == 422, (route, length, r.text)
            assert r.headers["content-type"] == "application/problem+json"
            assert r.json()["field"] == "inference-header-content-length" and detail in r.json()["detail"]
    # a binary header under a JSON media type says what to send instead
    r = client.post("/v1/act", content=body, headers={"content-type": "application/json", LENGTH: str(n)})
    assert r.status_code == 415 and "application/octet-stream" in r.json()["detail"]
    ok = client.post("/v1/act", content=body,
                     headers={"content-type": "application/octet-stream; x=y", LENGTH: str(n)})
    assert ok.status_code == 200, ok.text


def test_the_body_limit_holds_for_binary_bodies(client: TestClient) -> None:
    spec, blob = _tensor("observation", np.zeros(1_200_000, np.float32))  # 4.8 MB: over 4 MiB
    body, headers = _join({"parameters": {"env": "toy", "goal": "red"}, "inputs": [spec]}, [blob])
    r = client.post("/v1/act", content=body, headers=headers)
    assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it arrives
        for k in range(0, len(body), 65536):
            yield body[k:k + 65536]

    r = client.post("/v1/act/batch", content=chunks(), headers=headers)
    assert r.status_code == 413
    small, small_headers = encode_act(toy_request())
    assert client.post("/v1/act", content=small, headers=small_headers).status_code == 200


def test_the_openapi_description_names_both_forms(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for route in ("/v1/act", "/v1/act/batch"):
        post = spec["paths"][route]["post"]
        assert set(post["requestBody"]["content"]) == {"application/json", "application/octet-stream"}
        assert "binary_data_size" in post["requestBody"]["content"]["application/octet-stream"][
            "schema"]["description"]
        assert [p["name"] for p in post["parameters"]] == [LENGTH]


class _Recorder:
    """ASGI in front of the app: records each per-step body's media type; ``old`` answers binary
    ones 415, as a server from before the binary form does."""

    def __init__(self, app: Any, old: bool = False) -> None:
        self.app, self.old, self.seen = app, old, []

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["path"].startswith("/v1/act"):
            media = dict(scope["headers"]).get(b"content-type", b"").decode()
            self.seen.append(media)
            if self.old and media == "application/octet-stream":
                await send({"type": "http.response.start", "status": 415,
                            "headers": [(b"content-type", b"application/problem+json")]})
                await send({"type": "http.response.body", "body": b'{"status": 415, "detail": "json"}'})
                return
        await self.app(scope, receive, send)


@pytest.fixture
def live(engine: Engine) -> Iterator[Callable[[bool], tuple[str, _Recorder]]]:
    """A loopback uvicorn server over the app, on a thread: (base URL, recorder)."""
    servers: list[tuple[uvicorn.Server, threading.Thread]] = []

    def start(old: bool) -> tuple[str, _Recorder]:
        recorder, port = _Recorder(create_app(engine), old), free_port()
        server = uvicorn.Server(uvicorn.Config(recorder, host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        servers.append((server, thread))
        deadline = time.monotonic() + 20
        while not server.started:
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.02)
        return f"http://127.0.0.1:{port}", recorder

    yield start
    for server, thread in servers:
        server.should_exit = True
        thread.join(10)


def test_the_rest_client_sends_binary_by_default(
        live: Callable[[bool], tuple[str, _Recorder]], engine: Engine) -> None:
    base, seen = live(False)
    req = toy_request(seed=4)
    want = engine.act(req)
    with RestClient(base) as c:
        got = c.act_request(req)
        batch = c.act_batch([req, toy_request(goal="blue")])
        as_json = c.act_request(req, binary=False)
        with pytest.raises(ServiceCallError) as bad:  # ragged: not encodable, sent as JSON
            c.act_request(toy_request(others=[OtherAgent("a", toy_obs(1), history=[
                toy_obs(2), toy_obs(3), toy_obs(4, 5)])]))
        with pytest.raises(ServiceCallError) as unknown:
            c.act("toy", "purple", toy_obs(0))
    assert seen.seen == ["application/octet-stream"] * 2 + ["application/json"] * 2 + [
        "application/octet-stream"]
    assert got.probs == want.probs and got.action == want.action and got.versions == want.versions
    assert as_json.probs == got.probs
    assert batch[0].probs == pytest.approx(got.probs, rel=1e-6)  # a batch's forwards may be batched
    assert batch[1].versions["task"] == "toy/task/blue@1"
    assert (bad.value.status, bad.value.field) == (422, "others[0].history[2]")
    assert (unknown.value.status, unknown.value.field) == (422, "goal")
    with RestClient(base, binary=False) as c:
        c.act_request(req)
    assert seen.seen[-1] == "application/json"


def test_the_rest_client_falls_back_to_json_for_a_server_without_binary(
        live: Callable[[bool], tuple[str, _Recorder]], engine: Engine) -> None:
    base, seen = live(True)
    with RestClient(base) as c:
        first = c.act_request(toy_request())
        c.act_batch([toy_request()])
    assert seen.seen == ["application/octet-stream", "application/json", "application/json"]
    assert first.probs == engine.act(toy_request()).probs
