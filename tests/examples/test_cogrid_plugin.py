"""The worked plugin example, examples/coexist-cogrid: a search-and-rescue world on the
third-party `cogrid` package, wrapped in coexist's views by a package of its own. Installed into
this venv from its own pyproject.toml, it passes `coexist env check`, its tiny plan trains, it is
served, and it is evaluated: every step through the `coexist` command, which finds it by its
entry point. No line of coexist is written for it.

The package is installed for this module and uninstalled after it: the commands run as
subprocesses, which see the new installation (this process does not import it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path

import httpx
import pytest

from service.process import free_port, spawn_serve, stop, wait_ready

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "coexist-cogrid"
COEXIST = str(Path(sys.executable).with_name("coexist"))
ENV = "cogrid_rescue"


def _installed() -> bool:
    return any(ep.name == ENV for ep in metadata.entry_points(group="coexist.environments"))


@pytest.fixture(scope="module")
def plugin() -> Iterator[None]:
    pytest.importorskip("cogrid", reason="cogrid (the dev extra) is not installed")
    was_installed = _installed()
    if not was_installed:
        subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                        "--no-build-isolation", "-e", str(EXAMPLE)], check=True, timeout=300)
    try:
        yield
    finally:
        if not was_installed:
            subprocess.run([sys.executable, "-m", "pip", "uninstall", "--quiet", "-y", "coexist-cogrid"],
                           check=False, timeout=300)


def _coexist(*args: str, env: dict[str, str], timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([COEXIST, *args], capture_output=True, text=True, env={**os.environ, **env},
                          cwd=env.get("CWD", str(REPO)), timeout=timeout)


def test_the_example_passes_its_own_tests(plugin: None) -> None:
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"],
                          capture_output=True, text=True, cwd=EXAMPLE, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:]
    assert " passed" in done.stdout


def test_the_example_is_checked_trained_served_and_evaluated(plugin: None, tmp_path: Path) -> None:
    store = {"COEXIST_DATABASE_URL": f"sqlite:///{tmp_path}/s.sqlite",
             "COEXIST_ARTIFACT_ROOT": str(tmp_path / "art")}
    checked = _coexist("env", "check", ENV, env=store)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert f"{ENV}: all 13 checks passed" in checked.stdout

    assert _coexist("store", "upgrade", env=store).returncode == 0
    trained = _coexist("train", str(EXAMPLE / "plans/tiny.toml"), "--out", str(tmp_path / "runs"),
                       "--no-progress", "--jobs", "1", env=store)
    assert trained.returncode == 0, trained.stdout[-2000:] + trained.stderr[-2000:]
    assert "0 failed" in trained.stdout, trained.stdout

    listed = _coexist("store", "envs", "--json", env=store)
    declared = next(e for e in json.loads(listed.stdout) if e["name"] == ENV)
    port = free_port()
    proc = spawn_serve(port, env=store)
    try:
        base = f"http://127.0.0.1:{port}"
        wait_ready(base, proc)
        size = declared["observation_shapes"]["task"][0]
        history = [[0.0] * size] * declared["observation_shapes"]["goal_inference"][0]
        answer = httpx.post(f"{base}/v1/act", timeout=30, json={
            "env": ENV, "goal": "green_victim", "observation": [0.0] * size, "sample": False,
            "others": [{"id": "agent_1", "observation": [0.0] * size, "history": history}]})
    finally:
        stop(proc)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["versions"]["task"] == f"{ENV}/task/green_victim@1"
    assert len(body["probs"]) == declared["action_count"] and abs(sum(body["probs"]) - 1) < 1e-5
    goal_probs = body["others"][0]["goal_probs"]  # the GI model ran on the other's history
    assert set(goal_probs) == {"green_victim", "yellow_victim", "purple_victim"}
    assert abs(sum(goal_probs.values()) - 1) < 1e-5

    evaluated = _coexist("evaluate", ENV, "-c", "green_victim,purple_victim", "--episodes", "2",
                         "--seeds", "0", "--methods", "entropy,equal,task", "--out", str(tmp_path / "eval"),
                         env=store)
    assert evaluated.returncode == 0, evaluated.stdout[-2000:] + evaluated.stderr[-2000:]
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert {r["method"] for r in results["episodes"]} == {"entropy", "equal", "task"}
    assert len(results["episodes"]) == 3 * 2
