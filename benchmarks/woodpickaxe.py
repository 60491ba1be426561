"""WoodPickaxe on procedural Crafter worlds: random, expert, BC, SAC (task reward), SQIL, DIP-RL
and a PPO reference (task reward), 3 seeds with re-drawn data, 100 held-out worlds.

The same harness as ``benchmarks/treechop.py`` (every flag of it works here), with these
defaults: ``dip_core/WoodPickaxe-v0`` (TreeChop's worlds, 100-step limit), every method, 100k env
steps, 3 seeds, each with its own demos (25, scripted expert, noise 0.1), diverse frames and
encoder (``--data-seeds``), evaluated on the 100 held-out worlds (sampled and greedy actions).
The metric is the stages reached (0-3: 3 wood collected, a table placed, a wood pickaxe made),
the task reward SAC and PPO train on is +1 per stage, and an episode succeeds with the pickaxe.
The last stdout line is one JSON object; per method (``results``) it holds
``heldout_sampled_success``, ``heldout_greedy_success``, ``heldout_sampled_mean_stages`` and
``heldout_greedy_mean_stages``, each also per seed (``..._per_seed``), and the run time
(``seconds``, mean over seeds). ``learning_curves.png`` (stages per training episode vs env
step) and ``results.json`` go into ``--out``. PPO needs Stable-Baselines3
(``pip install -e ".[bench]"``); without it the default grid skips it and says so.

    python benchmarks/woodpickaxe.py                                  # defaults: 100k steps
    python benchmarks/woodpickaxe.py --methods random,expert --seeds 1   # the time limit's figures
    python benchmarks/woodpickaxe.py --methods dip --seeds 1 --steps 20000
    python benchmarks/woodpickaxe.py --steps 3000 --seeds 1 --eval-episodes 10   # smoke run
"""

from __future__ import annotations

import sys

from treechop import main

DEFAULTS = [
    "--env", "dip_core/WoodPickaxe-v0",
    "--steps", "100000",
    "--seeds", "3",
    "--data-seeds",
    "--out", "runs/bench-woodpickaxe",
]  # fmt: skip
"""Defaults; flags given on the command line come after them and win."""

if __name__ == "__main__":
    sys.argv[1:1] = DEFAULTS
    main()
