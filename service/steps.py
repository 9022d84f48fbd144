"""The tensor work and the blending of prepared control steps, one step or many at once.

:meth:`service.engine.Engine.prepare` checks a request and resolves what it needs (policies
loaded, inputs as arrays): a :class:`Step`. :func:`forward` then runs the networks of any number
of steps, one stacked forward per distinct network — the steps that share a task policy, a
goal-inference model or an interaction set have their inputs concatenated along the batch axis
— and :func:`finish` blends each step's columns and builds its answer. One step alone is the
same path with batches of one, so an answer does not depend on what it was batched with beyond
floating-point rounding of the larger products.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from service.blending import Mode, blend_log_batch, blend_log_columns
from service.schema import ActRequest, ActResponse, OtherAgent, OtherResult


@dataclass(slots=True)
class Step:
    """One request, checked and resolved: its networks and its inputs as arrays."""

    request: ActRequest
    goals: tuple[str, ...]
    actions: int
    mode: Mode
    others: Sequence[OtherAgent]
    task: Any
    """The task policy's stack (``forward(x) -> (1, B, A)``)."""
    observation: np.ndarray
    """(1, *task_shape) float32."""
    goal_probs: np.ndarray
    """(others, G): the known or given beliefs; rows in ``inferred`` are filled by GI."""
    inferred: list[int]
    gi: Any | None
    histories: np.ndarray | None
    """(len(inferred), steps, *step_shape) float32 for the GI model."""
    interaction: Any | None
    """The :class:`service.engine._InteractionSet` or None (mode task, or nobody present)."""
    views: np.ndarray
    """(others, *interaction_shape) float32."""
    versions: dict[str, Any]
    skipped: list[str]


@dataclass(slots=True)
class _Outputs:
    task: torch.Tensor | None = None  # (A, 1)
    gi: np.ndarray | None = None  # (k, G) float64
    interaction: torch.Tensor | None = None  # (Gc, n, A)


def _run(stack: Any, inputs: list[np.ndarray]) -> list[torch.Tensor]:
    """``stack`` on every input (each (b_i, ...)) as one forward; the (G, b_i, out) slices."""
    if len(inputs) == 1:
        return [stack.forward(torch.from_numpy(inputs[0]))]
    out = stack.forward(torch.from_numpy(np.concatenate(inputs)))
    pieces, start = [], 0
    for x in inputs:
        pieces.append(out[:, start:start + len(x)])
        start += len(x)
    return pieces


def _grouped(nets: Sequence[Any]) -> dict[int, list[int]]:
    """Indices of the steps that use each distinct network (by identity; None: no network)."""
    groups: dict[int, list[int]] = {}
    for i, net in enumerate(nets):
        if net is not None:
            groups.setdefault(id(net), []).append(i)
    return groups


def forward(steps: Sequence[Step]) -> list[_Outputs]:
    """Every network the steps need, one forward per distinct network."""
    outputs = [_Outputs() for _ in steps]
    for members in _grouped([s.task for s in steps]).values():
        pieces = _run(steps[members[0]].task, [steps[i].observation for i in members])
        for i, logits in zip(members, pieces, strict=True):
            outputs[i].task = logits.reshape(steps[i].actions, 1)
    for members in _grouped([s.gi for s in steps]).values():
        histories = [steps[i].histories for i in members]
        pieces = _run(steps[members[0]].gi, histories)  # type: ignore[arg-type]
        for i, logits in zip(members, pieces, strict=True):
            outputs[i].gi = torch.softmax(logits, -1, dtype=torch.float64).numpy()[0]
    for members in _grouped([s.interaction for s in steps]).values():
        iset: Any = steps[members[0]].interaction
        pieces = _run(iset.stack, [steps[i].views for i in members])
        for i, logits in zip(members, pieces, strict=True):
            outputs[i].interaction = logits
    return outputs


def finish_many(steps: Sequence[Step], outputs: Sequence[_Outputs], rng: random.Random
                ) -> list[ActResponse]:
    """:func:`finish` for many steps: those that share an interaction set, a number of others
    and a mode are blended together, by :func:`service.blending.blend_log_batch`."""
    answers: list[ActResponse | None] = [None] * len(steps)
    groups: dict[tuple[int, int, Mode], list[int]] = {}
    for i, step in enumerate(steps):
        if step.interaction is not None and not step.request.explain:
            groups.setdefault((id(step.interaction), len(step.others), step.mode), []).append(i)
    for members in groups.values():
        if len(members) > 1:
            for i, answer in zip(members, _finish_group([steps[i] for i in members],
                                                        [outputs[i] for i in members], rng),
                                 strict=True):
                answers[i] = answer
    return [answer if answer is not None else finish(step, out, rng)
            for answer, step, out in zip(answers, steps, outputs, strict=True)]


def _finish_group(steps: Sequence[Step], outputs: Sequence[_Outputs], rng: random.Random
                  ) -> list[ActResponse]:
    first = steps[0]
    iset: Any = first.interaction
    actions = first.actions
    task = torch.stack([out.task.reshape(actions) for out in outputs])  # type: ignore[union-attr]
    inter = torch.stack([out.interaction for out in outputs])  # type: ignore[misc]  # (m, Gc, n, A)
    task_logp = torch.log_softmax(task, -1, dtype=torch.float64).numpy()
    inter_logp = torch.log_softmax(inter.transpose(1, 2), -1, dtype=torch.float64).numpy()
    goal_probs = [_goal_probs(step, out) for step, out in zip(steps, outputs, strict=True)]
    beliefs = np.stack(goal_probs)
    if not iset.all_goals:
        beliefs = beliefs[:, :, iset.goal_index]
    blended = blend_log_batch(task_logp, inter_logp, beliefs, first.mode)
    task_weights = np.broadcast_to(blended.task_weight, (len(steps),)).tolist()
    covered = iset.goals
    answers = []
    for j, step in enumerate(steps):
        probs = blended.probs[j].tolist()
        others_out = [
            OtherResult(id=o.id, goal_probs=dict(zip(step.goals, gp, strict=False)),
                        weights=dict(zip(covered, w, strict=False)))
            for o, gp, w in zip(step.others, goal_probs[j].tolist(),
                                blended.interaction_weights[j].tolist(), strict=False)]
        answers.append(ActResponse(
            probs=probs, action=choose(probs, step.request.sample, step.request.seed, rng),
            task_weight=float(task_weights[j]), others=others_out, versions=step.versions,
            skipped_goals=step.skipped))
    return answers


def _goal_probs(step: Step, out: _Outputs) -> np.ndarray:
    """(others, G): the given beliefs with the inferred rows filled in."""
    if out.gi is None:
        return step.goal_probs
    if len(step.inferred) == len(step.others):
        return out.gi
    step.goal_probs[step.inferred] = out.gi
    return step.goal_probs


def finish(step: Step, out: _Outputs, rng: random.Random) -> ActResponse:
    """Blend one step's columns and build its answer.

    The task's and the interaction policies' logits become the columns of one (A, 1 + Gc·n)
    array, log-softmaxed down the columns in float64 by one torch call; the blending works on
    those columns (column j·n + i: goal j of the stack, other agent i)."""
    req, goals, actions = step.request, step.goals, step.actions
    goal_probs = _goal_probs(step, out)
    assert out.task is not None
    z = out.task
    iset = step.interaction
    if iset is not None:
        assert out.interaction is not None
        z = torch.cat((z, out.interaction.reshape(-1, actions).T), 1)
    logp = torch.log_softmax(z, 0, dtype=torch.float64).numpy()
    task_logp = logp[:, 0]
    inter_logp = logp[:, 1:]

    if iset is None:
        covered_goals: Sequence[str] = ()
        column_probs = np.zeros(0)
    else:
        covered_goals = iset.goals
        blend_goal_probs = goal_probs if iset.all_goals else goal_probs[:, iset.goal_index]
        column_probs = blend_goal_probs.T.reshape(-1)
    probs, task_weight, w_columns = blend_log_columns(task_logp, inter_logp, column_probs,
                                                     step.mode)
    weights = w_columns.reshape(len(covered_goals), len(step.others)).T
    action = choose(probs, req.sample, req.seed, rng)
    # Rows and names have the same lengths by construction: zip without strict.
    others_out = [
        OtherResult(id=o.id, goal_probs=dict(zip(goals, gp, strict=False)),
                    weights=dict(zip(covered_goals, w, strict=False)))
        for o, gp, w in zip(step.others, goal_probs.tolist(), weights.tolist(), strict=False)
    ]
    task_probs = interaction_probs = None
    if req.explain:
        inter = np.exp(inter_logp).T.reshape(len(covered_goals), len(step.others), actions)
        task_probs = np.exp(task_logp).tolist()
        interaction_probs = {o.id: {g: inter[j, i].tolist() for j, g in enumerate(covered_goals)}
                             for i, o in enumerate(step.others)}
    return ActResponse(probs=probs, action=action, task_weight=float(task_weight),
                       others=others_out, versions=step.versions, skipped_goals=step.skipped,
                       task_probs=task_probs, interaction_probs=interaction_probs)


def choose(probs: list[float], sample: bool, seed: int | None, rng: random.Random) -> int:
    """The action: the most probable one, or a draw (seeded: the same seed, the same action)."""
    if not sample:
        return max(range(len(probs)), key=probs.__getitem__)
    # random.Random seeds far faster than a numpy Generator, and one draw is all we need.
    draw = random.Random(seed).random() if seed is not None else rng.random()
    threshold, total = draw * sum(probs), 0.0
    for action, p in enumerate(probs):  # |A| is small: a plain loop, not cumsum + searchsorted
        total += p
        if total > threshold:
            return action
    return len(probs) - 1
