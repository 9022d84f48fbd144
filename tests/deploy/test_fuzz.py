"""Schemathesis against a real `coexist serve`, at a small size (the full run: `make fuzz`)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.deploy import fuzz

pytest.importorskip("schemathesis", reason="schemathesis is in the dev extra: make install")

EXAMPLES = int(os.environ.get("COEXIST_FUZZ_EXAMPLES", "5"))


@pytest.mark.slow
def test_every_route_fuzzed_without_5xx_or_schema_breaks(tmp_path: Path) -> None:
    summary = fuzz.run(EXAMPLES, seed=8, workdir=tmp_path)
    assert summary["ok"], summary["problems"]
    assert summary["requests"] >= 40 * EXAMPLES, summary["requests"]
    assert not any(int(code) >= 500 for code in summary["statuses"])
    # Schemathesis really called them all, and the happy paths too (not only rejections).
    assert len(set(summary["operations"]) - {"Stateful tests"}) == summary["routes"] >= 20
    assert summary["statuses"].get("200", 0) > 0
    for check in fuzz.GATING_CHECKS:
        assert summary["checks"][check].get("success", 0) > 0, check


def test_summary_counts_server_errors(tmp_path: Path) -> None:
    report = tmp_path / "r.ndjson"
    report.write_text(
        '{"ScenarioFinished": {"recorder": {"label": "POST /v1/act", "interactions": {'
        '"a": {"request": {"method": "POST", "uri": "http://x/v1/act"}, "response": {"status_code": 500}},'
        '"b": {"request": {"method": "POST", "uri": "http://x/v1/act"}, "response": {"status_code": 422}}},'
        '"checks": {"a": [{"name": "not_a_server_error", "status": "failure"}]}}}}\n'
        '{"SuiteStarted": {}}\n')
    summary = fuzz.summarise(report)
    assert summary["requests"] == 2 and summary["statuses"] == {"422": 1, "500": 1}
    assert summary["server_errors"] == ["POST http://x/v1/act -> 500"]
    assert summary["checks"]["not_a_server_error"] == {"failure": 1}


def test_a_405_says_which_methods_are_allowed(tmp_path: Path) -> None:
    # Found by the fuzzing (RFC 9110: a 405 carries Allow); the problem body stays as it was.
    from fastapi.testclient import TestClient

    from policy_store.store import PolicyStore
    from service.engine import Engine
    from service.rest import create_app
    from tests.service.helpers import populate

    store = PolicyStore.open(f"sqlite:///{tmp_path / 's.sqlite'}", str(tmp_path / "art"), check_schema=False)
    try:
        store.upgrade()
        populate(store)
        client = TestClient(create_app(Engine(store)))
        r = client.request("TRACE", "/v1/act")
        assert r.status_code == 405 and r.headers["allow"] == "POST"
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["title"] == "Method not allowed"
    finally:
        store.close()
