"""Where the stacked forwards run: torch (:mod:`policy_store.networks.stacked`) or ONNX Runtime.

:class:`OnnxStackedPolicies` does what :class:`~policy_store.networks.stacked.StackedPolicies` does — the
``head`` sub-network of G policies of one spec as one forward, logits (G, B, out) — as an ONNX
graph run by ONNX Runtime. The graph is written here, node by node, from the spec and the
policies' tensors as the store loaded them (verified safetensors, the one format of record); it
exists in memory only, a cache of the weights in another form, and no graph is ever read from
outside. The batch dimension B is dynamic.

:func:`resolve_backend` turns the ``backend`` setting into the backend that runs: ``auto`` is
ONNX Runtime when it is installed (the ``compiled`` extra), torch otherwise.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any, TypeAlias

import numpy as np
import torch

from policy_store.networks import NetworkSpec
from policy_store.networks.stacked import StackedPolicies

BACKENDS = ("auto", "torch", "onnxruntime")
OPSET = 17
IR_VERSION = 8  # the IR version that goes with opset 17


class BackendUnavailableError(RuntimeError):
    """The configured backend cannot run here (its package is not installed)."""


def onnxruntime_available() -> bool:
    """Whether ``onnxruntime`` and ``onnx`` import (checked on every call: cheap once imported)."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(setting: str) -> str:
    """The backend a setting means: ``"torch"`` or ``"onnxruntime"``.

    ``auto`` is onnxruntime when it imports, else torch; ``onnxruntime`` when it does not import
    is a :class:`BackendUnavailableError` naming the extra to install.
    """
    if setting not in BACKENDS:
        raise ValueError(f"unknown backend {setting!r}; known: {', '.join(BACKENDS)}")
    if setting == "torch":
        return "torch"
    if onnxruntime_available():
        return "onnxruntime"
    if setting == "auto":
        return "torch"
    raise BackendUnavailableError(
        "backend 'onnxruntime' needs the 'compiled' extra (onnxruntime and onnx), which is not "
        "installed: pip install 'coexist-policies[compiled]', or use --backend torch")


def make_stack(spec: NetworkSpec, tensors: Sequence[dict[str, np.ndarray]], head: str,
               backend: str, threads: int = 1) -> Stack:
    """The stacked ``head`` of ``tensors`` on a resolved backend (see :func:`resolve_backend`)."""
    if backend == "torch":
        return StackedPolicies(spec, tensors, head)
    if backend == "onnxruntime":
        return OnnxStackedPolicies(spec, tensors, head, threads=threads)
    raise ValueError(f"not a resolved backend: {backend!r} (torch or onnxruntime)")


class OnnxStackedPolicies:
    """The ``head`` sub-network of G policies with identical specs, as one ONNX Runtime session.

    The same computation as :class:`~policy_store.networks.stacked.StackedPolicies`: an MLP's first
    layer is one GEMM against the G weight matrices side by side; a conv_mlp's G filter banks are one
    convolution of G·C_out channels; every later layer is one batched MatMul over the G policies.
    """

    def __init__(self, spec: NetworkSpec, tensors: Sequence[dict[str, np.ndarray]], head: str,
                 *, threads: int = 1) -> None:
        if not tensors:
            raise ValueError("nothing to stack")
        net = spec.networks[head]
        if net.architecture not in ("mlp", "conv_mlp"):
            raise ValueError(f"architecture {net.architecture!r} cannot be stacked")
        self.spec, self.head, self.count = spec, head, len(tensors)
        self.input_size = spec.input_size
        model, self.nbytes = _graph(spec, tensors, head)
        self._session = _session(model, threads)
        self._input = self._session.get_inputs()[0].name
        self._outputs = [self._session.get_outputs()[0].name]
        self._run = self._session.run

    def forward_shared(self, x: torch.Tensor) -> torch.Tensor:
        """Every policy on the same B observations: x (B, *input) → logits (G, B, out)."""
        return self.forward(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, *input) float32 → logits (G, B, out) float32, ORT's output array without a copy."""
        arr = x.numpy().reshape(x.shape[0], self.input_size)
        return torch.from_numpy(self._run(self._outputs, {self._input: arr})[0])


Stack: TypeAlias = StackedPolicies | OnnxStackedPolicies
"""A stacked forward of either backend: ``forward``, ``count``, ``spec``, ``head``, ``nbytes``."""


def _graph(spec: NetworkSpec, tensors: Sequence[dict[str, np.ndarray]], head: str) -> tuple[Any, int]:
    """The ONNX model of the stacked forward, and the bytes of its weights."""
    from onnx import TensorProto, helper, numpy_helper

    net = spec.networks[head]
    count = len(tensors)
    act = "Tanh" if spec.activation == "tanh" else "Relu"
    nodes: list[Any] = []
    inits: list[Any] = []
    names = (f"t{i}" for i in itertools.count())

    def stack(name: str) -> np.ndarray:
        return np.stack([np.asarray(t[f"{head}.{name}"], dtype=np.float32) for t in tensors])

    def const(value: np.ndarray, dtype: Any = np.float32) -> str:
        name = next(names)
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value, dtype=dtype), name))
        return name

    def node(op: str, inputs: list[str], **attrs: Any) -> str:
        out = next(names)
        nodes.append(helper.make_node(op, inputs, [out], **attrs))
        return out

    def to_stacked(h: str, width: int) -> str:
        """(B, G·width) or (B, G·C, H, W) → (G, B, width); 0 in a shape copies B."""
        h = node("Reshape", [h, const(np.array([0, count, width]), np.int64)])
        return node("Transpose", [h], perm=[1, 0, 2])

    # Layers in (in, out) layout: x (.., in) @ W gives (.., out).
    layers = [(stack(f"hidden.{i}.weight").transpose(0, 2, 1), stack(f"hidden.{i}.bias"))
              for i in range(len(net.hidden))]
    layers.append((stack("output.weight").transpose(0, 2, 1), stack("output.bias")))
    activated = [True] * len(net.hidden) + [False]
    h = "x"
    if net.architecture == "conv_mlp":
        c, hh, ww = spec.input_shape
        w = stack("conv.weight")  # (G, C_out, C, k, k) → one conv of G·C_out channels
        pad = net.conv_kernel // 2
        h = node("Reshape", ["x", const(np.array([0, c, hh, ww]), np.int64)])
        h = node("Conv", [h, const(w.reshape(-1, *w.shape[2:])), const(stack("conv.bias").reshape(-1))],
                 kernel_shape=[net.conv_kernel] * 2, pads=[pad] * 4)
        # (B, G·C_out, H, W) → (G, B, C_out·H·W), channel-major as the single module flattens.
        h = to_stacked(node(act, [h]), net.conv_channels * hh * ww)
    else:
        # The first layer reads the same observation for every policy: one GEMM, (in, G·out).
        weight, bias = layers.pop(0)
        width = weight.shape[2]
        h = node("Gemm", ["x", const(weight.transpose(1, 0, 2).reshape(weight.shape[1], -1)),
                          const(bias.reshape(-1))])
        if activated.pop(0):
            h = node(act, [h])
        h = to_stacked(h, width)
    for (weight, bias), activate in zip(layers, activated, strict=True):
        h = node("Add", [node("MatMul", [h, const(weight)]), const(bias[:, None, :])])
        if activate:
            h = node(act, [h])
    nodes[-1].output[0] = "logits"
    graph = helper.make_graph(
        nodes, f"coexist_stacked_{head}",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", spec.input_size])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [count, "B", net.output])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="coexist", ir_version=IR_VERSION)
    nbytes = sum(math.prod(t.dims) * 4 for t in inits if t.data_type == TensorProto.FLOAT)
    return model, nbytes


def _session(model: Any, threads: int) -> Any:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # warnings about these small graphs are not the operator's
    return ort.InferenceSession(model.SerializeToString(), options,
                                providers=["CPUExecutionProvider"])
