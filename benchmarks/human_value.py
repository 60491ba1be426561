"""The value of human labels: DIP-RL with auto labels only vs. auto + simulated teacher labels.

On TreeChop (or WoodPickaxe: ``--setting woodpickaxe``), each via ``Trainer`` in its own run folder under ``--out``
(``<method>-s<seed>``; a finished run with the same config is reused, an unfinished one resumes):

- ``dip-auto``: DIP-RL, automatic demo-vs-agent labels only;
- ``dip-uniform-b<B>`` / ``dip-disagreement-b<B>``: the same run plus the ``oracle`` simulated
  teacher answering ``B`` agent-vs-agent queries, picked at random or by reward-ensemble
  disagreement (PEBBLE); the same budget for both selections;
- ``sqil``: the SQIL baseline (demo 1 / agent 0), no reward model;
- ``sac`` (``--sac``): SAC on the task reward, no demos: what the run length allows a learner
  that sees the reward, beside the expert, whose level no learner may reach in so few steps.

Every DIP-RL run gets the same ``dip`` settings, so the teacher is the only difference: enough
agent-vs-agent queries are created (``dip.queries_per_round``, ``--query-factor`` times the
largest budget over the rounds before ``--label-by`` of the run, so ``disagreement`` has a
choice) and the teacher's rate spends its budget by ``--label-by`` of the run.

Per method: final evaluation on the held-out worlds (the task's metric: mean logs, or stages on
WoodPickaxe; sampled and greedy), the metric's mean per training episode,
the last reward round's rank correlation of learned vs task return on held-out agent segments
(``reward/spearman``) and AUC for "segment holds a log" (``reward/auc_has_log``), and the store's
label counts by source. Then the question it answers: teacher minus auto-only, per selection and
budget, in final sampled eval mean and the training episodes' mean, and the smallest budget tried that
beats auto-only. Writes ``human_value.json`` and ``human_value.png`` (the metric per training episode
and Spearman vs env step) into ``--out``; the last stdout line is one JSON object with the figures.
``--ray`` trains the runs at once as Ray tasks, as in ``treechop.py`` (a failed run is listed and
the others finish).

    python benchmarks/human_value.py                                   # defaults: ~1 h on 2 cores
    python benchmarks/human_value.py --steps 2000 --seeds 1 --eval-episodes 2 --budget 20 \\
        --set dip.first_round_at=500 --set dip.reward_every=500 --set learning_starts=300
    python benchmarks/human_value.py --steps 40000 --seeds 3 --budget 50,200,800
    python benchmarks/human_value.py --setting poor-demonstrator --seeds 3 --reviews --budget 200
    python benchmarks/human_value.py --setting woodpickaxe --steps 30000 --data-seeds --reviews
    python benchmarks/human_value.py --steps 40000 --seeds 3 --ray   # the runs at once, on Ray
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import warnings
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
from treechop import data_config, expert_summary, learning_curve, task_label

from dip_core.cli.ae import data_seeds
from dip_core.cli.train import prepare
from dip_core.data.recording import episodes_to_record, record_demos
from dip_core.encoding.autoencoder import load_encoder
from dip_core.envs import TREECHOP_ID, WOODPICKAXE_ID, env_data
from dip_core.reward.teacher import PRESETS as TEACHER_PRESETS
from dip_core.reward.teacher import make_teacher
from dip_core.run.config import TREECHOP_REWARD_VIEW, WOOD_COUNT_PATCH, TrainConfig
from dip_core.run.runs import MetricsLog
from dip_core.run.sweep import run_one
from dip_core.store import PreferenceStore

SELECTIONS = ("uniform", "disagreement")


@dataclasses.dataclass(frozen=True)
class Setting:
    """A benchmark setting: what it changes in every run, and the demos it records."""

    why: str
    overrides: dict[str, Any]
    demo_episodes: int | None = None
    """Demos to record into the setting's own folder (None: the default demos)."""
    demo_noise: float = 0.1
    """The demonstrator's random-action rate (the default demos: 0.1)."""
    env: str = TREECHOP_ID
    """The task (a Crafter task id)."""


SETTINGS = {
    "default": Setting(
        why="TreeChop with the default demos: 25 scripted-expert demos (noise 0.1), 150-step"
        " limit. The auto labels are right here: the demos are near-optimal.",
        overrides={},
    ),
    "poor-demonstrator": Setting(
        why="TreeChop under a 40-step limit with 20 demos whose demonstrator takes a random"
        " action 80%% of the time: 20 such demos averaged 1.05 of 4 logs, while the expert needs a median"
        " 15 steps for all 4. Human demos are poor, and 'demo better' is then often wrong. The"
        " reward also sees the wood count: with demos that mostly wander, the count is its cue"
        " of progress (validation logs, 3 data seeds: auto-only 1.06 against 0.59 without it,"
        " +200 answers 2.29 against 1.44).",
        overrides={
            "env.max_steps": 40,
            "demos": "datasets/treechop_demos_poor",
            "encoder": "runs/autoencoder-poor",
            "reward.view": [w.model_dump() for w in (*TREECHOP_REWARD_VIEW, WOOD_COUNT_PATCH)],
        },
        demo_episodes=20,
        demo_noise=0.8,
    ),
    "woodpickaxe": Setting(
        why="WoodPickaxe (wood, a table, a wood pickaxe; 100-step limit) with its default demos:"
        " 25 scripted-expert demos (noise 0.1). Auto-only DIP-RL makes the pickaxe in well under"
        " half of the held-out worlds, so there is room for answers to count.",
        overrides={},
        env=WOODPICKAXE_ID,
    ),
}


# ----------------------------------------------------------------------------- configs


def setting_config(setting: Setting, overrides: dict[str, Any]) -> TrainConfig:
    """The base config of every run of ``setting``: its task's defaults, then its overrides,
    then ``overrides`` (the command line's)."""
    base = TrainConfig.model_validate({"env": env_data(setting.env)})
    return with_overrides(base, setting.overrides | overrides)


def rounds_before(cfg: TrainConfig, step: float) -> int:
    """Reward rounds that happen before env step ``step`` (at least 1)."""
    d = cfg.dip
    if step <= d.first_round_at:
        return 1
    return max(1, math.ceil((step - d.first_round_at) / d.reward_every))


def dip_settings(
    base: TrainConfig, budget: int, label_by: float, factor: float, reviews: bool = False
) -> dict[str, Any]:
    """``dip`` overrides so that at least ``factor * budget`` queries (``reviews``: demo-vs-agent
    pairs with clips) exist before the teacher must be done, with a clip pool big enough to draw
    them from."""
    rounds = rounds_before(base, label_by * base.total_steps)
    if reviews:
        r = max(base.dip.review_pairs_per_round, math.ceil(factor * budget / rounds))
        return {"dip.review_pairs_per_round": r, "dip.clip_pool": max(base.dip.clip_pool, r)}
    q = max(base.dip.queries_per_round, math.ceil(factor * budget / rounds))
    return {"dip.queries_per_round": q, "dip.clip_pool": max(base.dip.clip_pool, 2 * q)}


def teacher_rate(budget: int, steps: int, label_by: float) -> float:
    """Labels per 1000 env steps that spend ``budget`` by ``label_by`` of the run."""
    return 1000.0 * budget / max(1.0, label_by * steps)


def method_configs(
    base: TrainConfig,
    budgets: list[int],
    label_by: float,
    factor: float,
    teacher_name: str = "oracle",
    selections: tuple[str, ...] = SELECTIONS,
    reviews: bool = False,
    extra_teachers: tuple[str, ...] = (),
    sac: bool = False,
) -> dict[str, TrainConfig]:
    """``dip-auto``, ``dip-<selection>-b<budget>`` per budget and selection (``teacher_name``),
    ``dip-<selection>-b<largest>-<teacher>`` for each of ``extra_teachers`` (the largest budget
    only), ``sqil``, and with ``sac`` SAC on the task reward."""
    dip = with_overrides(
        base, {"method": "dip"} | dip_settings(base, max(budgets), label_by, factor, reviews)
    )
    runs = [(teacher_name, b, "") for b in budgets]
    runs += [(t, max(budgets), f"-{t}") for t in extra_teachers]
    configs = {"dip-auto": dip}
    for name, budget, suffix in runs:
        for selection in selections:
            teacher = make_teacher(
                name,
                budget=budget,
                selection=selection,
                labels_per_1000_steps=teacher_rate(budget, base.total_steps, label_by),
                reviews=reviews,
            )
            configs[f"dip-{selection}-b{budget}{suffix}"] = dip.model_copy(
                update={"teacher": teacher}
            )
    configs["sqil"] = with_overrides(base, {"method": "sqil"})
    if sac:
        configs["sac"] = with_overrides(base, {"method": "sac"})
    return configs


_TEACHER_RUN = re.compile(r"dip-[a-z]+-b(\d+)(?:-([a-z]+))?")
"""A teacher run's name: ``dip-<selection>-b<budget>[-<teacher>]``."""


def method_budget(method: str) -> int | None:
    """The teacher budget in a method name (``dip-disagreement-b200-noisy`` -> 200), or None."""
    m = _TEACHER_RUN.fullmatch(method)
    return int(m.group(1)) if m else None


def method_teacher(method: str, default: str) -> str | None:
    """The teacher preset in a method name (``default`` when it names none), or None."""
    m = _TEACHER_RUN.fullmatch(method)
    return (m.group(2) or default) if m else None


# ----------------------------------------------------------------------------- per-run figures


def _num(row: dict[str, Any], key: str) -> float | None:
    value = row.get(key)
    ok = isinstance(value, int | float) and not math.isnan(value)
    return float(value) if ok else None


def reward_figures(run_dir: Path) -> dict[str, Any]:
    """Last ``reward/spearman`` and ``reward/auc_has_log``, the Spearman curve, and the last
    round's answers trained on and positive-unlabelled prior."""
    rows = MetricsLog.read(run_dir / "metrics.jsonl")
    curve = [[int(r["step"]), v] for r in rows if (v := _num(r, "reward/spearman")) is not None]
    auc = [v for r in rows if (v := _num(r, "reward/auc_has_log")) is not None]
    last = [r for r in rows if "reward/round" in r][-1:] or [{}]
    return {
        "spearman": curve[-1][1] if curve else None,
        "auc_has_log": auc[-1] if auc else None,
        "spearman_curve": curve,
        "answers_trained_on": _num(last[0], "reward/answers_trained"),
        "pu_prior": _num(last[0], "reward/pu_prior"),
    }


def store_figures(run_dir: Path) -> dict[str, Any]:
    """Label counts by source and pair counts by kind of the run's store (DIP-RL only)."""
    path = run_dir / "store.sqlite"
    if not path.is_file():
        return {"labels_by_source": None, "pairs_by_kind": None}
    store = PreferenceStore.open(path)
    try:
        stats = store.stats()
    finally:
        store.close()
    return {"labels_by_source": dict(stats.labels_by_source), "pairs_by_kind": stats.pairs_by_kind}


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def aggregate(per_seed: list[dict[str, Any]], metric: str = "logs") -> dict[str, Any]:
    """Mean over seeds of one method's figures; the task's ``metric`` names its keys."""
    m = f"mean_{metric}"

    def ev(kind: str, split: str = "heldout") -> float | None:
        return _mean([(s.get(f"eval_{split}_{kind}") or {}).get(m) for s in per_seed])

    sources = sorted({k for s in per_seed for k in (s["labels_by_source"] or {})})
    return {
        "seeds": len(per_seed),
        "training_episodes": _mean([s["training_episodes"] for s in per_seed]),
        m: _mean([s[f"training_{m}"] for s in per_seed]),
        f"eval_sampled_{m}": ev("sampled"),
        f"eval_greedy_{m}": ev("greedy"),
        f"validation_sampled_{m}": ev("sampled", "validation"),
        f"validation_greedy_{m}": ev("greedy", "validation"),
        "spearman": _mean([s["spearman"] for s in per_seed]),
        "auc_has_log": _mean([s["auc_has_log"] for s in per_seed]),
        "answers_trained_on": _mean([s.get("answers_trained_on") for s in per_seed]),
        "pu_prior": _mean([s.get("pu_prior") for s in per_seed]),
        "labels_by_source": {
            k: _mean([(s["labels_by_source"] or {}).get(k, 0) for s in per_seed]) for k in sources
        }
        if per_seed[0]["labels_by_source"] is not None
        else None,
        "queries": _mean([(s["pairs_by_kind"] or {}).get("query", 0) for s in per_seed]),
        "seconds": _mean([s["seconds"] for s in per_seed]),
    }


def compare(
    results: dict[str, dict[str, Any]],
    per_seed: dict[str, list[dict]],
    budgets: list[int],
    selections: tuple[str, ...] = SELECTIONS,
    metric: str = "logs",
) -> dict[str, Any]:
    """Teacher minus auto-only per selection and budget (mean over the seeds both finished of
    paired differences), and the smallest budget tried whose sampled eval mean beats auto-only."""

    auto = {a["seed"]: a for a in per_seed.get("dip-auto", [])}

    def diff(method: str, key: str) -> float | None:
        pairs = [
            (t[key], auto[t["seed"]][key])
            for t in per_seed.get(method, [])
            if t["seed"] in auto and t[key] is not None and auto[t["seed"]][key] is not None
        ]
        return float(np.mean([t - a for t, a in pairs])) if pairs else None

    out: dict[str, Any] = {}
    for selection in selections:
        rows = []
        for budget in budgets:
            m = f"dip-{selection}-b{budget}"
            d_eval, d_train = diff(m, "sampled_mean"), diff(m, f"training_mean_{metric}")
            rows.append({
                "budget": budget,
                "teacher_labels": ((results.get(m) or {}).get("labels_by_source") or {}).get(
                    "teacher", 0
                ),
                "d_eval_sampled": d_eval,
                f"d_train_mean_{metric}": d_train,
                "beats_auto": d_eval is not None and d_eval > 0,
            })  # fmt: skip
        beating = [r for r in rows if r["beats_auto"]]
        out[selection] = {
            "by_budget": rows,
            "min_budget_beating_auto": beating[0]["budget"] if beating else None,
            "margin_at_min_budget": beating[0]["d_eval_sampled"] if beating else None,
        }
    return out


# ----------------------------------------------------------------------------- output


def task_name(args) -> str:
    """The setting's task, as tables and plots name it."""
    return task_label(SETTINGS[args.setting].env)


def _f(value: float | None, fmt: str = ".2f") -> str:
    return "-" if value is None else f"{value:{fmt}}"


def _signed(value: float | None) -> str:
    return "-" if value is None else f"{value:+.2f}"


def print_table(
    results: dict[str, dict[str, Any]], comparison: dict[str, Any], args, metric: str = "logs"
) -> None:
    m = f"mean_{metric}"
    print(
        f"\n{task_name(args)} ({args.setting}), {args.steps} env steps per run, {args.seeds} seed(s), teacher {args.teacher!r},"
        f" eval {args.eval_episodes} episodes each (mean over seeds)"
    )
    head = (f"{'method':<26} {'eval sampled':>12} {'eval greedy':>11} {metric + '/ep train':>13}"
            f" {'spearman':>8} {'auc log':>7} {'queries':>7} {'time s':>6}  labels by source")  # fmt: skip
    print(head)
    print("-" * (len(head) + 10))
    for method, f in results.items():
        labels = f["labels_by_source"]
        labels_s = "-" if labels is None else ", ".join(f"{k} {v:.0f}" for k, v in labels.items())
        queries = "-" if labels is None else _f(f["queries"], ".0f")
        print(
            f"{method:<26} {_f(f[f'eval_sampled_{m}']):>12}"
            f" {_f(f[f'eval_greedy_{m}']):>11} {_f(f[m]):>13}"
            f" {_f(f['spearman']):>8} {_f(f['auc_has_log']):>7} {queries:>7}"
            f" {_f(f['seconds'], '.0f'):>6}  {labels_s}"
        )
    print(
        f"\nteacher minus auto-only DIP-RL (eval: final sampled mean {metric}; train: mean"
        f" {metric}/ep)"
    )
    for selection, c in comparison.items():
        for r in c["by_budget"]:
            verdict = "beats" if r["beats_auto"] else "does not beat"
            print(
                f"  {selection:<12} budget {r['budget']:>5} ({r['teacher_labels']:.0f} teacher"
                f" labels): eval {_signed(r['d_eval_sampled'])}, train"
                f" {_signed(r[f'd_train_mean_{metric}'])} -> {verdict} auto-only"
            )
        best = c["min_budget_beating_auto"]
        if best is None:
            print(f"  {selection}: no budget tried beats auto-only on the sampled eval")
        else:
            print(
                f"  {selection}: smallest budget tried that beats auto-only: {best} labels,"
                f" by {c['margin_at_min_budget']:+.2f} {metric}/episode (sampled eval)"
            )
    short = [m for m, f in results.items() if (b := method_budget(m)) is not None
             and f["labels_by_source"] is not None
             and f["labels_by_source"].get("teacher", 0) < b]  # fmt: skip
    if short:
        print(
            f"  note: {', '.join(short)} gave fewer answers than their budget (a round draws at most"
            " half the clip pool, one clip per finished episode): raise --steps or lower"
            " dip.reward_every"
        )
    if args.seeds * args.eval_episodes < 20:
        print("  (few seeds / eval episodes: differences this small are mostly noise)")


def _nanmean(a: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():  # all-NaN columns before the first episode / round
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(a, axis=0)


def plot(
    curves: dict[str, np.ndarray],
    spearman: dict[str, list[list[list[float]]]],
    grid: np.ndarray,
    path: Path,
    args,
    metric: str = "logs",
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 4.8), dpi=110)
    colors = {}
    for method, per_seed in curves.items():
        style = "--" if method in ("sqil", "sac") else "-"
        (line,) = ax1.plot(grid, _nanmean(per_seed), style, lw=2, label=method)
        colors[method] = line.get_color()
    ax1.set_xlabel("env step")
    ax1.set_ylabel(f"{metric} per training episode (mean of last {args.smooth})")
    ax1.set_xlim(0, grid[-1])
    ax1.set_ylim(bottom=0)
    ax1.set_title("Learning curves")
    ax1.grid(alpha=0.3)
    ax1.legend(loc="upper left", fontsize=8)
    for method, runs in spearman.items():
        steps = sorted({int(s) for run in runs for s, _ in run})
        if not steps:
            continue
        table = np.full((len(runs), len(steps)), np.nan)
        index = {s: i for i, s in enumerate(steps)}
        for j, run in enumerate(runs):
            for s, v in run:
                table[j, index[int(s)]] = v
        ax2.plot(steps, _nanmean(table), "o-", ms=3, lw=1.5, label=method, c=colors.get(method))
    ax2.axhline(0, c="k", lw=0.8)
    ax2.set_xlabel("env step (reward rounds)")
    ax2.set_ylabel("Spearman: learned vs task return (held-out)")
    ax2.set_xlim(0, grid[-1])
    ax2.set_ylim(-1, 1)
    ax2.set_title("Reward rank correlation")
    ax2.grid(alpha=0.3)
    ax2.legend(loc="lower right", fontsize=8)
    seeds = f"{args.seeds} seed{'s' if args.seeds != 1 else ''}"
    fig.suptitle(f"{task_name(args)}: auto-only vs auto + {args.teacher} teacher labels ({seeds})")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def by_answers(
    per_seed: dict[str, list[dict[str, Any]]], teacher: str, selection: str
) -> list[dict[str, Any]]:
    """Held-out sampled score per seed against the teacher's budget (0: auto-only), one row per
    point, for ``selection``: the budget sweep of ``teacher`` and each other teacher's point."""
    rows = []
    for method, seeds in per_seed.items():
        budget = 0 if method == "dip-auto" else method_budget(method)
        if budget is None or (budget and not method.startswith(f"dip-{selection}-")):
            continue
        rows.append({
            "method": method,
            "teacher": None if budget == 0 else method_teacher(method, teacher),
            "budget": budget,
            "per_seed": [r["sampled_mean"] for r in seeds],
            "answers_trained_on": [r.get("answers_trained_on") for r in seeds],
        })  # fmt: skip
    return sorted(rows, key=lambda r: (r["budget"], r["teacher"] or ""))


def plot_answers(
    points: list[dict[str, Any]], levels: dict[str, float | None], path: Path, args, metric: str
) -> Path:
    """Held-out score against the number of answers: the mean over seeds (line for the main
    teacher, markers for the others) with each seed as a dot, and the demonstrator's and the
    expert's scores (and, with ``--sac``, SAC's on the task reward) as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.8), dpi=110)
    main = [r for r in points if r["teacher"] in (None, args.teacher)]
    xs = [r["budget"] for r in main]
    means = [_mean(r["per_seed"]) for r in main]
    ax.plot(xs, means, "o-", lw=2, c="C0", label=f"{args.teacher} teacher (mean of seeds)")
    for r in main:
        ax.scatter([r["budget"]] * len(r["per_seed"]), r["per_seed"], s=12, c="C0", alpha=0.4)
    for i, r in enumerate(x for x in points if x["teacher"] not in (None, args.teacher)):
        c, shift = f"C{i + 1}", (i + 1) * 0.02 * max(xs)
        ax.scatter([r["budget"] + shift], [_mean(r["per_seed"])], marker="D", s=40, c=c,
                   label=f"{r['teacher']} teacher")  # fmt: skip
        ax.scatter([r["budget"] + shift] * len(r["per_seed"]), r["per_seed"], s=12, c=c, alpha=0.4)
    styles = {"demonstrator": ("--", "0.4"), "expert": (":", "k"), "sac": ("-.", "C3")}
    names = {"sac": "SAC on the task reward"}
    for name, value in levels.items():
        if value is not None:
            ls, c = styles[name]
            ax.axhline(value, ls=ls, c=c, lw=1.2, label=f"{names.get(name, name)} {value:.2f}")
    ax.set_xticks(sorted({r["budget"] for r in points}))
    ax.set_xlabel("teacher answers (budget)")
    ax.set_ylabel(f"held-out {metric}, sampled")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(
        f"{task_name(args)} ({args.setting}): held-out score vs answers ({args.seeds} seeds)"
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- main


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-seeds", action="store_true",
                   help="each seed records its own demos and diverse frames and pre-trains its"
                   " own encoder (folders <demos>-d<seed>, ...)")  # fmt: skip
    p.add_argument("--setting", choices=tuple(SETTINGS), default="default",
                   help="; ".join(f"{k}: {v.why}" for k, v in SETTINGS.items()))  # fmt: skip
    p.add_argument("--steps", type=int, default=20_000, help="env steps per run")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument(
        "--teacher", default="oracle", help="simulated teacher preset (oracle, noisy, ...)"
    )
    p.add_argument("--extra-teachers", default="",
                   help="comma list of more teacher presets, each at the largest budget only"
                   " (e.g. noisy,coin: B-Pref's mistake teacher, the oracle that flips ties)")  # fmt: skip
    p.add_argument("--selections", default=",".join(SELECTIONS),
                   help="query selections to run, comma list of uniform, disagreement")  # fmt: skip
    p.add_argument("--budget", default="100",
                   help="teacher label budget, or a comma list to sweep (e.g. 25,100,400)")  # fmt: skip
    p.add_argument("--eval-episodes", type=int, default=20, help="each of sampled and greedy")
    p.add_argument("--out", type=Path, default=Path("runs/bench-human-value"))
    p.add_argument("--label-by", type=float, default=0.75,
                   help="share of the run by which the teacher spends its budget")  # fmt: skip
    p.add_argument("--query-factor", type=float, default=2.0,
                   help="queries created per label of budget (> 1: disagreement has a choice)")  # fmt: skip
    p.add_argument("--smooth", type=int, default=20, help="episodes in the curves' moving mean")
    p.add_argument("--no-sqil", action="store_true", help="skip the SQIL baseline")
    p.add_argument("--sac", action="store_true",
                   help="add SAC on the task reward (no demos): the score this run length allows"
                   " a learner that sees the reward")  # fmt: skip
    p.add_argument("--reviews", action="store_true",
                   help="the teacher reviews demo-vs-agent pairs (the ones the model doubts"
                   " first) besides agent-vs-agent queries")  # fmt: skip
    p.add_argument("--fresh", action="store_true", help="delete existing run folders first")
    p.add_argument("--encoder", default=None, help="encoder folder (default: TrainConfig's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="TrainConfig override for every run, e.g. --set dip.human_weight=4")  # fmt: skip
    add_sweep_arguments(p)
    args = p.parse_args()
    check_sweep_arguments(p, args)
    try:
        args.budgets = sorted({int(b) for b in args.budget.split(",") if b.strip()})
    except ValueError:
        p.error(f"--budget {args.budget!r}: expected an integer or a comma list of integers")
    if not args.budgets or min(args.budgets) < 1:
        p.error("--budget: at least one budget >= 1")
    if not 0 < args.label_by <= 1:
        p.error("--label-by: in (0, 1]")
    if args.query_factor < 1:
        p.error("--query-factor: >= 1")
    args.selections = tuple(x.strip() for x in args.selections.split(",") if x.strip())
    args.extra_teachers = tuple(
        t for x in args.extra_teachers.split(",") if (t := x.strip()) and t != args.teacher
    )
    for t in (args.teacher, *args.extra_teachers):
        if t not in TEACHER_PRESETS:
            p.error(f"--teacher/--extra-teachers {t!r}: choose among {sorted(TEACHER_PRESETS)}")
    if not args.selections or set(args.selections) - set(SELECTIONS):
        p.error(f"--selections: a comma list of {SELECTIONS}")
    return args


def _check_encoder(cfg: TrainConfig) -> None:
    """Refuse an encoder folder that exists but does not load: ``prepare`` would train a new
    encoder over it (someone else's)."""
    path = Path(cfg.encoder)
    if not path.exists():
        return
    try:
        load_encoder(path, expected=cfg.ae)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(
            f"{path}: exists but does not load with this AEConfig ({exc}); pass --encoder with a"
            " compatible folder, or a new one to train it there"
        ) from exc


def _prepare_data(cfg: TrainConfig, setting: Setting, data_seed: int | None) -> None:
    """Record the setting's demos and pre-train the encoder, where missing: the shared ones
    (``data_seed`` None) or seed ``data_seed``'s own (``--data-seeds``)."""
    if data_seed is not None:
        cfg = data_config(cfg, data_seed, True)
    _check_encoder(cfg)
    if setting.demo_episodes is not None:  # the setting's own demonstrator
        if (n := episodes_to_record(cfg.demos, setting.demo_episodes)) is not None:
            record_demos(
                cfg.demos, config=cfg.env, episodes=n, noise=setting.demo_noise,
                seed=data_seeds(data_seed or 0)[0], min_success=0.0,
            )  # poor by design: no demo reaches 4 logs  # fmt: skip
    prepare(cfg, data_seed=data_seed)


def main() -> None:
    args = _parse_args()
    overrides: dict[str, Any] = {"total_steps": args.steps, "eval_episodes": args.eval_episodes}
    if args.encoder:
        overrides["encoder"] = args.encoder
    setting = SETTINGS[args.setting]
    base = setting_config(setting, overrides | parse_set(args.set))
    configs = method_configs(
        base, args.budgets, args.label_by, args.query_factor, args.teacher, args.selections,
        reviews=args.reviews, extra_teachers=args.extra_teachers, sac=args.sac,
    )  # fmt: skip
    if args.no_sqil:
        configs.pop("sqil")
    data_seeds = list(range(args.seeds)) if args.data_seeds else [None]
    for data_seed in data_seeds:
        _prepare_data(configs["dip-auto"], setting, data_seed)
    if args.ray:
        base.env.prepare()  # the worlds, once, rather than in every run at the same time
    args.out.mkdir(parents=True, exist_ok=True)
    calls = {
        f"{method}-s{seed}": partial(
            run_one,
            data_config(cfg, seed, args.data_seeds),
            args.out / f"{method}-s{seed}",
            fresh=args.fresh,
            progress=not args.ray,
        )  # fmt: skip
        for method, cfg in configs.items()
        for seed in range(args.seeds)
    }
    done, errors = run_calls(calls, args)
    grid = np.linspace(0, args.steps, 200)
    results: dict[str, dict[str, Any]] = {}
    per_seed: dict[str, list[dict[str, Any]]] = {}
    curves: dict[str, np.ndarray] = {}
    spearman: dict[str, list] = {}
    metric = base.env.task().metric
    for method, cfg in configs.items():
        seeds = [s for s in range(args.seeds) if f"{method}-s{s}" in done]
        if not seeds:
            continue
        rows = []
        for seed in seeds:
            run_dir = args.out / f"{method}-s{seed}"
            summary = done[f"{method}-s{seed}"]
            rows.append(
                summary
                | reward_figures(run_dir)
                | store_figures(run_dir)
                | {
                    "seed": seed,
                    "sampled_mean": (summary["eval_heldout_sampled"] or {}).get(f"mean_{metric}"),
                }
            )
        per_seed[method] = rows
        results[method] = aggregate(rows, metric)
        runs = [args.out / f"{method}-s{s}" for s in seeds]
        curves[method] = np.stack([learning_curve(r, grid, args.smooth, metric) for r in runs])
        if cfg.method == "dip":
            spearman[method] = [r["spearman_curve"] for r in rows]
    comparison = compare(results, per_seed, args.budgets, args.selections, metric)
    # the demonstrator's own score, and the expert's, on the same held-out worlds
    levels = {
        "demonstrator": expert_summary(base, noise=setting.demo_noise),
        "expert": expert_summary(base, noise=0.0),
    }
    levels = {k: (v["eval_heldout_sampled"] or {}).get(f"mean_{metric}") for k, v in levels.items()}
    if "sac" in results:
        levels["sac"] = results["sac"][f"eval_sampled_mean_{metric}"]
    print_table(results, comparison, args, metric)
    print(
        f"  held-out, the demonstrator (noise {setting.demo_noise}): {_f(levels['demonstrator'])}"
        f" {metric}; the expert (noise 0): {_f(levels['expert'])}"
        + (f"; SAC on the task reward: {_f(levels['sac'])}" if "sac" in levels else "")
    )
    print_failures(errors)
    png = plot(curves, spearman, grid, args.out / "human_value.png", args, metric)
    answers = {sel: by_answers(per_seed, args.teacher, sel) for sel in args.selections}
    answers_png = None
    if answers.get(args.selections[-1]):
        answers_png = plot_answers(
            answers[args.selections[-1]], levels, args.out / "human_value_answers.png", args, metric
        )
    dip = configs["dip-auto"].dip
    payload = {
        "benchmark": "human_value",
        "setting": args.setting,
        "heldout_demonstrator": levels["demonstrator"],
        "heldout_expert": levels["expert"],
        "heldout_sac": levels.get("sac"),
        "steps": args.steps,
        "seeds": args.seeds,
        "budgets": args.budgets,
        "teacher": args.teacher,
        "eval_episodes": args.eval_episodes,
        "queries_per_round": dip.queries_per_round,
        "encoder": base.encoder,
        "data_seeds": args.data_seeds,
        "results": results,
        "heldout_sampled_per_seed": {
            m: [r["sampled_mean"] for r in rows] for m, rows in per_seed.items()
        },
        "answers_trained_on_per_seed": {
            m: [r.get("answers_trained_on") for r in rows] for m, rows in per_seed.items()
        },
        "comparison": comparison,
        "heldout_by_answers": answers,
        "png": str(png),
        "answers_png": None if answers_png is None else str(answers_png),
        "ray": args.ray,
        "runs_seconds": args.runs_seconds,
        "failed": errors,
    }
    full = payload | {
        "per_seed": {
            m: [{k: v for k, v in r.items() if k != "spearman_curve"} for r in rows]
            for m, rows in per_seed.items()
        },
        "spearman_curves": spearman,
        "configs": {m: c.model_dump(mode="json") for m, c in configs.items()},
    }
    out_json = args.out / "human_value.json"
    out_json.write_text(json.dumps(full, indent=2))
    print(f"\nwrote {png}{f', {answers_png}' if answers_png else ''} and {out_json}")
    print_json_last(payload)
    if errors:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
