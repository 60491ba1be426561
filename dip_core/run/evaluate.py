"""Policy evaluation: the task metric (summed task reward: logs on TreeChop) per episode with
sampled and with greedy actions, on the held-out worlds or layouts (never trained on) or on the
training ones.

The final policy acts with **sampled** actions. In this deterministic world a greedy (argmax)
policy that meets a state where its top action changes nothing (e.g. walking into water) repeats
it until the time limit; sampling escapes such loops. The prototype in docs/design.md saw greedy
policies stuck at 2-3 logs while sampled ones finished, and evaluation reports both.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from dip_core.encoding.step_encoder import Visits, as_step_encoder, frame_keys
from dip_core.envs import EnvConfig
from dip_core.envs.seeds import Split

STUCK_WINDOW = 30
"""Steps at an episode's end that :meth:`EvalResult.stuck` looks at."""
STUCK_FRAMES = 2
"""At most this many distinct frames over those steps is going round in circles (one frame:
e.g. walking into a wall; two: e.g. left, right, left)."""


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Outcome of ``evaluate``."""

    returns: tuple[float, ...]
    """Task metric of each episode (its summed task reward)."""
    lengths: tuple[int, ...]
    """Steps of each episode."""
    greedy: bool
    world_seeds: tuple[int, ...] = ()
    """World of each episode."""
    split: Split = "heldout"
    last_frames: tuple[int, ...] = ()
    """Distinct frames each episode showed in its last :data:`STUCK_WINDOW` steps (fewer
    steps: its length)."""

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns)) if self.returns else 0.0

    @property
    def max_return(self) -> float:
        return max(self.returns) if self.returns else 0.0

    def success_rate(self, threshold: float) -> float:
        """Share of episodes whose metric reached ``threshold``."""
        return float(np.mean([x >= threshold for x in self.returns])) if self.returns else 0.0

    def stuck(self, threshold: float) -> int:
        """Episodes that missed ``threshold`` and went round at most :data:`STUCK_FRAMES`
        frames over their last :data:`STUCK_WINDOW` steps: a policy in a loop, not one that
        ran out of time while still exploring."""
        return sum(
            ret < threshold and length >= STUCK_WINDOW and frames <= STUCK_FRAMES
            for ret, length, frames in zip(
                self.returns, self.lengths, self.last_frames, strict=True
            )
        )


def eval_worlds(env_config: EnvConfig, split: Split, episodes: int, seed: int) -> list[int]:
    """The world of each evaluation episode: held-out (or validation) worlds in order (episode
    ``i`` plays world ``i mod n``, so 100 episodes cover 100 held-out worlds once); training
    worlds drawn from the pool (the fixed setting: its one world)."""
    pool = env_config.seeds(split)
    if split != "train":
        return [pool[i % len(pool)] for i in range(episodes)]
    picks = np.random.default_rng([seed, 11]).integers(len(pool), size=episodes)
    return [pool[int(j)] for j in picks]


def evaluate(
    policy,
    encoder,
    env_config: EnvConfig,
    *,
    episodes: int,
    greedy: bool,
    seed: int,
    split: Split = "heldout",
) -> EvalResult:
    """Roll out ``policy`` (``act(z, greedy=, rng=)``) on embeddings from ``encoder`` (a
    :class:`~dip_core.encoding.step_encoder.StepEncoder`, or any ``encode(frames)``).

    All episodes run side by side in one batch of envs (one encoder and policy call per step).
    """
    if episodes <= 0:
        return EvalResult(returns=(), lengths=(), greedy=greedy, split=split)
    rng = np.random.default_rng([seed, int(greedy)])
    worlds = eval_worlds(env_config, split, episodes, seed)
    envs = [env_config.make(split=split) for _ in range(episodes)]
    obs = np.stack(
        [
            env.reset(seed=seed * 100_003 + i, options={"world_seed": w})[0]
            for i, (env, w) in enumerate(zip(envs, worlds, strict=True))
        ]
    )
    alive = np.ones(episodes, bool)
    returns = np.zeros(episodes, np.float64)
    lengths = np.zeros(episodes, np.int64)
    step_encoder = as_step_encoder(encoder)
    visits = [Visits() for _ in range(episodes)]
    z = step_encoder.encode(obs, visits)
    inner = getattr(step_encoder.inner, "latent_dim", None)  # None: an encoder of any shape
    recent = [collections.deque(maxlen=STUCK_WINDOW) for _ in range(episodes)]
    while alive.any():
        idx = np.flatnonzero(alive)
        actions = policy.act(z[idx], greedy=greedy, rng=rng)
        keys = frame_keys(z[idx, :inner] if inner is not None else z[idx].reshape(len(idx), -1))
        for j, i in enumerate(idx):
            recent[i].append(keys[j])
            o, _, terminated, truncated, info = envs[i].step(int(actions[j]))
            obs[i] = o
            lengths[i] += 1
            returns[i] += info["task_reward"]
            if terminated or truncated:
                alive[i] = False
        going = alive[idx]
        if going.any():
            idx = idx[going]
            z[idx] = step_encoder.encode_next(
                obs[idx], z[idx], actions[going], [visits[i] for i in idx]
            )
    for env in envs:
        env.close()
    return EvalResult(
        returns=tuple(returns.tolist()),
        lengths=tuple(lengths.tolist()),
        greedy=greedy,
        world_seeds=tuple(worlds),
        split=split,
        last_frames=tuple(len(set(r)) for r in recent),
    )
