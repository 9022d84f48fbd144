"""A Python client for the service: REST here, gRPC in :mod:`service.grpc.client` (re-exported).

Both return :class:`service.schema.ActResponse` and raise :class:`ServiceCallError` carrying the
status, the message and the field the server named.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import httpx
import numpy as np
import orjson

from service.errors import ServiceCallError
from service.schema import ActRequest, ActResponse, OtherAgent, OtherResult

BINARY_MEDIA_TYPE = "application/octet-stream"
HEADER_LENGTH = "Inference-Header-Content-Length"


def _floats(values: Any) -> list[float]:
    return np.asarray(values, dtype=np.float64).reshape(-1).tolist()


def request_to_json(req: ActRequest) -> dict[str, Any]:
    """The REST body for a request."""
    others = []
    for o in req.others:
        item: dict[str, Any] = {"id": o.id, "observation": _floats(o.observation)}
        if o.history is not None:
            item["history"] = [_floats(h) for h in o.history]
        if o.goal is not None:
            item["goal"] = o.goal
        if o.goal_probs is not None:
            item["goal_probs"] = dict(o.goal_probs)
        others.append(item)
    body: dict[str, Any] = {"env": req.env, "goal": req.goal, "observation": _floats(req.observation),
                            "others": others, "mode": req.mode, "sample": req.sample,
                            "explain": req.explain}
    for key in ("seed", "alias", "versions"):
        value = getattr(req, key)
        if value is not None:
            body[key] = dict(value) if key == "versions" else value
    return body


class NotEncodable(ValueError):
    """A request the binary form cannot carry as given (a ragged or non-numeric array, a value of
    another type than the schema's): the client sends it as JSON instead, so that the server's
    answer or error is the JSON path's."""


class _Binary:
    """The header's parameters and inputs, and the tensors' bytes, of one body."""

    def __init__(self, compact: bool) -> None:
        self.compact = compact
        self.parameters: dict[str, Any] = {}
        self.tensors: list[tuple[str, np.ndarray]] = []

    def scalar(self, name: str, value: Any, kind: type, optional: bool = False) -> None:
        if value is None and optional:
            return
        if type(value) is not kind:
            raise NotEncodable(name)
        self.parameters[name] = value

    def tensor(self, name: str, values: Any, steps: bool) -> None:
        """Flat float32 (``steps``: one row per step), or UINT8 when that loses nothing."""
        try:
            if not (type(values) is np.ndarray and values.dtype == np.float32):
                values = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise NotEncodable(name) from None
        if steps and (values.ndim < 2 or values.shape[0] == 0):
            raise NotEncodable(name)  # the JSON form gives such a history its error
        arr = values.reshape(values.shape[0], -1) if steps else values.reshape(-1)
        if self.compact:
            with np.errstate(invalid="ignore", over="ignore"):
                small = arr.astype(np.uint8)
            if np.array_equal(small, arr):  # one-hot grids: integers 0 … 255 travel as bytes
                self.tensors.append((name, small))
                return
        self.tensors.append((name, np.ascontiguousarray(arr, dtype="<f4")))

    def request(self, req: ActRequest, at: str = "") -> None:
        for key, kind in (("env", str), ("goal", str), ("mode", str), ("sample", bool),
                          ("explain", bool)):
            self.scalar(at + key, getattr(req, key), kind)
        self.scalar(at + "seed", req.seed, int, optional=True)
        self.scalar(at + "alias", req.alias, str, optional=True)
        for key, value in (req.versions or {}).items():
            if key == "interaction" and isinstance(value, Mapping):
                for goal, number in value.items():
                    self.scalar(f"{at}versions.interaction.{goal}", number, int)
            elif key in ("task", "goal_inference"):
                self.scalar(f"{at}versions.{key}", value, int)
            else:
                raise NotEncodable(f"{at}versions.{key}")
        self.tensor(at + "observation", req.observation, steps=False)
        for j, o in enumerate(req.others):
            p = f"{at}others[{j}]."
            self.scalar(p + "id", o.id, str)
            self.scalar(p + "goal", o.goal, str, optional=True)
            self.tensor(p + "observation", o.observation, steps=False)
            if o.history is not None:
                self.tensor(p + "history", o.history, steps=True)
            if o.goal_probs is not None:
                if not o.goal_probs:
                    raise NotEncodable(p + "goal_probs")
                for goal, prob in o.goal_probs.items():
                    if (not isinstance(goal, str) or isinstance(prob, bool)
                            or not isinstance(prob, int | float) or not np.isfinite(prob)):
                        raise NotEncodable(p + "goal_probs")
                    self.parameters[f"{p}goal_probs.{goal}"] = prob if type(prob) is int else float(prob)

    def encode(self) -> tuple[bytes, dict[str, str]]:
        # Wider types first, and the header padded to 8 bytes: every FP32 tensor starts aligned.
        tensors = sorted(self.tensors, key=lambda t: -t[1].itemsize)
        inputs = [{"name": name, "datatype": "UINT8" if arr.dtype == np.uint8 else "FP32",
                   "shape": list(arr.shape), "parameters": {"binary_data_size": arr.nbytes}}
                  for name, arr in tensors]
        try:
            header = orjson.dumps({"parameters": self.parameters, "inputs": inputs})
        except orjson.JSONEncodeError as exc:  # an integer beyond 64 bits, say
            raise NotEncodable(str(exc)) from None
        header += b" " * (-len(header) % 8)
        body = b"".join([header, *(arr.data for _, arr in tensors)])
        return body, {"content-type": BINARY_MEDIA_TYPE, HEADER_LENGTH: str(len(header))}


def encode_act(req: ActRequest, *, compact: bool = True) -> tuple[bytes, dict[str, str]]:
    """The binary ``/v1/act`` body of a request and its HTTP headers (docs/service.md, "Binary
    tensors"); ``compact``: arrays of integers 0 … 255 as UINT8. :class:`NotEncodable` for a
    request only the JSON form carries."""
    out = _Binary(compact)
    out.request(req)
    return out.encode()


def encode_batch(requests: Sequence[ActRequest], *, compact: bool = True) -> tuple[bytes, dict[str, str]]:
    """:func:`encode_act` for ``/v1/act/batch``: every name prefixed ``requests[i].``."""
    out = _Binary(compact)
    for i, req in enumerate(requests):
        out.request(req, f"requests[{i}].")
    return out.encode()


def response_from_json(data: Mapping[str, Any]) -> ActResponse:
    """An ActResponse from the REST answer."""
    return ActResponse(
        probs=list(data["probs"]),
        action=int(data["action"]),
        task_weight=float(data["task_weight"]),
        others=[OtherResult(o["id"], dict(o["goal_probs"]), dict(o["weights"]))
                for o in data["others"]],
        versions=dict(data["versions"]),
        task_probs=data.get("task_probs"),
        interaction_probs=data.get("interaction_probs"),
        skipped_goals=list(data.get("skipped_goals") or []),
    )


class RestClient:
    """Calls the REST API over one keep-alive connection pool.

    Steps travel as binary tensors (``binary=True``, :func:`encode_act`) unless a call or the
    client says ``binary=False``; a request the binary form cannot carry goes as JSON, and so does
    everything after a server answers a binary body with 415 (one from before the binary form).
    """

    def __init__(self, base_url: str, *, token: str | None = None, timeout: float = 10.0,
                 binary: bool = True) -> None:
        headers = {"authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout)
        self.binary = binary

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> RestClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _post(self, path: str, body: dict[str, Any]) -> Any:
        return self._answer(self._http.post(path, json=body))

    def _steps(self, path: str, requests: Sequence[ActRequest], batch: bool, binary: bool | None) -> Any:
        if self.binary if binary is None else binary:
            try:
                content, headers = encode_batch(requests) if batch else encode_act(requests[0])
            except NotEncodable:
                pass
            else:
                r = self._http.post(path, content=content, headers=headers)
                if r.status_code != 415:
                    return self._answer(r)
                self.binary = False
        body = {"requests": [request_to_json(r) for r in requests]} if batch else request_to_json(requests[0])
        return self._post(path, body)

    @staticmethod
    def _answer(r: httpx.Response) -> Any:
        if r.status_code != 200:
            try:
                problem = r.json()
                raise ServiceCallError(r.status_code, problem.get("detail", r.text), problem.get("field"))
            except ValueError:
                raise ServiceCallError(r.status_code, r.text) from None
        return r.json()

    def act_request(self, req: ActRequest, *, binary: bool | None = None) -> ActResponse:
        """One step, as an ActRequest (``binary``: this call's choice over the client's)."""
        return response_from_json(self._steps("/v1/act", [req], False, binary))

    def act(self, env: str, goal: str, observation: Sequence[float] | np.ndarray,
            others: Iterable[OtherAgent] = (), **options: Any) -> ActResponse:
        """One step: ``options`` are the request's other fields (mode, sample, seed, alias, ...)."""
        return self.act_request(ActRequest(env, goal, observation, tuple(others), **options))

    def act_batch(self, requests: Sequence[ActRequest], *, binary: bool | None = None
                  ) -> list[ActResponse]:
        """Many steps in one call, answered in order."""
        data = self._steps("/v1/act/batch", requests, True, binary)
        return [response_from_json(x) for x in data["responses"]]

    def ready(self) -> bool:
        """Whether /readyz says ready."""
        return self._http.get("/readyz").status_code == 200


def __getattr__(name: str) -> Any:
    if name == "GrpcClient":  # imported on use: grpc is heavy and not every caller needs it
        from service.grpc.client import GrpcClient

        return GrpcClient
    raise AttributeError(name)
