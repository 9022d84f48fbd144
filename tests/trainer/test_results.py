"""`coexist results`: a zoo in, a Markdown report with the paper's findings checked out."""

from __future__ import annotations

from pathlib import Path

from policy_store.store import PolicyStore
from policy_store.zoo import export_zoo
from tests.trainer.test_evaluate import particle_store  # noqa: F401 - the random-weight particle store
from trainer.results import generate


def test_results_from_a_zoo(particle_store: PolicyStore, tmp_path: Path) -> None:  # noqa: F811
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
