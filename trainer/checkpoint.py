"""Checkpoints: where a training run saves its state, so that a killed run (a machine stopped, a
session over) resumes from its last save instead of from scratch, and ends with the same weights,
bit for bit, as the run that was never stopped.

A checkpoint is one safetensors file: the tensors (network weights, Adam's moments, the torch
generator's state) as tensors, everything else (episode log, update history, attempt, numpy
generator states) as JSON in the header's ``__metadata__`` under ``coexist.checkpoint``. Loading
it runs no code: there is no pickle and no ``torch.load``. The file is written to a temporary name
and renamed, so a crash mid-write leaves the previous save.

**Environments are not saved.** A run saves between two updates, and a rollout ends at the end of
an episode, so what the environment carries into the next rollout is only its random streams: the
numpy, Python and torch generators reachable from the environment object (the env, its wrappers,
its partners' action samplers). :func:`random_streams` takes them, by attribute path, just before
the reset that starts the next rollout's first episode; on resume :func:`restore_random_streams`
puts them into a freshly built environment and the reset is done again. The observation it gives
must equal the saved one, or the resume stops with a :class:`CheckpointError` (an environment
whose episodes depend on more than its random streams cannot be resumed this way). A rollout cut
by a full buffer (an episode longer than ``buffer_size``) ends mid-episode: that update saves
nothing, the next one does.
"""

from __future__ import annotations

import base64
import json
import os
import random
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save as save_tensors

FORMAT = "coexist.checkpoint/2"
"""The ``format`` of every checkpoint this module writes; a file without it is not resumed."""

_META_KEY = "coexist.checkpoint"


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: unreadable, another format, or an environment that
    does not come back to the saved state."""


@dataclass
class Saved:
    """What a checkpoint holds: its JSON state and its tensors."""

    state: dict[str, Any]
    tensors: dict[str, torch.Tensor]


@dataclass
class Checkpoint:
    """One run's (or one seed's) checkpoint file."""

    path: Path
    every_s: float = 300.0
    """Seconds between saves (the first after ``every_s``)."""
    tag: str = ""
    """What the file belongs to (a job's fingerprint): a file with another tag is ignored."""
    writer: str = ""
    """Who saves (the trainer's code revision): a resumed run records whose save it continued."""

    def load(self) -> Saved | None:
        """The saved state, if there is one for this tag; a :class:`CheckpointError` if the file
        is not a checkpoint of this format."""
        if not self.path.exists():
            return None
        try:
            with safe_open(str(self.path), framework="pt") as f:
                meta = f.metadata() or {}
                tensors = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118
        except Exception as exc:  # safetensors raises its own error types for a bad header
            raise CheckpointError(f"{self.path} is not a checkpoint: {exc}") from None
        if _META_KEY not in meta:
            raise CheckpointError(f"{self.path} is a safetensors file without a checkpoint's state")
        state = json.loads(meta[_META_KEY])
        if state.get("format") != FORMAT:
            raise CheckpointError(f"{self.path} is a checkpoint of format {state.get('format')!r}, "
                                  f"not {FORMAT!r}")
        return Saved(state, tensors) if state.get("tag") == self.tag else None

    def progress(self, recent: int = 500) -> dict[str, Any] | None:
        """Where the saved run stands, for a status line: the episode it resumes at, the attempt
        (1-based), its completion rate over its last ``recent`` episodes, when it was saved."""
        try:
            saved = self.load()
        except Exception as exc:  # a status line names it; the run itself would fail on it
            return {"error": f"{type(exc).__name__}: {exc}"}
        if saved is None:
            return None
        state = saved.state
        out: dict[str, Any] = {"attempt": int(state.get("attempt", 0)) + 1, "episode": 0,
                               "saved_at": self.path.stat().st_mtime}
        runner = state.get("runner")
        if runner is not None:  # else a marker between attempts: the next one starts afresh
            done = runner["log"]["completed"]
            out |= {"episode": len(done), "env_steps": int(runner["env_steps"]),
                    "recent_episodes": min(recent, len(done)),
                    "recent_completion": float(np.mean(done[-recent:])) if done else 0.0}
        return out

    def save(self, state: dict[str, Any], tensors: dict[str, torch.Tensor] | None = None) -> None:
        """Write ``state`` (JSON-able) and ``tensors`` atomically."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        header = {**state, "format": FORMAT, "tag": self.tag, "writer": self.writer}
        plain = {name: t.detach().contiguous().clone() for name, t in (tensors or {}).items()}
        data = save_tensors(plain, metadata={_META_KEY: json.dumps(header)})
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, self.path)

    def remove(self) -> None:
        """The run ended: its saves are no longer needed."""
        self.path.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------
# Random streams


def random_streams(obj: Any) -> dict[str, Any]:
    """Every random generator reachable from ``obj``'s attributes, containers and closures, by
    path, as JSON: numpy ``Generator`` and ``RandomState``, ``random.Random``, ``torch.Generator``.
    A generator reached by two paths is taken once, at the first."""
    found: dict[str, Any] = {}
    _walk(obj, "", set(), found, 0)
    return {path: _stream_state(stream) for path, stream in found.items()}


def restore_random_streams(obj: Any, streams: dict[str, Any]) -> None:
    """Set the generators of ``obj`` (built as the saved one was) to ``streams``."""
    found: dict[str, Any] = {}
    _walk(obj, "", set(), found, 0)
    if set(found) != set(streams):
        missing, extra = sorted(set(streams) - set(found)), sorted(set(found) - set(streams))
        raise CheckpointError("the environment's random streams are not the saved ones "
                              f"(saved only: {missing[:5]}, here only: {extra[:5]})")
    for path, stream in found.items():
        _set_stream_state(stream, streams[path], path)


def reset_as_saved(env: Any, streams: dict[str, Any], saved_observation: torch.Tensor) -> np.ndarray:
    """Put ``streams`` back into ``env`` and do the reset that began the saved episode again; its
    observation, which must be the saved one (else a :class:`CheckpointError`)."""
    restore_random_streams(env, streams)
    observation = np.array(env.reset(), dtype=np.float32)
    if not np.array_equal(observation, saved_observation.numpy()):
        raise CheckpointError("the environment does not come back to the saved episode from its "
                              "random streams; this checkpoint cannot resume it (delete it to "
                              "start the job afresh)")
    return observation


_STREAMS = (np.random.Generator, np.random.RandomState, random.Random, torch.Generator)
_LEAVES = (str, bytes, int, float, complex, bool, type(None), np.ndarray, np.generic, torch.Tensor,
           types.ModuleType, type, types.BuiltinFunctionType, types.BuiltinMethodType)
_MAX_DEPTH = 40


def _walk(obj: Any, path: str, seen: set[int], found: dict[str, Any], depth: int) -> None:
    if isinstance(obj, _LEAVES) or id(obj) in seen or depth > _MAX_DEPTH:
        return
    seen.add(id(obj))
    if isinstance(obj, _STREAMS):
        found[path] = obj
        return
    children: list[tuple[str, Any]]
    if isinstance(obj, dict):
        children = [(f"[{k!r}]", v) for k, v in obj.items()]
    elif isinstance(obj, list | tuple):
        children = [(f"[{i}]", v) for i, v in enumerate(obj)]
    elif isinstance(obj, types.FunctionType):
        children = [(f".<cell {i}>", c.cell_contents) for i, c in enumerate(obj.__closure__ or ())
                    if _has_contents(c)]
    elif isinstance(obj, types.MethodType):
        children = [(".__self__", obj.__self__)]
    else:
        children = [(f".{k}", v) for k, v in getattr(obj, "__dict__", {}).items()]
        for cls in type(obj).__mro__:
            for slot in getattr(cls, "__slots__", ()):
                if isinstance(slot, str) and slot != "__dict__" and hasattr(obj, slot):
                    children.append((f".{slot}", getattr(obj, slot)))
    for name, child in children:
        _walk(child, path + name, seen, found, depth + 1)


def _has_contents(cell: Any) -> bool:
    try:
        cell.cell_contents  # noqa: B018
    except ValueError:  # an empty cell
        return False
    return True


def _stream_state(stream: Any) -> dict[str, Any]:
    if isinstance(stream, np.random.Generator):
        return {"kind": "numpy", "state": _jsonable(stream.bit_generator.state)}
    if isinstance(stream, np.random.RandomState):
        return {"kind": "numpy-legacy", "state": _jsonable(stream.get_state(legacy=False))}
    if isinstance(stream, random.Random):
        version, internal, gauss = stream.getstate()
        return {"kind": "python", "state": [version, list(internal), gauss]}
    state = stream.get_state().numpy().tobytes()
    return {"kind": "torch", "state": base64.b64encode(state).decode("ascii")}


def _set_stream_state(stream: Any, saved: dict[str, Any], path: str) -> None:
    kind = saved.get("kind")
    expected = {np.random.Generator: "numpy", np.random.RandomState: "numpy-legacy",
                random.Random: "python", torch.Generator: "torch"}
    if kind != next(v for t, v in expected.items() if isinstance(stream, t)):
        raise CheckpointError(f"the random stream at {path!r} is not of the saved kind {kind!r}")
    if kind == "numpy":
        stream.bit_generator.state = _from_jsonable(saved["state"])
    elif kind == "numpy-legacy":
        stream.set_state(_from_jsonable(saved["state"]))
    elif kind == "python":
        version, internal, gauss = saved["state"]
        stream.setstate((version, tuple(internal), gauss))
    else:
        raw = np.frombuffer(base64.b64decode(saved["state"]), dtype=np.uint8).copy()
        stream.set_state(torch.from_numpy(raw))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return {"__ndarray__": value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _from_jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        if "__ndarray__" in value:
            return np.asarray(value["__ndarray__"], dtype=value["dtype"])
        return {k: _from_jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_jsonable(v) for v in value]
    return value


# ---------------------------------------------------------------------------------------------
# Helpers for the trainers' states


def generator_tensor(generator: torch.Generator) -> torch.Tensor:
    """A torch generator's state as a tensor to save."""
    return generator.get_state().clone()


def history_to_json(history: list[dict[str, float]]) -> list[dict[str, Any]]:
    """An update history (floats, some NaN) as JSON that reads back to the same floats."""
    return [{k: (v if np.isfinite(v) else repr(float(v))) for k, v in row.items()} for row in history]


def history_from_json(rows: list[dict[str, Any]]) -> list[dict[str, float]]:
    return [{k: float(v) for k, v in row.items()} for row in rows]


def run_tensors(module: Any, optimizer: torch.optim.Optimizer,
                    generator: torch.Generator) -> dict[str, torch.Tensor]:
    """A PPO run's networks, Adam's per-parameter state and its minibatch generator, as tensors
    (what :func:`resume_run` loads back)."""
    tensors = {f"module.{name}": t for name, t in module.state_dict().items()}
    for index, values in optimizer.state_dict()["state"].items():
        tensors |= {f"optimizer.{index}.{key}": t for key, t in values.items()}
    return tensors | {"generator": generator_tensor(generator)}


def resume_run(saved: Saved, module: Any, optimizer: torch.optim.Optimizer, generator: torch.Generator,
               runner: Any) -> tuple[list[dict[str, float]], list[dict[str, Any]]]:
    """Load a save into a freshly built PPO run (``runner``: its rollout collector, which restores
    its own env and streams); (history, resumed records)."""
    t = saved.tensors
    module.load_state_dict({k[len("module."):]: v for k, v in t.items() if k.startswith("module.")})
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in t.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": optimizer.state_dict()["param_groups"]})
    generator.set_state(t["generator"])
    runner.resume(saved.state["runner"], t)
    resumed = [*saved.state.get("resumed", []),
               {"episode": len(runner.log.returns), "env_steps": runner.env_steps,
                "saved_by": saved.state.get("writer", "")}]
    return history_from_json(saved.state["history"]), resumed
