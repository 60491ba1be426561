"""TreeChop: expert demos, BC, SAC (task reward), SQIL and DIP-RL side by side, as the paper reports.

Per method: the paper's two figures (the most logs in any training episode, and mean logs per
training episode) with percentages relative to SAC, and the final evaluation (mean logs with
sampled and with greedy actions, share of episodes reaching 4 logs). The expert row is the demo
dataset itself (its steps and logs). BC has no training episodes (it only fits the demos): its
evaluation is reported, as in the paper. Each method and seed trains in its own run folder under
``--out`` (``<method>-s<seed>``); a finished run with the same config is reused, an unfinished
one resumes from its last checkpoint. Writes ``learning_curves.png`` (logs per training episode
vs env step, smoothed, mean over seeds) and ``results.json`` into ``--out``. The last stdout line
is one JSON object with the figures.

    python benchmarks/treechop.py                        # defaults: 40k steps, 1 seed, ~20-40 min

    python benchmarks/treechop.py --steps 3000 --seeds 1 --eval-episodes 4   # smoke run, ~2 min
    python benchmarks/treechop.py --steps 40000 --seeds 3 --methods sac,dip

Sizing (2 shared cores, measured with train_speed.py): the dip loop runs ~100-150 env steps/s,
SAC and SQIL a little faster (no reward rounds), BC ~15 s; at 40k steps a method takes ~5-7 min
plus evaluation, so the default fits the hour even when the machine is twice as loaded.
"""

from __future__ import annotations

import argparse
import json
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from _common import parse_set, print_json_last, with_overrides

from dip_core.config import TrainConfig, load_config
from dip_core.demos import load_manifest
from dip_core.runs import MetricsLog
from dip_core.train_cli import prepare
from dip_core.trainer import Trainer

METHODS = ("expert", "bc", "sac", "sqil", "dip")
LABELS = {"expert": "expert demos", "bc": "BC", "sac": "SAC (task reward)", "sqil": "SQIL",
          "dip": "DIP-RL"}  # fmt: skip


def expert_figures(demos: str) -> dict[str, Any]:
    """The demo dataset's steps and logs (from its manifest: no frames are read)."""
    eps = load_manifest(demos).episodes
    logs = np.array([e.logs for e in eps])
    steps = np.array([e.length for e in eps])
    return {
        "episodes": len(eps),
        "mean_logs": float(logs.mean()),
        "max_logs": int(logs.max()),
        "success": float(np.mean(logs >= 4)),
        "mean_steps": float(steps.mean()),
        "max_steps": int(steps.max()),
    }


def _same_config(run_dir: Path, cfg: TrainConfig) -> bool:
    try:
        return load_config(run_dir) == cfg
    except (FileNotFoundError, ValueError):
        return False


def run_one(cfg: TrainConfig, run_dir: Path, *, fresh: bool) -> dict[str, Any]:
    """Train ``cfg`` in ``run_dir`` (reusing a finished run, resuming an unfinished one)."""
    if fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    has_run = (run_dir / "config.json").is_file()
    if has_run and not _same_config(run_dir, cfg):
        raise SystemExit(
            f"{run_dir}: holds a run with another config; pass --fresh to replace it or choose"
            " another --out"
        )
    summary = run_dir / "summary.json"
    if has_run and summary.is_file():
        print(f"reusing the finished run in {run_dir}", flush=True)
    else:
        print(f"training {cfg.method} (seed {cfg.seed}) in {run_dir}", flush=True)
        Trainer(cfg, run_dir).train(resume=has_run)
    return json.loads(summary.read_text())


def learning_curve(run_dir: Path, grid: np.ndarray, smooth: int) -> np.ndarray:
    """Logs per training episode, trailing mean over ``smooth`` episodes, on ``grid`` env steps
    (NaN before the first episode ends)."""
    rows = [r for r in MetricsLog.read(run_dir / "metrics.jsonl") if "episode/logs" in r]
    if not rows:
        return np.full(len(grid), np.nan)
    step = np.array([r["step"] for r in rows], float)
    logs = np.array([r["episode/logs"] for r in rows], float)
    cs = np.concatenate([[0.0], np.cumsum(logs)])
    idx = np.arange(1, len(logs) + 1)
    lo = np.maximum(idx - smooth, 0)
    smoothed = (cs[idx] - cs[lo]) / (idx - lo)
    out = np.interp(grid, step, smoothed)
    out[grid < step[0]] = np.nan
    return out


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def aggregate(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds of a method's figures (training figures are None for BC)."""
    bc = summaries[0]["method"] == "bc"

    def ev(kind: str, key: str) -> float | None:
        return _mean([(s[f"eval_{kind}"] or {}).get(key) for s in summaries])

    return {
        "seeds": len(summaries),
        "training_episodes": None if bc else _mean([s["training_episodes"] for s in summaries]),
        "max_logs": None if bc else _mean([s["training_max_logs"] for s in summaries]),
        "mean_logs": None if bc else _mean([s["training_mean_logs"] for s in summaries]),
        "eval_sampled_mean_logs": ev("sampled", "mean_logs"),
        "eval_sampled_success": ev("sampled", "success"),
        "eval_greedy_mean_logs": ev("greedy", "mean_logs"),
        "eval_greedy_success": ev("greedy", "success"),
        "seconds": _mean([s["seconds"] for s in summaries]),
        "per_seed": summaries,
    }


def add_relative_to_sac(results: dict[str, dict[str, Any]]) -> None:
    """``<figure>_pct_sac``: 100 * value / SAC's value (None without SAC or when SAC's is 0)."""
    sac = results.get("sac")
    keys = ("max_logs", "mean_logs", "eval_sampled_mean_logs", "eval_greedy_mean_logs")
    for figures in results.values():
        for key in keys:
            ref, value = (sac or {}).get(key), figures.get(key)
            ok = ref not in (None, 0) and value is not None
            figures[f"{key}_pct_sac"] = 100.0 * value / ref if ok else None


def _cell(value: float | None, pct: float | None = None, fmt: str = ".2f") -> str:
    if value is None:
        return "-"
    return f"{value:{fmt}}" + (f" ({pct:.0f}%)" if pct is not None else "")


def print_table(results: dict[str, dict[str, Any]], steps: int) -> None:
    print(f"\nTreeChop, {steps} env steps per run; (%) = relative to SAC on the task reward")
    head = (f"{'method':<18} {'seeds':>5} {'episodes':>8} {'max logs (train)':>17}"
            f" {'mean logs/ep (train)':>21} {'eval sampled':>15} {'eval greedy':>15} {'time s':>7}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for method, f in results.items():
        if method == "expert":
            print(f"{LABELS[method]:<18} {'-':>5} {f['episodes']:>8} {f['max_logs']:>17}"
                  f" {f['mean_logs']:>21.2f} {'-':>15} {'-':>15} {'-':>7}"
                  f"   ({f['mean_steps']:.1f} steps/demo, max {f['max_steps']})")  # fmt: skip
            continue
        sampled = (
            _cell(f["eval_sampled_mean_logs"]) + f" [{100 * (f['eval_sampled_success'] or 0):.0f}%]"
        )
        greedy = (
            _cell(f["eval_greedy_mean_logs"]) + f" [{100 * (f['eval_greedy_success'] or 0):.0f}%]"
        )
        print(
            f"{LABELS[method]:<18} {f['seeds']:>5} {_cell(f['training_episodes'], fmt='.0f'):>8}"
            f" {_cell(f['max_logs'], f['max_logs_pct_sac'], '.1f'):>17}"
            f" {_cell(f['mean_logs'], f['mean_logs_pct_sac']):>21}"
            f" {sampled:>15} {greedy:>15} {_cell(f['seconds'], fmt='.0f'):>7}"
        )
    print("eval: mean logs [share of episodes reaching 4 logs]; BC trains on demos only (no"
          " training episodes)")  # fmt: skip


def plot_curves(
    curves: dict[str, np.ndarray],
    grid: np.ndarray,
    results: dict[str, Any],
    path: Path,
    smooth: int,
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
    if "expert" in results:
        ax.axhline(results["expert"]["mean_logs"], ls="--", c="k", lw=1, label="expert demos")
    bc = (results.get("bc") or {}).get("eval_sampled_mean_logs")
    if bc is not None:
        ax.axhline(bc, ls=":", c="tab:gray", lw=1.5, label="BC (final eval, sampled)")
    ax.set_xlabel("env step")
    ax.set_ylabel(f"logs per training episode (mean of last {smooth} episodes)")
    ax.set_ylim(0, 4.3)
    ax.set_xlim(0, grid[-1])
    seeds = max((len(c) for c in curves.values()), default=0)
    ax.set_title(f"TreeChop learning curves (mean over {seeds} seed{'s' if seeds != 1 else ''})")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40_000, help="env steps per run (not BC)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma list of {METHODS}")
    p.add_argument("--eval-episodes", type=int, default=20, help="each of sampled and greedy")
    p.add_argument("--out", type=Path, default=Path("runs/bench-treechop"))
    p.add_argument("--smooth", type=int, default=20, help="episodes in the curves' moving mean")
    p.add_argument("--fresh", action="store_true", help="delete existing run folders first")
    p.add_argument("--encoder", default=None, help="encoder folder (default: TrainConfig's)")
    p.add_argument("--ae-steps", type=int, default=None,
                   help="AE steps if the encoder must be trained (default: AEConfig's)")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="TrainConfig override for every method, e.g. --set num_envs=8")  # fmt: skip
    args = p.parse_args()
    args.methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(args.methods) - set(METHODS))
    if unknown:
        p.error(f"--methods: unknown {unknown}; choose from {METHODS}")
    return args


def _base_config(args: argparse.Namespace) -> TrainConfig:
    overrides: dict[str, Any] = {"total_steps": args.steps, "eval_episodes": args.eval_episodes}
    if args.encoder:
        overrides["encoder"] = args.encoder
    if args.ae_steps is not None:
        overrides["ae.steps"] = args.ae_steps
    return with_overrides(TrainConfig(), overrides | parse_set(args.set))


def main() -> None:
    args = _parse_args()
    base = _base_config(args)
    prepare(base)
    args.out.mkdir(parents=True, exist_ok=True)
    grid = np.linspace(0, args.steps, 200)
    results: dict[str, dict[str, Any]] = {}
    curves: dict[str, np.ndarray] = {}
    for method in args.methods:
        if method == "expert":
            results[method] = expert_figures(base.demos)
            continue
        summaries = []
        for seed in range(args.seeds):
            cfg = with_overrides(base, {"method": method, "seed": seed})
            summaries.append(run_one(cfg, args.out / f"{method}-s{seed}", fresh=args.fresh))
        results[method] = aggregate(summaries)
        if method != "bc":
            runs = [args.out / f"{method}-s{s}" for s in range(args.seeds)]
            curves[method] = np.stack([learning_curve(r, grid, args.smooth) for r in runs])
    add_relative_to_sac(results)
    print_table(results, args.steps)
    png = plot_curves(curves, grid, results, args.out / "learning_curves.png", args.smooth)
    payload = {
        "benchmark": "treechop",
        "steps": args.steps,
        "seeds": args.seeds,
        "eval_episodes": args.eval_episodes,
        "encoder": base.encoder,
        "results": {m: {k: v for k, v in f.items() if k != "per_seed"} for m, f in results.items()},
        "curves_png": str(png),
    }
    (args.out / "results.json").write_text(json.dumps(payload | {"full": results}, indent=2))
    print(f"\nwrote {png} and {args.out / 'results.json'}")
    print_json_last(payload)


if __name__ == "__main__":
    main()
