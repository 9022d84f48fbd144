"""The episode recorder and the `coexist env render | show` commands."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from service.cli import app
from trainer import envs
from trainer.envs import record


def gif_frames(path: Path) -> list[np.ndarray]:
    with Image.open(path) as im:
        out = []
        for k in range(getattr(im, "n_frames", 1)):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB")))
        return out


# ------------------------------------------------------------------------------- recorder


def test_gif_of_a_particle_episode(tmp_path: Path) -> None:
    out = tmp_path / "particle.gif"
    rec = record.record_episode("particle", out, agents=3, steps=12, seed=1)
    assert rec.path == out and rec.frames == 13 and rec.steps == 12
    assert set(rec.rewards) == {"agent_0", "agent_1", "agent_2"}
    frames = gif_frames(out)
    assert frames[0].shape == (320, 320, 3)
    assert len(frames) > 1  # Pillow may merge identical frames, never the moving ones
    assert not list(tmp_path.glob(".particle.gif.*"))  # no temporary file left behind


def test_png_strip_lays_frames_out_in_rows(tmp_path: Path) -> None:
    rec = record.record_episode("foraging", tmp_path / "f.png", steps=12, seed=2, columns=5)
    assert rec.frames == 13
    with Image.open(rec.path) as im:
        # 13 frames of 320×320, 5 per row → 5 columns × 3 rows with 2 px gaps.
        assert im.size == (5 * 320 + 4 * 2, 3 * 320 + 2 * 2)


def test_same_seed_same_file_other_seed_other_file(tmp_path: Path) -> None:
    paths = [tmp_path / f"{name}.gif" for name in "abc"]
    for path, seed in zip(paths, (5, 5, 6), strict=True):
        record.record_episode("particle", path, steps=8, seed=seed)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()


def test_a_policy_callback_chooses_the_actions(tmp_path: Path) -> None:
    seen: list[set[str]] = []

    def stay(env: Any, observations: dict[str, Any]) -> dict[str, int]:
        seen.append(set(observations))
        return dict.fromkeys(env.agents, 0)

    rec = record.record_episode(
        "particle", tmp_path / "still.png", steps=4, seed=0, policy=stay, columns=10
    )
    assert seen == [{"agent_0", "agent_1"}] * 4
    frames = np.asarray(Image.open(rec.path))
    first = frames[:, :320]
    # Standing still from rest: every frame is the first one and the reward never changes.
    for k in range(1, 5):
        np.testing.assert_array_equal(frames[:, k * 322 : k * 322 + 320], first)
    env = envs.make("particle")
    _, infos = env.reset(seed=0)
    expected = -infos["agent_0"]["distance"] - infos["agent_0"]["others_distance"]
    assert rec.rewards["agent_0"] == pytest.approx(4 * expected)


def test_recording_stops_when_the_episode_ends(tmp_path: Path) -> None:
    rec = record.record_episode(
        "particle", tmp_path / "short.gif", steps=50, options={"max_steps": 3}
    )
    assert rec.steps == 3 and rec.frames == 4


def test_bad_extension_and_bad_arguments_write_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"'.*x\.jpg'.*\.gif.*\.png"):
        record.record_episode("particle", tmp_path / "x.jpg")
    with pytest.raises(ValueError, match="unknown environment 'kitchen'"):
        record.record_episode("kitchen", tmp_path / "x.gif")
    with pytest.raises(ValueError, match="steps must be a positive integer, got 0"):
        record.record_episode("particle", tmp_path / "x.gif", steps=0)
    with pytest.raises(ValueError, match="'render_mode' is set by the recorder"):
        record.record_episode("particle", tmp_path / "x.gif", options={"render_mode": "ansi"})
    with pytest.raises(ValueError, match="no frames"):
        record.write_frames([], tmp_path / "x.gif")
    assert list(tmp_path.iterdir()) == []


def test_cooking_records_through_the_generic_interface(tmp_path: Path) -> None:
    try:
        importlib.import_module("trainer.envs.cooking")
    except ImportError:
        pytest.skip("trainer.envs.cooking does not import yet")
    rec = record.record_episode("cooking", tmp_path / "cooking.gif", agents=2, steps=5, seed=0)
    assert rec.frames == 6 and gif_frames(rec.path)[0].ndim == 3


# ------------------------------------------------------------------------------- CLI

runner = CliRunner()


def test_cli_render_writes_the_file(tmp_path: Path) -> None:
    out = tmp_path / "ep.gif"
    result = runner.invoke(
        app,
        [
            "env",
            "render",
            "foraging",
            "--agents",
            "3",
            "--steps",
            "6",
            "--seed",
            "4",
            "--out",
            str(out),
            "-o",
            "max_steps=20",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "7 frames, 6 steps" in result.stdout and out.exists()


def test_cli_show_prints_the_spec_and_a_text_rendering() -> None:
    result = runner.invoke(app, ["env", "show", "particle", "--agents", "3", "--seed", "2"])
    assert result.exit_code == 0, result.output
    spec_text, _, rendering = result.stdout.partition("\nstart of the episode with seed 2:\n")
    spec = json.loads(spec_text)
    assert spec["observation_shapes"]["interaction"] == [4, 10, 10]
    assert spec["options"]["n_agents"] == 3 and len(spec["goals"]) == 35
    assert rendering.startswith("step 0/50") and "agent_2" in rendering


def test_cli_show_foraging_text_grid() -> None:
    result = runner.invoke(app, ["env", "show", "foraging"])
    assert result.exit_code == 0, result.output
    assert '"collect_food"' in result.stdout and "food left" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["env", "render", "kitchen", "--out", "x.gif"], "unknown environment 'kitchen'"),
        (["env", "render", "particle", "--out", "x.bmp"], "extension must be .gif"),
        (["env", "render", "particle", "--agents", "9", "--out", "x.gif"], "'n_agents'"),
        (["env", "render", "particle", "-o", "speed=3", "--out", "x.gif"], "'speed'"),
        (["env", "render", "particle", "-o", "speed", "--out", "x.gif"], "KEY=VALUE"),
        (["env", "show", "foraging", "-o", 'goals=["a","b"]'], "unknown foraging goal 'a'"),
        (["env", "show", "nothing"], "unknown environment 'nothing'"),
    ],
)
def test_cli_errors_are_one_clear_line_without_traceback(
    args: list[str], message: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert message in result.stderr and result.stderr.startswith("error: ")
    assert "Traceback" not in result.output
    assert list(tmp_path.iterdir()) == []
