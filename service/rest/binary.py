"""``/v1/act`` and ``/v1/act/batch`` bodies as binary tensors: the framing of the Open Inference
Protocol's (KServe v2, Triton) binary tensor data extension (docs/service.md, "Binary tensors").

The body is a JSON header of ``Inference-Header-Content-Length`` bytes, then each input tensor's
raw little-endian bytes, in the order of the header's ``inputs``, each ``parameters.binary_data_size``
bytes long. A name is the field path of the JSON form: ``observation``, ``others[1].history``;
scalar fields are the header's ``parameters`` (``env``, ``seed``, ``others[0].id``,
``others[2].goal_probs.bread_carrot``, ``versions.interaction.bread_carrot``); in a batch every
name starts with ``requests[i].``. Tensors become float32 arrays over the body's own bytes
(``np.frombuffer``; other datatypes are converted) in the shapes declared, and go to the engine
as the JSON path's arrays do, so its checks and errors (lengths, finiteness, goals) are the same.
Anything wrong with the framing is a 422 naming the tensor or the parameter.

The client's encoder is :func:`service.client.encode_act` (it does not live here: importing this
package imports the app, the engine and torch, which a client does without).
"""

from __future__ import annotations

import functools
import math
import re
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from service import client
from service.errors import InvalidRequestError, UnsupportedMediaTypeError
from service.schema import ActRequest, OtherAgent

if TYPE_CHECKING:
    from starlette.requests import Request

MEDIA_TYPE = client.BINARY_MEDIA_TYPE
HEADER_LENGTH = client.HEADER_LENGTH.lower()  # as Starlette's headers and the errors' field name it
DATATYPES: dict[str, np.dtype[Any]] = {
    "FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"), "FP16": np.dtype("<f2"), "UINT8": np.dtype("u1")}
_F32 = DATATYPES["FP32"]
_NAME = re.compile(r"(?:requests\[(0|[1-9][0-9]{0,8})\]\.)?(?:others\[(0|[1-9][0-9]{0,8})\]\.)?"
                   r"([a-z_]+)(?:\.(.+))?", re.S)
_TOP = {"env": str, "goal": str, "mode": str, "alias": str, "sample": bool, "explain": bool, "seed": int}
_OTHER = {"id": str, "goal": str}
_KIND = {str: "a string", bool: "a boolean", int: "an integer"}
_INPUT_KEYS = frozenset({"name", "datatype", "shape", "parameters"})
_TENSORS = "observation, others[i].observation, others[i].history"


def _bad(detail: str, field: str) -> InvalidRequestError:
    return InvalidRequestError(detail, field)


def is_binary(request: Request) -> bool:
    """Whether the body is binary tensors (``application/octet-stream``); 415 for a body that
    announces a binary header under another media type."""
    media = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media == MEDIA_TYPE:
        return True
    if HEADER_LENGTH in request.headers:
        raise UnsupportedMediaTypeError(
            f"a body with an Inference-Header-Content-Length is binary: send it as {MEDIA_TYPE} "
            f"(Content-Type was {media or 'missing'})", "content-type")
    return False


async def _body(request: Request) -> bytearray:
    # A writable buffer: torch warns about arrays over read-only memory (bytes).
    buf = bytearray()
    async for chunk in request.stream():  # its size and its time are BodyLimit's
        buf += chunk
    return buf


async def read_act(request: Request) -> ActRequest:
    """The engine's request from a binary ``/v1/act`` body."""
    return parse_act(await _body(request), request.headers.get(HEADER_LENGTH))


async def read_batch(request: Request) -> list[ActRequest]:
    """The engine's requests from a binary ``/v1/act/batch`` body."""
    return parse_batch(await _body(request), request.headers.get(HEADER_LENGTH))


def parse_act(body: bytes | bytearray, header_length: str | None) -> ActRequest:
    """One request: names without a ``requests[i].`` prefix."""
    items = _items(body, header_length, batch=False)
    return _request(items.get(0) or _Item(), "")


def parse_batch(body: bytes | bytearray, header_length: str | None) -> list[ActRequest]:
    """A batch: every name prefixed ``requests[i].``, the indices 0 … n−1 without gaps."""
    items = _items(body, header_length, batch=True)
    return [_request(items[i], f"requests[{i}].") for i in _indices(items, "requests", "")]


class _Item:
    """One request's parameters and tensors as they arrive, before they are checked whole."""

    def __init__(self) -> None:
        self.top: dict[str, Any] = {}
        self.versions: dict[str, Any] = {}
        self.others: dict[int, dict[str, Any]] = {}


def _items(body: bytes | bytearray, header_length: str | None, batch: bool) -> dict[int, _Item]:
    header, offset = _header(body, header_length)
    items: dict[int, _Item] = {}
    params = header.get("parameters", {})
    if type(params) is not dict:
        raise _bad("the header's parameters must be an object", "parameters")
    for name, value in params.items():
        _parameter(items, name, value, batch)
    inputs = header.get("inputs")
    if type(inputs) is not list:
        raise _bad("the header's inputs must be a list of tensors", "inputs")
    for k, spec in enumerate(inputs):
        name, arr, offset = _tensor(body, offset, spec, k)
        item, other, leaf, sub = _slot(items, name, batch, "tensor")
        allowed = ("observation", "history") if other is not None else ("observation",)
        if leaf not in allowed or sub is not None:
            raise _bad(f"{name}: not a tensor of this request (tensors: {_TENSORS})", name)
        target = item.top if other is None else other
        if leaf in target:
            raise _bad(f"{name}: given twice", name)
        target[leaf] = arr
    if offset != len(body):
        raise _bad(f"the body has {len(body) - offset} bytes more than the header and its inputs' "
                   "binary_data_size account for (a tensor missing from inputs?)", "inputs")
    return items


def _header(body: bytes | bytearray, declared: str | None) -> tuple[dict[str, Any], int]:
    field = HEADER_LENGTH
    if declared is None:
        raise _bad("a binary body needs the Inference-Header-Content-Length header: the byte "
                   "length of its JSON header", field)
    declared = declared.strip()
    if not (declared.isascii() and declared.isdigit() and len(declared) < 16) or int(declared) > len(body):
        raise _bad(f"Inference-Header-Content-Length {declared!r} is not a byte count within the "
                   f"body's {len(body)} bytes", field)
    n = int(declared)
    try:
        header = orjson.loads(memoryview(body)[:n])
    except orjson.JSONDecodeError as exc:
        raise _bad(f"the body's first {n} bytes (Inference-Header-Content-Length) are not JSON: "
                   f"{exc}", field) from None
    if type(header) is not dict:
        raise _bad(f"the body's first {n} bytes must be a JSON object", field)
    for key in header:
        if key not in ("id", "parameters", "inputs"):
            why = ("answers are JSON; outputs cannot be chosen" if key == "outputs"
                   else "the header holds id, parameters and inputs")
            raise _bad(f"{key}: not read ({why})", key)
    if type(header.get("id", "")) is not str:
        raise _bad("id: must be a string", "id")
    return header, n


def _tensor(body: bytes | bytearray, offset: int, spec: Any, k: int) -> tuple[str, np.ndarray, int]:
    """The k-th input's name, its float32 array and the offset after its bytes."""
    if type(spec) is not dict or type(spec.get("name")) is not str:
        raise _bad(f"inputs[{k}]: must be an object with a name", f"inputs[{k}]")
    name = spec["name"]
    if not _INPUT_KEYS.issuperset(spec):
        key = next(k for k in spec if k not in _INPUT_KEYS)
        why = ("send its bytes after the header, with parameters.binary_data_size" if key == "data"
               else "an input has name, datatype, shape and parameters")
        raise _bad(f"{name}: {key} is not read ({why})", name)
    datatype, shape, params = spec.get("datatype"), spec.get("shape"), spec.get("parameters")
    dtype = DATATYPES.get(datatype) if type(datatype) is str else None
    if dtype is None:
        raise _bad(f"{name}: datatype {datatype!r} is not one of {', '.join(DATATYPES)}", name)
    if type(shape) is not list or not all([type(d) is int and d >= 0 for d in shape]):
        raise _bad(f"{name}: shape must be a list of non-negative integers, got {shape!r}", name)
    size = params.get("binary_data_size") if type(params) is dict and len(params) == 1 else None
    if type(size) is not int or size < 0:
        raise _bad(f"{name}: parameters must be exactly {{\"binary_data_size\": <bytes>}}, got "
                   f"{params!r}", name)
    count = math.prod(shape)
    if count * dtype.itemsize != size:
        raise _bad(f"{name}: shape {shape} of {datatype} is {count * dtype.itemsize} bytes, but "
                   f"binary_data_size is {size}", name)
    if offset + size > len(body):
        raise _bad(f"{name}: its {size} bytes from byte {offset} run past the body's end "
                   f"({len(body)} bytes)", name)
    arr = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
    if dtype is not _F32:
        with np.errstate(over="ignore"):  # FP64 beyond float32 → inf, refused by the engine
            arr = arr.astype(np.float32)
    elif not arr.flags.aligned:
        arr = arr.copy()
    return name, arr.reshape(shape), offset + size


def _slot(items: dict[int, _Item], name: str, batch: bool, what: str
          ) -> tuple[_Item, dict[str, Any] | None, str, str | None]:
    """Where a name belongs: its request, its other agent (or None), its leaf and sub-key."""
    parts = _parts(name)
    if parts is None or (parts[0] is not None) != batch:
        where = ("in a batch every name starts with requests[i]." if batch
                 else "requests[i]. prefixes names in /v1/act/batch only")
        raise _bad(f"{name}: not a {what} of this request ({where})", name)
    key, j, leaf, sub = parts
    item = items.get(key or 0) or items.setdefault(key or 0, _Item())
    other = None
    if j is not None:
        other = item.others.get(j)
        if other is None:
            other = item.others[j] = {}
    return item, other, leaf, sub


@functools.lru_cache(maxsize=8192)  # a server sees the same names step after step
def _parts(name: str) -> tuple[int | None, int | None, str, str | None] | None:
    m = _NAME.fullmatch(name)
    if m is None:
        return None
    return (None if m[1] is None else int(m[1]), None if m[2] is None else int(m[2]), m[3], m[4])


def _parameter(items: dict[int, _Item], name: Any, value: Any, batch: bool) -> None:
    item, other, leaf, sub = _slot(items, name, batch, "parameter")
    if other is None and sub is None and leaf in _TOP:
        _typed(name, value, _TOP[leaf])
        item.top[leaf] = value
    elif other is None and leaf == "versions" and sub is not None and (
            sub in ("task", "goal_inference") or sub.startswith("interaction.")):
        _typed(name, value, int)
        if sub.startswith("interaction."):
            item.versions.setdefault("interaction", {})[sub.removeprefix("interaction.")] = value
        else:
            item.versions[sub] = value
    elif other is not None and sub is None and leaf in _OTHER:
        _typed(name, value, str)
        other[leaf] = value
    elif other is not None and leaf == "goal_probs" and sub is not None:
        if type(value) is not float and type(value) is not int:
            raise _bad(f"{name}: must be a number", name)
        other.setdefault("goal_probs", {})[sub] = value
    elif leaf in ("observation", "history") and sub is None:
        raise _bad(f"{name}: send it as a tensor in inputs, not as a parameter", name)
    else:
        raise _bad(f"{name}: not a parameter of this request", name)


def _typed(name: str, value: Any, kind: type) -> None:
    if type(value) is not kind:
        raise _bad(f"{name}: must be {_KIND[kind]}", name)


def _indices(keyed: dict[int, Any], what: str, prefix: str) -> list[int]:
    """0 … n−1, or a 422 naming the first index missing."""
    ordered = sorted(keyed)
    for i, k in enumerate(ordered):
        if i != k:
            field = f"{prefix}{what}[{i}]" + (".id" if what == "others" else "")
            raise _bad(f"{field}: required ({what} are numbered 0, 1, … without gaps; "
                       f"{what}[{k}] is given)", field)
    return ordered


def _request(item: _Item, prefix: str) -> ActRequest:
    top = item.top
    for key in ("env", "goal"):
        if key not in top:
            raise _bad(f"{prefix}{key}: required (a parameter)", prefix + key)
    if "observation" not in top:
        raise _bad(f"{prefix}observation: a required tensor is missing", prefix + "observation")
    others = []
    for j in _indices(item.others, "others", prefix):
        o, at = item.others[j], f"{prefix}others[{j}]."
        if "id" not in o:
            raise _bad(f"{at}id: required (a parameter)", at + "id")
        if "observation" not in o:
            raise _bad(f"{at}observation: a required tensor is missing", at + "observation")
        others.append(OtherAgent(o["id"], o["observation"], o.get("history"), o.get("goal"),
                                 o.get("goal_probs")))
    return ActRequest(env=top["env"], goal=top["goal"], observation=top["observation"], others=others,
                      mode=top.get("mode", "entropy"), sample=top.get("sample", True),
                      seed=top.get("seed"), alias=top.get("alias"), versions=item.versions or None,
                      explain=top.get("explain", False))
