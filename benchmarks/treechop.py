"""TreeChop (or any env, ``--env``): random, expert, BC, SAC (task reward), SQIL, DIP-RL and a PPO
reference side by side.

Figures are named after the task's metric: ``mean_logs`` on TreeChop, ``mean_return`` on envs
whose metric is their own return (MiniGrid: ``benchmarks/minigrid_doorkey.py``).

Two settings (``--worlds``): ``procedural`` (default) trains on worlds drawn from the training
pool and evaluates on the held-out worlds, never trained on; ``fixed`` is the paper's setting (one
world in every episode; its demos live in ``datasets/treechop_demos_fixed``).

Per method: the final evaluation on held-out worlds and on training worlds (mean logs with sampled
and with greedy actions, share of episodes reaching 4 logs) and the mean logs per training
episode. ``random`` is a uniform random policy; ``expert`` the scripted expert that records the
demos (it reads the world's map: a ceiling, not a learner); BC fits the demos only; ``ppo`` is
Stable-Baselines3's PPO (CnnPolicy on pixels) trained on the **task reward**
(``pip install -e ".[bench]"``): what a user who has a reward gets. Each method and seed trains
in its own run folder under ``--out`` (``<method>-s<seed>``); a finished run with the same config
is reused, an unfinished one resumes from its last checkpoint. Writes ``learning_curves.png``
(logs per training episode vs env step, smoothed, mean over seeds) and ``results.json`` into
``--out``. The last stdout line is one JSON object: per method ``heldout_sampled_mean_logs``,
``heldout_greedy_mean_logs``, ``train_sampled_mean_logs``, the success rates
(``heldout_sampled_success``, ``heldout_greedy_success``, ...) and their per-seed values. PPO
needs Stable-Baselines3: without it, ``ppo`` in the default ``--methods`` is skipped with a note
(the JSON's ``skipped``) and asked for by name it is refused before any run starts.

``--ray`` runs the grid's runs at once as Ray tasks (``pip install -e ".[ray]"``; a local Ray
instance of ``--ray-cpus`` cores, or the cluster at ``RAY_ADDRESS``): the same run folders, so a
restarted sweep reuses the finished runs; a run that fails is listed under the table and in the
JSON's ``failed`` (run -> error) while the others finish, and the exit status is then 1.

    python benchmarks/treechop.py                        # defaults: 40k steps, 1 seed
    python benchmarks/treechop.py --steps 3000 --seeds 1 --eval-episodes 10   # smoke run
    python benchmarks/treechop.py --steps 100000 --seeds 3 --methods random,bc,sqil,dip,ppo
    python benchmarks/treechop.py --worlds fixed --steps 40000 --seeds 3   # the paper's setting
    python benchmarks/treechop.py --methods sqil,dip --seeds 2 --steps 3000 --ray --ray-cpus 2
"""

from __future__ import annotations

import argparse
import json
import shutil
import warnings
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from _common import (
    add_sweep_arguments,
    check_sweep_arguments,
    parse_set,
    print_failures,
    print_json_last,
    run_calls,
    with_overrides,
)

from dip_core.cli.train import prepare
from dip_core.data.recording import rollout
from dip_core.envs import EnvConfig, env_data, parse_env_kwargs
from dip_core.registration import CRAFTER_IDS, TREECHOP_ID
from dip_core.run.config import INVENTORY_REWARD_VIEW, TrainConfig
from dip_core.run.evaluate import EvalResult, eval_worlds, evaluate
from dip_core.run.results import EVAL_KINDS, eval_key, worlds_record
from dip_core.run.runs import MetricsLog
from dip_core.run.sweep import run_one
from dip_core.task import TaskSpec

METHODS = ("random", "expert", "bc", "sac", "sqil", "dip", "ppo")
LABELS = {"random": "uniform random", "expert": "scripted expert", "bc": "BC",
          "sac": "SAC (task reward)", "sqil": "SQIL", "dip": "DIP-RL",
          "ppo": "PPO (task reward)"}  # fmt: skip
NO_TRAINING = ("random", "expert", "bc")
"""Methods without training episodes of their own."""


def _eval_summary(evals: dict[str, EvalResult], task: TaskSpec) -> dict[str, Any]:
    m = task.metric
    return {
        key: {
            f"mean_{m}": r.mean_return,
            f"max_{m}": r.max_return,
            "success": r.success_rate(task.success_threshold),
        }
        for key, r in evals.items()
    }


class _Uniform:
    def __init__(self, actions: int) -> None:
        self.actions = actions

    def act(self, z, *, greedy, rng):
        return rng.integers(0, self.actions, len(z))


def random_summary(cfg: TrainConfig) -> dict[str, Any]:
    """The uniform random policy under the final evaluation of every run (no learning)."""
    from dip_core.encoding.autoencoder import load_encoder

    encoder = load_encoder(cfg.encoder)
    task = cfg.env.task()
    evals = {
        eval_key(split, greedy): evaluate(
            _Uniform(len(task.action_names)), encoder, cfg.env, episodes=cfg.episodes_for(split), greedy=greedy,
            seed=cfg.seed + 7, split=split,
        )
        for split, greedy in EVAL_KINDS
        if not greedy and cfg.episodes_for(split)  # a uniform policy has no greedy action
    }  # fmt: skip
    return {"method": "random", "seed": cfg.seed} | _eval_summary(evals, task)


def expert_summary(cfg: TrainConfig, noise: float = 0.1) -> dict[str, Any]:
    """The scripted expert (the demos' policy, noise 0.1) on the evaluation worlds; it reads the
    world's true state (map, positions), so it is the ceiling of the task, not a learner."""
    env = cfg.env.make(expert=True)
    rng = np.random.default_rng([cfg.seed, 5])
    expert = cfg.env.make_expert(env, noise=noise, rng=rng)
    task = cfg.env.task()
    out: dict[str, Any] = {"method": "expert", "seed": cfg.seed}
    for split in ("heldout", "validation", "train"):
        if not cfg.episodes_for(split):
            continue
        worlds = eval_worlds(cfg.env, split, cfg.episodes_for(split), cfg.seed + 7)
        eps = [rollout(env, expert, seed=i, rng=rng, world_seed=w) for i, w in enumerate(worlds)]
        r = EvalResult(tuple(e.ret for e in eps), tuple(e.length for e in eps), greedy=False)
        out |= _eval_summary({eval_key(split, False): r}, task)
        out[eval_key(split, False)]["mean_steps"] = float(np.mean(r.lengths))
    return out


def _task_reward_env(env_cfg: EnvConfig):
    """The env with the task reward as the reward (the PPO reference only)."""
    import gymnasium as gym

    class TaskRewardEnv(gym.Wrapper):
        def step(self, action):
            obs, _, terminated, truncated, info = self.env.step(action)
            return obs, float(info["task_reward"]), terminated, truncated, info

    return TaskRewardEnv(env_cfg.make())


class _Pixels:
    """Identity "encoder": evaluate() hands the PPO policy raw frames."""

    def encode(self, frames: np.ndarray) -> np.ndarray:
        return frames


class _PPOPolicy:
    def __init__(self, model) -> None:
        self.model = model

    def act(self, frames, *, greedy, rng):
        actions, _ = self.model.predict(frames, deterministic=greedy)
        return np.asarray(actions)


def ppo_summary(cfg: TrainConfig, run_dir: Path, *, fresh: bool) -> dict[str, Any]:
    """Stable-Baselines3 PPO (CnnPolicy, ``num_envs`` envs) on the task reward, evaluated like
    every run. Settings measured on this task: n_steps 128, batch 256, 4 epochs, lr 2.5e-4, clip
    0.1, entropy 0.01. Training episodes' logs go to ``metrics.jsonl`` for the curves."""
    import time

    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.vec_env import DummyVecEnv
    except ImportError as exc:
        raise SystemExit(
            f"--methods ppo needs Stable-Baselines3 ({exc}): pip install -e '.[bench]'"
        ) from exc

    summary_path = run_dir / "summary.json"
    if fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    if summary_path.is_file():
        done = json.loads(summary_path.read_text())
        if done.get("config") == cfg.model_dump(mode="json"):
            print(f"reusing the finished run in {run_dir}", flush=True)
            return done
    shutil.rmtree(run_dir, ignore_errors=True)  # PPO does not resume: start over
    run_dir.mkdir(parents=True)
    metrics = MetricsLog(run_dir / "metrics.jsonl")
    task = cfg.env.task()
    logs: list[float] = []
    running = np.zeros(cfg.num_envs)

    class EpisodeLogs(BaseCallback):
        def _on_step(self) -> bool:
            infos = self.locals["infos"]
            running[:] += [float(info["task_reward"]) for info in infos]
            for i, done in enumerate(self.locals["dones"]):
                if done:
                    logs.append(float(running[i]))
                    metrics.write(self.num_timesteps, {f"episode/{task.metric}": logs[-1]})
                    running[i] = 0.0
            return True

    print(f"training ppo (seed {cfg.seed}) in {run_dir}", flush=True)
    torch.set_num_threads(cfg.threads)
    venv = DummyVecEnv([lambda: _task_reward_env(cfg.env)] * cfg.num_envs)
    venv.seed(cfg.seed)
    model = PPO(
        "CnnPolicy", venv, n_steps=128, batch_size=256, n_epochs=4, learning_rate=2.5e-4,
        clip_range=0.1, ent_coef=0.01, seed=cfg.seed, device="cpu", verbose=0,
    )  # fmt: skip
    t0 = time.time()
    model.learn(cfg.total_steps, callback=EpisodeLogs())
    seconds = time.time() - t0
    metrics.close()
    model.save(run_dir / "ppo.zip")
    evals = {}
    for split, greedy in EVAL_KINDS:
        if not cfg.episodes_for(split):
            continue
        torch.manual_seed(cfg.seed + 7)
        evals[eval_key(split, greedy)] = evaluate(
            _PPOPolicy(model), _Pixels(), cfg.env, episodes=cfg.episodes_for(split), greedy=greedy,
            seed=cfg.seed + 7, split=split,
        )  # fmt: skip
    summary = {
        "method": "ppo",
        "seed": cfg.seed,
        "training_episodes": len(logs),
        f"training_mean_{task.metric}": float(np.mean(logs)) if logs else 0.0,
        f"training_max_{task.metric}": max(logs) if logs else 0.0,
        "worlds": worlds_record(cfg.env),
        "seconds": round(seconds, 1),
    } | _eval_summary(evals, task)
    summary_path.write_text(json.dumps(summary | {"config": cfg.model_dump(mode="json")}))
    return summary


def learning_curve(run_dir: Path, grid: np.ndarray, smooth: int, metric: str) -> np.ndarray:
    """The metric per training episode, trailing mean over ``smooth`` episodes, on ``grid`` env
    steps (NaN until ``smooth`` episodes ended: the first episodes to end are the early
    successes, so a mean over fewer is biased upwards)."""
    key = f"episode/{metric}"
    rows = [r for r in MetricsLog.read(run_dir / "metrics.jsonl") if key in r]
    if len(rows) < smooth:
        return np.full(len(grid), np.nan)
    step = np.array([r["step"] for r in rows], float)
    logs = np.array([r[key] for r in rows], float)
    cs = np.concatenate([[0.0], np.cumsum(logs)])
    idx = np.arange(1, len(logs) + 1)
    lo = np.maximum(idx - smooth, 0)
    smoothed = (cs[idx] - cs[lo]) / (idx - lo)
    out = np.interp(grid, step[smooth - 1 :], smoothed[smooth - 1 :])
    out[grid < step[smooth - 1]] = np.nan
    return out


def time_to_level(
    run_dir: Path, level: float, smooth: int, metric: str
) -> tuple[int | None, float | None]:
    """Env steps and wall seconds (from the run's first metrics row) until the mean of the last
    ``smooth`` training episodes first reaches ``level``; ``(None, None)`` if it never does."""
    key = f"episode/{metric}"
    rows = list(MetricsLog.read(run_dir / "metrics.jsonl"))
    episodes = [r for r in rows if key in r]
    if len(episodes) < smooth or not rows:
        return None, None
    values = np.array([r[key] for r in episodes], float)
    means = np.convolve(values, np.ones(smooth) / smooth, mode="valid")
    hit = np.flatnonzero(means >= level)
    if hit.size == 0:
        return None, None
    row = episodes[int(hit[0]) + smooth - 1]
    start = rows[0].get("time")
    seconds = None if start is None or "time" not in row else float(row["time"] - start)
    return int(row["step"]), seconds


REWARD_FIGURES = (
    "reward/shortcut_actions_acc", "reward/shortcut_first_step_acc",
    "reward/acc_auto_holdout", "reward/logged_agent_minus_demo",
)  # fmt: skip
"""The last reward round's diagnostics a learned-reward run reports (evaluation only)."""


def reward_figures(run_dir: Path) -> dict[str, float]:
    """The last value of each of ``REWARD_FIGURES`` in the run's metrics (empty without)."""
    last: dict[str, float] = {}
    for row in MetricsLog.read(run_dir / "metrics.jsonl"):
        last |= {k.removeprefix("reward/"): row[k] for k in REWARD_FIGURES if k in row}
    return last


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def aggregate(summaries: list[dict[str, Any]], m: str) -> dict[str, Any]:
    """Mean over seeds of a method's figures (metric ``m``), with the per-seed evaluations."""
    trains = summaries[0]["method"] not in NO_TRAINING

    def per_seed(name: str, key: str = f"mean_{m}") -> list[float | None]:
        return [(s.get(name) or {}).get(key) for s in summaries]

    out: dict[str, Any] = {
        "seeds": len(summaries),
        "training_episodes": _mean([s["training_episodes"] for s in summaries]) if trains else None,
        f"max_{m}": _mean([s[f"training_max_{m}"] for s in summaries]) if trains else None,
        f"mean_{m}": _mean([s[f"training_mean_{m}"] for s in summaries]) if trains else None,
    }
    for split, greedy in EVAL_KINDS:
        name = eval_key(split, greedy)
        short = name.removeprefix("eval_")
        out[f"{short}_mean_{m}"] = _mean(per_seed(name))
        out[f"{short}_success"] = _mean(per_seed(name, "success"))
        out[f"{short}_mean_{m}_per_seed"] = per_seed(name)
        out[f"{short}_success_per_seed"] = per_seed(name, "success")
    out["seconds"] = _mean([s.get("seconds") for s in summaries])
    out["per_seed"] = summaries
    return out


def _cell(value: float | None, pct: float | None = None, fmt: str = ".2f") -> str:
    if value is None:
        return "-"
    return f"{value:{fmt}}" + (f" ({pct:.0f}%)" if pct is not None else "")


def _eval_cell(f: dict[str, Any], key: str, m: str) -> str:
    v, rate = f.get(f"{key}_mean_{m}"), f.get(f"{key}_success")
    return "-" if v is None else f"{v:.2f} [{100 * (rate or 0):.0f}%]"


def print_table(
    results: dict[str, dict[str, Any]], steps: int, worlds: str, task: TaskSpec
) -> None:
    held = "held-out"  # the fixed setting is judged on the held-out worlds too
    m = task.metric
    print(f"\n{task.env_id} ({worlds} worlds), {steps} env steps per run; means over seeds")
    head = (f"{'method':<18} {'seeds':>5} {held + ' sampled':>20} {'greedy':>12}"
            f" {'train world' + ('s' if worlds == 'procedural' else ''):>13} {m + '/ep (train)':>16} {'time s':>7}  {held} sampled per seed")  # fmt: skip
    print(head)
    print("-" * len(head))
    for method, f in results.items():
        seeds = ", ".join("-" if v is None else f"{v:.2f}"
                          for v in f[f"heldout_sampled_mean_{m}_per_seed"])  # fmt: skip
        print(
            f"{LABELS[method]:<18} {f['seeds']:>5} {_eval_cell(f, 'heldout_sampled', m):>20}"
            f" {_eval_cell(f, 'heldout_greedy', m):>12} {_eval_cell(f, 'train_sampled', m):>13}"
            f" {_cell(f[f'mean_{m}']):>16} {_cell(f['seconds'], fmt='.0f'):>7}  {seeds}"
        )
    print(f"mean {m} [share of episodes reaching {task.success_threshold:g}]; train worlds:"
          " sampled actions; random, expert and BC have no training episodes")  # fmt: skip
    if any(f.get(f"validation_sampled_mean_{m}") is not None for f in results.values()):
        print(f"\n{'method':<18} {'validation sampled':>20} {'greedy':>12}  (tune on these)")
        for method, f in results.items():
            print(f"{LABELS[method]:<18} {_eval_cell(f, 'validation_sampled', m):>20}"
                  f" {_eval_cell(f, 'validation_greedy', m):>12}")  # fmt: skip
    extra = [(method, f) for method, f in results.items()
             if f.get("reward_figures_per_seed") or f.get("steps_to_90pct_expert_per_seed")]  # fmt: skip
    if extra:
        print(f"\n{'method':<18} {'actions-only acc':>17} {'first-step acc':>15}"
              f" {'steps to 90% of expert (per seed)':>36}")  # fmt: skip
        for method, f in extra:
            figs = [r for r in f.get("reward_figures_per_seed", []) if r]
            act = _mean([r.get("shortcut_actions_acc") for r in figs])
            first = _mean([r.get("shortcut_first_step_acc") for r in figs])
            steps = ", ".join("never" if s is None else f"{s}"
                              for s in f.get("steps_to_90pct_expert_per_seed", []))  # fmt: skip
            print(f"{LABELS[method]:<18} {_cell(act):>17} {_cell(first):>15} {steps or '-':>36}")
        print("acc: held-out accuracy of a linear probe telling demo from agent segments by that"
              " cue alone (0.5: the cue gives nothing away), last reward round")  # fmt: skip


def task_label(env_id: str) -> str:
    """An env id as tables and plots name it: the project's own tasks without the package and
    version (``dip_core/WoodPickaxe-v0`` -> ``WoodPickaxe``), any other env as it is."""
    if env_id in CRAFTER_IDS:
        return env_id.removeprefix("dip_core/").removesuffix("-v0")
    return env_id


def plot_curves(
    curves: dict[str, np.ndarray],
    grid: np.ndarray,
    results: dict[str, Any],
    path: Path,
    smooth: int,
    task: TaskSpec,
) -> Path:
    """One line per method (mean over seeds, band = min..max), expert and BC as levels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=120)
    for method, per_seed in curves.items():
        with warnings.catch_warnings():  # all-NaN columns before the first episode ends
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(per_seed, axis=0)
            lo, hi = np.nanmin(per_seed, axis=0), np.nanmax(per_seed, axis=0)
        (line,) = ax.plot(grid, mean, label=LABELS[method], lw=2)
        if len(per_seed) > 1:
            ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.15)
    for method, style in (("expert", "--"), ("bc", ":"), ("random", "-.")):
        level = (results.get(method) or {}).get(f"heldout_sampled_mean_{task.metric}")
        if level is not None:
            ax.axhline(level, ls=style, c="k" if method == "expert" else "tab:gray", lw=1.2,
                       label=f"{LABELS[method]} (held-out eval, sampled)")  # fmt: skip
    ax.set_xlabel("env step")
    ax.set_ylabel(f"{task.metric} per training episode (mean of last {smooth} episodes)")
    top = 4.3 if task.metric == "logs" else 1.05 * max(1.0, task.success_threshold)
    ax.set_ylim(0, top)
    ax.set_xlim(0, grid[-1])
    seeds = max((len(c) for c in curves.values()), default=0)
    ax.set_title(
        f"{task_label(task.env_id)} learning curves (mean over {seeds} seed{'s' if seeds != 1 else ''})"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default=TREECHOP_ID, help="Gymnasium env id (default TreeChop)")
    p.add_argument("--env-kwargs", default=None, metavar="JSON", help="the env's kwargs")
    p.add_argument("--steps", type=int, default=40_000, help="env steps per run (not BC)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--ppo-steps", type=int, default=None,
                   help="env steps for the PPO reference (default --steps; its updates are"
                   " cheap, so it can be given more); the curves show the first --steps")  # fmt: skip
    p.add_argument("--methods", default=None,
                   help=f"comma list of {METHODS} (default: all)")  # fmt: skip
    p.add_argument("--worlds", choices=("procedural", "fixed"), default="procedural",
                   help="Crafter tasks only (TreeChop, WoodPickaxe)")  # fmt: skip
    p.add_argument("--eval-episodes", type=int, default=100,
                   help="held-out episodes of each of sampled and greedy (one per world)")  # fmt: skip
    p.add_argument("--eval-train-episodes", type=int, default=20)
    p.add_argument("--out", type=Path, default=Path("runs/bench-treechop"))
    p.add_argument("--smooth", type=int, default=20, help="episodes in the curves' moving mean")
    p.add_argument("--fresh", action="store_true", help="delete existing run folders first")
    p.add_argument("--encoder", default=None, help="encoder folder (default: TrainConfig's)")
    p.add_argument("--ae-steps", type=int, default=None,
                   help="AE steps if the encoder must be trained (default: AEConfig's)")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="TrainConfig override for every method, e.g. --set num_envs=8")  # fmt: skip
    p.add_argument("--data-seeds", action=argparse.BooleanOptionalAction, default=False,
                   help="each seed records its own demos and diverse frames (other worlds) and"
                        " pre-trains its own encoder (<folder>-d<seed>): seeds then vary the data"
                        " too, not only the RL randomness")  # fmt: skip
    p.add_argument("--validation-episodes", type=int, default=0,
                   help="also evaluate on this many validation worlds (tune on these, report"
                        " the held-out figure once)")  # fmt: skip
    add_sweep_arguments(p)
    args = p.parse_args()
    check_sweep_arguments(p, args)
    if args.ppo_steps is not None and args.ppo_steps < 1:
        p.error("--ppo-steps: at least 1")
    asked = args.methods is not None
    args.methods = [m.strip() for m in (args.methods or ",".join(METHODS)).split(",") if m.strip()]
    unknown = sorted(set(args.methods) - set(METHODS))
    if unknown:
        p.error(f"--methods: unknown {unknown}; choose from {METHODS}")
    args.skipped = {}
    if "ppo" in args.methods and (missing := _missing_ppo()) is not None:
        if asked:
            p.error(f"--methods ppo: {missing}")
        args.methods.remove("ppo")
        args.skipped["ppo"] = missing
        print(f"skipping ppo: {missing}", flush=True)
    return args


def _missing_ppo() -> str | None:
    """Why the PPO reference cannot run here (None: it can)."""
    import importlib.util

    if importlib.util.find_spec("stable_baselines3") is None:
        return "needs Stable-Baselines3, not installed: pip install -e '.[bench]'"
    return None


def _base_config(args: argparse.Namespace) -> TrainConfig:
    overrides: dict[str, Any] = {
        "total_steps": args.steps,
        "eval_episodes": args.eval_episodes,
        "eval_train_episodes": args.eval_train_episodes,
        "eval_validation_episodes": args.validation_episodes,
    }
    treechop = args.env == TREECHOP_ID
    if args.env in CRAFTER_IDS:
        overrides["env.worlds"] = args.worlds
    if treechop and args.worlds == "fixed":  # the paper's world has demos and an encoder of its own
        overrides["demos"] = "datasets/treechop_demos_fixed"
        overrides["encoder"] = "runs/autoencoder-fixed"
        overrides["env.max_steps"] = 250  # the time limit of the fixed-world table
        overrides["sac.gamma"] = 0.99  # and its discount, demo share and reward view
        overrides["demo_fraction"] = 0.5
        overrides["reward.view"] = [w.model_dump() for w in INVENTORY_REWARD_VIEW]
        overrides["changed_flag"] = False  # and the frame-only input
        overrides["previous_action"] = False
        overrides["revisits"] = False
        overrides["reward.pu_prior"] = 0.0  # and the paper's auto labels
        overrides["sac.value_clip"] = False  # and its unclipped values
        overrides["dip.segment_length"] = 10  # and its segments
    if args.encoder:
        overrides["encoder"] = args.encoder
    if args.ae_steps is not None:
        overrides["ae.steps"] = args.ae_steps
    base = TrainConfig.model_validate(
        {"env": env_data(args.env, parse_env_kwargs(args.env_kwargs))}
    )
    return with_overrides(base, overrides | parse_set(args.set))


def data_config(base: TrainConfig, seed: int, data_seeds: bool) -> TrainConfig:
    """``base`` with seed ``seed``'s datasets and encoder (``--data-seeds``: its own folders)."""
    if not data_seeds:
        return with_overrides(base, {"seed": seed})
    return with_overrides(base, {
        "seed": seed, "demos": f"{base.demos}-d{seed}", "diverse": f"{base.diverse}-d{seed}",
        "encoder": f"{base.encoder}-d{seed}",
    })  # fmt: skip


def prepare_data(args: argparse.Namespace, base: TrainConfig) -> None:
    """Record the demos and frames and pre-train the encoder(s) the runs will read. The fixed
    world's encoder pre-trains on the diverse frames of the procedural training worlds, as the
    fixed-world table's did: recorded with the fixed setting they would all show world 2."""
    if base.env.id == TREECHOP_ID and not base.env.procedural:
        from dip_core.data.recording import DIVERSE_WORLDS, episodes_to_record, record_diverse
        from dip_core.envs.treechop.env import TreeChopConfig

        if (worlds := episodes_to_record(base.diverse, DIVERSE_WORLDS)) is not None:
            record_diverse(base.diverse, worlds=worlds, config=TreeChopConfig())
    if not args.data_seeds:
        prepare(base)
        return
    for seed in range(args.seeds):
        prepare(data_config(base, seed, True), data_seed=seed)


def _calls(args: argparse.Namespace, base: TrainConfig) -> dict[str, Callable[[], dict]]:
    """One call per method and seed (``<method>-s<seed>``), each returning that run's summary."""
    calls: dict[str, Callable[[], dict]] = {}
    for method in args.methods:
        for seed in range(args.seeds):
            name = f"{method}-s{seed}"
            data = data_config(base, seed, args.data_seeds)
            if method in ("random", "expert"):
                cfg = data
                calls[name] = partial(random_summary if method == "random" else expert_summary, cfg)
                continue
            cfg = with_overrides(data, {"method": "sac" if method == "ppo" else method})
            run_dir = args.out / name
            if method == "ppo":
                if args.ppo_steps is not None:
                    cfg = with_overrides(cfg, {"total_steps": args.ppo_steps})
                calls[name] = partial(ppo_summary, cfg, run_dir, fresh=args.fresh)
            else:
                calls[name] = partial(
                    run_one, cfg, run_dir, fresh=args.fresh, progress=not args.ray
                )
    return calls


def main() -> None:
    args = _parse_args()
    base = _base_config(args)
    task = base.env.task()
    m = task.metric
    prepare_data(args, base)
    if args.ray:
        base.env.prepare()  # the worlds, once, rather than in every run at the same time
    args.out.mkdir(parents=True, exist_ok=True)
    grid = np.linspace(0, args.steps, 200)
    done, errors = run_calls(_calls(args, base), args)
    results: dict[str, dict[str, Any]] = {}
    curves: dict[str, np.ndarray] = {}
    for method in args.methods:
        seeds = [s for s in range(args.seeds) if f"{method}-s{s}" in done]
        if not seeds:
            continue
        results[method] = aggregate([done[f"{method}-s{s}"] for s in seeds], m)
        if method not in NO_TRAINING:
            runs = [args.out / f"{method}-s{s}" for s in seeds]
            curves[method] = np.stack([learning_curve(r, grid, args.smooth, m) for r in runs])
            results[method]["reward_figures_per_seed"] = [reward_figures(r) for r in runs]
    expert = (results.get("expert") or {}).get(f"heldout_sampled_mean_{m}")
    for method, f in results.items():
        if method in NO_TRAINING or expert is None:
            continue
        hits = [time_to_level(args.out / f"{method}-s{s}", 0.9 * expert, args.smooth, m)
                for s in range(args.seeds) if f"{method}-s{s}" in done]  # fmt: skip
        f["steps_to_90pct_expert_per_seed"] = [h[0] for h in hits]
        f["seconds_to_90pct_expert_per_seed"] = [h[1] for h in hits]
    setting = "procedural" if base.env.procedural else "fixed"
    print_table(results, args.steps, setting, task)
    print_failures(errors)
    png = plot_curves(curves, grid, results, args.out / "learning_curves.png", args.smooth, task)
    payload = {
        "benchmark": "treechop" if args.env == TREECHOP_ID else args.env,
        "metric": m,
        "steps": args.steps,
        "ppo_steps": args.ppo_steps or args.steps,
        "seeds": args.seeds,
        "worlds": worlds_record(base.env),
        "eval_episodes": args.eval_episodes,
        "encoder": base.encoder,
        "data_seeds": args.data_seeds,
        "evaluated_on": ["heldout"] + (["validation"] if args.validation_episodes else []),
        "results": {m: {k: v for k, v in f.items() if k != "per_seed"} for m, f in results.items()},
        "curves_png": str(png),
        "ray": args.ray,
        "runs_seconds": args.runs_seconds,
        "failed": errors,
        "skipped": args.skipped,
    }
    (args.out / "results.json").write_text(json.dumps(payload | {"full": results}, indent=2))
    print(f"\nwrote {png} and {args.out / 'results.json'}")
    print_json_last(payload)
    if errors:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
