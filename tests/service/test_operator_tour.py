"""The README's operator tour against a running `coexist serve`: a token, an upload with plain HTTP
and one with the CLI, inspection, a promotion while /v1/act is answering, the switch (the README
says within 2 s), and a roll-back."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import httpx
import pytest
from typer.testing import CliRunner

from policy_store.store import PolicyStore
from service.cli import app
from tests.policy_store.helpers import toy_spec, toy_weights

STEP = {"env": "toy", "goal": "red", "observation": [0.1] * 18, "sample": False}
# The README promises the switch within 2 s (the service polls every 0.2 s here). The tour only
# checks that it happens: the bound is for liveness on a shared 2-core machine (measured here:
# well under a second); how fast is `make bench`'s to say.
SWITCH_WITHIN_S = 30.0


def _task_version(base: str) -> str:
    r = httpx.post(f"{base}/v1/act", json=STEP, timeout=10)
    r.raise_for_status()
    return str(r.json()["versions"]["task"])


def _wait_for(base: str, ref: str) -> None:
    start = time.monotonic()
    while _task_version(base) != ref:
        assert time.monotonic() - start < SWITCH_WITHIN_S, f"{ref} not served after {SWITCH_WITHIN_S:.0f} s"
        time.sleep(0.02)


def test_operator_tour(serve_process: tuple, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _proc, base, _grpc_port, store = serve_process
    assert isinstance(store, PolicyStore)
    cli = CliRunner()
    monkeypatch.setenv("COEXIST_DATABASE_URL", store.url)
    monkeypatch.setenv("COEXIST_ARTIFACT_ROOT", store.artifacts.describe())

    # 1. An admin on the database host creates a write token; the secret is printed once.
    created = cli.invoke(app, ["token", "create", "ops", "--scope", "write"])
    assert created.exit_code == 0, created.output
    secret = created.stdout.strip().splitlines()[0]
    headers = {"authorization": f"Bearer {secret}"}

    # 2. Upload with plain HTTP (what curl -F does) ...
    weights = toy_weights("task", 123)
    r = httpx.post(f"{base}/v1/versions", headers=headers,
                   data={"env": "toy", "kind": "task", "goal": "red", "metadata": '{"seed": 123}'},
                   files={"weights": ("w.safetensors", weights),
                          "spec": ("spec.json", json.dumps(toy_spec()))})
    assert r.status_code == 201, r.text
    assert r.json()["ref"] == "toy/task/red@3"
    # ... and with the CLI against the service's URL.
    (tmp_path / "w.safetensors").write_bytes(toy_weights("task", 456))
    (tmp_path / "spec.json").write_text(json.dumps(toy_spec()))
    remote = ["policies", "--url", base, "--token", secret]
    up = cli.invoke(app, [*remote, "upload", "toy", "task", "red",
                          "--weights", str(tmp_path / "w.safetensors"),
                          "--spec", str(tmp_path / "spec.json")])
    assert up.exit_code == 0, up.output
    assert up.output.startswith("registered toy/task/red@4")
    denied = cli.invoke(app, ["policies", "--url", base, "list"])  # no token: refused, one line
    assert denied.exit_code == 1 and "401" in denied.output

    # 3. Inspect.
    shown = json.loads(cli.invoke(app, [*remote, "show", "toy/task/red@3"]).stdout)
    assert shown["metadata"] == {"seed": 123} and shown["registered_by"] == "token:ops"

    # 4. Promote while the service answers /v1/act, and watch it switch.
    failures: list[str] = []
    stop = threading.Event()

    def traffic() -> None:
        with httpx.Client(timeout=10) as c:
            while not stop.is_set():
                resp = c.post(f"{base}/v1/act", json=STEP)
                if resp.status_code != 200:
                    failures.append(resp.text)

    load = threading.Thread(target=traffic)
    load.start()
    try:
        assert _task_version(base) == "toy/task/red@1"
        promoted = cli.invoke(app, [*remote, "promote", "toy/task/red", "production", "3", "--expect", "1"])
        assert promoted.exit_code == 0, promoted.output
        _wait_for(base, "toy/task/red@3")
        stale = cli.invoke(app, [*remote, "promote", "toy/task/red", "production", "4", "--expect", "1"])
        assert stale.exit_code == 1 and "409" in stale.output
        # 5. Roll back.
        back = cli.invoke(app, [*remote, "promote", "toy/task/red", "production", "1", "--expect", "3"])
        assert back.exit_code == 0, back.output
        _wait_for(base, "toy/task/red@1")
    finally:
        stop.set()
        load.join()
    assert failures == []
    history = json.loads(cli.invoke(app, [*remote, "history", "toy/task/red", "production", "--json"]).stdout)
    assert [(e["action"], e["to_version"]) for e in history][-3:] == [
        ("alias.set", 3), ("alias.set_rejected", 4), ("alias.set", 1)]
