"""`coexist results`: a zoo in, a Markdown report with the paper's findings checked out."""

from __future__ import annotations

from pathlib import Path

from policy_store.store import PolicyStore
from policy_store.zoo import export_zoo
from trainer.results import generate


def test_results_from_a_zoo(particle_store: PolicyStore, tmp_path: Path) -> None:
    export_zoo(particle_store, tmp_path / "zoo")
    out = tmp_path / "docs" / "results.md"
    out.parent.mkdir()
    findings = generate(tmp_path / "zoo", out, episodes=2, seeds=(0, 1))
    text = out.read_text()
    claims = {f.claim for f in findings}
    assert "entropy blending raises the others' completion over task only" in claims
    assert "goal-inference accuracy rises over the episode" in claims
    assert all(f.scenario == "particle, 2 agents" for f in findings)
    assert "### particle, 5 agents\n\nNot evaluated: the zoo lacks its policies." in text
    assert "| entropy |" in text and "| joint |" in text  # (a0, e4) has a joint learner in the zoo
    assert (tmp_path / "docs" / "results" / "particle-2" / "completion.png").exists()
    assert "](results/particle-2/completion.png)" in text


def test_a_joint_learner_is_compared_on_its_own_combination(tmp_path: Path) -> None:
    """Cooking's joint learner exists for one of the 2-agent combinations only: the claim that
    blending beats it is measured on that combination instead of being left unmeasured."""
    from policy_store.artifacts import encode_safetensors
    from policy_store.networks import init_tensors, paper_spec, parse_spec
    from trainer import envs

    store = PolicyStore.open(f"sqlite:///{tmp_path / 'c.sqlite'}", str(tmp_path / "art"), check_schema=False)
    store.upgrade()
    spec = envs.make("cooking").spec()
    store.register_environment(spec.name, {k: list(v) for k, v in spec.observation_shapes.items()},
                               spec.action_count, spec.goals, spec.options, actor="t")

    def register(kind: str, goal: str, seed: int) -> None:
        view = "task" if kind == "joint" else kind
        net = paper_spec(kind, spec.observation_shapes[view], action_count=spec.action_count,
                         goal_count=len(spec.goals), hidden=(8,))
        store.register("cooking", kind, goal, encode_safetensors(init_tensors(parse_spec(net), seed)), net,
                       actor="t", aliases=["production"])

    for i, goal in enumerate(("tomato_lettuce", "bread_carrot", "cucumber_onion", "bread_banana")):
        register("task", goal, i)
    register("interaction", "bread_carrot", 10)
    register("interaction", "bread_banana", 11)
    register("goal_inference", "", 12)
    register("joint", "tomato_lettuce+bread_carrot", 13)
    export_zoo(store, tmp_path / "zoo")
    store.close()
    out = tmp_path / "docs" / "results.md"
    out.parent.mkdir()
    findings = generate(tmp_path / "zoo", out, episodes=1, seeds=(0,), environments=("cooking",))
    joint = [f for f in findings if f.claim == "blending beats the joint learner (team reward)"]
    assert [(f.scenario, f.verdict == "not measured") for f in joint] == [
        ("cooking, 2 agents (tomato_lettuce+bread_carrot)", False),
        ("cooking, 3 agents", True)]  # no 3-agent joint learner in this zoo
    assert joint[0].verdict != "not measured" and "entropy" in joint[0].figures
    text = out.read_text()
    assert "The joint learner on the combination it was trained for" in text
    assert (tmp_path / "docs" / "results" / "cooking-2-joint" / "report.md").exists()
