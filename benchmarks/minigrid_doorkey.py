"""MiniGrid DoorKey on procedural layouts: random, expert, BC, SAC (env reward), SQIL, DIP-RL, PPO.

The same harness as ``benchmarks/treechop.py`` (every flag of it works here, ``--env`` for other
MiniGrid or BabyAI envs), with these defaults: ``MiniGrid-DoorKey-8x8-v0`` with a 200-step time
limit, 40k env steps (200k for PPO on the env reward: its updates are cheap), 3 seeds, each
with its own demos (25, BFS expert, noise 0.1), diverse frames and encoder (``--data-seeds``),
evaluated on 100 validation and 100 held-out layouts kept apart from the training ones by
content. Frames are the agent's own view (the family's
default). The metric is the env's own return (``1 - 0.9 * steps / max_steps`` on reaching the
goal, else 0), so the JSON keys are ``heldout_sampled_mean_return`` and friends; an episode
succeeds at 0.1 (any success scores at least that).

    python benchmarks/minigrid_doorkey.py                       # defaults (~40 min on 2 cores)
    python benchmarks/minigrid_doorkey.py --steps 3000 --seeds 1 --eval-episodes 10   # smoke run
    python benchmarks/minigrid_doorkey.py --env MiniGrid-DoorKey-6x6-v0 --env-kwargs '{}'
"""

from __future__ import annotations

# Not named minigrid.py: this folder is first on sys.path and would shadow the package.
import sys

from treechop import main

DEFAULTS = [
    "--env", "MiniGrid-DoorKey-8x8-v0",
    "--env-kwargs", '{"max_steps": 200}',
    "--steps", "40000",
    "--ppo-steps", "200000",
    "--seeds", "3",
    "--data-seeds",
    "--validation-episodes", "100",
    "--eval-train-episodes", "0",
    "--out", "runs/bench-minigrid",
]  # fmt: skip
"""Defaults; flags given on the command line come after them and win."""

if __name__ == "__main__":
    sys.argv[1:1] = DEFAULTS
    main()
