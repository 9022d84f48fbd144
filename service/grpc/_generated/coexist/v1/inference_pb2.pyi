from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Observation(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class History(_message.Message):
    __slots__ = ("steps",)
    STEPS_FIELD_NUMBER: _ClassVar[int]
    steps: _containers.RepeatedCompositeFieldContainer[Observation]
    def __init__(self, steps: _Optional[_Iterable[_Union[Observation, _Mapping]]] = ...) -> None: ...

class GoalProbs(_message.Message):
    __slots__ = ("probs",)
    class ProbsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    PROBS_FIELD_NUMBER: _ClassVar[int]
    probs: _containers.ScalarMap[str, float]
    def __init__(self, probs: _Optional[_Mapping[str, float]] = ...) -> None: ...

class OtherAgent(_message.Message):
    __slots__ = ("id", "observation", "history", "goal", "goal_probs")
    ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    GOAL_PROBS_FIELD_NUMBER: _ClassVar[int]
    id: str
    observation: _containers.RepeatedScalarFieldContainer[float]
    history: History
    goal: str
    goal_probs: GoalProbs
    def __init__(self, id: _Optional[str] = ..., observation: _Optional[_Iterable[float]] = ..., history: _Optional[_Union[History, _Mapping]] = ..., goal: _Optional[str] = ..., goal_probs: _Optional[_Union[GoalProbs, _Mapping]] = ...) -> None: ...

class Versions(_message.Message):
    __slots__ = ("task", "interaction", "goal_inference")
    class InteractionEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    TASK_FIELD_NUMBER: _ClassVar[int]
    INTERACTION_FIELD_NUMBER: _ClassVar[int]
    GOAL_INFERENCE_FIELD_NUMBER: _ClassVar[int]
    task: int
    interaction: _containers.ScalarMap[str, int]
    goal_inference: int
    def __init__(self, task: _Optional[int] = ..., interaction: _Optional[_Mapping[str, int]] = ..., goal_inference: _Optional[int] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("env", "goal", "observation", "others", "mode", "sample", "seed", "alias", "versions", "explain")
    ENV_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    OTHERS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    ALIAS_FIELD_NUMBER: _ClassVar[int]
    VERSIONS_FIELD_NUMBER: _ClassVar[int]
    EXPLAIN_FIELD_NUMBER: _ClassVar[int]
    env: str
    goal: str
    observation: _containers.RepeatedScalarFieldContainer[float]
    others: _containers.RepeatedCompositeFieldContainer[OtherAgent]
    mode: str
    sample: bool
    seed: int
    alias: str
    versions: Versions
    explain: bool
    def __init__(self, env: _Optional[str] = ..., goal: _Optional[str] = ..., observation: _Optional[_Iterable[float]] = ..., others: _Optional[_Iterable[_Union[OtherAgent, _Mapping]]] = ..., mode: _Optional[str] = ..., sample: _Optional[bool] = ..., seed: _Optional[int] = ..., alias: _Optional[str] = ..., versions: _Optional[_Union[Versions, _Mapping]] = ..., explain: _Optional[bool] = ...) -> None: ...

class ActBatchRequest(_message.Message):
    __slots__ = ("requests",)
    REQUESTS_FIELD_NUMBER: _ClassVar[int]
    requests: _containers.RepeatedCompositeFieldContainer[ActRequest]
    def __init__(self, requests: _Optional[_Iterable[_Union[ActRequest, _Mapping]]] = ...) -> None: ...

class Probs(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class GoalDistributions(_message.Message):
    __slots__ = ("goals",)
    class GoalsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Probs
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Probs, _Mapping]] = ...) -> None: ...
    GOALS_FIELD_NUMBER: _ClassVar[int]
    goals: _containers.MessageMap[str, Probs]
    def __init__(self, goals: _Optional[_Mapping[str, Probs]] = ...) -> None: ...

class OtherResult(_message.Message):
    __slots__ = ("id", "goal_probs", "weights")
    class GoalProbsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    class WeightsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    ID_FIELD_NUMBER: _ClassVar[int]
    GOAL_PROBS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    id: str
    goal_probs: _containers.ScalarMap[str, float]
    weights: _containers.ScalarMap[str, float]
    def __init__(self, id: _Optional[str] = ..., goal_probs: _Optional[_Mapping[str, float]] = ..., weights: _Optional[_Mapping[str, float]] = ...) -> None: ...

class ResolvedVersions(_message.Message):
    __slots__ = ("task", "interaction", "goal_inference")
    class InteractionEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    TASK_FIELD_NUMBER: _ClassVar[int]
    INTERACTION_FIELD_NUMBER: _ClassVar[int]
    GOAL_INFERENCE_FIELD_NUMBER: _ClassVar[int]
    task: str
    interaction: _containers.ScalarMap[str, str]
    goal_inference: str
    def __init__(self, task: _Optional[str] = ..., interaction: _Optional[_Mapping[str, str]] = ..., goal_inference: _Optional[str] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("probs", "action", "task_weight", "others", "versions", "task_probs", "interaction_probs", "skipped_goals")
    class InteractionProbsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: GoalDistributions
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[GoalDistributions, _Mapping]] = ...) -> None: ...
    PROBS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    TASK_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    OTHERS_FIELD_NUMBER: _ClassVar[int]
    VERSIONS_FIELD_NUMBER: _ClassVar[int]
    TASK_PROBS_FIELD_NUMBER: _ClassVar[int]
    INTERACTION_PROBS_FIELD_NUMBER: _ClassVar[int]
    SKIPPED_GOALS_FIELD_NUMBER: _ClassVar[int]
    probs: _containers.RepeatedScalarFieldContainer[float]
    action: int
    task_weight: float
    others: _containers.RepeatedCompositeFieldContainer[OtherResult]
    versions: ResolvedVersions
    task_probs: _containers.RepeatedScalarFieldContainer[float]
    interaction_probs: _containers.MessageMap[str, GoalDistributions]
    skipped_goals: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, probs: _Optional[_Iterable[float]] = ..., action: _Optional[int] = ..., task_weight: _Optional[float] = ..., others: _Optional[_Iterable[_Union[OtherResult, _Mapping]]] = ..., versions: _Optional[_Union[ResolvedVersions, _Mapping]] = ..., task_probs: _Optional[_Iterable[float]] = ..., interaction_probs: _Optional[_Mapping[str, GoalDistributions]] = ..., skipped_goals: _Optional[_Iterable[str]] = ...) -> None: ...

class ActBatchResponse(_message.Message):
    __slots__ = ("responses",)
    RESPONSES_FIELD_NUMBER: _ClassVar[int]
    responses: _containers.RepeatedCompositeFieldContainer[ActResponse]
    def __init__(self, responses: _Optional[_Iterable[_Union[ActResponse, _Mapping]]] = ...) -> None: ...

class StreamOther(_message.Message):
    __slots__ = ("id", "observation", "own_observation", "goal", "goal_probs")
    ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    OWN_OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    GOAL_PROBS_FIELD_NUMBER: _ClassVar[int]
    id: str
    observation: _containers.RepeatedScalarFieldContainer[float]
    own_observation: _containers.RepeatedScalarFieldContainer[float]
    goal: str
    goal_probs: GoalProbs
    def __init__(self, id: _Optional[str] = ..., observation: _Optional[_Iterable[float]] = ..., own_observation: _Optional[_Iterable[float]] = ..., goal: _Optional[str] = ..., goal_probs: _Optional[_Union[GoalProbs, _Mapping]] = ...) -> None: ...

class StreamStep(_message.Message):
    __slots__ = ("env", "goal", "mode", "sample", "seed", "alias", "versions", "explain", "observation", "others")
    ENV_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    ALIAS_FIELD_NUMBER: _ClassVar[int]
    VERSIONS_FIELD_NUMBER: _ClassVar[int]
    EXPLAIN_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    OTHERS_FIELD_NUMBER: _ClassVar[int]
    env: str
    goal: str
    mode: str
    sample: bool
    seed: int
    alias: str
    versions: Versions
    explain: bool
    observation: _containers.RepeatedScalarFieldContainer[float]
    others: _containers.RepeatedCompositeFieldContainer[StreamOther]
    def __init__(self, env: _Optional[str] = ..., goal: _Optional[str] = ..., mode: _Optional[str] = ..., sample: _Optional[bool] = ..., seed: _Optional[int] = ..., alias: _Optional[str] = ..., versions: _Optional[_Union[Versions, _Mapping]] = ..., explain: _Optional[bool] = ..., observation: _Optional[_Iterable[float]] = ..., others: _Optional[_Iterable[_Union[StreamOther, _Mapping]]] = ...) -> None: ...
