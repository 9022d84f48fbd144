"""Wire schemas of the REST API (pydantic). They parse; the engine checks meaning."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from service.schema import ActRequest, OtherAgent


class _Strict(BaseModel):
    # strict: a number is a JSON number ("0.5" and true are not), an integer is an integer, a
    # boolean a boolean; no unknown keys
    model_config = ConfigDict(extra="forbid", strict=True)


class OtherAgentIn(_Strict):
    """Someone present now. Give exactly one of ``history``, ``goal`` or ``goal_probs``."""

    id: str = Field(description="Stable id of the other agent within the episode.")
    observation: list[float] = Field(
        description="The interaction view pairing the focal agent with this agent, flat row-major.")
    history: list[list[float]] | None = Field(
        default=None, description="Its last observations (its own task view), oldest first → GI model.")
    goal: str | None = Field(default=None, description="Its goal, when known (perfect goal inference).")
    goal_probs: dict[str, float] | None = Field(default=None, description="The caller's own belief.")


class VersionsIn(_Strict):
    """Exact versions instead of the alias; what is not pinned follows the alias."""

    task: int | None = None
    interaction: dict[str, int] | None = None
    goal_inference: int | None = None


class ActRequestIn(_Strict):
    """One control step of one focal agent."""

    env: str
    goal: str = Field(description="The focal agent's own goal → its task policy.")
    observation: list[float] = Field(description="The focal agent's task view, flat row-major.")
    others: list[OtherAgentIn] = Field(default_factory=list)
    mode: str = Field(default="entropy", description="entropy | equal | task")
    sample: bool = Field(default=True, description="false → the most probable action")
    seed: int | None = Field(default=None, description="Makes the sampled action reproducible.")
    alias: str | None = Field(default=None, description="Default: the service's default alias.")
    versions: VersionsIn | None = None
    explain: bool = Field(default=False, description="Also return the component distributions.")

    def to_request(self) -> ActRequest:
        """The engine's form of this request."""
        return ActRequest(
            env=self.env,
            goal=self.goal,
            observation=self.observation,
            others=[OtherAgent(o.id, o.observation, o.history, o.goal, o.goal_probs)
                    for o in self.others],
            mode=self.mode,
            sample=self.sample,
            seed=self.seed,
            alias=self.alias,
            versions=self.versions.model_dump(exclude_none=True) if self.versions else None,
            explain=self.explain,
        )


class ActBatchIn(_Strict):
    """Many steps (of one or many focal agents), answered in order."""

    requests: list[ActRequestIn]


class OtherResultOut(BaseModel):
    id: str
    goal_probs: dict[str, float]
    weights: dict[str, float] = Field(description="ŵ per goal: this agent's share of the interaction term.")


class ActResponseOut(BaseModel):
    """The blended distribution π_c, the chosen action and what produced them."""

    probs: list[float]
    action: int
    task_weight: float = Field(description="w_t as applied (1 when no interaction term contributed).")
    others: list[OtherResultOut]
    versions: dict[str, object] = Field(description="The exact versions that answered.")
    skipped_goals: list[str] | None = Field(
        default=None, description="Goals without an interaction policy, left out of blending.")
    task_probs: list[float] | None = None
    interaction_probs: dict[str, dict[str, list[float]]] | None = None


class ActBatchOut(BaseModel):
    responses: list[ActResponseOut]


class Problem(BaseModel):
    """An RFC 9457 problem detail."""

    type: str
    title: str
    status: int
    detail: str
    field: str | None = None
