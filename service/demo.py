"""`make demo`: what coexist can do so far, on an embedded SQLite store, in under a minute.

It drives the real `coexist` commands in process and prints each one as an operator would type
it: migrate a fresh store, import the zoo, register the built-in environments, register policies
with random weights on a "staging" alias, promote one with a compare-and-set, deprecate one, catch
a tampered artifact with `verify`, read the audit trail; then it starts `coexist serve`, steps a
cooking episode through `/v1/act` — the robot blending the zoo's trained policies, the human
running its trained task policy — with a live view of the kitchen, the robot's actions and the
blending weights, and leaves the service running (``COEXIST_DEMO_KEEP_SERVING=0``: it stops).
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import shutil
import sys
from pathlib import Path
from typing import Any

import click

from policy_store.artifacts import encode_safetensors
from policy_store.networks import init_tensors, parse_spec


def demo_dir() -> Path:
    """Where the demo keeps its store: ``COEXIST_DEMO_DIR``, read when the demo runs (runs/demo)."""
    return Path(os.environ.get("COEXIST_DEMO_DIR", "runs/demo")).resolve()


ZOO = Path(__file__).resolve().parents[1] / "zoo"
STEPS = 30
ROBOT_GOAL = "tomato_lettuce"  # the left-room recipe the zoo's cooking policies learnt best
HUMAN_GOAL = "bread_carrot"


def _run(*args: str, expect_fail: bool = False) -> None:
    """Run `coexist ARGS` in process, echoing it like a shell session."""
    from service.cli import app

    print(f"\n$ coexist {shlex.join(args)}", flush=True)
    try:
        # Without standalone mode click returns a command's exit code instead of exiting.
        code = int(app(list(args), standalone_mode=False) or 0)
    except SystemExit as exc:
        code = int(exc.code or 0)
    except click.exceptions.Exit as exc:
        code = exc.exit_code
    except click.ClickException as exc:
        exc.show()
        code = exc.exit_code
    sys.stdout.flush()
    if (code != 0) != expect_fail:
        raise SystemExit(f"demo step failed unexpectedly (exit {code}): coexist {shlex.join(args)}")
    if expect_fail:
        print(f"(exit code {code}, as expected)")


def _zoo_spec(kind: str) -> dict[str, Any]:
    """The network of the store's cooking ``kind`` policies (the zoo's): the demo registers new
    versions with the same network, as an operator registering a retrained policy would."""
    from policy_store.store import PolicyStore

    store = PolicyStore.open()
    try:
        page = store.list_versions(env="cooking", kind=kind, limit=1)
    finally:
        store.close()
    if not page.items:  # the zoo ships every cooking kind; a hand-edited one may not
        raise SystemExit(f"demo: the zoo ({ZOO}) has no cooking {kind} policy to take the network from")
    return page.items[0].spec


def _write_policy(kind: str, seed: int) -> list[str]:
    """Random weights for the zoo's cooking ``kind`` network, as the files `store register` reads."""
    spec = _zoo_spec(kind)
    weights = demo_dir() / f"{kind}-{seed}.safetensors"
    weights.write_bytes(encode_safetensors(init_tensors(parse_spec(spec), seed)))
    spec_path = demo_dir() / f"{kind}.spec.json"
    spec_path.write_text(json.dumps(spec, indent=2))
    return ["--weights", str(weights), "--spec", str(spec_path)]


def _latest_number(kind: str, goal: str) -> int:
    """The highest version number of ``cooking/<kind>/<goal>`` in the store, 0 if it has none."""
    from policy_store.store import PolicyStore

    store = PolicyStore.open()
    try:
        page = store.list_versions(env="cooking", kind=kind, goal=goal, limit=100)
        return max((v.number for v in page.items), default=0)
    finally:
        store.close()


def _human_actor(env: Any) -> Any:
    """The human's policy: its trained task policy from the zoo if the store has one, else random."""
    import numpy as np

    from policy_store.errors import NotFoundError
    from policy_store.networks.numpy_forward import FastNetwork, PolicyActor
    from policy_store.store import PolicyStore

    store = PolicyStore.open()
    try:
        loaded = store.load(store.resolve(f"cooking/task/{HUMAN_GOAL}", "production").ref)
    except NotFoundError:  # no trained policy in the zoo: the human moves at random
        return lambda _obs: int(env.action_space("agent_1").sample())
    finally:
        store.close()
    return PolicyActor(FastNetwork(loaded.spec, loaded.tensors), np.random.default_rng(0))


def _serve_and_call() -> None:
    """Register what one blended step needs, start `coexist serve`, and step an episode through it."""
    from policy_store.store import PolicyStore
    from policy_store.worlds import trained_options
    from service.client import RestClient
    from service.demo_view import EpisodeView
    from service.process import free_port, spawn_serve, stop, wait_ready
    from service.schema import OtherAgent
    from trainer import envs

    right_goals = ["bread_tomato", "bread_carrot", "bread_banana", "bread_pepper"]
    print("\n# the service: a task policy for the robot (left room), interaction policies for the four "
          "right-room recipes and a goal-inference model — from the zoo where trained, else random")
    store = PolicyStore.open()
    needed = [("task", ROBOT_GOAL), ("goal_inference", "")] + [("interaction", g) for g in right_goals]
    served = {(a.policy.kind.value, a.policy.goal) for a in store.list_aliases()
              if a.policy.env == "cooking" and a.name == "production"}
    for seed, (kind, goal) in enumerate(needed):
        if (kind, goal) in served:  # trained, from the zoo
            continue
        args = _write_policy(kind, 11 + seed)
        spec = json.loads(Path(args[3]).read_text())
        store.register("cooking", kind, goal, Path(args[1]).read_bytes(), spec, actor="demo-operator",
                       aliases=["production"])
    # The episode is played in the kitchen the task policies were trained in (e.g. plates per agent).
    world = trained_options(store, "cooking", [ROBOT_GOAL, HUMAN_GOAL],
                            given={"n_agents": 2, "goals": [ROBOT_GOAL, HUMAN_GOAL],
                                   "scenario": "interaction", "render_mode": "ansi"})
    store.close()
    port, grpc = free_port(8000), free_port(50051)
    server = spawn_serve(port, grpc)
    base = f"http://127.0.0.1:{port}"
    try:
        try:
            wait_ready(base, server)
        except RuntimeError as exc:
            raise SystemExit(f"demo: the service did not start: {exc}") from None
        env = envs.make("cooking", **world)
        env.reset(seed=3)
        human = _human_actor(env)
        print(f"\n$ POST {base}/v1/act, every step of a cooking episode: the robot (0, left room, "
              f"{ROBOT_GOAL}) blends; the human (1, right room) cooks {HUMAN_GOAL}")
        with RestClient(base) as client, EpisodeView(STEPS) as view:
            for step in range(STEPS):
                answer = client.act(
                    "cooking", ROBOT_GOAL, env.task_observation("agent_0"),
                    others=[OtherAgent("human", env.interaction_observation("agent_0", "agent_1"),
                                       history=list(env.goal_inference_observation("agent_1")))],
                    seed=step)
                view.update(step, str(env.render()), answer)
                actions = {"agent_0": answer.action}
                if "agent_1" in env.agents:  # the human may have delivered its dish and left
                    actions["agent_1"] = human(env.task_observation("agent_1"))
                env.step(actions)
                if "agent_0" not in env.agents:  # the robot's dish is delivered (or time is up)
                    break
        keep = os.environ.get("COEXIST_DEMO_KEEP_SERVING", "1") != "0"
        print(f"\nThe service is at {base} — API docs: {base}/docs — gRPC on {grpc}.")
        if keep:
            print("It keeps serving until you press Ctrl-C.", flush=True)
            with contextlib.suppress(KeyboardInterrupt):
                server.wait()
    finally:
        stop(server)


def main() -> None:
    if not ZOO.joinpath("manifest.json").exists():
        raise SystemExit(f"demo: the zoo is missing ({ZOO}): the demo serves its trained policies and "
                         "takes its networks from them; run it from a clone of the repository")
    root = demo_dir()
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    os.environ["COEXIST_DATABASE_URL"] = f"sqlite:///{root / 'store.sqlite'}"
    os.environ["COEXIST_ARTIFACT_ROOT"] = str(root / "artifacts")
    os.environ.setdefault("COEXIST_USER", "demo-operator")
    print(f"coexist demo — an embedded store in {root}")
    print("(the zoo in zoo/ holds the trained policies; the store tour below registers extra ones "
          "with random weights, and so does the episode for whatever the zoo lacks)")

    _run("store", "upgrade")
    _run("store", "import", str(ZOO))  # the trained policies that ship with coexist
    _run("store", "envs", "register", "--all")
    _run("store", "envs")

    meta = root / "metadata.json"
    meta.write_text(json.dumps({"seed": 1, "hyperparameters": {"lr": 3e-4, "gamma": 0.99},
                                "metrics": {"note": "random weights for the demo"}}))
    # The tour works on the "staging" alias, so the zoo's trained "production" versions (the ones
    # the episode below is served from) stay as they are, whatever version numbers the zoo brought.
    base = _latest_number("task", "tomato_lettuce")
    first, second = f"cooking/task/tomato_lettuce@{base + 1}", f"cooking/task/tomato_lettuce@{base + 2}"
    _run("policies", "upload", "cooking", "task", "tomato_lettuce",
         *_write_policy("task", 1), "--metadata", str(meta), "--alias", "staging")
    _run("policies", "upload", "cooking", "task", "tomato_lettuce", *_write_policy("task", 2))
    _run("policies", "upload", "cooking", "interaction", "bread_carrot",
         *_write_policy("interaction", 3), "--trained-against", first)
    _run("policies", "upload", "cooking", "task", "not_a_recipe", *_write_policy("task", 4),
         expect_fail=True)
    (root / "evil.pkl").write_bytes(b"\x80\x04\x95" + bytes(32))
    _run("policies", "upload", "cooking", "task", "tomato_lettuce", "--weights",
         str(root / "evil.pkl"), "--spec", str(root / "task.spec.json"), expect_fail=True)

    _run("policies", "list", "--env", "cooking")
    helper = f"cooking/interaction/bread_carrot@{_latest_number('interaction', 'bread_carrot')}"
    _run("policies", "show", helper)
    _run("policies", "promote", "cooking/task/tomato_lettuce", "staging", str(base + 2),
         "--expect", str(base + 1))
    _run("policies", "promote", "cooking/task/tomato_lettuce", "staging", str(base + 1),
         "--expect", str(base + 1), expect_fail=True)
    _run("policies", "deprecate", first, "--reason", f"superseded by @{base + 2}")
    _run("policies", "show", "cooking/task/tomato_lettuce:staging")
    _run("store", "verify")

    from policy_store.store import PolicyStore

    store = PolicyStore.open()
    digest = store.get_version(second).digest
    store.close()
    victim = root / "artifacts" / "sha256" / digest[:2] / digest
    data = bytearray(victim.read_bytes())
    data[-1] ^= 0xFF
    victim.write_bytes(bytes(data))
    print(f"\n# flipping one byte of {second}'s artifact behind the store's back")
    _run("store", "verify", expect_fail=True)
    _run("policies", "audit")
    _serve_and_call()
    print(f"\nThe store is in {root}; point COEXIST_DATABASE_URL at it to explore:\n"
          f"  export COEXIST_DATABASE_URL={os.environ['COEXIST_DATABASE_URL']} "
          f"COEXIST_ARTIFACT_ROOT={os.environ['COEXIST_ARTIFACT_ROOT']}\n"
          "  .venv/bin/coexist policies --help")


if __name__ == "__main__":
    main()
