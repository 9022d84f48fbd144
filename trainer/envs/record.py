"""Write an episode of any registered environment as an animated GIF or a PNG strip.

Frames come from the environment's own ``render()`` with ``render_mode="rgb_array"``; actions are
uniform random (seeded) or come from a callback ``policy(env, observations) -> actions``. The file
is written to a temporary name beside the target and moved into place, so a failure never leaves
a half-written picture.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

Policy = Callable[[Any, dict[str, Any]], dict[str, Any]]
"""``policy(env, observations) -> {agent: action}`` for the live agents, called once per step."""

FORMATS = (".gif", ".png")

AGENT_COUNT_OPTION = "n_agents"
"""The option every registered environment takes for its number of agents."""


@dataclass(frozen=True)
class Recording:
    """What :func:`record_episode` wrote."""

    path: Path
    frames: int
    steps: int
    rewards: dict[str, float]
    """Each agent's summed reward over the recorded steps."""


def check_output_path(out: str | os.PathLike[str]) -> Path:
    """``out`` as a Path with a supported extension (``.gif`` or ``.png``), else ``ValueError``."""
    path = Path(out)
    if path.suffix.lower() not in FORMATS:
        raise ValueError(
            f"unsupported output file {str(path)!r}: the extension must be .gif (animation) "
            "or .png (strip of frames)"
        )
    return path


def record_episode(
    name: str,
    out: str | os.PathLike[str],
    *,
    agents: int | None = None,
    steps: int = 50,
    seed: int = 0,
    options: Mapping[str, Any] | None = None,
    policy: Policy | None = None,
    fps: int = 10,
    columns: int = 10,
) -> Recording:
    """Build env ``name`` (``rgb_array`` rendering), play up to ``steps`` steps, write ``out``."""
    from trainer import envs

    path = check_output_path(out)
    _check_positive("steps", steps)
    _check_positive("fps", fps)
    _check_positive("columns", columns)
    env_options = dict(options or {})
    if "render_mode" in env_options:
        raise ValueError("option 'render_mode' is set by the recorder (rgb_array); leave it out")
    if agents is not None:
        env_options[AGENT_COUNT_OPTION] = agents
    env = envs.make(name, render_mode="rgb_array", **env_options)
    try:
        frames, played, rewards = play_episode(env, steps=steps, seed=seed, policy=policy)
    finally:
        env.close()
    write_frames(frames, path, fps=fps, columns=columns)
    return Recording(path=path, frames=len(frames), steps=played, rewards=rewards)


def play_episode(
    env: Any, *, steps: int, seed: int, policy: Policy | None = None
) -> tuple[list[np.ndarray], int, dict[str, float]]:
    """Reset ``env`` with ``seed`` and step it; the frames (first one after reset), steps played."""
    observations, _ = env.reset(seed=seed)
    # Seeded action spaces make the random actions part of the reproducible episode.
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(seed + i)
    frames = [_frame(env)]
    totals = dict.fromkeys(env.possible_agents, 0.0)
    played = 0
    while env.agents and played < steps:
        if policy is None:
            actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        else:
            actions = policy(env, observations)
        observations, rewards, _, _, _ = env.step(actions)
        for agent, reward in rewards.items():
            totals[agent] += float(reward)
        frames.append(_frame(env))
        played += 1
    return frames, played, totals


def write_frames(
    frames: list[np.ndarray], out: str | os.PathLike[str], *, fps: int = 10, columns: int = 10
) -> Path:
    """Write RGB frames as a looping GIF, or as a PNG grid of ``columns`` frames per row."""
    from PIL import Image

    path = check_output_path(out)
    if not frames:
        raise ValueError("no frames to write")
    images = [Image.fromarray(np.ascontiguousarray(f, dtype=np.uint8), "RGB") for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        if path.suffix.lower() == ".gif":
            images[0].save(
                tmp,
                format="GIF",
                save_all=True,
                append_images=images[1:],
                duration=max(1, round(1000 / fps)),
                loop=0,
            )
        else:
            _strip(images, columns).save(tmp, format="PNG")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _strip(images: list[Any], columns: int) -> Any:
    """The frames in reading order, ``columns`` per row, 2 px white gaps."""
    from PIL import Image

    width = max(im.width for im in images)
    height = max(im.height for im in images)
    cols = min(columns, len(images))
    rows = -(-len(images) // cols)
    gap = 2
    sheet = Image.new(
        "RGB", (cols * width + (cols - 1) * gap, rows * height + (rows - 1) * gap), "white"
    )
    for k, im in enumerate(images):
        r, c = divmod(k, cols)
        sheet.paste(im, (c * (width + gap), r * (height + gap)))
    return sheet


def _frame(env: Any) -> np.ndarray:
    frame = env.render()
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(
            f"render() of {type(env).__name__} did not return an RGB array (H, W, 3), "
            f"got {type(frame).__name__}"
        )
    return frame


def _check_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
