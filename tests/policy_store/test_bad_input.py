"""Bad input never writes anything: each case names what is wrong and leaves the store as it was."""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from policy_store.artifacts import encode_safetensors
from policy_store.errors import InvalidInputError, NotFoundError
from policy_store.networks import init_tensors, parse_spec
from policy_store.store import PolicyStore
from tests.policy_store.helpers import toy_spec, toy_weights


class _Bomb:
    """Unpickling this writes a file: proof that a pickle was (or was not) ever loaded."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.write_text, (Path(self.marker), "unpickled!"))


def _snapshot(store: PolicyStore) -> tuple[int, int, list[str]]:
    versions = len(store.list_versions(limit=1000).items)
    events = len(store.audit(limit=1000).items)
    return versions, events, list(store.artifacts.digests())


def _spec_with(**changes: Any) -> dict[str, Any]:
    spec = toy_spec()
    spec["networks"]["policy"].update(changes)
    return spec


def _weights_without(name: str) -> bytes:
    tensors = init_tensors(parse_spec(toy_spec()))
    del tensors[name]
    return encode_safetensors(tensors)


def _weights_reshaped(name: str, shape: tuple[int, ...]) -> bytes:
    tensors = init_tensors(parse_spec(toy_spec()))
    tensors[name] = np.zeros(shape, dtype=np.float32)
    return encode_safetensors(tensors)


def _nan_weights() -> bytes:
    tensors = init_tensors(parse_spec(toy_spec()))
    tensors["value.output.bias"][0] = np.nan
    return encode_safetensors(tensors)


def _truncated() -> bytes:
    return toy_weights()[:-10]


def _bad_header_length() -> bytes:
    return struct.pack("<Q", 10**9) + b"{}"


CASES = [
    # (description, env, kind, goal, weights factory, spec factory, error type, message part)
    ("unknown environment", "nowhere", "task", "red", toy_weights, toy_spec, NotFoundError,
     "unknown environment 'nowhere'"),
    ("unknown kind", "toy", "tusk", "red", toy_weights, toy_spec, InvalidInputError,
     "unknown policy kind 'tusk'"),
    ("unknown goal", "toy", "task", "purple", toy_weights, toy_spec, InvalidInputError,
     "unknown goal 'purple'"),
    ("goal on a GI model", "toy", "goal_inference", "red", toy_weights, toy_spec,
     InvalidInputError, "has no goal"),
    ("missing goal", "toy", "task", "", toy_weights, toy_spec, InvalidInputError, "needs a goal"),
    ("joint with an unknown part", "toy", "joint", "red+mauve", toy_weights, toy_spec,
     InvalidInputError, "unknown goal 'mauve'"),
    ("spec input disagrees with the env", "toy", "task", "red", toy_weights,
     lambda: {**toy_spec(), "input_shape": [2, 4, 4]}, InvalidInputError,
     "does not match the environment's task view"),
    ("spec actions disagree with the env", "toy", "task", "red", toy_weights,
     lambda: _spec_with(output=4), InvalidInputError, "outputs 4, the environment needs 5"),
    ("spec lacks the critic a task policy needs", "toy", "task", "red", toy_weights,
     lambda: {**toy_spec(), "networks": {"policy": toy_spec()["networks"]["policy"]}},
     InvalidInputError, "needs network(s) ['value']"),
    ("spec of another format", "toy", "task", "red", toy_weights,
     lambda: {**toy_spec(), "format": "onnx"}, InvalidInputError, "format must be"),
    ("spec with an unknown key", "toy", "task", "red", toy_weights,
     lambda: {**toy_spec(), "pickle": True}, InvalidInputError, "unknown key(s) ['pickle']"),
    ("weights missing a tensor", "toy", "task", "red",
     lambda: _weights_without("policy.conv.bias"), toy_spec, InvalidInputError,
     "missing ['policy.conv.bias']"),
    ("weights of the wrong shape", "toy", "task", "red",
     lambda: _weights_reshaped("value.output.weight", (1, 7)), toy_spec, InvalidInputError,
     "value.output.weight has shape [1, 7], the spec needs [1, 8]"),
    ("weights with NaN", "toy", "task", "red", _nan_weights, toy_spec, InvalidInputError,
     "NaN or infinity"),
    ("truncated safetensors", "toy", "task", "red", _truncated, toy_spec, InvalidInputError,
     "truncated"),
    ("absurd header length", "toy", "task", "red", _bad_header_length, toy_spec,
     InvalidInputError, "header length"),
    ("not safetensors at all", "toy", "task", "red", lambda: b"GIF89a" + bytes(100), toy_spec,
     InvalidInputError, "not safetensors"),
]


@pytest.mark.parametrize(
    ("env", "kind", "goal", "weights", "spec", "error", "message"),
    [c[1:] for c in CASES],
    ids=[c[0] for c in CASES],
)
def test_bad_registration_names_the_problem_and_writes_nothing(
    store: PolicyStore, env: str, kind: str, goal: str, weights: Any, spec: Any,
    error: type[Exception], message: str,
) -> None:
    before = _snapshot(store)
    with pytest.raises(error) as err:
        store.register(env, kind, goal, weights(), spec(), actor="t")
    assert message in str(err.value)
    assert _snapshot(store) == before


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_a_pickle_is_refused_without_being_unpickled(
    store: PolicyStore, tmp_path: Path, protocol: int
) -> None:
    marker = tmp_path / "was-unpickled"
    payload = pickle.dumps({"policy.output.weight": _Bomb(str(marker))}, protocol=protocol)
    before = _snapshot(store)
    with pytest.raises(InvalidInputError, match=r"Python pickle\. Pickles are never loaded"):
        store.register("toy", "task", "red", payload, toy_spec(), actor="t")
    assert not marker.exists()
    assert _snapshot(store) == before
    # The bomb is real: unpickling it does write the marker.
    pickle.loads(payload)
    assert marker.read_text() == "unpickled!"


def test_torch_save_zip_is_refused(store: PolicyStore, tmp_path: Path) -> None:
    import torch

    path = tmp_path / "w.pt"
    torch.save({"x": torch.zeros(2)}, path)
    with pytest.raises(InvalidInputError, match="zip archive"):
        store.register("toy", "task", "red", path.read_bytes(), toy_spec(), actor="t")


def test_a_header_that_lies_about_its_offsets_is_refused(store: PolicyStore) -> None:
    good = toy_weights()
    (n,) = struct.unpack("<Q", good[:8])
    header = json.loads(good[8 : 8 + n])
    name = next(k for k in header if k != "__metadata__")
    header[name]["data_offsets"][1] += 4
    raw = json.dumps(header).encode()
    forged = struct.pack("<Q", len(raw)) + raw + good[8 + n :]
    with pytest.raises(InvalidInputError, match="weights"):
        store.register("toy", "task", "red", forged, toy_spec(), actor="t")


@pytest.mark.parametrize(("call", "field"), [
    (lambda s: s.get_environment("x\x00"), "name"),
    (lambda s: s.list_versions(env="toy\x00"), "env"),
    (lambda s: s.resolve("toy/task/red", "prod\x00uction"), "alias"),
    (lambda s: s.get_version("toy/task/red@1099511627776"), "version"),
    (lambda s: s.get_version("toy/task/red@18446744073709551616"), "version"),
    (lambda s: s.list_versions(env="toy", limit=18446744073709551616), "limit"),
])
def test_values_no_database_holds_are_bad_input_not_an_outage(store: PolicyStore, call: Any,
                                                              field: str) -> None:
    store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="t")
    with pytest.raises(InvalidInputError) as caught:
        call(store)
    assert caught.value.field == field
    assert store.get_version("toy/task/red@1").number == 1  # the store still answers
