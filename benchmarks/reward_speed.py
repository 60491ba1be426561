"""Reward-round speed: the Bradley-Terry fit and the store read a round makes, at 1k and 10k pairs.

A DIP-RL round reads the store's effective labels (``preference_data``) and refits the reward
model, warm-started, with the run's ``reward`` settings (``TrainConfig().reward`` unless ``--set``
says otherwise). This benchmark builds a store of N auto pairs shaped as the default task's
(10-step segments of the default encoder's embeddings; random values: the fit's cost does not
depend on them), then per N times

- ``read_s``: ``preference_data`` the first time (every segment's arrays read) and ``reread_s``
  after one more round of 256 new pairs (what a round pays: the store keeps arrays it has read);
- ``fit_s``: ``train_reward`` as a round calls it (10% early-stopping hold-out), median of
  ``--repeats`` warm-started fits.

Targets (#14): a fit <= 0.3 s at 1,000 pairs and <= 1 s at 10,000 on this machine.

    python benchmarks/reward_speed.py                       # defaults: ~1-2 minutes on 2 cores
    python benchmarks/reward_speed.py --pairs 1000,10000,50000 --set reward.hidden=256

The last stdout line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import parse_set, print_json_last, with_overrides

from dip_core.encoding.autoencoder import load_encoder
from dip_core.reward.diagnostics import holdout_mask
from dip_core.reward.model import RewardModel, train_reward
from dip_core.reward.schedule import AUTO_SEGMENT_STEPS
from dip_core.run.config import TrainConfig
from dip_core.store import PreferenceStore, SegmentIn


def _shape(cfg: TrainConfig) -> tuple[int, tuple[int, int] | None]:
    """Embedding size and patch grid of the run's encoder (the default patch encoder's if it
    has not been trained here)."""
    if (Path(cfg.encoder) / "config.json").is_file():
        enc = load_encoder(cfg.encoder)
        return enc.latent_dim, enc.patch_grid
    return 648, (9, 8)


def _add_pairs(
    store: PreferenceStore, n: int, length: int, dim: int, n_actions: int, rng, first: int
) -> None:
    for lo in range(0, n, 1000):
        k = min(1000, n - lo)
        emb = rng.standard_normal((2, k, length, dim), dtype=np.float32)
        act = rng.integers(0, n_actions, (2, k, length))
        demo = [SegmentIn("demo", f"demo-{i % 25}", 0, emb[0, i], act[0, i]) for i in range(k)]
        agent = [SegmentIn("agent", "replay-env0", first + lo + i, emb[1, i], act[1, i])
                 for i in range(k)]  # fmt: skip
        store.add_auto_pairs(demo, agent)


def bench(cfg: TrainConfig, n: int, repeats: int, folder: Path) -> dict[str, float]:
    dim, grid = _shape(cfg)
    n_actions = len(cfg.env.task().action_names)
    length = AUTO_SEGMENT_STEPS if cfg.dip.segment_length == "auto" else cfg.dip.segment_length
    rng = np.random.default_rng(0)
    with PreferenceStore.open(folder / f"store-{n}.sqlite") as store:
        _add_pairs(store, n, length, dim, n_actions, rng, 0)
        t0 = time.perf_counter()
        data = store.preference_data()
        read_s = time.perf_counter() - t0
        del data  # a round's arrays go with the round
        _add_pairs(store, cfg.dip.pairs_per_round, length, dim, n_actions, rng, n)
        t0 = time.perf_counter()
        data = store.preference_data()
        reread_s = time.perf_counter() - t0
    model = RewardModel(dim, n_actions, cfg.reward, seed=0, patch_grid=grid)
    hold = holdout_mask(data.pair_ids, 0.1, salt=1)
    fits = []
    for i in range(repeats + 1):  # the first fit starts cold; a round's fit is warm
        t0 = time.perf_counter()
        report = train_reward(model, data, cfg.reward, np.random.default_rng(i), holdout=hold)
        fits.append(time.perf_counter() - t0)
    return {
        "pairs": len(data.target),
        "read_s": read_s,
        "reread_s": reread_s,
        "fit_s": statistics.median(fits[1:]),
        "fit_iterations": report.iterations,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", default="1000,10000", help="comma list of store sizes")
    p.add_argument("--repeats", type=int, default=3, help="warm fits timed per size")
    p.add_argument("--threads", type=int, default=1, help="torch threads (a run's fit_threads)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="TrainConfig override, e.g. --set reward.hidden=256")  # fmt: skip
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = with_overrides(TrainConfig(), parse_set(args.set))
    sizes = [int(x) for x in args.pairs.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            rows.append(bench(cfg, n, args.repeats, Path(tmp)))
    r = cfg.reward
    print(f"reward model: {r.ensemble_size} x MLP {r.n_hidden} x {r.hidden}, batch {r.batch_size},"
          f" {r.max_iters} iterations at most; {args.threads} torch thread(s)")  # fmt: skip
    print(f"{'pairs':>7} {'first read s':>13} {'round read s':>13} {'fit s':>7} {'iterations':>11}")
    for row in rows:
        print(f"{row['pairs']:>7} {row['read_s']:>13.3f} {row['reread_s']:>13.3f}"
              f" {row['fit_s']:>7.3f} {row['fit_iterations']:>11}")  # fmt: skip
    print("targets: fit <= 0.3 s at 1,000 pairs, <= 1 s at 10,000")
    print_json_last({
        "benchmark": "reward_speed",
        "reward": r.model_dump(exclude={"view"}),
        "threads": args.threads,
        "sizes": {str(n): row for n, row in zip(sizes, rows, strict=True)},
    })  # fmt: skip


if __name__ == "__main__":
    main()
