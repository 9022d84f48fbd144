"""The store's behaviour on SQLite and PostgreSQL: versions, aliases, lineage, listing, audit."""

from __future__ import annotations

import pytest

from policy_store.entities import PolicyKind
from policy_store.errors import (
    AlreadyExistsError,
    ConflictError,
    DeprecatedVersionError,
    InvalidInputError,
    NotFoundError,
)
from policy_store.store import PolicyStore
from tests.policy_store.helpers import TOY_ENV, toy_spec, toy_weights


def test_environment_round_trip_and_idempotent_redeclaration(store: PolicyStore) -> None:
    env = store.get_environment("toy")
    assert env.observation_shapes["goal_inference"] == (3, 2, 3, 3)
    assert env.goals == ("red", "green", "blue")
    assert env.action_count == 5
    again = store.register_environment(**TOY_ENV, actor="someone-else")
    assert again == env
    changed = dict(TOY_ENV, goals=["red", "green"])
    with pytest.raises(AlreadyExistsError, match="different definition"):
        store.register_environment(**changed, actor="tester")
    assert [e.name for e in store.list_environments()] == ["toy"]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"name": "Bad Name"}, "environment"),
        ({"action_count": 1}, "action_count"),
        ({"goals": []}, "goals"),
        ({"goals": ["a", "a"]}, "goals"),
        ({"observation_shapes": {"task": [3]}}, "observation_shapes"),
        ({"observation_shapes": {"task": [0], "interaction": [1], "goal_inference": [1]}},
         "observation_shapes"),
    ],
)
def test_bad_environment_declarations_name_the_field(
    store: PolicyStore, change: dict[str, object], field: str
) -> None:
    decl = dict(TOY_ENV, name="other") | change
    with pytest.raises(InvalidInputError) as err:
        store.register_environment(**decl, actor="t")  # type: ignore[arg-type]
    assert err.value.field == field
    assert [e.name for e in store.list_environments()] == ["toy"]


def test_versions_are_numbered_per_policy_and_immutable(store: PolicyStore) -> None:
    a1 = store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="alice",
                        metadata={"seed": 1, "metrics": {"return": 3.5}})
    a2 = store.register("toy", "task", "red", toy_weights(seed=2), toy_spec(), actor="bob")
    b1 = store.register("toy", "task", "green", toy_weights(seed=1), toy_spec(), actor="alice")
    assert (a1.number, a2.number, b1.number) == (1, 2, 1)
    assert a1.digest == b1.digest != a2.digest  # content-addressed: same bytes, same blob
    assert a1.metadata == {"seed": 1, "metrics": {"return": 3.5}}
    again = store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="alice")
    assert again.number == 3  # a re-upload is a new version, never an overwrite
    assert store.get_version("toy/task/red@1") == store.get_version("toy/task/red@1")
    assert store.get_version("toy/task/red").number == 3  # bare ref: the latest
    assert store.get_version("toy/task/red@1").registered_by == "alice"


def test_idempotent_registration_returns_the_existing_version(store: PolicyStore) -> None:
    v1 = store.register("toy", "task", "red", toy_weights(), toy_spec(), actor="a")
    same = store.register("toy", "task", "red", toy_weights(), toy_spec(), actor="a",
                          idempotent=True)
    assert same.number == v1.number == 1
    other = store.register("toy", "task", "red", toy_weights(seed=9), toy_spec(), actor="a",
                           idempotent=True)
    assert other.number == 2


def test_kinds_and_goals(store: PolicyStore) -> None:
    gi = store.register("toy", "goal_inference", "", toy_weights("goal_inference"),
                        toy_spec("goal_inference"), actor="t")
    assert gi.ref == "toy/goal_inference@1"
    joint = store.register("toy", "joint", "red+blue", toy_weights("joint"), toy_spec("joint"),
                           actor="t")
    assert joint.policy.kind is PolicyKind.JOINT and joint.policy.goal == "red+blue"
    inter = store.register("toy", "interaction", "blue", toy_weights("interaction"),
                           toy_spec("interaction"), actor="t")
    assert inter.ref == "toy/interaction/blue@1"
    policies = {p.name for p in store.list_policies(env="toy")}
    assert policies == {"toy/goal_inference", "toy/joint/red+blue", "toy/interaction/blue"}


def test_lineage_names_the_partner_version(store: PolicyStore) -> None:
    task = store.register("toy", "task", "red", toy_weights(), toy_spec(), actor="t")
    inter = store.register("toy", "interaction", "red", toy_weights("interaction"),
                           toy_spec("interaction"), actor="t", trained_against=[task.ref])
    assert inter.trained_against == ("toy/task/red@1",)
    assert store.get_version(inter.ref).trained_against == ("toy/task/red@1",)
    with pytest.raises(NotFoundError, match="toy/task/red@7"):
        store.register("toy", "interaction", "red", toy_weights("interaction"),
                       toy_spec("interaction"), actor="t", trained_against=["toy/task/red@7"])
    with pytest.raises(InvalidInputError, match="exact versions"):
        store.register("toy", "interaction", "red", toy_weights("interaction"),
                       toy_spec("interaction"), actor="t", trained_against=["toy/task/red"])
    assert store.get_version("toy/interaction/red").number == 1


def test_aliases_set_move_cas_delete(store: PolicyStore) -> None:
    for seed in range(3):
        store.register("toy", "task", "red", toy_weights(seed=seed), toy_spec(), actor="t")
    store.set_alias("toy/task/red", "production", 1, actor="op1", expected_version=0)
    assert store.resolve("toy/task/red", "production").number == 1
    moved = store.set_alias("toy/task/red", "production", 2, actor="op1", expected_version=1)
    assert moved.version == 2
    with pytest.raises(ConflictError, match="points at version 2, the caller expected version 1"):
        store.set_alias("toy/task/red", "production", 3, actor="op2", expected_version=1)
    assert store.resolve("toy/task/red", "production").number == 2
    store.set_alias("toy/task/red", "staging", 3, actor="op2")
    assert store.get_version("toy/task/red@3").aliases == ("staging",)
    assert {(a.name, a.version) for a in store.list_aliases("toy/task/red")} == {
        ("production", 2), ("staging", 3)}
    with pytest.raises(ConflictError):
        store.delete_alias("toy/task/red", "staging", actor="op2", expected_version=2)
    store.delete_alias("toy/task/red", "staging", actor="op2", expected_version=3)
    with pytest.raises(NotFoundError, match="no alias 'staging'"):
        store.resolve("toy/task/red", "staging")
    with pytest.raises(NotFoundError, match="unknown version toy/task/red@9"):
        store.set_alias("toy/task/red", "production", 9, actor="op1")
    # Both the successful moves and the rejected attempt are in the trail.
    trail = [(e.action, e.actor, e.from_version, e.to_version)
             for e in store.audit(subject_prefix="toy/task/red:production").items]
    assert trail == [
        ("alias.set", "op1", None, 1),
        ("alias.set", "op1", 1, 2),
        ("alias.set_rejected", "op2", None, 3),
    ]


def test_deprecated_versions_load_by_pin_but_never_through_an_alias(store: PolicyStore) -> None:
    store.register("toy", "task", "red", toy_weights(seed=1), toy_spec(), actor="t",
                   aliases=["production"])
    store.register("toy", "task", "red", toy_weights(seed=2), toy_spec(), actor="t")
    dep = store.deprecate("toy/task/red@1", actor="op", reason="diverged")
    assert dep.deprecated and dep.deprecation_reason == "diverged"
    with pytest.raises(DeprecatedVersionError, match="deprecated"):
        store.resolve("toy/task/red", "production")
    with pytest.raises(DeprecatedVersionError):
        store.load("toy/task/red:production")
    assert store.load("toy/task/red@1").version.number == 1
    with pytest.raises(DeprecatedVersionError):
        store.set_alias("toy/task/red", "staging", 1, actor="op")
    store.set_alias("toy/task/red", "production", 2, actor="op")
    assert store.resolve("toy/task/red", "production").number == 2
    listed = store.list_versions(env="toy", include_deprecated=False).items
    assert [v.number for v in listed] == [2]
    with pytest.raises(InvalidInputError, match="exact version"):
        store.deprecate("toy/task/red", actor="op")


def test_listing_filters_and_pages(store: PolicyStore) -> None:
    for i in range(12):
        store.register("toy", "task", ["red", "green", "blue"][i % 3], toy_weights(seed=i),
                       toy_spec(), actor="alice" if i < 6 else "bob")
    seen, token, pages = [], None, 0
    while True:
        page = store.list_versions(env="toy", limit=5, page_token=token)
        seen += [v.ref for v in page.items]
        pages += 1
        token = page.next_token
        if token is None:
            break
    assert pages == 3 and len(seen) == 12 == len(set(seen))
    assert [v.ref for v in store.list_versions(goal="green").items] == [
        "toy/task/green@1", "toy/task/green@2", "toy/task/green@3", "toy/task/green@4"]
    assert len(store.list_versions(registered_by="bob").items) == 6
    assert store.list_versions(env="nope").items == ()
    assert len(store.list_versions(kind="task", limit=1000).items) == 12
    with pytest.raises(InvalidInputError, match="kind"):
        store.list_versions(kind="tusk")
    with pytest.raises(InvalidInputError, match="page token"):
        store.list_versions(page_token="garbage!")
    with pytest.raises(InvalidInputError, match="limit"):
        store.list_versions(limit=0)


def test_load_builds_the_network_with_the_stored_weights(store: PolicyStore) -> None:
    import numpy as np
    import torch

    v = store.register("toy", "task", "red", toy_weights(seed=4), toy_spec(), actor="t")
    loaded = store.load(v.ref)
    module = loaded.build_module()
    out = module(torch.zeros(2, 2, 3, 3))
    assert out["policy"].shape == (2, 5) and out["value"].shape == (2, 1)
    np.testing.assert_array_equal(
        module.nets["policy"].output.weight.detach().numpy(), loaded.tensors["policy.output.weight"]
    )


def test_unknown_things_are_not_found(store: PolicyStore) -> None:
    with pytest.raises(NotFoundError, match="unknown environment 'nope'"):
        store.get_environment("nope")
    with pytest.raises(NotFoundError, match="unknown policy toy/task/red"):
        store.get_version("toy/task/red@1")
    with pytest.raises(InvalidInputError, match="policy kind"):
        store.get_version("toy/tusk/red@1")


def test_a_policy_packaged_as_the_docs_say_registers_and_loads_back(
    store: PolicyStore, tmp_path
) -> None:  # type: ignore[no-untyped-def]
    import torch
    from safetensors.torch import save_file

    from policy_store.networks import build_module, parse_spec

    spec = toy_spec()
    net = build_module(parse_spec(spec))
    save_file(net.state_dict_for_artifact(), str(tmp_path / "weights.safetensors"))
    v = store.register("toy", "task", "blue", (tmp_path / "weights.safetensors").read_bytes(),
                       spec, actor="elsewhere")
    loaded = store.load(v.ref).build_module()
    x = torch.randn(3, 2, 3, 3)
    torch.testing.assert_close(loaded(x)["policy"], net(x)["policy"])


def test_tokens_are_random_hashed_scoped_and_revocable(store: PolicyStore) -> None:
    from policy_store.errors import AlreadyExistsError as Exists

    token, secret = store.create_token("ci-bot", ["write"], actor="admin")
    other, secret2 = store.create_token("robot", ["infer"], actor="admin")
    assert secret.startswith("cx_") and len(secret) > 40 and secret != secret2
    assert store.authenticate(secret) == token
    assert token.allows("read") and token.allows("write") and not token.allows("admin")
    assert other.allows("infer") and not other.allows("read")
    assert store.authenticate(secret + "x") is None and store.authenticate("garbage") is None
    # Only the hash is stored: the secret appears nowhere in the tokens table.
    from sqlalchemy import text

    with store._engine.connect() as conn:
        rows = [tuple(r) for r in conn.execute(text("SELECT * FROM tokens"))]
    assert all(secret not in str(r) for r in rows)
    store.revoke_token("ci-bot", actor="admin")
    assert store.authenticate(secret) is None
    assert [t.revoked for t in store.list_tokens()] == [True, False]
    with pytest.raises(Exists):
        store.create_token("robot", ["read"], actor="admin")
    with pytest.raises(InvalidInputError, match="scopes"):
        store.create_token("x", ["root"], actor="admin")
    assert [e.action for e in store.audit(action="token.revoke").items] == ["token.revoke"]
