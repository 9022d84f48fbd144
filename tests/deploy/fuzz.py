"""Schemathesis against a running `coexist serve`: every route of its OpenAPI schema.

    .venv/bin/python -m tests.deploy.fuzz [--examples N] [--seed S] [--json OUT]   (`make fuzz`)

The service runs as a real process on loopback over a toy SQLite store (random-weight policies,
an admin token so that every registry route is reachable). Schemathesis runs every phase
(examples, coverage, fuzzing, stateful) with all of its checks; the run fails on what the issue
forbids — a 5xx (``not_a_server_error``) or a response that breaks its own schema
(``response_schema_conformance``, ``response_headers_conformance``) — or on a route left
untested, and reports the other checks' findings without failing on them: statuses and
problem+json bodies the registry routes do not declare, schema-valid requests the service rightly
rejects (an unknown environment), ``Allow`` headers that list one route's methods where a path
has two, and ``GET /v1/versions/{ref}/deprecate`` reaching ``GET /v1/versions/{ref:path}``. ``--examples 100``
(the `make fuzz` default) sends well over 2,000 requests; the test suite runs a small size.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

from service.process import free_port

REPO = Path(__file__).resolve().parents[2]
GATING_CHECKS = ("not_a_server_error", "response_schema_conformance", "response_headers_conformance")


def _prepare_store(root: Path) -> tuple[str, str, str]:
    """A migrated toy store; returns (database URL, artifact root, admin token)."""
    sys.path.insert(0, str(REPO))
    from policy_store.store import PolicyStore
    from tests.service.helpers import populate

    url, artifacts = f"sqlite:///{root / 'fuzz.sqlite'}", str(root / "artifacts")
    store = PolicyStore.open(url, artifacts, check_schema=False)
    try:
        store.upgrade()
        populate(store)
        _, token = store.create_token("fuzz-admin", ["admin"], actor="fuzz")
    finally:
        store.close()
    return url, artifacts, token


def _serve(url: str, artifacts: str, port: int, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "COEXIST_DATABASE_URL": url, "COEXIST_ARTIFACT_ROOT": artifacts,
           "PYTHONPATH": str(REPO)}
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--rest-port", str(port),
                                 "--grpc-port", "0", "--grace", "2", "--log-level", "warning"],
                                env=env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 90
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"coexist serve exited {proc.returncode}: {log.read_text()[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("coexist serve did not become ready")
        time.sleep(0.1)


def summarise(ndjson: Path) -> dict[str, Any]:
    """Requests per operation, statuses, and every check's successes and failures."""
    by_operation: Counter[str] = Counter()
    statuses: Counter[int] = Counter()
    checks: dict[str, Counter[str]] = {}
    server_errors: list[str] = []
    for line in ndjson.read_text().splitlines():
        event = json.loads(line)
        finished = event.get("ScenarioFinished")
        if not finished:
            continue
        recorder = finished["recorder"]
        for interaction in (recorder.get("interactions") or {}).values():
            response = interaction.get("response") or {}
            status = int(response.get("status_code", 0))
            by_operation[recorder["label"]] += 1
            statuses[status] += 1
            if status >= 500 and len(server_errors) < 20:
                server_errors.append(f"{interaction['request']['method']} {interaction['request']['uri']}"
                                     f" -> {status}")
        for results in (recorder.get("checks") or {}).values():
            for check in results:
                checks.setdefault(check["name"], Counter())[check["status"]] += 1
    return {
        "requests": sum(by_operation.values()),
        "operations": dict(sorted(by_operation.items())),
        "statuses": {str(k): v for k, v in sorted(statuses.items())},
        "checks": {name: dict(c) for name, c in sorted(checks.items())},
        "server_errors": server_errors,
    }


def run(examples: int, seed: int, workdir: Path) -> dict[str, Any]:
    """Serve, fuzz, stop; the summary with ``ok`` and the reasons when it is not."""
    url, artifacts, token = _prepare_store(workdir)
    port = free_port()
    proc = _serve(url, artifacts, port, workdir / "server.log")
    reports = workdir / "reports"
    try:
        schema = httpx.get(f"http://127.0.0.1:{port}/openapi.json", timeout=10).json()
        routes = {f"{method.upper()} {path}" for path, ops in schema["paths"].items() for method in ops}
        st = shutil.which("st", path=str(Path(sys.executable).parent)) or "st"
        completed = subprocess.run(
            [st, "run", f"http://127.0.0.1:{port}/openapi.json", "--checks", "all",
             "--max-examples", str(examples), "--seed", str(seed), "--workers", "1",
             "--request-timeout", "30", "--suppress-health-check", "all", "--continue-on-failure",
             "--header", f"Authorization: Bearer {token}",
             "--report", "ndjson", "--report-dir", str(reports), "--output-truncate", "true"],
            cwd=workdir, capture_output=True, text=True, timeout=3600)
        (workdir / "schemathesis.out").write_text(completed.stdout + completed.stderr)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    files = sorted(reports.glob("*.ndjson"))
    if not files:
        raise RuntimeError("schemathesis wrote no report:\n"
                           f"{completed.stdout[-3000:]}{completed.stderr[-2000:]}")
    summary = summarise(files[-1])
    problems = [f"{name}: {summary['checks'].get(name, {}).get('failure', 0)} failures"
                for name in GATING_CHECKS if summary["checks"].get(name, {}).get("failure")]
    untested = sorted(routes - set(summary["operations"]))  # ("Stateful tests" is no route)
    if untested:
        problems.append(f"routes never called: {untested}")
    if summary["server_errors"]:
        problems.append(f"5xx answers: {summary['server_errors']}")
    summary.update(examples=examples, seed=seed, routes=len(routes), ok=not problems, problems=problems,
                   findings={name: c["failure"] for name, c in summary["checks"].items()
                             if c.get("failure") and name not in GATING_CHECKS})
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=100, help="test cases per operation and phase")
    parser.add_argument("--seed", type=int, default=8)
    parser.add_argument("--json", type=Path, help="write the summary here")
    parser.add_argument("--keep", action="store_true", help="keep the work directory (reports, log)")
    args = parser.parse_args(argv)
    workdir = Path(tempfile.mkdtemp(prefix="coexist-fuzz-"))
    try:
        summary = run(args.examples, args.seed, workdir)
    finally:
        if not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    called = len(set(summary["operations"]) - {"Stateful tests"})
    print(f"schemathesis: {summary['requests']} requests over {called}/{summary['routes']} routes, "
          f"statuses {summary['statuses']}")
    print("not gating (documentation findings):", summary["findings"] or "none")
    if args.keep:
        print(f"reports and the server log: {workdir}")
    if not summary["ok"]:
        print("FAILED:", *summary["problems"], sep="\n  ")
        return 1
    print("ok: no 5xx, no response that breaks its own schema")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
