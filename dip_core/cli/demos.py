"""``dip-rl demos ...``: record, import and show demonstration datasets."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from dip_core.cli import minari as minari_cli
from dip_core.data.demos import DemoDataset, demo_score, load_dataset
from dip_core.data.recording import (
    DEMO_EPISODES,
    DIVERSE_WORLDS,
    MIN_DEMO_SUCCESS,
    record_demos,
    record_diverse,
    success_line,
)
from dip_core.envs import add_env_arguments, env_config, parse_env_kwargs
from dip_core.envs.treechop.crafter_import import import_crafter
from dip_core.envs.treechop.env import TreeChopConfig
from dip_core.registration import CRAFTER_IDS, TREECHOP_ID
from dip_core.run import paths

DEFAULT_DEMOS = Path(paths.TREECHOP_DEMOS)
DEFAULT_DIVERSE = Path(paths.TREECHOP_DIVERSE)


def register(subparsers: argparse._SubParsersAction) -> None:
    demos = subparsers.add_parser("demos", help="record, import and show demonstrations")
    sub = demos.add_subparsers(dest="demos_command", required=True, metavar="ACTION")

    rec = sub.add_parser("record", help="record scripted-expert demos (TreeChop or --env ID)")
    add_env_arguments(rec)
    rec.add_argument(
        "--out", type=Path, default=None,
        help=f"dataset folder (default {DEFAULT_DEMOS}; other envs: datasets/<env>/demos)",
    )  # fmt: skip
    rec.add_argument(
        "--episodes", type=int, default=DEMO_EPISODES, help="number of demos (paper: 25)"
    )
    rec.add_argument("--noise", type=float, default=0.1, help="random-action rate of the expert")
    rec.add_argument(
        "--worlds",
        choices=("procedural", "fixed"),
        default="procedural",
        help="Crafter tasks: procedural: each demo in its own training world (default); fixed:"
        " the paper's one world (--world-seed)",
    )
    rec.add_argument("--world-seed", type=int, default=TreeChopConfig().world_seed)
    rec.add_argument(
        "--max-steps", type=int, default=None,
        help=f"Crafter tasks: time limit (default the task's: TreeChop {TreeChopConfig().max_steps})",
    )  # fmt: skip
    rec.add_argument("--size", type=int, choices=(64, 128), default=64, help="Crafter tasks")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    rec.add_argument(
        "--keep-failing",
        action="store_true",
        help=f"keep the demos even if fewer than {MIN_DEMO_SUCCESS:.0%} reach the goal (a"
        " warning says so; without it such a recording is refused)",
    )
    rec.set_defaults(func=_record)

    div = sub.add_parser(
        "record-diverse", help="record non-task frames on many worlds (for the AE)"
    )
    add_env_arguments(div)
    div.add_argument(
        "--out", type=Path, default=None,
        help=f"dataset folder (default {DEFAULT_DIVERSE}; other envs: datasets/<env>/diverse)",
    )  # fmt: skip
    div.add_argument(
        "--worlds", type=int, default=DIVERSE_WORLDS, help="episodes, each on a new world"
    )
    div.add_argument(
        "--max-steps", type=int, default=None,
        help="Crafter tasks: episode length (default the task's diverse play: TreeChop 200)",
    )  # fmt: skip
    div.add_argument("--size", type=int, choices=(64, 128), default=64)
    div.add_argument("--seed", type=int, default=1000)
    div.add_argument("--overwrite", action="store_true")
    div.set_defaults(func=_record_diverse)

    show = sub.add_parser("show", help="summarise a dataset and write a contact sheet PNG")
    show.add_argument("dataset", type=Path, nargs="?", default=DEFAULT_DEMOS)
    show.add_argument("--png", type=Path, default=None, help="default: DATASET/contact_sheet.png")
    show.add_argument("--rows", type=int, default=6, help="episodes shown")
    show.set_defaults(func=_show)

    imp = sub.add_parser("import-crafter", help="convert crafter.Recorder .npz files to a dataset")
    imp.add_argument("src", type=Path, help="folder of .npz files written by crafter.Recorder")
    imp.add_argument("--out", type=Path, default=Path(paths.CRAFTER_IMPORT))
    imp.add_argument(
        "--unmapped",
        choices=("refuse", "noop", "drop-episode"),
        default="refuse",
        help="steps whose action is not in the six-action set: refuse the import (default),"
        " replace by noop, or skip the episode",
    )
    imp.add_argument("--logs-target", type=int, default=4)
    imp.add_argument("--overwrite", action="store_true")
    imp.set_defaults(func=_import)

    minari_cli.register(sub)


def _env(args: argparse.Namespace, crafter: dict):
    """The env config of ``--env`` / ``--env-kwargs`` (a Crafter task: its flags that were
    given, then the kwargs)."""
    kwargs = parse_env_kwargs(args.env_kwargs)
    env_id = args.env or TREECHOP_ID
    if env_id in CRAFTER_IDS:
        given = {k: v for k, v in crafter.items() if v is not None}
        return env_config(env_id, {**given, **kwargs})
    return env_config(env_id, kwargs)


def _folder(given: Path | None, env, key: str) -> Path:
    """``given``, else the folder a run of ``env`` reads (``demos`` or ``diverse``)."""
    from dip_core.run.config import TrainConfig

    return given or Path(getattr(TrainConfig.model_validate({"env": env.model_dump()}), key))


def _record(args: argparse.Namespace) -> int:
    cfg = _env(
        args,
        {"worlds": args.worlds, "world_seed": args.world_seed, "max_steps": args.max_steps,
         "size": args.size},
    )  # fmt: skip
    args.out = _folder(args.out, cfg, "demos")
    record_demos(
        args.out,
        episodes=args.episodes,
        config=cfg,
        noise=args.noise,
        seed=args.seed,
        overwrite=args.overwrite,
        min_success=0.0 if args.keep_failing else MIN_DEMO_SUCCESS,
    )
    ds = load_dataset(args.out)
    print(summary_table(ds))
    task = cfg.task()
    score = demo_score(ds.manifest, task)
    print(success_line(score, task))
    if score["success"] < MIN_DEMO_SUCCESS:
        print(
            f"warning: {args.out}: fewer than {MIN_DEMO_SUCCESS:.0%} of the demos reach the goal;"
            " kept as --keep-failing asks, but a learner trained on them learns to fail",
            file=sys.stderr,
        )
    return 0


def _record_diverse(args: argparse.Namespace) -> int:
    cfg = _env(args, {"size": args.size})
    args.out = _folder(args.out, cfg, "diverse")
    record_diverse(
        args.out,
        worlds=args.worlds,
        config=cfg,
        max_steps=args.max_steps,
        seed=args.seed,
        overwrite=args.overwrite,
    )
    ds = load_dataset(args.out)
    print(f"{args.out}: {len(ds)} episodes, {ds.manifest.total_steps + len(ds)} frames")
    return 0


def _show(args: argparse.Namespace) -> int:
    ds = load_dataset(args.dataset)
    print(summary_table(ds))
    png = args.png or args.dataset / "contact_sheet.png"
    contact_sheet(ds, png, rows=args.rows)
    print(f"contact sheet: {png}")
    return 0


def _import(args: argparse.Namespace) -> int:
    report = import_crafter(
        args.src,
        args.out,
        logs_target=args.logs_target,
        on_unmapped=args.unmapped,
        overwrite=args.overwrite,
    )
    print(f"imported {report.imported} episodes into {args.out}")
    if report.already_imported:
        print(
            f"skipped {len(report.already_imported)} files the dataset already holds: "
            f"{list(report.already_imported)}"
        )
    if report.dropped:
        print(f"dropped {len(report.dropped)} files with unmapped actions: {list(report.dropped)}")
    if report.unmapped_steps:
        print(f"unmapped actions seen: {report.unmapped_steps}")
    if report.replaced_with_noop:
        print(f"steps replaced with noop: {report.replaced_with_noop}")
    print(summary_table(load_dataset(args.out)))
    return 0


def summary_table(ds: DemoDataset) -> str:
    """A text table of a dataset's episodes."""
    m = ds.manifest
    lines = [
        f"{ds.root}  kind={m.kind}  env={m.env_id}  frames={m.obs_shape}  episodes={len(m.episodes)}",
        f"{'episode':>7} {'world':>8} {'steps':>6} {'return':>7} {'success':>8}  source",
    ]
    for e in m.episodes:
        world = "-" if e.world_seed is None else str(e.world_seed)
        ret = e.logs if e.task_return is None else e.task_return
        lines.append(
            f"{e.index:>7} {world:>8} {e.length:>6} {ret:>7.3g} {e.success!s:>8}  {e.source}"
        )
    if m.episodes:
        lengths = np.array([e.length for e in m.episodes])
        wins = sum(e.success for e in m.episodes)
        lines.append(
            f"steps mean {lengths.mean():.1f} (min {lengths.min()}, max {lengths.max()}),"
            f" success {wins}/{len(m.episodes)}"
        )
    return "\n".join(lines)


def contact_sheet(ds: DemoDataset, path: Path, *, rows: int = 6, cols: int = 8) -> None:
    """A PNG grid: one row per episode, ``cols`` frames evenly spaced from reset to end."""
    tiles = []
    for i in range(min(rows, len(ds))):
        frames = ds.episode(i).frames
        idx = np.linspace(0, len(frames) - 1, cols).round().astype(int)
        tiles.append(np.concatenate([np.pad(frames[j], ((2, 2), (2, 2), (0, 0))) for j in idx], 1))
    if not tiles:
        raise ValueError(f"{ds.root}: the dataset has no episodes to show")
    image = Image.fromarray(np.concatenate(tiles, 0))
    scale = max(1, 512 // image.width)
    image.resize((image.width * scale, image.height * scale), Image.NEAREST).save(path)
