"""Network specs and every inference forward of them, in one package.

- :mod:`~policy_store.networks.spec`: the ``coexist.network/1`` JSON, parsed and checked; the
  tensors a spec's safetensors must hold; random weights for a spec (tests, benchmarks, the demo).
- :mod:`~policy_store.networks.modules`: the torch module of a spec, the reference forward.
- :mod:`~policy_store.networks.numpy_forward`: a numpy forward for one observation at a time
  (rollouts, the demo's human), cheaper than torch at batch size 1.
- :mod:`~policy_store.networks.stacked`: G policies of one spec as one batched torch forward
  (the service's engine).
- :mod:`~policy_store.networks.backends`: the same stacked forward as an ONNX graph run by ONNX
  Runtime, and the choice between the two.

Every forward is tested against the torch module. Two forwards live with their training code
instead, because they exist only to compute gradients the way one algorithm needs them: PPO's
minibatch forward of grid networks (``trainer.sparse_conv.GridForward``) and GPL's graph network
(``trainer.gpl.network``), a baseline the service never serves. The paper's choice of sizes
(``paper_spec``) is the trainer's (:mod:`trainer.architecture`).

This package imports only ``policy_store.errors``, numpy and (lazily, where a forward needs it)
torch and onnxruntime; ``import policy_store.networks`` itself imports neither.
"""

from policy_store.networks.modules import build_loaded_module, build_module
from policy_store.networks.spec import (
    ACTIVATIONS,
    ARCHITECTURES,
    GPL_KEYS,
    HEAD_OUTPUTS,
    MAX_TENSOR_ELEMENTS,
    SPEC_FORMAT,
    NetworkSpec,
    SubnetSpec,
    check_against_environment,
    expected_tensors,
    gpl_tensors,
    init_tensors,
    parameter_count,
    parse_spec,
    required_networks,
    view_for,
)

__all__ = [
    "ACTIVATIONS", "ARCHITECTURES", "GPL_KEYS", "HEAD_OUTPUTS", "MAX_TENSOR_ELEMENTS", "SPEC_FORMAT",
    "NetworkSpec", "SubnetSpec", "build_loaded_module", "build_module", "check_against_environment",
    "expected_tensors", "gpl_tensors", "init_tensors", "parameter_count", "parse_spec",
    "required_networks", "view_for",
]
