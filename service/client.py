"""A Python client for the service: REST here, gRPC in :mod:`service.grpc.client` (re-exported).

Both return :class:`service.schema.ActResponse` and raise :class:`ServiceCallError` carrying the
status, the message and the field the server named.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import httpx
import numpy as np

from service.errors import ServiceCallError
from service.schema import ActRequest, ActResponse, OtherAgent, OtherResult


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
    """Calls the REST API over one keep-alive connection pool."""

    def __init__(self, base_url: str, *, token: str | None = None, timeout: float = 10.0) -> None:
        headers = {"authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> RestClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _post(self, path: str, body: dict[str, Any]) -> Any:
        r = self._http.post(path, json=body)
        if r.status_code != 200:
            try:
                problem = r.json()
                raise ServiceCallError(r.status_code, problem.get("detail", r.text), problem.get("field"))
            except ValueError:
                raise ServiceCallError(r.status_code, r.text) from None
        return r.json()

    def act_request(self, req: ActRequest) -> ActResponse:
        """One step, as an ActRequest."""
        return response_from_json(self._post("/v1/act", request_to_json(req)))

    def act(self, env: str, goal: str, observation: Sequence[float] | np.ndarray,
            others: Iterable[OtherAgent] = (), **options: Any) -> ActResponse:
        """One step: ``options`` are the request's other fields (mode, sample, seed, alias, ...)."""
        return self.act_request(ActRequest(env, goal, observation, tuple(others), **options))

    def act_batch(self, requests: Sequence[ActRequest]) -> list[ActResponse]:
        """Many steps in one call, answered in order."""
        data = self._post("/v1/act/batch", {"requests": [request_to_json(r) for r in requests]})
        return [response_from_json(x) for x in data["responses"]]

    def ready(self) -> bool:
        """Whether /readyz says ready."""
        return self._http.get("/readyz").status_code == 200


def __getattr__(name: str) -> Any:
    if name == "GrpcClient":  # imported on use: grpc is heavy and not every caller needs it
        from service.grpc.client import GrpcClient

        return GrpcClient
    raise AttributeError(name)
