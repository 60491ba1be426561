"""What a Crafter run's policy does at each wood count, and what its learned reward pays there.

Rolls the run's last checkpoint out (sampled actions, or ``--greedy``) on validation worlds and
sorts every step by the wood the player holds (0-3) and by whether it faces a tree. Per group it
prints how often the policy took each action and the reward model's mean reward for each action
in those states. A reward that pays less for holding more wood shows here as a policy that stops
chopping at some count: facing a tree, it no longer takes ``do``.

TreeChop runs (metric ``logs``) and WoodPickaxe runs (metric ``stages``) are both read. On
WoodPickaxe the wood held is the inventory's (a table and a pickaxe use some), a group's name
ends in ``-table`` where a placed table stands within one cell of the player (where the pickaxe
can be made), and every episode's end (stages, wood held, tables placed) is counted: a policy
that hoards wood without placing a table, or stalls at 2 wood, shows there.

    python benchmarks/treechop_counts.py runs/<run> [--episodes 20] [--split validation]
    python benchmarks/treechop_counts.py runs/<run> --expert 0.1   # the scripted expert instead

It also prints what the learned reward paid for the actions taken: the mean per step and the
discounted return per episode (the run's discount). With ``--expert NOISE`` the task's scripted
expert plays instead of the policy, on the same worlds, so the two figures say whether the
learned reward pays the task more than what the policy does: if the policy's per-step reward
is the higher, the policy is optimising the learned reward well and the reward's optimum is
not the task.

The last stdout line is one JSON object: per group its steps, the policy's action shares and
the mean reward per action (and on WoodPickaxe the episodes' ends), and the two reward figures.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from dip_core.cli.train import load_policy
from dip_core.encoding.step_encoder import Visits, as_step_encoder
from dip_core.envs.woodpickaxe.recipes import table_nearby
from dip_core.reward.model import RewardModel
from dip_core.run.evaluate import eval_worlds


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path,
                   help="a finished (or checkpointed) TreeChop or WoodPickaxe run folder")  # fmt: skip
    p.add_argument("--episodes", type=int, default=20, help="episodes, one world each")
    p.add_argument("--split", choices=("validation", "train"), default="validation")
    p.add_argument("--greedy", action="store_true", help="argmax actions instead of sampled")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--expert", type=float, default=None, metavar="NOISE",
                   help="roll out the task's scripted expert with this noise instead of the"
                   " policy")  # fmt: skip
    return p.parse_args()


def _faces_tree(info: dict, tree: int) -> bool:
    semantic, (x, y), (dx, dy) = info["semantic"], info["player_pos"], info["facing"]
    ax, ay = int(x) + int(dx), int(y) + int(dy)
    inside = 0 <= ax < semantic.shape[0] and 0 <= ay < semantic.shape[1]
    return bool(inside and semantic[ax, ay] == tree)


def main() -> None:
    args = _parse_args()
    torch.set_num_threads(1)
    cfg, ckpt, policy_encoder, agent = load_policy(args.run, "cpu")
    metric = cfg.env.task().metric
    if metric not in ("logs", "stages"):
        raise SystemExit(
            f"{args.run}: a TreeChop (metric logs) or WoodPickaxe (metric stages) run is needed,"
            f" this one's metric is {metric}"
        )
    chain = metric == "stages"
    names = cfg.env.task().action_names
    encoder = as_step_encoder(policy_encoder)
    reward = RewardModel(
        encoder.latent_dim, len(names), cfg.reward, seed=cfg.seed, patch_grid=encoder.patch_grid
    )
    reward.load_state_dict(torch.load(ckpt / "reward.pt", map_location="cpu", weights_only=True))

    rng = np.random.default_rng(args.seed)
    counts: dict[str, np.ndarray] = {}
    rewards: dict[str, list[np.ndarray]] = {}
    scores, steps, ends = [], [], Counter()
    paid, returns, gamma = [], [], cfg.sac.gamma
    all_actions = torch.arange(len(names))
    for i, world in enumerate(eval_worlds(cfg.env, args.split, args.episodes, args.seed)):
        env = cfg.env.make(split=args.split, expert=True)
        obs, info = env.reset(seed=args.seed * 100_003 + i, options={"world_seed": world})
        tree, table = env.material_ids["tree"], env.material_ids["table"]
        expert = (
            None if args.expert is None else cfg.env.make_expert(env, noise=args.expert, rng=rng)
        )
        visits = [Visits()]
        ret = 0.0
        z = encoder.encode(obs[None], visits)
        score, t, done = 0, 0, False
        while not done:
            held = info["wood"] if chain else score  # TreeChop: every log collected is held
            group = f"{'tree' if _faces_tree(info, tree) else 'free'}-{min(held, 3)}"
            if chain and table_nearby(info["semantic"] == table, info["player_pos"]):
                group += "-table"
            if expert is None:
                action = int(agent.act(z, greedy=args.greedy, rng=rng)[0])
            else:
                action = int(expert.act(info))
            with torch.no_grad():
                r = reward.reward(torch.from_numpy(z).expand(len(names), -1), all_actions)
            paid.append(float(r[action]))
            ret += gamma**t * paid[-1]
            counts.setdefault(group, np.zeros(len(names), np.int64))[action] += 1
            rewards.setdefault(group, []).append(r.numpy())
            obs, _, terminated, truncated, info = env.step(action)
            score, t, done = score + int(info["task_reward"]), t + 1, terminated or truncated
            if not done:
                z = encoder.encode_next(obs[None], z, np.array([action]), visits)
        env.close()
        scores.append(score)
        steps.append(t)
        returns.append(ret)
        if chain:
            ends[f"stages {info['stages']}, wood {info['wood']}, tables {info['tables']}"] += 1

    mode = "greedy" if args.greedy else "sampled"
    if args.expert is not None:
        mode = f"the scripted expert's (noise {args.expert})"
    print(f"{args.run}: {args.episodes} {args.split} episodes, {mode} actions, checkpoint "
          f"{ckpt.name}: {np.mean(scores):.2f} {metric} in {np.mean(steps):.1f} steps")  # fmt: skip
    print(f"learned reward of the actions taken: {np.mean(paid):.3f} per step, discounted return"
          f" {np.mean(returns):.2f} per episode (discount {gamma})")  # fmt: skip
    if chain:
        print("episode ends: " + "; ".join(f"{n} x {end}" for end, n in ends.most_common()))
    print(f"{'state':<8} {'steps':>6}  {'share of each action':<42}  mean reward of each action")
    print(f"{'':<8} {'':>6}  {' '.join(f'{n[:6]:>6}' for n in names):<42}")
    groups = {}
    for key in sorted(counts, key=lambda k: (k.split("-")[0] != "tree", k)):
        n = int(counts[key].sum())
        share = counts[key] / n
        mean_r = np.mean(rewards[key], axis=0).astype(np.float64)
        groups[key] = {
            "steps": n,
            "action_share": dict(zip(names, np.round(share, 3).tolist(), strict=True)),
            "reward": dict(zip(names, np.round(mean_r, 3).tolist(), strict=True)),
        }
        print(f"{key:<8} {n:>6}  {' '.join(f'{s:>6.2f}' for s in share):<42}  "
              f"{' '.join(f'{r:>6.2f}' for r in mean_r)}")  # fmt: skip
    print("state: 'tree' facing a tree, 'free' not; the number is the wood held (3: 3 or more)"
          + ("; '-table': a table within one cell" if chain else ""))  # fmt: skip
    print(json.dumps({
        "benchmark": "treechop_counts", "run": str(args.run), "split": args.split,
        "actions": mode, "episodes": args.episodes, "metric": metric,
        f"mean_{metric}": float(np.mean(scores)), "mean_steps": float(np.mean(steps)),
        "reward_per_step": float(np.mean(paid)), "discounted_return": float(np.mean(returns)),
        "groups": groups, **({"ends": dict(ends)} if chain else {}),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
