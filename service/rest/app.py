"""The REST API: ``POST /v1/act``, ``POST /v1/act/batch``, health, readiness, metrics, OpenAPI.

Errors are RFC 9457 problem details (``application/problem+json``) naming the field; bad input is
a 4xx, never a 500. A JSON body is parsed by pydantic-core (``model_validate_json``) against
:mod:`service.rest.models`; a body of binary tensors (``application/octet-stream``), the fast
path for large observations, by :mod:`service.rest.binary`. Answers are encoded with orjson.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, InfoMetricFamily
from prometheus_client.registry import Collector
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.auth import Authenticator
from service.config import ServiceSettings
from service.engine import Engine
from service.errors import InvalidRequestError, ServiceError
from service.offloop import StoreCalls
from service.rest import binary
from service.rest.limits import BodyLimit, require_json
from service.rest.models import ActBatchIn, ActBatchOut, ActRequestIn, ActResponseOut, Problem
from service.rest.problems import PROBLEM, problem, service_problem
from service.rest.registry import registry_router

LATENCY_BUCKETS = (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0)


def _field_of(loc: tuple[Any, ...]) -> str:
    """('others', 0, 'observation') → 'others[0].observation' (the engine's way of naming fields)."""
    out = ""
    for part in loc:
        if part in ("body",):
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def validation_problem(errors: list[Any]) -> Response:
    """A 422 problem for pydantic errors: the first error, its field named."""
    first = errors[0]
    field = _field_of(tuple(first.get("loc", ())))
    detail = f"{field}: {first.get('msg', 'invalid')}" if field else str(first.get("msg"))
    if first.get("type") == "json_invalid":
        return problem(400, "Malformed JSON", f"the body is not valid JSON: {first.get('msg')}")
    return problem(422, "Invalid request", detail, field or None)


class _EngineCollector(Collector):
    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def collect(self) -> Iterator[Any]:
        s = self.engine.stats
        for name, value, doc in [
            ("coexist_cache_hits", s.cache_hits, "Policy cache hits."),
            ("coexist_cache_misses", s.cache_misses, "Policy cache misses."),
            ("coexist_policy_loads", s.loads, "Policies loaded from the store."),
            ("coexist_cache_evictions", s.evictions, "Cache entries evicted (byte budget)."),
            ("coexist_alias_reloads", s.reloads, "Alias moves picked up (hot reload)."),
            ("coexist_alias_moves_refused", s.refused_moves,
             "Alias moves onto a version that did not load; the version before kept serving."),
            ("coexist_store_poll_failures", s.poll_failures, "Failed alias polls."),
            ("coexist_dynamic_batches", s.batches,
             "Dynamic batches of single steps run (REST and gRPC)."),
            ("coexist_dynamic_batched_steps", s.batched_steps,
             "Single steps answered in dynamic batches; divided by the batches: the mean size."),
        ]:
            yield CounterMetricFamily(name, doc, value=value)
        yield GaugeMetricFamily("coexist_loaded_bytes", "Bytes of loaded policies.",
                                value=self.engine.loaded_bytes)
        yield GaugeMetricFamily("coexist_loaded_entries", "Entries in the policy cache.",
                                value=self.engine.loaded_items)
        yield GaugeMetricFamily("coexist_store_reachable", "1 when the store answered last.",
                                value=1.0 if s.store_reachable else 0.0)
        yield InfoMetricFamily("coexist_backend", "What runs the stacked forwards.",
                               value={"backend": self.engine.backend})


def authenticator(engine: Engine, settings: ServiceSettings, require_infer_token: bool) -> Authenticator:
    """The token checker both protocols share; the settings' choice overrides the default."""
    if settings.require_infer_token is not None:
        require_infer_token = settings.require_infer_token
    return Authenticator(engine.store, require_infer=require_infer_token, cache_s=settings.token_cache_s,
                         outage_s=settings.token_outage_s)


def create_app(engine: Engine, settings: ServiceSettings | None = None, *,
               require_infer_token: bool = False, auth: Authenticator | None = None) -> FastAPI:
    """The FastAPI application over ``engine`` (and its store, for the registry routes).

    ``require_infer_token`` applies when the settings leave it unset (``serve`` decides it from
    the address it binds to); ``auth``, when given, is used as is (shared with gRPC).
    """
    settings = settings or engine.settings
    auth = auth or authenticator(engine, settings, require_infer_token)
    app = FastAPI(
        title="coexist",
        version="0.1.0",
        description="Entropy-based blending of task and interaction policies, one control step "
                    "at a time. Errors are RFC 9457 problem details.",
    )
    app.state.engine = engine
    app.state.auth = auth  # the registry's scope dependencies read it (service.rest.registry)
    app.state.draining = False
    calls = StoreCalls(engine, settings.store_wait_s)
    app.add_middleware(BodyLimit, max_body_bytes=settings.max_body_bytes,
                       max_upload_bytes=settings.max_upload_bytes, body_read_s=settings.body_read_s)
    registry = CollectorRegistry()
    requests = Counter("coexist_requests", "Requests by route and status.", ["route", "status"],
                       registry=registry)
    latency = Histogram("coexist_request_seconds", "Request latency by route.", ["route"],
                        buckets=LATENCY_BUCKETS, registry=registry)
    in_flight = Gauge("coexist_requests_in_flight", "Per-step requests being answered now.",
                      registry=registry)
    registry.register(_EngineCollector(engine))
    app.state.metrics_registry = registry
    problem_responses: dict[int | str, dict[str, Any]] = {
        code: {"model": Problem, "content": {PROBLEM: {}}}
        for code in (400, 401, 403, 404, 408, 409, 413, 415, 422, 503)
    }

    def timed(route: str, handler: Callable[[Request], Awaitable[Response]]
              ) -> Callable[[Request], Awaitable[Response]]:
        counters: dict[int, Any] = {}  # the labelled children, looked up once
        route_latency = latency.labels(route)

        async def run(request: Request) -> Response:
            t0 = time.perf_counter()
            in_flight.inc()
            try:
                response = await handler(request)
            except ServiceError as exc:
                response = service_problem(exc)
            except ValidationError as exc:
                response = validation_problem(exc.errors())
            finally:
                in_flight.dec()
            if app.state.draining:  # clients on keep-alive move to another replica, not a closed socket
                response.headers["connection"] = "close"
            counter = counters.get(response.status_code)
            if counter is None:
                counter = counters[response.status_code] = requests.labels(
                    route, str(response.status_code))
            counter.inc()
            route_latency.observe(time.perf_counter() - t0)
            return response

        return run

    async def authorize(request: Request) -> None:
        """The infer scope; a check that needs the store runs off the loop (``service.offloop``)."""
        if auth.answers_without_store(request.headers.get("authorization"), "infer"):
            auth.require(request, "infer")
        else:
            await calls.run(auth.require, request, "infer")

    async def _act(request: Request) -> Response:
        await authorize(request)
        if binary.is_binary(request):  # binary tensors (service.rest.binary)
            req = await binary.read_act(request)
        else:
            require_json(request)
            body = await request.body()  # its size and its time are BodyLimit's (service.rest.limits)
            req = ActRequestIn.model_validate_json(body).to_request()
        answer = await calls.act(req)
        return Response(orjson.dumps(answer.to_dict()), media_type="application/json")

    async def _act_batch(request: Request) -> Response:
        await authorize(request)
        if binary.is_binary(request):
            reqs = await binary.read_batch(request)
        else:
            require_json(request)
            body = await request.body()
            reqs = [r.to_request() for r in ActBatchIn.model_validate_json(body).requests]
        if len(reqs) > settings.max_batch:
            raise InvalidRequestError(
                f"a batch holds at most {settings.max_batch} requests, got {len(reqs)}",
                "requests")
        # A batch can take a while: off the event loop, so single steps, health and metrics
        # keep being answered meanwhile.
        answers = await run_in_threadpool(engine.act_batch, reqs)
        return Response(orjson.dumps({"responses": [a.to_dict() for a in answers]}),
                        media_type="application/json")

    act_run, batch_run = timed("/v1/act", _act), timed("/v1/act/batch", _act_batch)
    binary_doc = {binary.MEDIA_TYPE: {"schema": {"type": "string", "format": "binary", "description": (
        "Binary tensors (KServe v2 binary tensor data extension): a JSON header of "
        "Inference-Header-Content-Length bytes — parameters (the scalar fields, by field path) "
        "and inputs (name, datatype FP32|FP64|FP16|UINT8, shape, parameters.binary_data_size) — "
        "then each input's little-endian bytes in order. docs/service.md, \"Binary tensors\".")}}}
    length_doc = [{"name": "Inference-Header-Content-Length", "in": "header", "required": False,
                   "schema": {"type": "integer"},
                   "description": "With application/octet-stream: the JSON header's byte length."}]
    body_doc = {"parameters": length_doc, "requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/ActRequestIn"}}, **binary_doc}}}
    batch_doc = {"parameters": length_doc, "requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/ActBatchIn"}}, **binary_doc}}}

    @app.post("/v1/act", response_model=ActResponseOut, responses=problem_responses,
              openapi_extra=body_doc, summary="Blend one control step")
    async def act(request: Request) -> Response:
        """Observation of the focal agent and whoever is present → blended action distribution
        (JSON, or binary tensors: application/octet-stream)."""
        return await act_run(request)

    @app.post("/v1/act/batch", response_model=ActBatchOut, responses=problem_responses,
              openapi_extra=batch_doc, summary="Blend many control steps, in order")
    async def act_batch(request: Request) -> Response:
        """A bad item makes the whole batch a 4xx naming its index (``requests[i]...``); JSON, or
        binary tensors named ``requests[i].…``."""
        return await batch_run(request)

    app.include_router(registry_router(engine.store, settings.max_upload_bytes))
    app.include_router(__import__("service.ui", fromlist=["console_router"]).console_router(engine, auth))

    @app.get("/healthz", summary="Liveness", responses={503: {"description": "Draining"}})
    async def healthz() -> Response:
        """The process is up — 503 once it is draining, so a load balancer stops sending to it
        (a replica whose store is unreachable stays healthy: it still serves what it has loaded)."""
        if app.state.draining:
            return Response(orjson.dumps({"status": "draining"}), status_code=503,
                            media_type="application/json")
        return Response(orjson.dumps({"status": "ok"}), media_type="application/json")

    @app.get("/readyz", summary="Readiness", responses={503: {"description": "Not ready"}})
    async def readyz() -> Response:
        """Ready to serve: the store answered, and the server is not draining."""
        if app.state.draining:
            return Response(orjson.dumps({"status": "draining"}), status_code=503,
                            media_type="application/json")
        ok, detail = engine.ready()
        return Response(orjson.dumps({"status": detail, "backend": engine.backend}),
                        status_code=200 if ok else 503,
                        media_type="application/json")

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics() -> Response:
        """Requests, latency histograms, cache hits, loaded bytes, reloads."""
        return Response(generate_latest(registry), media_type="text/plain; version=0.0.4")

    # The documented schemas must exist in the OpenAPI components even though the routes
    # parse raw bytes themselves.
    original_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = original_openapi()
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in (ActRequestIn, ActBatchIn):
                full = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, sub in full.pop("$defs", {}).items():
                    components.setdefault(name, sub)
                components[model.__name__] = full
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> Response:
        return validation_problem(list(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> Response:
        titles = {404: "Not found", 405: "Method not allowed"}
        response = problem(exc.status_code, titles.get(exc.status_code, "HTTP error"), str(exc.detail))
        response.headers.update(exc.headers or {})  # a 405 must say which methods are allowed (Allow)
        return response

    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> Response:
        return service_problem(exc)

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> Response:
        return problem(500, "Internal error", f"unexpected {type(exc).__name__}; see the server log")

    return app
