"""The task record: what the rest of the system needs to know about an env, and nothing more.

One small frozen record per run, built from the env config (``env_config.task()``), saved in the
run's ``config.json`` summary and in the preference store's metadata. The labeler reads action
names and the question it asks people from the store's copy, so it never imports env code; the
trainer and evaluation read the metric's name and success threshold from it.

The metric is the episode's summed task reward (hidden from the learner: it reaches the code only
as ``info["task_reward"]``): logs collected on TreeChop, the env's own return elsewhere. An
episode succeeds when its metric reaches ``success_threshold``.

Example:
    >>> spec = TaskSpec(env_id="MyEnv-v0", action_names=("left", "right"), success_threshold=1)
    >>> spec.action_name(1), spec.action_name(7), spec.metric
    ('right', 'a7', 'return')
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

TASK_META_KEY = "task"
"""Key of the task record (JSON) in the preference store's ``meta`` table."""


class TaskSpec(BaseModel):
    """Describes a task to the trainer, the evaluation, the store and the labeler."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    env_id: str
    """Gymnasium id of the env."""
    env_kwargs: dict[str, Any] = {}
    """Keyword arguments the env is made with (JSON values)."""
    action_names: tuple[str, ...] = Field(min_length=1)
    """Name of each discrete action, by index."""
    metric: str = "return"
    """Name of the episode metric (the summed task reward), e.g. ``logs``."""
    success_threshold: float
    """An episode succeeds when its metric is at least this."""
    question: str = "Which clip is closer to doing the task well?"
    """What people are asked about two clips in the labeler."""
    expert: str | None = None
    """Dotted path of the scripted expert that records demos (``None``: bring your own demos)."""

    def action_name(self, action: int) -> str:
        """Name of an action id, or ``a<id>`` for an id outside ``action_names``."""
        names = self.action_names
        return names[action] if 0 <= action < len(names) else f"a{action}"

    def succeeded(self, metric_value: float) -> bool:
        return metric_value >= self.success_threshold

    def to_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TaskSpec:
        return cls.model_validate_json(text)
