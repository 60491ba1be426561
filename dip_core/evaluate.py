"""Policy evaluation on TreeChop: logs per episode with sampled and with greedy actions.

The final policy acts with **sampled** actions. In this deterministic world a greedy (argmax)
policy that meets a state where its top action changes nothing (e.g. walking into water) repeats
it until the time limit; sampling escapes such loops. The prototype in DESIGN.md saw greedy
policies stuck at 2-3 logs while sampled ones finished, and evaluation reports both.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dip_core.env import TreeChopConfig, TreeChopEnv


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Outcome of ``evaluate``."""

    logs: tuple[int, ...]
    """Logs collected in each episode."""
    lengths: tuple[int, ...]
    """Steps of each episode."""
    greedy: bool

    @property
    def mean_logs(self) -> float:
        return float(np.mean(self.logs)) if self.logs else 0.0

    @property
    def max_logs(self) -> int:
        return max(self.logs) if self.logs else 0

    def success_rate(self, target: int = 4) -> float:
        return float(np.mean([x >= target for x in self.logs])) if self.logs else 0.0


def evaluate(
    policy,
    encoder,
    env_config: TreeChopConfig,
    *,
    episodes: int,
    greedy: bool,
    seed: int,
) -> EvalResult:
    """Roll out ``policy`` (``act(z, greedy=, rng=)``) on embeddings from ``encoder``.

    All episodes run side by side in one batch of envs (one encoder and policy call per step).
    """
    if episodes <= 0:
        return EvalResult(logs=(), lengths=(), greedy=greedy)
    rng = np.random.default_rng([seed, int(greedy)])
    envs = [TreeChopEnv(env_config) for _ in range(episodes)]
    obs = np.stack([env.reset(seed=seed * 100_003 + i)[0] for i, env in enumerate(envs)])
    alive = np.ones(episodes, bool)
    logs = np.zeros(episodes, np.int64)
    lengths = np.zeros(episodes, np.int64)
    while alive.any():
        idx = np.flatnonzero(alive)
        actions = policy.act(encoder.encode(obs[idx]), greedy=greedy, rng=rng)
        for j, i in enumerate(idx):
            o, _, terminated, truncated, info = envs[i].step(int(actions[j]))
            obs[i] = o
            lengths[i] += 1
            logs[i] = info["logs"]
            if terminated or truncated:
                alive[i] = False
    return EvalResult(logs=tuple(logs.tolist()), lengths=tuple(lengths.tolist()), greedy=greedy)
