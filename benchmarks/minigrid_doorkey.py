"""MiniGrid DoorKey on procedural layouts: random, expert, BC, SAC (env reward), SQIL and DIP-RL.

The same harness as ``benchmarks/treechop.py`` (every flag of it works here), with MiniGrid's
defaults: ``MiniGrid-DoorKey-6x6-v0`` with a 100-step time limit, trained on layouts (reset seeds)
10000-10999 and evaluated on the 100 held-out layouts 1000000-1000099, 25 demos of the BFS expert
(noise 0.1). The metric is the env's own return (``1 - 0.9 * steps / max_steps`` on reaching the
goal, else 0), so the JSON keys are ``heldout_sampled_mean_return`` and friends; an episode
succeeds at 0.1 (any success scores at least that).

    python benchmarks/minigrid_doorkey.py                       # defaults: 20k steps, 3 seeds
    python benchmarks/minigrid_doorkey.py --steps 3000 --seeds 1 --eval-episodes 10   # smoke run
"""

from __future__ import annotations

# Not named minigrid.py: this folder is first on sys.path and would shadow the package.
import sys

from treechop import main

DEFAULTS = [
    "--env", "MiniGrid-DoorKey-6x6-v0",
    "--env-kwargs", '{"max_steps": 100}',
    "--methods", "random,expert,bc,sac,sqil,dip",
    "--steps", "20000",
    "--seeds", "3",
    "--out", "runs/bench-minigrid",
]  # fmt: skip
"""Defaults; flags given on the command line come after them and win."""

if __name__ == "__main__":
    sys.argv[1:1] = DEFAULTS
    main()
