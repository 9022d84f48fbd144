"""A ``/v1/act`` body parsed as JSON and as binary tensors.

For the same request (cooking with 3 others and their histories, the largest body; particle with
4 others; foraging with 4 others), the time to turn the body into the engine's ``ActRequest``:

- **pydantic**: the JSON body by pydantic-core (``ActRequestIn.model_validate_json(...).to_request()``),
  as the REST adapter parses it. It leaves Python lists, which the engine then turns into float32
  arrays: **pydantic + arrays** adds that step (``np.asarray(..., float32)`` of every observation
  and history);
- **binary**: the KServe-v2 binary tensor body (``service.rest.binary.parse_act``), what
  ``RestClient`` sends by default.

Both give the same arrays (checked here). Writes ``benchmarks/results/parse.json`` with each
median and the ratio (pydantic + arrays) / binary, in one run.

A third parser, orjson straight into float32 arrays, was measured here beside these (commit
c06ddf5, its ``parse.json``): 4–26% faster than pydantic + arrays, while binary was 4.5–25× faster
than it on the cooking and foraging bodies; it was removed as a second copy of the request schema.
"""

from __future__ import annotations

import functools
import statistics
from typing import Any

import numpy as np
import orjson

from benchmarks.common import time_each, write_result
from benchmarks.fixtures import case_request
from service.client import encode_act, request_to_json
from service.rest import binary
from service.rest.models import ActRequestIn

CASES = (("cooking", 3, True), ("particle", 4, False), ("foraging", 4, True))
REPEAT = 300


def _arrays(req: Any) -> list[np.ndarray]:
    """Every observation and history of a request as float32 arrays (what the engine makes)."""
    out = [np.asarray(req.observation, dtype=np.float32)]
    for o in req.others:
        out.append(np.asarray(o.observation, dtype=np.float32))
        if o.history is not None:
            out.append(np.asarray(o.history, dtype=np.float32))
    return out


def _same(a: Any, b: Any) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(_arrays(a), _arrays(b), strict=True))


def _pydantic(body: bytes) -> Any:
    return ActRequestIn.model_validate_json(body).to_request()


def _pydantic_arrays(body: bytes) -> list[np.ndarray]:
    return _arrays(_pydantic(body))


def main() -> None:
    figures: dict[str, Any] = {}
    for env_name, others, history in CASES:
        req = case_request(env_name, others, history=history, as_lists=True)
        body = orjson.dumps(request_to_json(req))
        raw, headers = encode_act(req, compact=False)
        header_length = headers["Inference-Header-Content-Length"]
        assert _same(_pydantic(body), binary.parse_act(raw, header_length))
        times = {
            "pydantic": time_each(functools.partial(_pydantic, body), REPEAT),
            "pydantic_arrays": time_each(functools.partial(_pydantic_arrays, body), REPEAT),
            "binary": time_each(functools.partial(binary.parse_act, raw, header_length), REPEAT),
        }
        medians = {k: statistics.median(v) * 1e6 for k, v in times.items()}
        figures[f"{env_name}-{others}-others"] = {
            "json_bytes": len(body), "binary_bytes": len(raw),
            "median_us": {k: round(v, 1) for k, v in medians.items()},
            "pydantic_arrays_over_binary": round(medians["pydantic_arrays"] / medians["binary"], 2),
            "repeat": REPEAT,
        }
        print(f"{env_name}: {figures[f'{env_name}-{others}-others']}", flush=True)
    print(write_result("parse", figures))


if __name__ == "__main__":
    main()
