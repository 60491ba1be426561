"""Learning curves of finished runs side by side: one line per group of run folders (mean over
the group, band = min..max), the metric per training episode against env steps.

    python benchmarks/plot_curves.py --out docs/treechop_100k.png \\
        '"demo better"=runs/e100-base/dip-s0,runs/e100-base/dip-s1,runs/e100-base/dip-s2' \\
        'positive-unlabelled=runs/e100-pu/dip-s0,runs/e100-pu/dip-s1,runs/e100-pu/dip-s2'

Prints, per group, the smoothed training mean at a few points of the run, and as its last line
one JSON object with those figures.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
from treechop import learning_curve


def _group(spec: str) -> tuple[str, list[Path]]:
    label, sep, dirs = spec.partition("=")
    if not sep or not dirs:
        raise SystemExit(f"{spec!r}: expected LABEL=RUN_DIR[,RUN_DIR...]")
    runs = [Path(d) for d in dirs.split(",") if d]
    for run in runs:
        if not (run / "metrics.jsonl").is_file():
            raise SystemExit(f"{run}: no metrics.jsonl (not a run folder)")
    return label.strip('"'), runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("groups", nargs="+", metavar="LABEL=RUN_DIR[,RUN_DIR...]")
    p.add_argument("--out", type=Path, required=True, help="the PNG to write")
    p.add_argument("--metric", default="logs", help="the task's metric (logs, return)")
    p.add_argument("--smooth", type=int, default=50, help="episodes in the moving mean")
    p.add_argument("--steps", type=int, default=None, help="x-axis end (default: longest run)")
    args = p.parse_args()
    groups = [_group(g) for g in args.groups]
    last = max(
        max(json.loads(line)["step"] for line in (r / "metrics.jsonl").open())
        for _, runs in groups
        for r in runs
    )
    grid = np.linspace(0, args.steps or last, 200)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=120)
    marks = [int(x) for x in np.linspace(0, grid[-1], 6)[1:]]
    figures: dict[str, dict[str, float | None]] = {}
    print(f"{'group':<24} " + " ".join(f"{m:>8}" for m in marks))
    for label, runs in groups:
        curves = np.stack([learning_curve(r, grid, args.smooth, args.metric) for r in runs])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(curves, axis=0)
            lo, hi = np.nanmin(curves, axis=0), np.nanmax(curves, axis=0)
        (line,) = ax.plot(grid, mean, lw=2, label=f"{label} ({len(runs)} runs)")
        ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.15)
        at = {str(m): float(np.interp(m, grid, mean)) for m in marks}
        figures[label] = {k: (None if np.isnan(v) else round(v, 3)) for k, v in at.items()}
        print(f"{label:<24} " + " ".join(f"{v:>8.2f}" for v in at.values()))
    ax.set_xlabel("env step")
    ax.set_ylabel(f"{args.metric} per training episode (mean of last {args.smooth})")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out)
    plt.close(fig)
    print(f"wrote {args.out}")
    print(json.dumps({"benchmark": "plot_curves", "png": str(args.out), "smooth": args.smooth,
                      "at_steps": figures}))  # fmt: skip


if __name__ == "__main__":
    main()
