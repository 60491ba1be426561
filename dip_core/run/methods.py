"""The methods the harness trains, one record each, in one registry.

A method says what it learns from: whether it reads demonstrations, which reward relabels each
SAC batch (:func:`dip_core.learner.mixing.relabel` is the one place a reward enters a batch), whether its
batches mix in demo transitions, whether it bootstraps through termination, whether it learns a
reward model from preferences (the store, reward rounds, the labeler), and whether it trains in
the env at all (BC fits the demos only). The trainer, the config and the CLI read these fields and
never test a method's name.

To add a method, add one :class:`Method` to ``METHODS`` (with its reward function) and a test.

Example:
    >>> from dip_core.run.methods import method
    >>> m = method("sqil")
    >>> m.uses_demos, m.learns_reward, m.env_loop
    (True, False, True)
"""

from __future__ import annotations

import dataclasses

from dip_core.learner.mixing import RewardFn, env_reward, model_reward, sqil_reward


@dataclasses.dataclass(frozen=True)
class Method:
    """One method of the harness."""

    name: str
    summary: str
    """One line for ``--help`` and the README."""
    reward: RewardFn | None
    """Reward of a SAC batch (``None``: no SAC updates, e.g. BC)."""
    uses_demos: bool
    """Reads the demonstration dataset."""
    mixes_demos: bool
    """Mixes demo transitions into SAC batches (``TrainConfig.demo_fraction``)."""
    imitation: bool = False
    """An imitation reward (positive on demo-like behaviour): bootstraps through termination
    when ``TrainConfig.bootstrap_terminal`` is on, so the agent is not taught to avoid
    finishing."""
    learns_reward: bool = False
    """Learns its reward from preferences (store, reward rounds, teacher, labeler)."""
    env_loop: bool = True
    """Trains by acting in the env (``False``: fits the demos only)."""
    sees_task_reward: bool = False
    """Reads the task reward while learning (only the SAC baseline; everything else must not)."""


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            "dip",
            "DIP-RL: a reward model learnt from demo-vs-agent preferences (and people's labels)",
            # Stored per transition and kept current by the reward rounds; 0 before the first.
            reward=model_reward,
            uses_demos=True,
            mixes_demos=True,
            imitation=True,
            learns_reward=True,
        ),
        Method(
            "sqil",
            "SQIL: reward 1 on demo transitions, 0 on the agent's",
            reward=sqil_reward,
            uses_demos=True,
            mixes_demos=True,
            imitation=True,
        ),
        Method(
            "sac",
            "SAC on the task reward (the only method that sees it; no demos)",
            reward=env_reward,
            uses_demos=False,
            mixes_demos=False,
            sees_task_reward=True,
        ),
        Method(
            "bc",
            "behavioural cloning: the actor fit to the demos' actions",
            reward=None,
            uses_demos=True,
            mixes_demos=False,
            env_loop=False,
        ),
    )
}
"""Every method by name."""


def method(name: str) -> Method:
    """The method called ``name``; a clear error naming the known ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None
