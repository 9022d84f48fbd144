"""Seed-batched PPO: the K seeds of one job trained together in one process, each its own run.

The paper trains every policy on ten seeds. Trained one after another, each seed pays for its own
small matrix products, one observation (rollouts) or one minibatch (updates) at a time; batched,
the K seeds' policy and value networks are stacked on a leading seed axis and every product is
one batched call (PureJaxRL's ``vmap`` over seeds, written out for torch and numpy):

- **Rollouts.** K learner environments step in lockstep; one stacked numpy forward gives every
  seed's logits and value for its current observation. A seed that has collected its rollout
  waits (its slot is computed and ignored) until every seed has.
- **Updates.** Minibatch ``j`` of every seed is one stacked forward (batched matmul, the
  convolutions as one grouped ``conv2d``), one backward of the sum of the seeds' losses, and one
  Adam step over the stacked parameters. The seeds' losses share no parameter, so each seed's
  gradient is its own loss's. Rollouts differ in length, so a seed's last minibatch of an epoch
  may be short and it may have fewer minibatches than another: a mask keeps the padding out of
  its means, and a seed without a minibatch at step ``j`` takes no Adam step (Adam's moments and
  step count are per seed), no clip (the gradient norm is clipped per seed).

What stays per seed, so that a seed's result does not depend on which seeds share its batch
(``tests/trainer/test_batched.py`` checks it to 1e-6): its initial weights (``init_network`` with
its seed, as the unbatched trainer), its action and minibatch generators, its environment, rollout
buffer, advantages, entropy schedule, restart rule and episode log. Each seed's result is a
:class:`trainer.ppo.TrainResult`, registered as its own version.

One module, as ``trainer/ppo.py`` is one: the batched rollout, update and loop mirror the
unbatched ones part by part, and are read side by side with them.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from policy_store.networks import NetworkSpec, build_loaded_module, parse_spec
from policy_store.networks.numpy_forward import im2col_index, sample_action
from trainer.checkpoint import (
    Checkpoint,
    Saved,
    generator_tensor,
    history_from_json,
    history_to_json,
    random_streams,
    reset_as_saved,
    restore_random_streams,
)
from trainer.config import check_device_name
from trainer.ppo import EpisodeLog, LearnerEnv, PPOConfig, Rollout, TrainResult, compute_gae, init_network
from trainer.restarts import RestartRule
from trainer.sparse_conv import StackedSparseConvolution

SeedProgress = Callable[[int, dict[str, float]], None]
"""Progress: (index of the seed in the batch, the same figures as ``trainer.ppo.train`` reports)."""


def resolve_device(name: str) -> torch.device:
    """The torch device a batch trains on; a ValueError when it is not there."""
    check_device_name(name)
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r}: torch sees no CUDA device on this machine "
                             f"(torch {torch.__version__}); train on 'cpu'")
        index = int(name.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA "
                             "device(s)")
    return torch.device(name)


# ---------------------------------------------------------------------------------------------
# K networks, stacked


class StackedNetworks:
    """The policy and value networks of K seeds in one ``(K, P)`` tensor, ``flat``: row s is seed
    s's P parameters, and each named parameter is a ``(K, *shape)`` leaf over its columns.

    On the CPU, ``numpy_forward`` reads numpy views of the same memory (the optimiser updates it in
    place), so the rollouts always act with the current weights without a copy. On another device
    (``device="cuda"``), or with ``rollouts="torch"``, the rollouts' forward is the torch one there,
    its outputs copied back.
    """

    def __init__(self, spec: NetworkSpec, modules: Sequence[Any], device: torch.device | None = None,
                 rollouts: str | None = None) -> None:
        self.spec = spec
        self.k = len(modules)
        self.device = device or torch.device("cpu")
        self.rollouts = rollouts or ("numpy" if self.device.type == "cpu" else "torch")
        if self.rollouts not in ("numpy", "torch") or (self.rollouts, self.device.type) == ("numpy", "cuda"):
            raise ValueError(f"rollouts must be 'numpy' (on the CPU) or 'torch', got {self.rollouts!r}")
        states = [m.state_dict_for_artifact() for m in modules]
        self._columns: dict[str, tuple[int, int, tuple[int, ...]]] = {}
        offset = 0
        for name, tensor in states[0].items():
            self._columns[name] = (offset, offset + tensor.numel(), tuple(tensor.shape))
            offset += tensor.numel()
        self.flat = torch.cat([torch.stack([s[n] for s in states]).reshape(self.k, -1)
                               for n in self._columns], 1).contiguous().to(self.device)
        self.flat.grad = torch.zeros_like(self.flat)
        # Each parameter is a leaf of its own whose memory is its columns of `flat`, and so is its
        # gradient: a backward accumulates straight into `flat.grad`, which the optimiser reads.
        # (Views taken inside the graph would give every backward a zero-filled (K, P) tensor
        # per parameter.)
        self._params: dict[str, torch.Tensor] = {}
        for n, (a, b, shape) in self._columns.items():
            leaf = self.flat[:, a:b].view(self.k, *shape).requires_grad_()
            leaf.grad = self.flat.grad[:, a:b].view(self.k, *shape)
            self._params[n] = leaf
        self._views: dict[str, np.ndarray] = {}
        if self.rollouts == "numpy":
            flat = self.flat.numpy()
            self._views = {n: flat[:, a:b].reshape(self.k, *shape)
                           for n, (a, b, shape) in self._columns.items()}
            assert all(np.shares_memory(v, flat) for v in self._views.values())
        self._tanh = spec.activation == "tanh"
        self._index: dict[str, np.ndarray] = {}
        for name, net in spec.networks.items():
            if net.architecture == "conv_mlp":
                c, h, w = spec.input_shape
                self._index[name] = im2col_index(c, h, w, net.conv_kernel)

    def param(self, name: str) -> torch.Tensor:
        """Parameter ``name`` of every seed, ``(K, *shape)``, in ``flat``'s memory (its gradient in
        ``flat.grad``'s)."""
        return self._params[name]

    def zero_grad(self) -> None:
        """Clear every gradient before a backward (one fill of ``flat.grad``)."""
        assert self.flat.grad is not None
        self.flat.grad.zero_()

    def backward(self, loss: torch.Tensor) -> None:
        """``loss.backward()`` into ``flat.grad``. Autograd accumulates into a leaf's existing
        gradient in place; it warns that these strided ones break its layout contract (they
        must, being columns of one buffer), and the check after it makes sure none was replaced."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout")
            loss.backward()
        assert self.flat.grad is not None
        memory = self.flat.grad.untyped_storage().data_ptr()
        for leaf in self._params.values():
            if leaf.grad is None or leaf.grad.untyped_storage().data_ptr() != memory:
                raise RuntimeError("a gradient left flat.grad: the stacked update would lose it")

    # -- torch, for the update ----------------------------------------------------------------

    def forward(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every sub-network's output for ``obs`` of shape ``(K, B, *input_shape)``: ``(K, B, out)``."""
        k, b = obs.shape[:2]
        out = {}
        for name, net in self.spec.networks.items():
            x = obs
            if net.architecture == "conv_mlp":
                c, h, w = self.spec.input_shape
                weight, bias = self.param(f"{name}.conv.weight"), self.param(f"{name}.conv.bias")
                channels = weight.shape[1]
                grouped = x.reshape(k, b, c, h, w).transpose(0, 1).reshape(b, k * c, h, w)
                y = F.conv2d(grouped, weight.reshape(k * channels, *weight.shape[2:]),
                             bias.reshape(-1), padding=net.conv_kernel // 2, groups=k)
                x = self._torch_act(y).reshape(b, k, channels * h * w).transpose(0, 1)
            out[name] = self._mlp(name, x.reshape(k, b, -1))
        return out

    def sparse_conv(self, rollouts: list[np.ndarray | None]) -> StackedSparseConvolution | None:
        """The rollouts' observations laid out for :meth:`forward_sparse`, when the policy and the
        value network start with the same convolution (the paper's grid networks), on the CPU
        (elsewhere the grouped ``conv2d`` of :meth:`forward` runs)."""
        policy, value = self.spec.networks["policy"], self.spec.networks["value"]
        if self.device.type != "cpu":
            return None
        if policy.architecture != "conv_mlp" or value.architecture != "conv_mlp" \
                or (policy.conv_kernel, policy.conv_channels) != (value.conv_kernel, value.conv_channels):
            return None
        return StackedSparseConvolution(rollouts, policy.conv_kernel)

    def forward_sparse(self, conv: StackedSparseConvolution, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """:meth:`forward` of every seed's samples ``idx`` (K, B), the two first convolutions as
        one stacked sparse product (their filters side by side)."""
        k, b = idx.shape
        weight = torch.cat([self.param("policy.conv.weight"), self.param("value.conv.weight")], 1)
        bias = torch.cat([self.param("policy.conv.bias"), self.param("value.conv.bias")], 1)
        features = self._torch_act(conv(idx, weight, bias))          # (K, B, 2·O, H, W)
        half = weight.shape[1] // 2
        return {"policy": self._mlp("policy", features[:, :, :half].reshape(k, b, -1)),
                "value": self._mlp("value", features[:, :, half:].reshape(k, b, -1))}

    def _mlp(self, name: str, x: torch.Tensor) -> torch.Tensor:
        layers = [*(f"hidden.{i}" for i in range(len(self.spec.networks[name].hidden))), "output"]
        for i, layer in enumerate(layers):
            weight, bias = self.param(f"{name}.{layer}.weight"), self.param(f"{name}.{layer}.bias")
            x = torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))
            if i < len(layers) - 1:
                x = self._torch_act(x)
        return x

    def _torch_act(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x) if self._tanh else torch.relu(x)

    # -- numpy, for the rollouts --------------------------------------------------------------

    def numpy_forward(self, name: str, obs: np.ndarray, seeds: slice = slice(None)) -> np.ndarray:
        """Sub-network ``name`` of the seeds ``seeds`` for one observation each: ``obs`` is
        ``(k, *input_shape)`` (k seeds), the result ``(k, out)``."""
        net = self.spec.networks[name]
        if self.rollouts == "torch":
            return self._torch_rollout(name, obs, seeds)
        v = self._views
        x = np.asarray(obs, dtype=np.float32)
        k = x.shape[0]
        if net.architecture == "conv_mlp":
            c, h, w = self.spec.input_shape
            pad = net.conv_kernel // 2
            padded = np.zeros((k, c, h + 2 * pad, w + 2 * pad), dtype=np.float32)
            padded[:, :, pad:pad + h, pad:pad + w] = x.reshape(k, c, h, w)
            patches = padded.reshape(k, -1)[:, self._index[name]]          # (k, c·kk, h·w)
            weight = v[f"{name}.conv.weight"][seeds]
            x = np.matmul(weight.reshape(k, weight.shape[1], -1), patches)
            x = self._act(x + v[f"{name}.conv.bias"][seeds][:, :, None])
        x = x.reshape(k, -1)
        layers = [*(f"hidden.{i}" for i in range(len(net.hidden))), "output"]
        for i, layer in enumerate(layers):
            x = np.matmul(v[f"{name}.{layer}.weight"][seeds], x[:, :, None])[:, :, 0] \
                + v[f"{name}.{layer}.bias"][seeds]
            if i < len(layers) - 1:
                x = self._act(x)
        return x

    def _torch_rollout(self, name: str, obs: np.ndarray, seeds: slice) -> np.ndarray:
        """:meth:`numpy_forward` through :meth:`forward` on the networks' device."""
        x = torch.zeros((self.k, 1, *self.spec.input_shape), device=self.device)
        x[seeds, 0] = torch.as_tensor(np.asarray(obs, dtype=np.float32)).to(self.device)
        with torch.no_grad():
            out = self.forward(x)[name][:, 0]
        return out[seeds].cpu().numpy()

    def _act(self, x: np.ndarray) -> np.ndarray:
        return np.tanh(x) if self._tanh else np.maximum(x, 0.0)

    def value_of(self, seed: int, observation: np.ndarray) -> float:
        """Seed ``seed``'s critic on one observation."""
        return float(self.numpy_forward("value", observation[None], slice(seed, seed + 1))[0, 0])

    # -- per seed -------------------------------------------------------------------------------

    def load_seed(self, seed: int, module: Any) -> None:
        """Put ``module``'s weights into slot ``seed`` (a restarted attempt's fresh init)."""
        with torch.no_grad():
            for name, tensor in module.state_dict_for_artifact().items():
                self.param(name)[seed].copy_(tensor.to(self.device))

    def module_of(self, seed: int) -> Any:
        """A module holding a copy of slot ``seed``'s current weights."""
        return build_loaded_module(self.spec, {name: self.param(name)[seed].detach().cpu().clone()
                                               for name in self._columns})


class StackedAdam:
    """Adam over the rows of a ``(K, P)`` parameter tensor, one seed a row: ``torch.optim.Adam``
    itself (fused, as the unbatched trainer), each row a parameter of its own, so step counts and
    moments are per seed, and a seed left out of a step keeps both."""

    def __init__(self, flat: torch.Tensor, lr: float, eps: float, weight_decay: float) -> None:
        assert flat.grad is not None
        self.rows = [flat[i].requires_grad_() for i in range(flat.shape[0])]
        self.grads = [flat.grad[i] for i in range(flat.shape[0])]
        # contiguous rows, each its own parameter: a cache-sized sweep per seed
        self.optimizer = torch.optim.Adam(self.rows, lr=lr, eps=eps, weight_decay=weight_decay,
                                          fused=True)

    def reset_seed(self, seed: int) -> None:
        """Slot ``seed`` starts over (a restarted attempt): no moments, step 0."""
        self.optimizer.state.pop(self.rows[seed], None)

    def step(self, active: torch.Tensor) -> None:
        """One step for the seeds where ``active`` (bool, ``(K,)``) holds; the others are untouched."""
        for row, grad, on in zip(self.rows, self.grads, active.tolist(), strict=True):
            row.grad = grad if on else None
        self.optimizer.step()

    def steps(self) -> list[int]:
        """Each seed's Adam step count."""
        return [int(self.optimizer.state[r]["step"]) if r in self.optimizer.state else 0 for r in self.rows]


def clip_per_seed(flat: torch.Tensor, max_norm: float) -> torch.Tensor:
    """Clip each seed's gradient (a row of ``flat.grad``) to norm ``max_norm``, as
    ``clip_grad_norm_`` does for one network; returns the norms before clipping, ``(K,)``."""
    grad = flat.grad
    assert grad is not None
    norms = grad.norm(dim=1)
    grad.mul_((max_norm / (norms + 1e-6)).clamp(max=1.0)[:, None])
    return norms


# ---------------------------------------------------------------------------------------------
# One seed's run inside the batch


@dataclass
class _Seed:
    """One seed's run: what ``trainer.ppo._Runner`` holds for one unbatched run, plus its attempt."""

    env: LearnerEnv
    seed: int
    """The job's seed; attempt a trains with ``rule.seed(seed, a)``."""
    attempt: int = 0
    rng: np.random.Generator = field(init=False)
    generator: torch.Generator = field(init=False)
    observation: np.ndarray = field(init=False)
    log: EpisodeLog = field(default_factory=EpisodeLog)
    history: list[dict[str, float]] = field(default_factory=list)
    attempts: list[dict[str, Any]] = field(default_factory=list)
    env_steps: int = 0
    episode_return: float = 0.0
    episode_length: int = 0
    done: bool = False
    abandoned: bool = False
    started: float = 0.0
    # the rollout in flight
    buf: dict[str, np.ndarray] = field(default_factory=dict)
    n: int = 0
    finished: int = 0
    collecting: bool = False
    # checkpoints (trainer.checkpoint)
    resume_streams: dict[str, Any] | None = None
    """The env's streams before the reset of the episode in flight (None: cut by a full buffer)."""
    fresh_attempt: bool = False
    """The seed has just started an attempt (a restart) and has not collected yet."""
    resumed: list[dict[str, Any]] = field(default_factory=list)
    saved_done: bool = False

    def start(self, attempt_seed: int) -> None:
        """A fresh run with ``attempt_seed`` (as ``trainer.ppo.train`` starts one)."""
        self.rng = np.random.default_rng(attempt_seed)
        self.generator = torch.Generator().manual_seed(attempt_seed)
        self.observation = np.array(self.env.reset(seed=attempt_seed), dtype=np.float32)
        self.log, self.history = EpisodeLog(), []
        self.env_steps, self.episode_return, self.episode_length = 0, 0.0, 0
        self.started = time.perf_counter()


def train_batched(
    envs: Sequence[LearnerEnv],
    spec: dict[str, Any],
    config: PPOConfig,
    *,
    episodes: int,
    seeds: Sequence[int],
    rule: RestartRule | None = None,
    progress: SeedProgress | None = None,
    checkpoints: Sequence[Checkpoint | None] | None = None,
    device: str = "cpu",
) -> list[tuple[TrainResult, list[dict[str, Any]]]]:
    """Train one policy per seed, ``envs[i]`` being seed ``seeds[i]``'s learner environment.

    Returns, per seed, what ``trainer.restarts.train_with_restarts`` returns for it: the kept run and
    every attempt's record. Under ``rule`` an abandoned seed starts its next attempt in its slot
    while the others go on. With ``checkpoints`` (one per seed, or None for a seed without), each
    seed resumes from its own save and saves between updates, every ``every_s`` seconds; a
    seed's result is the same whether or not it was stopped and resumed, and whichever seeds
    share its batch. The files go once every seed has finished. ``device`` is where the stacked
    networks, their updates and their rollouts' forwards run (``cpu``, ``cuda``, ``cuda:N``); the
    environments step on the CPU.
    """
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    if len(envs) != len(seeds) or not seeds:
        raise ValueError("give one learner environment per seed, and at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must differ, got {list(seeds)}")
    saves: list[Checkpoint | None] = list(checkpoints) if checkpoints is not None else [None] * len(seeds)
    where = resolve_device(device)
    if len(saves) != len(seeds):
        raise ValueError("give one checkpoint (or None) per seed")
    parsed = parse_spec(spec)
    if set(parsed.networks) != {"policy", "value"}:
        raise ValueError("PPO needs a spec with a policy and a value network")
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        return _train(list(envs), parsed, config, episodes, list(seeds), rule, progress, saves, where)
    finally:
        torch.set_num_threads(threads)


def _train(envs: list[LearnerEnv], spec: NetworkSpec, config: PPOConfig, episodes: int,
           seeds: list[int], rule: RestartRule | None, progress: SeedProgress | None,
           saves: list[Checkpoint | None], device: torch.device
           ) -> list[tuple[TrainResult, list[dict[str, Any]]]]:
    k = len(seeds)
    attempts_allowed = rule.attempts if rule is not None else 1
    runs = [_Seed(env, seed) for env, seed in zip(envs, seeds, strict=True)]
    nets = StackedNetworks(spec, [init_network(spec, s) for s in seeds], device)
    adam = StackedAdam(nets.flat, config.learning_rate, 1e-5, config.weight_decay)
    for run in runs:
        run.start(run.seed)
    for i, save in enumerate(saves):
        saved = save.load() if save is not None else None
        if saved is not None and saved.state.get("seed") == runs[i].seed:
            _resume_seed(runs[i], i, saved, nets, adam, spec, rule)
    every = min((s.every_s for s in saves if s is not None), default=math.inf)
    last_save = time.perf_counter()
    shape = tuple(envs[0].observation_shape)
    while not all(r.done for r in runs):
        live = [i for i, r in enumerate(runs) if not r.done]
        for i in live:
            _begin_rollout(runs[i], config, shape)
        _collect(runs, nets, config, episodes)
        rollouts: dict[int, Rollout] = {i: _end_rollout(runs[i], nets, i, config) for i in live}
        coefs = torch.zeros(k)
        before = {}
        for i in live:
            r = runs[i]
            done_before = len(r.log.returns) - r.finished
            before[i] = done_before
            coefs[i] = config.entropy_coefficient(done_before, r.env_steps - len(rollouts[i].actions),
                                                  len(r.history))
        stats = _update(nets, adam, rollouts, config, coefs, {i: runs[i].generator for i in live}, k)
        for i in live:
            _after_update(runs[i], i, stats[i], float(coefs[i]), before[i], episodes, rule,
                          attempts_allowed, nets, adam, spec, progress)
        if time.perf_counter() - last_save >= every and not all(r.done for r in runs):
            for i, save in enumerate(saves):
                if save is not None:
                    _save_seed(runs[i], i, save, nets, adam)
            last_save = time.perf_counter()
    for save in saves:
        if save is not None:
            save.remove()
    results = []
    for i, r in enumerate(runs):
        module = nets.module_of(i)
        wall = time.perf_counter() - r.started
        results.append((TrainResult(module.eval(), spec.to_json(), r.log, r.history, r.env_steps, wall,
                                    r.abandoned, r.resumed), r.attempts))
    return results


def _begin_rollout(r: _Seed, config: PPOConfig, shape: tuple[int, ...]) -> None:
    cap = config.buffer_size
    r.buf = {"obs": np.zeros((cap, *shape), dtype=np.float32), "actions": np.zeros(cap, dtype=np.int64),
             "logprobs": np.zeros(cap, dtype=np.float32), "rewards": np.zeros(cap, dtype=np.float64),
             "values": np.zeros(cap, dtype=np.float64), "dones": np.zeros(cap, dtype=np.bool_)}
    r.n, r.finished, r.collecting = 0, 0, True
    r.resume_streams, r.fresh_attempt = None, False


def _collect(runs: list[_Seed], nets: StackedNetworks, config: PPOConfig, episodes: int) -> None:
    """Step every collecting seed's env in lockstep until each has its rollout (the rule of
    ``trainer.ppo._Runner.collect``: at least T steps, then to the episode's end, at most the
    buffer, or until the budget's episodes are done)."""
    observations = np.stack([r.observation for r in runs])
    while any(r.collecting for r in runs):
        logits = nets.numpy_forward("policy", observations)
        values = nets.numpy_forward("value", observations)[:, 0]
        for i, r in enumerate(runs):
            if not r.collecting:
                continue
            b, n = r.buf, r.n
            b["obs"][n] = r.observation
            b["values"][n] = values[i]
            action, logprob = sample_action(logits[i], r.rng)
            next_obs, reward, terminated, truncated, info = r.env.step(action)
            b["actions"][n], b["logprobs"][n] = action, logprob
            r.episode_return += reward
            r.episode_length += 1
            if truncated and not terminated:  # a time limit: the critic stands in for the future
                reward += config.gamma * nets.value_of(i, np.asarray(next_obs, dtype=np.float32))
            b["rewards"][n], b["dones"][n] = reward, terminated or truncated
            r.n = n = n + 1
            if b["dones"][n - 1]:
                r.log.returns.append(r.episode_return)
                r.log.lengths.append(r.episode_length)
                r.log.completed.append(bool(info.get("completed", False)))
                r.episode_return, r.episode_length = 0.0, 0
                r.finished += 1
                episodes_left = episodes - (len(r.log.returns) - r.finished)
                if n >= config.rollout_steps or r.finished >= episodes_left:
                    r.collecting = False
                    r.resume_streams = random_streams(r.env)  # where a checkpoint resumes
                next_obs = r.env.reset()
            if n >= config.buffer_size:
                r.collecting = False
            r.observation = np.array(next_obs, dtype=np.float32)
            observations[i] = r.observation


def _end_rollout(r: _Seed, nets: StackedNetworks, i: int, config: PPOConfig) -> Rollout:
    n, b = r.n, r.buf
    r.env_steps += n
    last_value = 0.0 if b["dones"][n - 1] else nets.value_of(i, r.observation)
    advantages, returns = compute_gae(b["rewards"][:n], b["values"][:n], b["dones"][:n], last_value,
                                      config.gamma, config.gae_lambda)
    rollout = Rollout(b["obs"][:n], b["actions"][:n], b["logprobs"][:n], advantages, returns)
    r.buf = {}
    return rollout


def _update(nets: StackedNetworks, adam: StackedAdam, rollouts: dict[int, Rollout], config: PPOConfig,
            coefs: torch.Tensor, generators: dict[int, torch.Generator], k: int
            ) -> dict[int, dict[str, float]]:
    """K epochs of stacked minibatch steps over every live seed's rollout (``trainer.ppo.update``
    per seed); each seed's last-epoch mean loss terms."""
    mb = config.minibatch_size
    sizes = {i: len(r.actions) for i, r in rollouts.items()}
    longest = max(sizes.values())
    shape = rollouts[next(iter(rollouts))].observations.shape[1:]
    device = nets.device
    obs = torch.zeros((k, longest, *shape), device=device)
    actions = torch.zeros((k, longest), dtype=torch.int64, device=device)
    old_logprobs, advantages, returns = (torch.zeros((k, longest), device=device) for _ in range(3))
    coefs = coefs.to(device)
    for i, r in rollouts.items():
        n = sizes[i]
        obs[i, :n] = torch.from_numpy(r.observations)
        actions[i, :n] = torch.from_numpy(r.actions)
        old_logprobs[i, :n] = torch.from_numpy(r.logprobs)
        advantages[i, :n] = torch.from_numpy(r.advantages)
        returns[i, :n] = torch.from_numpy(r.returns)
    sparse = nets.sparse_conv([rollouts[i].observations if i in rollouts else None for i in range(k)])
    steps = math.ceil(longest / mb)
    rows = torch.arange(k, device=device)[:, None]
    sums = torch.zeros((k, 5), dtype=torch.float64, device=device)
    counts = torch.zeros(k, device=device)
    for epoch in range(config.update_epochs):
        order = torch.zeros((k, steps * mb), dtype=torch.int64)
        valid = torch.zeros((k, steps * mb), dtype=torch.bool)
        for i, n in sizes.items():
            order[i, :n] = torch.randperm(n, generator=generators[i])
            valid[i, :n] = True
        for j in range(steps):
            idx, mask = order[:, j * mb:(j + 1) * mb], valid[:, j * mb:(j + 1) * mb]
            active = mask.any(1)
            if sparse is not None:
                out = nets.forward_sparse(sparse, idx.numpy())
            else:
                idx, mask = idx.to(device), mask.to(device)
                out = nets.forward(obs[rows, idx])
            terms = masked_ppo_loss(out["policy"], out["value"][..., 0], actions[rows, idx],
                                    old_logprobs[rows, idx], advantages[rows, idx], returns[rows, idx],
                                    mask, config, coefs)
            nets.zero_grad()
            nets.backward(terms[0].sum())
            clip_per_seed(nets.flat, config.max_grad_norm)
            adam.step(active)
            if epoch == config.update_epochs - 1:
                on = active.to(device)
                sums += torch.stack([t.detach() for t in terms[1:]], 1).double() * on[:, None]
                counts += on
    means = (sums / counts.clamp(min=1)[:, None]).cpu()
    names = ("pg_loss", "v_loss", "entropy", "approx_kl", "clip_fraction")
    return {i: dict(zip(names, means[i].tolist(), strict=True)) for i in rollouts}


def masked_ppo_loss(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
                    old_logprobs: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                    mask: torch.Tensor, config: PPOConfig, entropy_coefs: torch.Tensor
                    ) -> tuple[torch.Tensor, ...]:
    """``trainer.ppo.ppo_loss`` for each seed's minibatch at once, ``(K, B)`` inputs of which
    ``mask`` says what is data: per seed (loss, pg_loss, v_loss, entropy, approx_kl,
    clip_fraction), each ``(K,)``; a seed with no data has zeros."""
    w = mask.to(logits.dtype)
    count = w.sum(1)
    denom = count.clamp(min=1)

    def mean(x: torch.Tensor) -> torch.Tensor:
        return (x * w).sum(1) / denom

    logp_all = torch.log_softmax(logits, dim=-1)
    logprobs = logp_all.gather(2, actions[..., None])[..., 0]
    entropy = mean(-(logp_all.exp() * logp_all).sum(-1))
    if config.normalize_advantages:
        mu = mean(advantages)
        var = ((advantages - mu[:, None]) ** 2 * w).sum(1) / (count - 1).clamp(min=1)
        normalized = (advantages - mu[:, None]) / (var.sqrt()[:, None] + 1e-8)
        advantages = torch.where((count > 1)[:, None], normalized, advantages)
    log_ratio = logprobs - old_logprobs
    ratio = log_ratio.exp()
    pg_loss = mean(torch.max(-advantages * ratio,
                             -advantages * ratio.clamp(1 - config.clip_coef, 1 + config.clip_coef)))
    v_loss = mean((values - returns) ** 2)
    loss = pg_loss - entropy_coefs * entropy + config.value_coef * v_loss
    with torch.no_grad():
        approx_kl = mean((ratio - 1) - log_ratio)
        clip_fraction = mean(((ratio - 1).abs() > config.clip_coef).to(logits.dtype))
    return loss, pg_loss, v_loss, entropy, approx_kl, clip_fraction


def _after_update(r: _Seed, i: int, stats: dict[str, float], coef: float, done_before: int,
                  episodes: int, rule: RestartRule | None, attempts_allowed: int,
                  nets: StackedNetworks, adam: StackedAdam, spec: NetworkSpec,
                  progress: SeedProgress | None) -> None:
    """The seed's figures for this update, then its budget and its restart rule."""
    new_returns = r.log.returns[done_before:]
    new_completed = r.log.completed[done_before:]
    stats |= {
        "env_steps": float(r.env_steps), "episodes": float(len(r.log.returns)), "entropy_coef": coef,
        "mean_return": float(np.mean(new_returns)) if new_returns else float("nan"),
        "completion_rate": float(np.mean(new_completed)) if new_completed else float("nan"),
        "steps_per_s": r.env_steps / max(time.perf_counter() - r.started, 1e-9),
    }
    if rule is not None:
        stats["attempt"] = float(r.attempt + 1)
    r.history.append(stats)
    if progress is not None:
        progress(i, stats)
    attempt_seed = rule.seed(r.seed, r.attempt) if rule is not None else r.seed
    last = r.attempt == attempts_allowed - 1
    if rule is not None and not last and done_before < rule.by_episode:
        rate = rule.window_completion(r.log.completed)
        if rate is not None and rate < rule.min_completion:
            r.attempts.append(_attempt_record(r, attempt_seed, rule, abandoned=True))
            r.attempt += 1
            _start_attempt(r, i, nets, adam, spec, rule)
            return
    if len(r.log.returns) >= episodes:
        r.done = True
        r.attempts.append(_attempt_record(r, attempt_seed, rule, abandoned=False))


def _attempt_record(r: _Seed, attempt_seed: int, rule: RestartRule | None, abandoned: bool) -> dict[str, Any]:
    record: dict[str, Any] = {
        "attempt": r.attempt, "seed": attempt_seed, "episodes": len(r.log.returns),
        "env_steps": r.env_steps, "wall_time_s": round(time.perf_counter() - r.started, 3),
        "abandoned": abandoned,
    }
    if rule is not None:
        record["window_completion"] = rule.window_completion(r.log.completed)
    return record


def _start_attempt(r: _Seed, i: int, nets: StackedNetworks, adam: StackedAdam, spec: NetworkSpec,
                   rule: RestartRule) -> None:
    """Slot ``i`` starts the seed's attempt ``r.attempt`` afresh (a restart)."""
    nets.load_seed(i, init_network(spec, rule.seed(r.seed, r.attempt)))
    adam.reset_seed(i)
    r.resume_streams = random_streams(r.env)  # as the abandoned attempt left them
    r.fresh_attempt = True
    r.start(rule.seed(r.seed, r.attempt))


# ---------------------------------------------------------------------------------------------
# Checkpoints, one per seed (trainer.checkpoint)


def _save_seed(r: _Seed, i: int, save: Checkpoint, nets: StackedNetworks, adam: StackedAdam) -> None:
    """Seed ``i``'s state between two updates; nothing when its rollout was cut mid-episode, nor
    again once its finished state is saved."""
    if r.saved_done or (not r.done and r.resume_streams is None):
        return
    state: dict[str, Any] = {
        "seed": r.seed, "attempt": r.attempt, "attempts": r.attempts, "done": r.done,
        "abandoned": r.abandoned, "fresh_attempt": r.fresh_attempt,
        "history": history_to_json(r.history), "resumed": r.resumed,
        "wall_time_s": time.perf_counter() - r.started,
        "runner": {"log": r.log.to_json(), "env_steps": r.env_steps, "rng": dict(r.rng.bit_generator.state),
                   "env_streams": r.resume_streams},
    }
    tensors = {"params": nets.flat[i].detach().cpu(), "generator": generator_tensor(r.generator),
               "observation": torch.from_numpy(r.observation)}
    moments = adam.optimizer.state.get(adam.rows[i], {})
    tensors |= {f"adam.{key}": value.cpu() for key, value in moments.items()}
    save.save(state, tensors)
    r.saved_done = r.done


def _resume_seed(r: _Seed, i: int, saved: Saved, nets: StackedNetworks, adam: StackedAdam,
                 spec: NetworkSpec, rule: RestartRule | None) -> None:
    """Put seed ``i``'s save into its slot and its environment (``r`` has just been started)."""
    state, t = saved.state, saved.tensors
    r.attempt, r.attempts = int(state["attempt"]), list(state["attempts"])
    r.resumed = [*state.get("resumed", []), {"episode": len(state["runner"]["log"]["returns"]),
                                             "env_steps": int(state["runner"]["env_steps"]),
                                             "saved_by": state.get("writer", "")}]
    if state.get("fresh_attempt"):  # saved before the attempt's first rollout: start it again
        assert rule is not None
        restore_random_streams(r.env, state["runner"]["env_streams"])
        _start_attempt(r, i, nets, adam, spec, rule)
        r.started -= float(state["wall_time_s"])
        return
    r.start(rule.seed(r.seed, r.attempt) if rule is not None else r.seed)  # as its attempt began
    with torch.no_grad():
        nets.flat[i].copy_(t["params"].to(nets.device))
    moments = {key[len("adam."):]: value.to(nets.device).clone() for key, value in t.items()
               if key.startswith("adam.")}
    if moments:
        adam.optimizer.state[adam.rows[i]] = moments
    r.generator.set_state(t["generator"])
    runner = state["runner"]
    r.log = EpisodeLog.from_json(runner["log"])
    r.history = history_from_json(state["history"])
    r.env_steps = int(runner["env_steps"])
    r.rng.bit_generator.state = runner["rng"]
    r.started = time.perf_counter() - float(state["wall_time_s"])
    r.done, r.abandoned, r.saved_done = bool(state["done"]), bool(state["abandoned"]), bool(state["done"])
    if r.done:
        return
    r.observation = reset_as_saved(r.env, runner["env_streams"], t["observation"])
    r.resume_streams = runner["env_streams"]
