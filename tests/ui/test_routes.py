"""The console's routes in process (no browser): scopes, bad input as clear 4xx, live-episode bounds."""

from __future__ import annotations

import hashlib
import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from policy_store.artifacts import encode_safetensors
from policy_store.store import PolicyStore
from service.engine import Engine
from service.rest.app import create_app
from service.ui import ConsoleSettings
from service.ui.episodes import LiveEpisodes
from service.ui.reports import figure_path, find_reports
from tests.ui.populate import register_cooking
from trainer import envs


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PolicyStore]:
    root = tmp_path_factory.mktemp("routes")
    st = PolicyStore.open(f"sqlite:///{root / 's.sqlite'}", str(root / "art"), check_schema=False)
    st.upgrade()
    register_cooking(st)
    yield st
    st.close()


@pytest.fixture(scope="module")
def tokens(store: PolicyStore) -> dict[str, str]:
    return {name: store.create_token(name, scopes, actor="t")[1]
            for name, scopes in (("r", ["read"]), ("w", ["read", "write"]), ("i", ["infer"]))}


@pytest.fixture
def client(store: PolicyStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[TestClient]:
    monkeypatch.setenv("COEXIST_REPORTS_DIR", str(tmp_path / "reports"))
    with TestClient(create_app(Engine(store), require_infer_token=True)) as c:
        yield c


def bearer(secret: str) -> dict[str, str]:
    return {"authorization": f"Bearer {secret}"}


def test_pages_need_read_and_sign_in_keeps_the_token_in_an_httponly_cookie(
        client: TestClient, tokens: dict[str, str]) -> None:
    assert client.get("/ui/policies").status_code == 401
    assert client.get("/ui/policies", headers=bearer(tokens["i"])).status_code == 403  # infer only
    bad = client.post("/ui/login", data={"token": "cx_nope"})
    assert bad.status_code == 401 and "valid bearer token" in bad.text
    ok = client.post("/ui/login", data={"token": tokens["r"], "next": "https://evil.example/"},
                     follow_redirects=False)
    assert ok.status_code == 303 and ok.headers["location"] == "/ui"  # no redirect off the console
    cookie = ok.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "path=/ui" in cookie
    page = client.get("/ui/policies")
    assert page.status_code == 200 and "cooking/task/cucumber_onion" in page.text
    home = client.get("/ui").text  # goals marked by what production serves for them
    assert '<span class="tag served-task" title="task">cucumber_onion</span>' in home
    assert '<span class="tag served-interaction" title="interaction">bread_carrot</span>' in home
    assert '<span class="tag " title="no policy served">tomato_lettuce</span>' in home
    weights = client.get("/ui/artifact/cooking/task/cucumber_onion@1")
    assert weights.status_code == 200
    assert hashlib.sha256(weights.content).hexdigest() == weights.headers["x-coexist-sha256"]


@pytest.mark.parametrize(("path", "status", "field"), [
    ("/ui/version/not-a-ref", 422, "ref"),
    ("/ui/version/cooking/task/cucumber_onion@99", 404, "ref"),
    ("/ui/policy/cooking/task/nope", 404, "policy"),
    ("/ui/audit?limit=0", 422, "limit"),
    ("/ui/audit?page_token=garbage", 422, None),
    ("/ui/policies?kind=bogus", 422, None),
    ("/ui/reports?run=../../etc", 404, "run"),
])
def test_bad_input_is_a_clear_error_page_never_a_500(client: TestClient, tokens: dict[str, str], path: str,
                                                      status: int, field: str | None) -> None:
    answer = client.get(path, headers=bearer(tokens["r"]))
    assert answer.status_code == status, answer.text
    assert 'role="alert"' in answer.text
    if field:
        assert f"<code>{field}</code>" in answer.text


def test_alias_moves_need_write_the_session_form_field_and_a_current_expectation(
        client: TestClient, store: PolicyStore, tokens: dict[str, str]) -> None:
    policy = "cooking/task/cucumber_onion"
    page = f"/ui/move/{policy}?alias=staging&version=1"
    assert client.get(page, headers=bearer(tokens["r"])).status_code == 403
    form = client.get(page, headers=bearer(tokens["w"]))
    assert form.status_code == 200
    csrf = re.search(r'name="csrf" value="(\w+)"', form.text)
    assert csrf is not None
    fields = {"alias": "staging", "version": "1", "expected_version": "0"}
    forged = client.post(f"/ui/move/{policy}", headers=bearer(tokens["w"]), data={**fields, "csrf": "0" * 32})
    assert forged.status_code == 403 and "csrf" in forged.text
    moved = client.post(f"/ui/move/{policy}", headers=bearer(tokens["w"]), data={**fields, "csrf": csrf[1]},
                        follow_redirects=False)
    assert moved.status_code == 303
    assert store.resolve(policy, "staging").number == 1
    again = client.post(f"/ui/move/{policy}", headers=bearer(tokens["w"]), data={**fields, "csrf": csrf[1]})
    assert again.status_code == 409 and "expected absent" in again.text
    bad = client.post(f"/ui/move/{policy}", headers=bearer(tokens["w"]),
                      data={**fields, "version": "x", "csrf": csrf[1]})
    assert bad.status_code == 422 and "<code>version</code>" in bad.text
    zero = client.get(f"/ui/move/{policy}?alias=staging&version=0", headers=bearer(tokens["w"]))
    assert zero.status_code == 422
    # The store numbers versions up to 2**31 - 1: one more is refused as the form's field.
    huge = client.get(f"/ui/move/{policy}?alias=staging&version={2**31}", headers=bearer(tokens["w"]))
    assert huge.status_code == 422 and "<code>version</code>" in huge.text
    top = client.get(f"/ui/move/{policy}?alias=staging&version={2**31 - 1}", headers=bearer(tokens["w"]))
    assert top.status_code == 404  # a valid number the store has no version for


def test_live_episode_needs_infer_when_required_and_validates_its_body(
        client: TestClient, tokens: dict[str, str]) -> None:
    body = {"env": "cooking", "n_agents": 2, "method": "perfect_gi", "seed": 3}
    assert client.post("/ui/api/episodes", json=body).status_code == 401
    for bad, field in [({**body, "env": "nowhere"}, "env"), ({**body, "n_agents": 7}, "n_agents"),
                       ({**body, "n_agents": True}, "n_agents"), ({**body, "method": "joint"}, "method"),
                       ({**body, "goals": ["cucumber_onion"]}, "goals"),
                       ({**body, "goals": ["cucumber_onion", "soup"]}, "goals"),
                       ({**body, "seed": "1"}, "seed")]:
        answer = client.post("/ui/api/episodes", json=bad, headers=bearer(tokens["i"]))
        assert answer.status_code == 422 and answer.json()["field"] == field, (bad, answer.text)
    unserved = client.post("/ui/api/episodes", json={**body, "goals": ["tomato_lettuce", "bread_carrot"]},
                           headers=bearer(tokens["i"]))
    assert unserved.status_code == 404 and "task policy for agent_0's goal 'tomato_lettuce'" in unserved.text
    raw = client.post("/ui/api/episodes", content=b"{", headers={**bearer(tokens["i"]),
                                                                "content-type": "application/json"})
    assert raw.status_code == 422 and raw.json()["field"] == "body"
    created = client.post("/ui/api/episodes", json=body, headers=bearer(tokens["i"]))
    assert created.status_code == 201
    state = created.json()
    assert state["goals"]["agent_0"] == "cucumber_onion"
    assert state["frame"].startswith("data:image/png;base64,")
    step = client.post(f"/ui/api/episodes/{state['id']}/step", headers=bearer(tokens["i"])).json()
    assert step["t"] == 1 and 0.0 <= step["task_weight"] <= 1.0
    (other,) = step["others"]
    truth = state["goals"]["agent_1"]
    assert other["goal_probs"][truth] == pytest.approx(1.0)  # perfect_gi: told the true goal
    assert sum(other["weights"].values()) == pytest.approx(1.0)
    assert client.delete(f"/ui/api/episodes/{state['id']}", headers=bearer(tokens["i"])).status_code == 204
    gone = client.post(f"/ui/api/episodes/{state['id']}/step", headers=bearer(tokens["i"]))
    assert gone.status_code == 404 and gone.json()["field"] == "episode"


def test_live_episodes_are_bounded_and_time_out(store: PolicyStore) -> None:
    live = LiveEpisodes(Engine(store), capacity=2, idle_s=0.2)
    first, _ = live.create("cooking", 1, "task", None, 0)
    live.create("cooking", 1, "task", None, 1)
    with pytest.raises(Exception, match="2 live episodes are running") as full:
        live.create("cooking", 1, "task", None, 2)
    assert getattr(full.value, "status", None) == 503
    assert live.step(first.id)["t"] == 1
    time.sleep(0.3)
    live.create("cooking", 1, "task", None, 3)  # the idle two were closed
    assert len(live) == 1


def test_a_live_episode_with_others_plays_the_envs_coexistence_options(store: PolicyStore) -> None:
    """Cooking with two agents lays its ingredients out for interaction (its class's
    ``coexistence_options``); alone it keeps the task layout; environments that declare none get none."""
    assert envs.coexistence_options("cooking") == {"scenario": "interaction"}
    assert envs.coexistence_options("particle") == envs.coexistence_options("foraging") == {}
    live = LiveEpisodes(Engine(store), capacity=4, idle_s=60)
    pair, _ = live.create("cooking", 2, "perfect_gi", None, 3)
    alone, _ = live.create("cooking", 1, "task", None, 4)
    assert pair.env.scenario == "interaction" and alone.env.scenario == "task"


def test_reports_are_found_and_figures_cannot_leave_the_root(tmp_path: Path) -> None:
    (tmp_path / "a" / "run1").mkdir(parents=True)
    (tmp_path / "a" / "run1" / "results.json").write_text('{"scenario": {"env": "cooking"}, "summary": {}}')
    (tmp_path / "a" / "run1" / "reward.png").write_bytes(b"\x89PNG")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "results.json").write_text("{")
    (tmp_path / "secret.png").write_bytes(b"\x89PNG")
    found = {r.name: r for r in find_reports(tmp_path)}
    assert set(found) == {"a/run1", "broken"}
    assert found["a/run1"].figures == ("reward.png",) and found["broken"].error
    assert figure_path(tmp_path, "a/run1", "reward.png") == (tmp_path / "a/run1/reward.png").resolve()
    assert figure_path(tmp_path, "a/run1", "../../secret.png") is None
    assert figure_path(tmp_path, "..", "secret.png") is None
    assert figure_path(tmp_path, ".", "secret.png") is None  # no results.json beside it


def test_console_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COEXIST_REPORTS_DIR", "/nowhere")
    monkeypatch.setenv("COEXIST_CONSOLE_LIVE_EPISODES", "3")
    settings = ConsoleSettings()
    assert settings.reports_dir == Path("/nowhere") and settings.console_live_episodes == 3
    monkeypatch.setenv("COEXIST_CONSOLE_LIVE_EPISODES", "0")
    with pytest.raises(ValueError, match="console_live_episodes"):
        ConsoleSettings()


def test_a_live_episode_is_played_in_the_kitchen_its_task_policy_was_trained_in(tmp_path: Path) -> None:
    st = PolicyStore.open(f"sqlite:///{tmp_path / 's.sqlite'}", str(tmp_path / "art"), check_schema=False)
    st.upgrade()
    register_cooking(st)
    live = LiveEpisodes(Engine(st), capacity=2, idle_s=60)
    try:
        before, _ = live.create("cooking", 1, "task", ["cucumber_onion"], 0)
        assert "plates_per_agent" not in before.env.spec().options  # trained with the env's defaults
        latest = st.resolve("cooking/task/cucumber_onion", "production")
        loaded = st.load(latest.ref)
        st.register("cooking", "task", "cucumber_onion", encode_safetensors(loaded.tensors), latest.spec,
                    actor="t", aliases=["production"],
                    metadata={"env_options": {"n_agents": 1, "plates_per_agent": 1}})
        after, _ = live.create("cooking", 1, "task", ["cucumber_onion"], 0)
        assert after.env.spec().options["plates_per_agent"] == 1
        assert after.env.spec().options["n_agents"] == 1
    finally:
        st.close()


def test_a_policy_page_lists_that_policys_versions_only(client: TestClient, tokens: dict[str, str]) -> None:
    # cooking holds a task policy, a goal-inference model and four interaction policies, one version each
    for name in ("cooking/goal_inference", "cooking/interaction/bread_carrot"):
        page = client.get(f"/ui/policy/{name}", headers=bearer(tokens["r"]))
        assert page.status_code == 200
        refs = set(re.findall(r"cooking/[a-z_]+(?:/[a-z_]+)?@\d+", page.text))
        assert refs == {f"{name}@1"}
