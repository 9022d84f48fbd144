"""Network specs: the JSON that says which architecture a set of weights belongs to.

The architecture always comes from this code, never from the artifact: a spec names one of the
paper's building blocks (an MLP, or one 3×3 convolution followed by an MLP for grid observations)
and its sizes; :func:`expected_tensors` says exactly which tensors a safetensors file must hold
for it, and :func:`~policy_store.networks.modules.build_module` builds the torch module those
tensors load into.
The format is documented for operators in ``docs/artifact-format.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from policy_store.errors import InvalidInputError

SPEC_FORMAT = "coexist.network/1"
ARCHITECTURES = ("mlp", "conv_mlp", "gpl")
ACTIVATIONS = ("tanh", "relu")
# Which sub-networks each policy kind must have, and what its output must be sized by.
HEAD_OUTPUTS = {"policy": "action_count", "value": "one", "goal": "goal_count", "q": "action_count"}
# GPL's sizes beyond ``hidden`` and ``output`` (docs/artifact-format.md, "GPL").
GPL_KEYS = ("type_dim", "utility_hidden", "pair_rank", "model_hidden", "message_dim")
MAX_TENSOR_ELEMENTS = 50_000_000


@dataclass(frozen=True)
class SubnetSpec:
    """One sub-network (a trunk and its output layer) reading the whole observation."""

    architecture: str
    hidden: tuple[int, ...]
    output: int
    conv_channels: int = 0
    conv_kernel: int = 3
    type_dim: int = 0
    """GPL: size of the LSTM type vectors."""
    utility_hidden: tuple[int, ...] = ()
    """GPL: hidden layers of the individual and pairwise utility MLPs."""
    pair_rank: int = 0
    """GPL: rank K of the pairwise utility factorisation (each pair's |A|×|A| is a product of two |A|×K)."""
    model_hidden: tuple[int, ...] = ()
    """GPL: hidden layers of the agent model's edge and node MLPs."""
    message_dim: int = 0
    """GPL: size of the agent model's edge messages."""


@dataclass(frozen=True)
class NetworkSpec:
    """A parsed, validated network spec."""

    input_shape: tuple[int, ...]
    activation: str
    networks: dict[str, SubnetSpec]

    @property
    def input_size(self) -> int:
        """Number of floats in one flat observation."""
        return math.prod(self.input_shape)

    def to_json(self) -> dict[str, Any]:
        """The canonical JSON form (what the store records)."""
        nets: dict[str, Any] = {}
        for name, net in self.networks.items():
            entry: dict[str, Any] = {
                "architecture": net.architecture,
                "hidden": list(net.hidden),
                "output": net.output,
            }
            if net.architecture == "conv_mlp":
                entry["conv_channels"] = net.conv_channels
                entry["conv_kernel"] = net.conv_kernel
            if net.architecture == "gpl":
                entry |= {"type_dim": net.type_dim, "utility_hidden": list(net.utility_hidden),
                          "pair_rank": net.pair_rank, "model_hidden": list(net.model_hidden),
                          "message_dim": net.message_dim}
            nets[name] = entry
        return {
            "format": SPEC_FORMAT,
            "input_shape": list(self.input_shape),
            "activation": self.activation,
            "networks": nets,
        }


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise InvalidInputError(f"spec: {where} must be a positive integer, got {value!r}", where)
    return value


def _check_keys(obj: dict[str, Any], allowed: set[str], required: set[str], where: str) -> None:
    unknown = set(obj) - allowed
    if unknown:
        raise InvalidInputError(f"spec: unknown key(s) {sorted(unknown)} in {where}", where)
    missing = required - set(obj)
    if missing:
        raise InvalidInputError(f"spec: missing key(s) {sorted(missing)} in {where}", where)


def parse_spec(raw: Any) -> NetworkSpec:
    """Validate a spec (a dict, as read from JSON); an InvalidInputError names what is wrong."""
    if not isinstance(raw, dict):
        raise InvalidInputError("spec: must be a JSON object", "spec")
    _check_keys(raw, {"format", "input_shape", "activation", "networks"},
                {"format", "input_shape", "networks"}, "spec")
    if raw["format"] != SPEC_FORMAT:
        raise InvalidInputError(
            f"spec: format must be {SPEC_FORMAT!r}, got {raw['format']!r}", "spec.format"
        )
    shape = raw["input_shape"]
    if not isinstance(shape, list) or not shape:
        raise InvalidInputError("spec: input_shape must be a non-empty list", "spec.input_shape")
    input_shape = tuple(_positive_int(d, "spec.input_shape") for d in shape)
    activation = raw.get("activation", "tanh")
    if activation not in ACTIVATIONS:
        raise InvalidInputError(
            f"spec: activation must be one of {ACTIVATIONS}, got {activation!r}", "spec.activation"
        )
    nets = raw["networks"]
    if not isinstance(nets, dict) or not nets:
        raise InvalidInputError("spec: networks must be a non-empty object", "spec.networks")
    networks = {}
    for name, net in nets.items():
        if name not in HEAD_OUTPUTS:
            raise InvalidInputError(
                f"spec: unknown network {name!r}; known: {', '.join(HEAD_OUTPUTS)}",
                "spec.networks",
            )
        networks[name] = _parse_subnet(net, input_shape, f"spec.networks.{name}")
        if (name == "q") != (networks[name].architecture == "gpl"):
            raise InvalidInputError(f"spec: the gpl architecture belongs to network 'q' alone, "
                                    f"got {name!r} as {networks[name].architecture!r}",
                                    f"spec.networks.{name}")
    spec = NetworkSpec(input_shape, activation, networks)
    for name, shape_ in expected_tensors(spec).items():
        if math.prod(shape_) > MAX_TENSOR_ELEMENTS:
            raise InvalidInputError(f"spec: tensor {name} would be too large {shape_}", "spec")
    return spec


def _parse_subnet(net: Any, input_shape: tuple[int, ...], where: str) -> SubnetSpec:
    if not isinstance(net, dict):
        raise InvalidInputError(f"{where}: must be an object", where)
    if not isinstance(net.get("architecture"), str) or net["architecture"] not in ARCHITECTURES:
        raise InvalidInputError(f"{where}: architecture must be one of {ARCHITECTURES}", where)
    arch = net["architecture"]
    gpl_keys = set(GPL_KEYS) if arch == "gpl" else set()
    _check_keys(net, {"architecture", "hidden", "output", "conv_channels", "conv_kernel", *gpl_keys},
                {"architecture", "hidden", "output", *gpl_keys}, where)
    sizes = _sizes(net["hidden"], f"{where}.hidden")
    output = _positive_int(net["output"], f"{where}.output")
    if arch == "gpl":
        if "conv_channels" in net or "conv_kernel" in net:
            raise InvalidInputError(f"{where}: conv_* keys only belong to conv_mlp", where)
        return SubnetSpec(arch, sizes, output,
                          type_dim=_positive_int(net["type_dim"], f"{where}.type_dim"),
                          utility_hidden=_sizes(net["utility_hidden"], f"{where}.utility_hidden"),
                          pair_rank=_positive_int(net["pair_rank"], f"{where}.pair_rank"),
                          model_hidden=_sizes(net["model_hidden"], f"{where}.model_hidden"),
                          message_dim=_positive_int(net["message_dim"], f"{where}.message_dim"))
    if arch == "mlp":
        if "conv_channels" in net or "conv_kernel" in net:
            raise InvalidInputError(f"{where}: conv_* keys only belong to conv_mlp", where)
        return SubnetSpec(arch, sizes, output)
    if len(input_shape) != 3:
        raise InvalidInputError(
            f"{where}: conv_mlp needs a (channels, height, width) input_shape, got {input_shape}",
            where,
        )
    kernel = _positive_int(net.get("conv_kernel", 3), f"{where}.conv_kernel")
    if kernel % 2 == 0:
        raise InvalidInputError(f"{where}: conv_kernel must be odd ('same' padding)", where)
    channels = _positive_int(net.get("conv_channels", 16), f"{where}.conv_channels")
    return SubnetSpec(arch, sizes, output, channels, kernel)


def _sizes(value: Any, where: str) -> tuple[int, ...]:
    if not isinstance(value, list):
        raise InvalidInputError(f"{where} must be a list of layer sizes", where)
    return tuple(_positive_int(h, where) for h in value)


def _mlp_tensors(prefix: str, width: int, hidden: Sequence[int], output: int) -> dict[str, tuple[int, ...]]:
    """``prefix.hidden.{i}`` and ``prefix.output`` weights and biases of an MLP."""
    tensors: dict[str, tuple[int, ...]] = {}
    for i, size in enumerate(hidden):
        tensors[f"{prefix}.hidden.{i}.weight"] = (size, width)
        tensors[f"{prefix}.hidden.{i}.bias"] = (size,)
        width = size
    tensors[f"{prefix}.output.weight"] = (output, width)
    tensors[f"{prefix}.output.bias"] = (output,)
    return tensors


def gpl_tensors(name: str, net: SubnetSpec, input_size: int) -> dict[str, tuple[int, ...]]:
    """GPL's tensors: two type-inference nets (an encoder MLP into an LSTM cell each), the
    individual and pairwise utility MLPs and the agent model's edge and node MLPs."""
    t, a = net.type_dim, net.output
    tensors: dict[str, tuple[int, ...]] = {}
    for part in ("type_q", "type_model"):
        width = input_size
        for i, size in enumerate(net.hidden):
            tensors[f"{name}.{part}.encoder.{i}.weight"] = (size, width)
            tensors[f"{name}.{part}.encoder.{i}.bias"] = (size,)
            width = size
        tensors[f"{name}.{part}.lstm.weight_ih"] = (4 * t, width)
        tensors[f"{name}.{part}.lstm.weight_hh"] = (4 * t, t)
        tensors[f"{name}.{part}.lstm.bias_ih"] = (4 * t,)
        tensors[f"{name}.{part}.lstm.bias_hh"] = (4 * t,)
    tensors |= _mlp_tensors(f"{name}.individual", 2 * t, net.utility_hidden, a)
    tensors |= _mlp_tensors(f"{name}.pairwise", 3 * t, net.utility_hidden, a * net.pair_rank)
    tensors |= _mlp_tensors(f"{name}.model_edge", 2 * t, net.model_hidden, net.message_dim)
    tensors |= _mlp_tensors(f"{name}.model_node", t + net.message_dim, net.model_hidden, a)
    return tensors


def expected_tensors(spec: NetworkSpec) -> dict[str, tuple[int, ...]]:
    """Every tensor name the weights must hold, with its shape (PyTorch layout: out × in)."""
    tensors: dict[str, tuple[int, ...]] = {}
    for name, net in spec.networks.items():
        if net.architecture == "gpl":
            tensors |= gpl_tensors(name, net, spec.input_size)
            continue
        width = spec.input_size
        if net.architecture == "conv_mlp":
            c, h, w = spec.input_shape
            k = net.conv_kernel
            tensors[f"{name}.conv.weight"] = (net.conv_channels, c, k, k)
            tensors[f"{name}.conv.bias"] = (net.conv_channels,)
            width = net.conv_channels * h * w
        for i, size in enumerate(net.hidden):
            tensors[f"{name}.hidden.{i}.weight"] = (size, width)
            tensors[f"{name}.hidden.{i}.bias"] = (size,)
            width = size
        tensors[f"{name}.output.weight"] = (net.output, width)
        tensors[f"{name}.output.bias"] = (net.output,)
    return tensors


def parameter_count(spec: NetworkSpec) -> int:
    """Number of parameters a spec's weights hold."""
    return sum(math.prod(s) for s in expected_tensors(spec).values())


def required_networks(kind: str) -> dict[str, str]:
    """The sub-networks a policy kind must have, each mapped to what sizes its output."""
    return {
        "task": {"policy": "action_count", "value": "one"},
        "interaction": {"policy": "action_count"},
        "joint": {"policy": "action_count"},
        "goal_inference": {"goal": "goal_count"},
        "gpl": {"q": "action_count"},
    }[kind]


def view_for(kind: str) -> str:
    """Which observation view of the environment a policy kind reads."""
    return {
        "task": "task",
        "joint": "task",
        "interaction": "interaction",
        "goal_inference": "goal_inference",
        "gpl": "task",  # every agent present, each in its own task view
    }[kind]


def check_against_environment(
    spec: NetworkSpec,
    kind: str,
    observation_shapes: dict[str, tuple[int, ...]],
    action_count: int,
    goal_count: int,
) -> None:
    """Refuse a spec whose input or outputs disagree with the environment's declared sizes.

    A ``gpl`` network with a 1-D input reads each agent's coordinates instead of its task view
    (``trainer.gpl``, ``GPLConfig.observation``); their length follows the env's food count, which
    no declared view holds, so only its outputs are checked here."""
    if kind == "gpl" and len(spec.input_shape) == 1:
        _check_outputs(spec, kind, action_count, goal_count)
        return
    view = view_for(kind)
    declared = observation_shapes.get(view)
    if declared is None:
        raise InvalidInputError(f"the environment declares no {view!r} observation view", "spec")
    if tuple(declared) != spec.input_shape and math.prod(declared) != spec.input_size:
        raise InvalidInputError(
            f"spec: input_shape {list(spec.input_shape)} does not match the environment's "
            f"{view} view {list(declared)}",
            "spec.input_shape",
        )
    if any(n.architecture == "conv_mlp" for n in spec.networks.values()) and tuple(
        declared
    ) != spec.input_shape:
        raise InvalidInputError(
            f"spec: conv_mlp input_shape {list(spec.input_shape)} must equal the {view} view "
            f"{list(declared)} exactly",
            "spec.input_shape",
        )
    _check_outputs(spec, kind, action_count, goal_count)


def _check_outputs(spec: NetworkSpec, kind: str, action_count: int, goal_count: int) -> None:
    """The spec has the networks ``kind`` needs, and each outputs what the environment needs."""
    sizes = {"action_count": action_count, "one": 1, "goal_count": goal_count}
    needed = required_networks(kind)
    missing = set(needed) - set(spec.networks)
    if missing:
        raise InvalidInputError(
            f"spec: a {kind} policy needs network(s) {sorted(missing)}", "spec.networks"
        )
    allowed = {"goal_inference": {"goal"}, "gpl": {"q"}}.get(kind, {"policy", "value"})
    extra = set(spec.networks) - allowed
    if extra:
        raise InvalidInputError(
            f"spec: a {kind} policy has no network(s) {sorted(extra)}; allowed: {sorted(allowed)}",
            "spec.networks",
        )
    for name, net in spec.networks.items():
        want = sizes[HEAD_OUTPUTS[name]]
        if net.output != want:
            raise InvalidInputError(
                f"spec: network {name!r} outputs {net.output}, the environment needs {want} "
                f"({HEAD_OUTPUTS[name].replace('_', ' ')})",
                f"spec.networks.{name}.output",
            )


def init_tensors(spec: NetworkSpec, seed: int = 0) -> dict[str, Any]:
    """Random weights for ``spec`` (scaled normal, zero biases), as float32 numpy arrays.

    Used for tests, benchmarks and as a starting point; training initialises its own way.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in expected_tensors(spec).items():
        if name.endswith(".bias"):
            out[name] = np.zeros(shape, dtype=np.float32)
        else:
            fan_in = math.prod(shape[1:])
            out[name] = (rng.standard_normal(shape) / math.sqrt(fan_in)).astype(np.float32)
    return out
