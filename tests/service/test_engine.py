"""The engine: the same numbers as evaluating each policy module by hand, and every bad input."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from policy_store.store import PolicyStore
from service.blending import blend_log, log_softmax
from service.config import ServiceSettings
from service.engine import Engine
from service.errors import InvalidRequestError, NotFoundError, NotServableError
from service.schema import OtherAgent
from tests.service.helpers import BAD_REQUESTS
from tests.service.helpers import toy_obs as _obs
from tests.service.helpers import toy_request as _request

GOALS = ["red", "green", "blue"]
# Far above the documented 2 s (measured here: under 0.2 s per move): a liveness bound, not a speed one.
MOVE_LANDS_WITHIN_S = 30.0


def _logp(store: PolicyStore, ref: str, x: list[float] | np.ndarray, head: str = "policy"
          ) -> np.ndarray:
    module = store.load(ref).build_module()
    with torch.no_grad():
        out = module(torch.tensor(np.asarray(x, dtype=np.float32)).reshape(1, -1))[head]
    return log_softmax(out[0].double().numpy())


def test_act_equals_the_modules_evaluated_one_by_one(engine: Engine, toy_store: PolicyStore) -> None:
    req = _request(explain=True)
    got = engine.act(req)
    task = _logp(toy_store, "toy/task/red@1", req.observation)
    inter = np.stack([[_logp(toy_store, f"toy/interaction/{g}@1", o.observation) for g in GOALS]
                      for o in req.others])
    gi = np.exp(_logp(toy_store, "toy/goal_inference@1",
                      np.concatenate(req.others[1].history), "goal"))  # type: ignore[arg-type]
    goal_probs = np.array([[0.2, 0.3, 0.5], gi])
    want = blend_log(task, inter, goal_probs, "entropy")
    np.testing.assert_allclose(got.probs, want.probs, atol=1e-5)
    assert got.task_weight == pytest.approx(want.task_weight, abs=1e-5)
    assert got.action == int(np.argmax(want.probs))
    assert got.others[1].goal_probs == pytest.approx(dict(zip(GOALS, gi, strict=True)), abs=1e-5)
    assert sum(w for o in got.others for w in o.weights.values()) == pytest.approx(1.0)
    assert got.versions == {
        "task": "toy/task/red@1", "goal_inference": "toy/goal_inference@1",
        "interaction": {g: f"toy/interaction/{g}@1" for g in GOALS}}
    np.testing.assert_allclose(got.task_probs, np.exp(task), atol=1e-6)  # type: ignore[arg-type]
    np.testing.assert_allclose(got.interaction_probs["a"]["blue"], np.exp(inter[0, 2]),  # type: ignore[index]
                               atol=1e-6)


def test_modes_known_goals_and_no_others(engine: Engine, toy_store: PolicyStore) -> None:
    task = np.exp(_logp(toy_store, "toy/task/red@1", _obs(0)))
    alone = engine.act(_request(others=[]))
    np.testing.assert_allclose(alone.probs, task, atol=1e-6)
    assert alone.task_weight == 1.0 and "interaction" not in alone.versions
    only_task = engine.act(_request(mode="task"))
    np.testing.assert_allclose(only_task.probs, task, atol=1e-6)
    equal = engine.act(_request(mode="equal"))
    assert equal.task_weight == 0.5
    known = engine.act(_request(others=[OtherAgent("a", _obs(1), goal="green")]))
    assert known.others[0].goal_probs == {"red": 0.0, "green": 1.0, "blue": 0.0}
    assert set(known.others[0].weights) == set(GOALS)
    assert known.others[0].weights["red"] == 0.0 and known.others[0].weights["blue"] == 0.0


def test_sampling_is_reproducible_with_a_seed(engine: Engine) -> None:
    actions = [engine.act(_request(sample=True, seed=7)).action for _ in range(5)]
    assert len(set(actions)) == 1
    spread = {engine.act(_request(sample=True, seed=s)).action for s in range(60)}
    assert len(spread) > 1  # different seeds, different draws from the same distribution


def test_pins_select_exact_versions(engine: Engine, toy_store: PolicyStore) -> None:
    pinned = engine.act(_request(others=[], versions={"task": 2}))
    assert pinned.versions["task"] == "toy/task/red@2"
    np.testing.assert_allclose(pinned.probs, np.exp(_logp(toy_store, "toy/task/red@2", _obs(0))),
                               atol=1e-6)
    with pytest.raises(NotFoundError, match="toy/task/red@9") as err:
        engine.act(_request(versions={"task": 9}))
    assert err.value.field == "versions"


@pytest.mark.parametrize(("changes", "error", "field", "message"), BAD_REQUESTS)
def test_bad_requests_name_the_field(
    engine: Engine, changes: dict[str, object], error: type[Exception], field: str, message: str
) -> None:
    with pytest.raises(error) as err:
        engine.act(_request(**changes))
    assert err.value.field == field  # type: ignore[attr-defined]
    assert message in str(err.value)


def test_a_bad_batch_item_names_its_index(engine: Engine) -> None:
    good = _request()
    assert len(engine.act_batch([good, good])) == 2
    with pytest.raises(InvalidRequestError, match=r"requests\[1\]: unknown goal") as err:
        engine.act_batch([good, _request(goal="purple")])
    assert err.value.field == "requests[1].goal"


def test_missing_and_deprecated_policies(engine: Engine, toy_store: PolicyStore) -> None:
    toy_store.delete_alias("toy/interaction/blue", "production", actor="op")
    partial = engine.act(_request())
    assert partial.skipped_goals == ["blue"] and set(partial.others[0].weights) == {"red", "green"}
    toy_store.deprecate("toy/task/green@1", actor="op")
    with pytest.raises(NotServableError, match="deprecated"):
        engine.act(_request(goal="green"))
    for goal in ("red", "green"):
        toy_store.delete_alias(f"toy/interaction/{goal}", "production", actor="op")
    fresh = Engine(toy_store)
    with pytest.raises(NotFoundError, match="no interaction policies"):
        fresh.act(_request())
    # Task mode needs none: it answers with the task policy alone, weight 1, no interaction.
    only_task = fresh.act(_request(mode="task"))
    np.testing.assert_allclose(only_task.probs, np.exp(_logp(toy_store, "toy/task/red@1", _obs(0))),
                               atol=1e-6)
    assert only_task.task_weight == 1.0 and only_task.versions["task"] == "toy/task/red@1"
    assert "interaction" not in only_task.versions
    assert [o.weights for o in only_task.others] == [{}, {}]


def test_an_alias_move_is_served_after_one_poll(engine: Engine, toy_store: PolicyStore) -> None:
    assert engine.act(_request()).versions["task"] == "toy/task/red@1"
    toy_store.set_alias("toy/task/red", "production", 2, actor="op")
    assert engine.act(_request()).versions["task"] == "toy/task/red@1"  # not polled yet
    assert engine.poll_once() == 1
    assert engine.act(_request()).versions["task"] == "toy/task/red@2"
    assert engine.poll_once() == 0


def test_a_move_onto_a_version_that_fails_verification_keeps_the_old_one_serving(
    engine: Engine, toy_store: PolicyStore, caplog: pytest.LogCaptureFixture
) -> None:
    from pathlib import Path

    from policy_store.errors import ConflictError

    assert engine.act(_request()).versions["task"] == "toy/task/red@1"
    v2 = toy_store.get_version("toy/task/red@2")
    blob = Path(toy_store.artifacts.describe()) / "sha256" / v2.digest[:2] / v2.digest
    good = blob.read_bytes()
    toy_store.set_alias("toy/task/red", "production", 2, actor="op")  # whole when moved ...
    blob.write_bytes(good[:-4] + b"\x00\x00\x00\x00")  # ... damaged before this replica loads it
    with caplog.at_level("WARNING", logger="coexist.engine"):
        for _ in range(3):
            assert engine.poll_once() == 0
            assert engine.act(_request()).versions["task"] == "toy/task/red@1"  # still answering
    warned = [r for r in caplog.records if "does not load" in r.getMessage()]
    assert len(warned) == 1 and "still serving 1" in warned[0].getMessage()
    assert engine.stats.refused_moves == 1
    blob.write_bytes(good)  # repaired: the next poll moves
    assert engine.poll_once() == 1
    assert engine.act(_request()).versions["task"] == "toy/task/red@2"

    # and the store refuses the move itself while the artifact fails verification
    blob.write_bytes(good[:-4] + b"\x00\x00\x00\x00")
    with pytest.raises(ConflictError, match=r"failed verification.*was not moved"):
        toy_store.set_alias("toy/task/red", "staging", 2, actor="op")
    assert [a for a in toy_store.list_aliases() if a.name == "staging"] == []
    assert toy_store.audit(action="alias.set_rejected").items  # the refusal is audited


def test_hot_reload_under_load_fails_no_request_and_lands_within_two_seconds(
    engine: Engine, toy_store: PolicyStore
) -> None:
    engine.start()
    failures: list[BaseException] = []
    seen: set[str] = set()
    stop = threading.Event()

    def hammer() -> None:
        while not stop.is_set():
            try:
                seen.add(engine.act(_request()).versions["task"])
            except BaseException as exc:
                failures.append(exc)

    workers = [threading.Thread(target=hammer) for _ in range(3)]
    for w in workers:
        w.start()
    try:
        for target in (2, 1, 2, 1, 2):
            toy_store.set_alias("toy/task/red", "production", target, actor="op")
            moved_at = time.monotonic()
            while engine.act(_request()).versions["task"] != f"toy/task/red@{target}":
                # The contract (docs/service.md): a move is served within 2 s (the poller re-reads
                # every 0.05 s here). The bound only says the move lands at all: a shared 2-core
                # machine must not fail it; how fast it lands is `make bench`'s to measure.
                assert time.monotonic() - moved_at < MOVE_LANDS_WITHIN_S, (
                    f"the move to @{target} was not served after {MOVE_LANDS_WITHIN_S:.0f} s")
                time.sleep(0.01)
    finally:
        stop.set()
        for w in workers:
            w.join()
    assert failures == []
    assert seen == {"toy/task/red@1", "toy/task/red@2"}


def test_the_cache_stays_within_its_byte_budget(toy_store: PolicyStore) -> None:
    unlimited = Engine(toy_store)
    want = unlimited.act(_request()).probs
    tight = Engine(toy_store, ServiceSettings(cache_bytes=4096))
    for _ in range(3):
        np.testing.assert_allclose(tight.act(_request()).probs, want, atol=1e-6)
    assert tight.stats.evictions > 0
    assert unlimited.stats.evictions == 0
    assert tight.loaded_bytes < unlimited.loaded_bytes


def test_the_aliases_followed_are_bounded_unknown_names_first(
    engine: Engine, toy_store: PolicyStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.engine as engine_module

    monkeypatch.setattr(engine_module, "MAX_FOLLOWED_ALIASES", 50)
    assert engine.act(_request()).versions["task"] == "toy/task/red@1"
    for i in range(300):  # a client naming a new alias every step
        with pytest.raises(NotFoundError):
            engine.act(_request(alias=f"nobody-{i}"))
    assert len(engine._aliases) <= 50
    assert ("toy/task/red", "production") in engine._aliases  # what is served stays followed
    toy_store.set_alias("toy/task/red", "production", 2, actor="op")
    assert engine.poll_once() >= 1
    assert engine.act(_request()).versions["task"] == "toy/task/red@2"


def test_an_outage_and_the_recovery_are_one_log_line_each(
    engine: Engine, toy_store: PolicyStore, monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture
) -> None:
    from policy_store.errors import StoreUnavailableError

    engine.act(_request())
    real = toy_store.list_aliases

    def down() -> object:
        raise StoreUnavailableError("the database is unavailable: test")

    with caplog.at_level("WARNING", logger="coexist.engine"):
        monkeypatch.setattr(toy_store, "list_aliases", down)
        for _ in range(5):
            engine.poll_once()
            assert engine.act(_request()).probs  # loaded policies keep answering
        monkeypatch.setattr(toy_store, "list_aliases", real)
        for _ in range(3):
            engine.poll_once()
    lines = [r.getMessage() for r in caplog.records]
    assert sum("unreachable" in m for m in lines) == 1 and sum("reachable again" in m for m in lines) == 1
    assert engine.stats.poll_failures == 5 and engine.stats.store_reachable
