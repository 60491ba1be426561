"""TreeChop env speed and difficulty, procedural worlds and the paper's fixed world.

Prints, in one run:

- procedural worlds: generation time of a new world, the one-time cost of filling the world
  cache (in parallel), the reset cost amortised over resets as the trainer makes them (each reset
  a training world drawn from the pool, read from the disk cache the first time; target <= 5 ms),
  the uniform random policy's and the expert's results on the held-out worlds (target: random
  reaches the goal in <= 10% of episodes);
- the fixed world: reset time (first frame identical to a fresh generation), random and expert;
- env steps/s in one process, with Gymnasium's async vector env (one process per env) and with
  the trainer's ``EnvBatch`` (all envs in one worker).

The last stdout line is one JSON object with the figures.

    python benchmarks/env_speed.py                 # defaults: ~2-3 minutes on 2 cores
    python benchmarks/env_speed.py --random-episodes 1000 --expert-episodes 100
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np

from dip_core.data.recording import rollout
from dip_core.envs.treechop.env import TreeChopConfig, TreeChopEnv, make_vector_env
from dip_core.envs.treechop.expert import TreeChopExpert
from dip_core.envs.treechop.worlds import WorldBank, ensure_worlds
from dip_core.envs.vector import EnvBatch


def _timed(fn, repeats: int) -> np.ndarray:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out)


def _steps_per_s(env: TreeChopEnv, steps: int, rng: np.random.Generator) -> float:
    env.reset(seed=0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(6)))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def _vector_steps_per_s(cfg: TreeChopConfig, num_envs: int, steps: int) -> float:
    venv = make_vector_env(num_envs, cfg, mode="async")
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):  # warm up the worker processes
        venv.step(rng.integers(0, 6, num_envs))
    t = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.integers(0, 6, num_envs))
    rate = steps * num_envs / (time.perf_counter() - t)
    venv.close()
    return rate


def _env_batch_steps_per_s(cfg: TreeChopConfig, num_envs: int, steps: int) -> float:
    """The trainer's ``EnvBatch`` (``num_envs`` envs in one worker process), no learner."""
    envs = EnvBatch(cfg, num_envs, "async", workers=1)
    try:
        envs.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(20):
            envs.step_async(rng.integers(0, 6, num_envs))
            envs.step_wait()
        t = time.perf_counter()
        for _ in range(steps):
            envs.step_async(rng.integers(0, 6, num_envs))
            envs.step_wait()
        return steps * num_envs / (time.perf_counter() - t)
    finally:
        envs.close()


def _episodes(env: TreeChopEnv, policy, worlds, rng: np.random.Generator) -> list:
    return [rollout(env, policy, seed=i, rng=rng, world_seed=w) for i, w in enumerate(worlds)]


def _procedural(args: argparse.Namespace) -> dict:
    cfg = TreeChopConfig(max_steps=args.max_steps, size=args.size)
    env = TreeChopEnv(cfg, semantic_info=True)
    gen = _timed(lambda: env.generate_world(int(np.random.default_rng().integers(2**30))), 5)
    with tempfile.TemporaryDirectory() as tmp:  # the one-time fill, on an empty cache
        t = time.perf_counter()
        ensure_worlds(tmp, cfg.peaceful, range(args.fill_worlds), progress=False)
        fill_s = time.perf_counter() - t
    ensure_worlds(cfg.world_cache, cfg.peaceful, [*cfg.train_seeds, *cfg.heldout_seeds])
    # Resets as the trainer makes them: a world drawn from the pool per episode, a cold
    # in-memory bank (each world read from disk the first time it is drawn).
    plain = TreeChopEnv(cfg)
    plain._bank = WorldBank(cfg.world_cache, cfg.peaceful)
    resets = _timed(lambda: plain.reset(), args.resets)
    rng = np.random.default_rng(0)
    held = list(cfg.heldout_seeds)
    rand = _episodes(env, None, held[: args.random_episodes], rng)
    expert = TreeChopExpert.for_env(env, noise=args.expert_noise, rng=rng)
    demos = _episodes(env, expert, held[: args.expert_episodes], rng)
    steps = np.array([ep.length for ep in demos])
    return {
        "train_worlds": cfg.train_worlds,
        "heldout_worlds": cfg.heldout_worlds,
        "world_generation_ms_median": round(1000 * float(np.median(gen)), 1),
        "cache_fill_worlds": args.fill_worlds,
        "cache_fill_s": round(fill_s, 1),
        "procedural_resets": args.resets,
        "procedural_reset_ms": round(1000 * float(np.mean(resets)), 3),
        "procedural_reset_ms_p95": round(1000 * float(np.percentile(resets, 95)), 3),
        "heldout_random_episodes": len(rand),
        "heldout_random_success": round(
            float(np.mean([e.logs >= cfg.logs_target for e in rand])), 4
        ),
        "heldout_random_mean_logs": round(float(np.mean([e.logs for e in rand])), 3),
        "heldout_expert_success": float(np.mean([e.logs >= cfg.logs_target for e in demos])),
        "heldout_expert_steps_median": float(np.median(steps)),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world-seed", type=int, default=TreeChopConfig().world_seed)
    p.add_argument("--max-steps", type=int, default=TreeChopConfig().max_steps)
    p.add_argument("--size", type=int, choices=(64, 128), default=64)
    p.add_argument("--random-episodes", type=int, default=100,
                   help="per setting (procedural: one per held-out world)")  # fmt: skip
    p.add_argument("--expert-episodes", type=int, default=25)
    p.add_argument("--resets", type=int, default=2000, help="procedural resets timed")
    p.add_argument("--fill-worlds", type=int, default=100,
                   help="worlds generated into an empty cache for the fill figure")  # fmt: skip
    p.add_argument("--expert-noise", type=float, default=0.1)
    p.add_argument("--steps", type=int, default=3000, help="steps for the speed figures")
    p.add_argument("--num-envs", type=int, default=2, help="vector env size")
    p.add_argument("--batch-envs", type=int, default=8,
                   help="envs of the trainer's EnvBatch (one worker process)")  # fmt: skip
    args = p.parse_args()
    procedural = _procedural(args)
    cfg = TreeChopConfig(
        worlds="fixed", world_seed=args.world_seed, max_steps=args.max_steps, size=args.size
    )
    env = TreeChopEnv(cfg, semantic_info=True)
    rng = np.random.default_rng(0)

    gen = _timed(lambda: env.generate_world(cfg.world_seed), 3)
    fresh = env.generate_world(cfg.world_seed)
    env.reset(seed=0)
    resets = _timed(lambda: env.reset(), 200)
    first_equal = bool(np.array_equal(env.reset(seed=1)[0], fresh))
    plain = TreeChopEnv(cfg)
    single = _steps_per_s(plain, args.steps, rng)
    vector = _vector_steps_per_s(cfg, args.num_envs, args.steps // args.num_envs)
    batch = _env_batch_steps_per_s(cfg, args.batch_envs, args.steps // args.batch_envs)

    rand = [rollout(env, None, seed=10_000 + i, rng=rng) for i in range(args.random_episodes)]
    rand_success = float(np.mean([ep.logs >= cfg.logs_target for ep in rand]))
    rand_logs = float(np.mean([ep.logs for ep in rand]))
    expert = TreeChopExpert.for_env(env, noise=args.expert_noise, rng=rng)
    demos = [rollout(env, expert, seed=i, rng=rng) for i in range(args.expert_episodes)]
    exp_success = float(np.mean([ep.logs >= cfg.logs_target for ep in demos]))
    exp_steps = np.array([ep.length for ep in demos])

    figures = procedural | {
        "world_seed": cfg.world_seed,
        "max_steps": cfg.max_steps,
        "size": cfg.size,
        "fresh_generation_ms_median": round(1000 * float(np.median(gen)), 1),
        "fast_reset_ms_median": round(1000 * float(np.median(resets)), 3),
        "fast_reset_ms_p95": round(1000 * float(np.percentile(resets, 95)), 3),
        "fast_reset_first_frame_identical": first_equal,
        "steps_per_s_single": round(single, 1),
        f"steps_per_s_vector_{args.num_envs}": round(vector, 1),
        f"steps_per_s_env_batch_{args.batch_envs}_one_worker": round(batch, 1),
        "random_episodes": args.random_episodes,
        "random_success_rate": round(rand_success, 4),
        "random_mean_logs": round(rand_logs, 3),
        "expert_episodes": args.expert_episodes,
        "expert_noise": args.expert_noise,
        "expert_success_rate": exp_success,
        "expert_steps_mean": round(float(exp_steps.mean()), 1),
        "expert_steps_min": int(exp_steps.min()),
        "expert_steps_max": int(exp_steps.max()),
    }
    width = max(len(k) for k in figures)
    print(
        f"TreeChop env benchmark ({cfg.max_steps}-step limit): procedural worlds, then the"
        f" fixed world {cfg.world_seed}"
    )
    for key, value in figures.items():
        print(f"  {key:<{width}}  {value}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
