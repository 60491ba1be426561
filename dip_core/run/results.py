"""What a finished run reports: its final evaluations, its worlds and its ``summary.json``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from dip_core.envs import EnvConfig
from dip_core.run.evaluate import EvalResult
from dip_core.task import TaskSpec

EVAL_KINDS = (
    ("heldout", False), ("heldout", True), ("validation", False), ("validation", True),
    ("train", False), ("train", True),
)  # fmt: skip
"""(split, greedy) of the final evaluations; the summary key is ``eval_<split>_<sampled|greedy>``."""


def eval_key(split: str, greedy: bool) -> str:
    return f"eval_{split}_{'greedy' if greedy else 'sampled'}"


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What a finished run learned, and where its outputs are."""

    run_dir: Path
    task: TaskSpec
    episodes: int
    mean_return: float
    """Mean task metric per training episode."""
    max_return: float
    """Highest task metric of any training episode."""
    evals: dict[str, EvalResult]
    """Final evaluations by ``eval_key`` (empty when ``eval_episodes`` is 0)."""
    worlds: dict[str, Any]
    """The worlds trained on and evaluated on (setting, seed ranges)."""
    seconds: float
    demos: dict[str, Any] | None = None
    """The demos' own score (episodes, mean and max metric, success), if the method has demos."""

    def summary(self) -> dict[str, Any]:
        """The run's ``summary.json``; figures are named after the task's metric
        (``mean_logs`` on TreeChop, ``mean_return`` where the metric is the env's return)."""
        m = self.task.metric
        out: dict[str, Any] = {
            "run_dir": str(self.run_dir),
            "task": self.task.model_dump(mode="json"),
            "training_episodes": self.episodes,
            f"training_mean_{m}": self.mean_return,
            f"training_max_{m}": self.max_return,
            "worlds": self.worlds,
            "demos": self.demos,
        }
        for split, greedy in EVAL_KINDS:
            r = self.evals.get(eval_key(split, greedy))
            out[eval_key(split, greedy)] = None if r is None else {
                f"mean_{m}": r.mean_return,
                f"max_{m}": r.max_return,
                "success": r.success_rate(self.task.success_threshold),
                "stuck": r.stuck(self.task.success_threshold),
                "episodes": len(r.returns),
                "worlds": len(set(r.world_seeds)),
            }  # fmt: skip
        out["seconds"] = round(self.seconds, 1)
        return out


def worlds_record(env: EnvConfig) -> dict[str, Any]:
    """What a run's summary records of its worlds: setting, training and held-out seed ranges."""
    train, held, val = env.train_seeds, env.heldout_seeds, env.validation_seeds
    task = env.task()
    return {
        "env_id": task.env_id,
        "setting": "procedural" if env.procedural else "fixed",
        "logs_target" if task.metric == "logs" else "success_threshold": task.success_threshold,
        "train_seeds": [train[0], train[-1]],
        "validation_seeds": [val[0], val[-1]],
        "heldout_seeds": [held[0], held[-1]],
        "split_by": getattr(env, "split_by", "content"),
    }
