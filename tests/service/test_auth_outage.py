"""A store that goes away or hangs: a real PostgreSQL behind a TCP proxy on loopback.

- Cut and restored: known infer tokens keep working from their cache; a token never seen gets
  503 (not 401); a revocation made while the store was away takes effect within the cache's
  second of its return.
- Hung (connections open, nothing forwarded): a step that needs the store is a 503 after
  ``COEXIST_STORE_WAIT_S``, while health and every step of loaded policies go on answering."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from policy_store.store import PolicyStore
from service.config import ServiceSettings
from service.engine import Engine
from service.rest import create_app
from tests.faults import TcpProxy
from tests.service.helpers import populate

OBS = 18


@pytest.fixture
def proxied_store(postgres_database: str, tmp_path: Path) -> Iterator[tuple[PolicyStore, TcpProxy]]:
    admin = create_engine(postgres_database)
    with admin.begin() as conn:  # the session's database, emptied: this test's store alone
        conn.execute(text("DROP SCHEMA public CASCADE; CREATE SCHEMA public"))
    admin.dispose()
    url = make_url(postgres_database)
    proxy = TcpProxy((url.host or "127.0.0.1", url.port or 5432))
    through = url.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
    store = PolicyStore.open(through, str(tmp_path / "art"), check_schema=False)
    store.upgrade()
    populate(store)
    try:
        yield store, proxy
    finally:
        store.close()
        proxy.close()


def _act(client: TestClient, token: str) -> Any:
    return client.post("/v1/act", headers={"authorization": f"Bearer {token}"},
                       json={"env": "toy", "goal": "red", "observation": [0.5] * OBS, "sample": False})


def _revoked_takes_effect(store: PolicyStore, client: TestClient, token: str, within_s: float) -> None:
    """Revoke the robot's token once the store takes writes again; its steps get 401 within
    ``within_s``."""
    name = next(t.name for t in store.list_tokens() if t.name.startswith("robot-"))
    for _ in range(100):  # the pool reconnects once the database is back
        try:
            store.revoke_token(name, actor="op")
            break
        except Exception:
            time.sleep(0.1)
    deadline = time.monotonic() + within_s
    while _act(client, token).status_code == 200:
        assert time.monotonic() < deadline, f"a revoked token still works {within_s:.0f} s after"
        time.sleep(0.05)
    assert _act(client, token).status_code == 401


def test_known_tokens_keep_working_through_an_outage_and_revocation_holds_after(
    proxied_store: tuple[PolicyStore, TcpProxy], tmp_path: Path
) -> None:
    store, proxy = proxied_store
    _, known = store.create_token(f"robot-{time.monotonic_ns()}", ["infer"], actor="op")
    _, never_used = store.create_token(f"spare-{time.monotonic_ns()}", ["infer"], actor="op")
    engine = Engine(store, ServiceSettings(reload_interval_s=0.2))
    settings = ServiceSettings(token_cache_s=0.2, require_infer_token=True)
    try:
        with TestClient(create_app(engine, settings)) as client:
            assert _act(client, known).status_code == 200  # checked once, policies loaded
            proxy.cut()
            statuses = []
            deadline = time.monotonic() + 3.0  # well past the token cache's 0.2 s
            while time.monotonic() < deadline:
                statuses.append(_act(client, known).status_code)
                time.sleep(0.02)
            assert set(statuses) == {200}, statuses  # every request during the outage answered
            unknown = _act(client, never_used)
            assert unknown.status_code == 503 and "retry" in unknown.json()["detail"]
            assert _act(client, "cx_unknown-to-anyone").status_code == 503  # cannot tell it is bad
            assert _act(client, "not-even-a-token").status_code == 401  # refused without the store
            proxy.restore()
            _revoked_takes_effect(store, client, known, within_s=5.0)
            assert _act(client, never_used).status_code == 200
    finally:
        engine.stop()


def test_a_hung_database_costs_the_step_that_needs_it_a_503_not_the_server(
    proxied_store: tuple[PolicyStore, TcpProxy]
) -> None:
    store, proxy = proxied_store
    engine = Engine(store, ServiceSettings(reload_interval_s=0.2))
    settings = ServiceSettings(store_wait_s=3.0, require_infer_token=False)
    try:
        with TestClient(create_app(engine, settings)) as client:
            assert _act(client, "").status_code == 200  # red's policies loaded
            proxy.hang()
            slow: dict[str, Any] = {}

            def needs_the_store() -> None:  # blue's task policy is not loaded
                t = time.monotonic()
                slow["response"] = client.post("/v1/act", json={
                    "env": "toy", "goal": "blue", "observation": [0.5] * OBS, "sample": False})
                slow["s"] = time.monotonic() - t

            thread = threading.Thread(target=needs_the_store)
            thread.start()
            time.sleep(0.2)
            worst, answered_meanwhile = 0.0, 0
            while thread.is_alive():  # meanwhile: health and loaded policies answer at once
                t = time.monotonic()
                assert client.get("/healthz").status_code == 200
                assert _act(client, "").status_code == 200
                worst = max(worst, time.monotonic() - t)
                answered_meanwhile += thread.is_alive()  # both answered, the step still waiting
            thread.join()
            assert slow["response"].status_code == 503, slow["response"].text
            assert "did not answer within 3 s" in slow["response"].json()["detail"]
            # The step waited its 3 s, and no more than that by far (the bound is for liveness).
            assert 2.9 <= slow["s"] < 30.0, slow["s"]
            # A loop that waited on the database would hold health and the loaded policies' steps
            # until the step's 3 s were up: no pair of them would be answered while it waits.
            # Measured here: 500-650 pairs (the slowest pair 0.04 s); 10 leaves room for a
            # machine many times busier without counting time.
            assert answered_meanwhile >= 10, (answered_meanwhile, worst)
            proxy.restore()
    finally:
        engine.stop()


def test_known_tokens_keep_working_while_the_database_hangs(
    proxied_store: tuple[PolicyStore, TcpProxy]
) -> None:
    """A token whose cached check is stale is answered from the cache and asked again in the
    background: a store that hangs costs its steps nothing, and a revocation still lands."""
    store, proxy = proxied_store
    _, known = store.create_token(f"robot-{time.monotonic_ns()}", ["infer"], actor="op")
    _, never_used = store.create_token(f"spare-{time.monotonic_ns()}", ["infer"], actor="op")
    engine = Engine(store, ServiceSettings(reload_interval_s=0.2))
    # A step that waited for the store would take its whole 5 s wait; one answered from the cache
    # takes milliseconds (measured: the slowest 0.2 s). The 5 s keep the two far apart.
    settings = ServiceSettings(token_cache_s=0.2, require_infer_token=True, store_wait_s=5.0)
    try:
        with TestClient(create_app(engine, settings)) as client:
            assert _act(client, known).status_code == 200
            proxy.hang()
            statuses, worst = [], 0.0
            deadline = time.monotonic() + 3.0  # fifteen times the token cache's 0.2 s
            while time.monotonic() < deadline:
                t = time.monotonic()
                statuses.append(_act(client, known).status_code)
                worst = max(worst, time.monotonic() - t)
                time.sleep(0.02)
            assert set(statuses) == {200}, statuses
            assert worst < 4.0, worst  # none waited for the store (its wait is 5 s)
            t = time.monotonic()
            assert _act(client, never_used).status_code == 503  # cannot be checked: retry
            assert time.monotonic() - t >= 4.9  # this one did wait for the store
            proxy.restore()
            _revoked_takes_effect(store, client, known, within_s=20.0)  # hung connections give up first
    finally:
        engine.stop()
