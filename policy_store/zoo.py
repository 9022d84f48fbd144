"""Export and import a set of versions (a "zoo"): a directory with a manifest and the artifacts.

``manifest.json`` lists the environments' declarations and, per version, its policy, spec,
metadata, lineage (as the source store named it), aliases and the SHA-256 and size of its
weights, stored beside it as ``artifacts/<sha256>.safetensors``. Import checks every digest before
registering anything, registers parents before children (lineage is re-pointed at the versions the
target store gives them) and sets the aliases; importing the same zoo again changes nothing.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path
from typing import Any

from policy_store.artifacts import sha256
from policy_store.entities import PolicyVersion, jsonable
from policy_store.errors import ArtifactIntegrityError, InvalidInputError
from policy_store.store import PolicyStore

FORMAT = "coexist.zoo/1"


@dataclass(frozen=True)
class ImportReport:
    """What an import did: source ref → target ref, and how many were new."""

    mapping: dict[str, str]
    new: int
    environments: int


def export_zoo(store: PolicyStore, out: Path, *, envs: Iterable[str] | None = None,
               alias: str | Sequence[str] = "production") -> dict[str, Any]:
    """Write the versions ``alias`` points at (and their lineage) for ``envs`` (default: all).

    ``alias`` may be a glob (``seed-*``): every version an alias it matches points at is written,
    e.g. all training seeds of a plan (``trainer.evaluate.alias_training_seeds``) at once. Several
    aliases or globs (``["seed-*", "sb3"]``) write what any of them matches.
    """
    patterns = [alias] if isinstance(alias, str) else list(alias)
    if not patterns:
        raise ValueError("name at least one alias to export")
    wanted = set(envs) if envs is not None else {e.name for e in store.list_environments()}
    chosen: dict[str, PolicyVersion] = {}
    for a in store.list_aliases():
        if (any(fnmatchcase(a.name, p) for p in patterns) and a.policy.env in wanted
                and not a.version_deprecated):
            v = store.get_version(f"{a.policy.name}@{a.version}")
            chosen[v.ref] = v
    pending = [p for v in chosen.values() for p in v.trained_against]
    while pending:  # lineage parents travel too
        ref = pending.pop()
        if ref not in chosen:
            chosen[ref] = store.get_version(ref)
            pending += chosen[ref].trained_against
    (out / "artifacts").mkdir(parents=True, exist_ok=True)
    versions = []
    for v in sorted(chosen.values(), key=lambda v: v.ref):
        data = store.artifacts.get(v.digest)
        (out / "artifacts" / f"{v.digest}.safetensors").write_bytes(data)
        versions.append({"ref": v.ref, "env": v.policy.env, "kind": v.policy.kind.value,
                         "goal": v.policy.goal, "digest": v.digest, "size_bytes": v.size_bytes,
                         "spec": v.spec, "metadata": jsonable(v.metadata),
                         "trained_against": list(v.trained_against), "aliases": list(v.aliases),
                         "registered_by": v.registered_by})
    environments = [jsonable(e) for e in store.list_environments() if e.name in wanted]
    for e in environments:
        e.pop("created_at", None)
    manifest = {"format": FORMAT, "alias": patterns[0] if len(patterns) == 1 else patterns,
                "environments": environments, "versions": versions}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


def import_zoo(store: PolicyStore, source: Path, *, actor: str) -> ImportReport:
    """Load a zoo into ``store``; nothing is registered unless every artifact verifies."""
    try:
        manifest = json.loads((source / "manifest.json").read_text())
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"{source}: no readable manifest.json ({exc})", "zoo") from None
    if manifest.get("format") != FORMAT:
        raise InvalidInputError(f"{source}: not a {FORMAT} manifest", "zoo")
    blobs: dict[str, bytes] = {}
    for v in manifest["versions"]:
        path = source / "artifacts" / f"{v['digest']}.safetensors"
        try:
            data = path.read_bytes()
        except OSError:
            raise ArtifactIntegrityError(f"{v['ref']}: artifact {path.name} is missing") from None
        if sha256(data) != v["digest"] or len(data) != v["size_bytes"]:
            raise ArtifactIntegrityError(f"{v['ref']}: artifact {path.name} does not match the manifest")
        blobs[v["digest"]] = data
    for e in manifest["environments"]:
        store.register_environment(e["name"], e["observation_shapes"], e["action_count"], e["goals"],
                                   e.get("options", {}), actor=actor)
    mapping: dict[str, str] = {}
    new = 0
    remaining = list(manifest["versions"])
    while remaining:
        ready = [v for v in remaining if all(p in mapping for p in v["trained_against"])]
        if not ready:
            raise InvalidInputError("the manifest's lineage refers to versions it does not hold", "zoo")
        for v in ready:
            existed = _existing(store, v)
            registered = store.register(
                v["env"], v["kind"], v["goal"], blobs[v["digest"]], v["spec"], actor=actor,
                metadata={**v["metadata"], "imported_from": v["ref"]},
                trained_against=[mapping[p] for p in v["trained_against"]],
                idempotent=True)
            mapping[v["ref"]] = registered.ref
            new += existed is None
            for alias in v["aliases"]:
                if alias not in registered.aliases:
                    store.set_alias(registered.policy, alias, registered.number, actor=actor)
        remaining = [v for v in remaining if v["ref"] not in mapping]
    return ImportReport(mapping, new, len(manifest["environments"]))


def _existing(store: PolicyStore, v: dict[str, Any]) -> PolicyVersion | None:
    """The version of the same policy with the same weights and spec, if the store has one."""
    token = None
    while True:
        page = store.list_versions(env=v["env"], kind=v["kind"], goal=v["goal"], limit=1000,
                                   page_token=token)
        for item in page.items:
            if item.digest == v["digest"] and item.spec == v["spec"]:
                return item
        if page.next_token is None:
            return None
        token = page.next_token
