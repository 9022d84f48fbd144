"""The REST floor: a FastAPI app taking the same payload as /v1/act and doing nothing with it.

``/raw`` only reads the body; ``/parsed`` also validates it with the same pydantic model.
Run by bench_rest as ``python -m uvicorn benchmarks.minimal_rest:app``.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import Response

from service.rest.models import ActRequestIn

app = FastAPI()
ANSWER = b'{"probs":[0.2,0.2,0.2,0.2,0.2],"action":0,"task_weight":1.0,"others":[],"versions":{}}'


@app.post("/raw")
async def raw(request: Request) -> Response:
    await request.body()
    return Response(ANSWER, media_type="application/json")


@app.post("/parsed")
async def parsed(request: Request) -> Response:
    ActRequestIn.model_validate_json(await request.body())
    return Response(ANSWER, media_type="application/json")
