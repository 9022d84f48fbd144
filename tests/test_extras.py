"""Each extra (pyproject.toml) installs alone, with the lock, and does its role's job.

One clean environment holds the base install (the store and the `coexist` command, from a copy
of the source tree, not linked to it); each role's environment is a copy of it into which that
role's extra alone is installed. A command of a role whose extra is missing names the extra.

Needs the package index pip is configured with (here: local files and the registry);
``COEXIST_SKIP_BUILD_TEST=1`` skips it on a machine without one, as it does the image's build test.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest

from tests.lockfile import LOCK, ROOT, install_disagreements, parse_lock

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.environ.get("COEXIST_SKIP_BUILD_TEST") == "1",
                       reason="COEXIST_SKIP_BUILD_TEST=1: the extras are not installed alone"),
]

SOURCE = ("pyproject.toml", "README.md", "requirements.lock.txt", "policy_store", "service", "trainer")
ROLE_PACKAGES = {  # a distribution each extra brings, and only it
    "serve": "fastapi", "train": "pettingzoo", "postgres": "psycopg", "distributed": "ray",
    "dev": "pytest",
}


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith(("COEXIST_", "VIRTUAL_ENV"))}


def _run(args: list[str | Path], cwd: Path, timeout: float = 600, **env: str
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(a) for a in args], cwd=cwd, env=_env() | env, capture_output=True,
                          text=True, timeout=timeout)


def _pip_install(venv: Path, *args: str | Path) -> None:
    # --no-compile: byte-compiling Ray's and mypy's thousands of modules is most of an install's
    # time, and nothing here depends on it
    done = _run([venv / "bin" / "python", "-m", "pip", "--no-input", "install", "--quiet",
                 "--no-compile", "-c", LOCK, *args], cwd=venv.parent)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]


def _installed(venv: Path) -> dict[str, str]:
    # packaging may be absent from a role's environment: canonicalise names as it does (PEP 503)
    code = ("import importlib.metadata as m, json, re\n"
            "print(json.dumps({re.sub(r'[-_.]+', '-', d.metadata['Name']).lower(): d.version"
            " for d in m.distributions()}))")
    done = _run([venv / "bin" / "python", "-c", code], cwd=venv.parent, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("extras") / "src"
    src.mkdir()
    for name in SOURCE:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            shutil.copy2(ROOT / name, src / name)
    return src


@pytest.fixture(scope="module")
def wheel(source: Path) -> Path:
    """The project built once, as every role installs it."""
    out = source.parent / "dist"
    built = _run([Path(sys.executable).parent / "python", "-m", "pip", "--no-input", "wheel",
                  "--quiet", "--no-deps", "-w", out, source], cwd=source.parent)
    assert built.returncode == 0, built.stderr[-3000:]
    (found,) = out.glob("coexist_policies-*.whl")
    return found


@pytest.fixture(scope="module")
def base(source: Path, wheel: Path) -> Path:
    venv = source.parent / "base"
    made = _run(["python3.11", "-m", "venv", venv], cwd=source.parent, timeout=120)
    assert made.returncode == 0, made.stderr
    _pip_install(venv, "torch==2.13.0")
    _pip_install(venv, wheel)
    return venv


def _role_env(base: Path, wheel: Path, extra: str) -> Path:
    venv = base.parent / extra
    shutil.copytree(base, venv, symlinks=True)
    # The copy's scripts name the base's interpreter: reinstalling the project (alone, its
    # dependencies are there) rewrites `coexist` for this environment; then the extra.
    _pip_install(venv, "--force-reinstall", "--no-deps", wheel)
    _pip_install(venv, f"{wheel}[{extra}]")
    assert (venv / "bin" / "coexist").read_text().startswith(f"#!{venv}/bin/python")
    return venv


@pytest.fixture(scope="module")
def roles(base: Path, wheel: Path) -> dict[str, Future[Path]]:
    """Every role's environment, installed side by side (pip waits on the index as much as on
    the cores); a test waits for its own."""
    pool = ThreadPoolExecutor(max_workers=3)
    futures = {extra: pool.submit(_role_env, base, wheel, extra) for extra in ROLE_PACKAGES}
    pool.shutdown(wait=False)
    return futures


def _coexist(venv: Path, cwd: Path, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    return _run([venv / "bin" / "coexist", *args], cwd=cwd, timeout=300, **env)


def _store_env(tmp: Path) -> dict[str, str]:
    return {"COEXIST_DATABASE_URL": f"sqlite:///{tmp / 'store.sqlite'}",
            "COEXIST_ARTIFACT_ROOT": str(tmp / "artifacts")}


def _assert_locked_and_consistent(venv: Path, present: set[str]) -> None:
    installed = _installed(venv)
    assert install_disagreements(installed, parse_lock(LOCK.read_text())) == []
    for extra, package in ROLE_PACKAGES.items():
        if extra in present:
            assert package in installed, (extra, package)
        elif "dev" not in present:  # dev's tools pull in some of the others' (mpe2: pettingzoo)
            assert package not in installed, (extra, package)
    checked = _run([venv / "bin" / "python", "-m", "pip", "check"], cwd=venv.parent, timeout=120)
    assert checked.returncode == 0, checked.stdout


def test_the_base_install_is_the_store_and_names_the_extra_a_command_needs(base: Path, tmp_path: Path
                                                                           ) -> None:
    _assert_locked_and_consistent(base, set())
    env = _store_env(tmp_path)
    upgraded = _coexist(base, tmp_path, "store", "upgrade", **env)
    assert upgraded.returncode == 0, upgraded.stderr
    served = _coexist(base, tmp_path, "serve", "--rest-port", "0", **env)
    assert served.returncode == 1
    assert "needs the 'serve' extra" in served.stderr
    assert "pip install 'coexist-policies[serve]'" in served.stderr
    assert "Traceback" not in served.stderr
    registered = _coexist(base, tmp_path, "store", "envs", "register", "--all", **env)
    assert registered.returncode != 0
    assert "needs the 'train' extra" in registered.stderr and "--from-json" in registered.stderr


def test_serve_alone_serves_and_stores_but_does_not_train(roles: dict[str, Future[Path]], source: Path,
                                                          tmp_path: Path) -> None:
    venv = roles["serve"].result(timeout=900)
    _assert_locked_and_consistent(venv, {"serve"})
    probe = _run([venv / "bin" / "python", "-c",
                  "import service.serve, service.rest.app, service.grpc.server, service.engine\n"
                  # the console's templates are package data of the wheel, found from the install
                  "from service.ui.templating import render\n"
                  "assert 'id=\"sign-in\"' in render('login.html', title='t', who=None, active='',"
                  " next='/ui', error=None)"],
                 cwd=tmp_path, timeout=120)
    assert probe.returncode == 0, probe.stderr
    trained = _coexist(venv, tmp_path, "train", str(source / "trainer" / "plans" / "tiny.toml"),
                       "--dry-run", **_store_env(tmp_path))
    assert trained.returncode == 1 and "needs the 'train' extra" in trained.stderr, trained.stderr


def test_train_alone_trains_a_plan_and_builds_every_environment(roles: dict[str, Future[Path]],
                                                                source: Path, tmp_path: Path) -> None:
    venv = roles["train"].result(timeout=900)
    _assert_locked_and_consistent(venv, {"train"})
    probe = _run([venv / "bin" / "python", "-c",
                  "from trainer import envs, ppo, plan, goal_inference, impact, joint, curves\n"
                  "for name in envs.names(): envs.make(name).reset(seed=0)"],
                 cwd=tmp_path, timeout=120)
    assert probe.returncode == 0, probe.stderr
    env = _store_env(tmp_path)
    assert _coexist(venv, tmp_path, "store", "upgrade", **env).returncode == 0
    trained = _coexist(venv, tmp_path, "train", str(source / "trainer" / "plans" / "tiny.toml"),
                       "--out", str(tmp_path / "runs"), "--no-progress", **env)
    assert trained.returncode == 0, trained.stdout + trained.stderr
    listed = _coexist(venv, tmp_path, "store", "list", "--env", "particle", "--json", **env)
    kinds = sorted({v["policy"]["kind"] for v in json.loads(listed.stdout)["items"]})
    assert kinds == ["goal_inference", "interaction", "joint", "task"], listed.stdout
    served = _coexist(venv, tmp_path, "serve", "--rest-port", "0", **_store_env(tmp_path))
    assert served.returncode == 1 and "needs the 'serve' extra" in served.stderr, served.stderr


@pytest.mark.parametrize(("extra", "probe"), [
    ("postgres", "import psycopg; from sqlalchemy import create_engine; "
                 "create_engine('postgresql+psycopg://u@127.0.0.1:1/x')"),
    ("distributed", "import ray; assert ray.__version__"),
    ("dev", "import pytest, hypothesis, mypy.api, grpc_tools.protoc, stable_baselines3, schemathesis, "
            "selenium, yaml, packaging"),
])
def test_each_other_extra_installs_alone(roles: dict[str, Future[Path]], tmp_path: Path, extra: str,
                                         probe: str) -> None:
    venv = roles[extra].result(timeout=900)
    _assert_locked_and_consistent(venv, {extra})
    done = _run([venv / "bin" / "python", "-c", probe], cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr
