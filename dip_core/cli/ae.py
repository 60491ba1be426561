"""``dip-rl pretrain-ae``: pre-train the frame autoencoder on demos + diverse frames, and check it.

Besides the reconstruction errors of ``train_autoencoder``, the report measures what the task
needs: the error on tree pixels and a linear probe of "a tree is next to the player" on the
embeddings. Trees are found exactly from the frame: Crafter draws the local view as a 9x7 grid of
7-px tiles (64 // 9 = 7, no border at 64 px), and a tree tile equals the tree texture (daylight off).
The player stands on tile (4, 3). Whole episodes are held out for every number in the report, and
the probe is also scored on frames of the held-out evaluation worlds, which no dataset records.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from crafter import constants, engine

from dip_core.data.demos import load_dataset
from dip_core.data.recording import (
    DEMO_EPISODES,
    DIVERSE_WORLDS,
    episodes_to_record,
    record_demos,
    record_diverse,
    rollout,
)
from dip_core.encoding.autoencoder import (
    CONFIG_FILE,
    ENCODER_FILE,
    AEConfig,
    Autoencoder,
    FrozenEncoder,
    load_encoder,
    reconstruction_error,
    save_autoencoder,
    save_reconstructions,
    train_autoencoder,
)
from dip_core.envs import EnvConfig, add_env_arguments, env_config, parse_env_kwargs
from dip_core.envs.treechop.env import CrafterConfig, TreeChopConfig
from dip_core.run import paths
from dip_core.run.devices import resolve as resolve_device

logger = logging.getLogger(__name__)
DEFAULT_DEMOS = Path(paths.TREECHOP_DEMOS)
DEFAULT_DIVERSE = Path(paths.TREECHOP_DIVERSE)
DEFAULT_OUT = Path(paths.TREECHOP_ENCODER)
REPORT_FILE, RECONSTRUCTIONS_FILE = "report.json", "reconstructions.png"
TILE, VIEW_TILES, PLAYER_TILE = 7, (9, 7), (4, 3)
"""Tile size in px at 64x64, local view (columns, rows) and the player's tile (column, row)."""


def tree_tiles(frames: np.ndarray, tolerance: float = 12.0) -> np.ndarray:
    """Bool (N, 7, 9) [row, column]: the local-view tile shows a tree (64x64 frames only).

    A tile is a tree when its mean absolute difference to the tree texture is below
    ``tolerance`` (measured: 0 for trees, >= 38 for every other tile).
    """
    if frames.shape[1:] != (64, 64, 3):
        raise ValueError(f"tree_tiles needs 64x64 RGB frames, got {frames.shape[1:]}")
    tex = engine.Textures(constants.root / "assets").get("tree", (TILE, TILE))
    tex = tex.transpose(1, 0, 2)[..., :3].astype(np.int16)  # Crafter stores textures as (x, y)
    cols, rows = VIEW_TILES
    view = frames[:, : rows * TILE, : cols * TILE].astype(np.int16)
    tiles = view.reshape(len(frames), rows, TILE, cols, TILE, 3).transpose(0, 1, 3, 2, 4, 5)
    return np.abs(tiles - tex).mean((3, 4, 5)) < tolerance


def tree_pixels(frames: np.ndarray) -> np.ndarray:
    """Bool (N, 64, 64): pixels of tree tiles."""
    tiles = tree_tiles(frames)
    mask = np.zeros(frames.shape[:3], bool)
    rows, cols = tiles.shape[1] * TILE, tiles.shape[2] * TILE
    mask[:, :rows, :cols] = tiles.repeat(TILE, 1).repeat(TILE, 2)
    return mask


def tree_adjacent(frames: np.ndarray) -> np.ndarray:
    """Bool (N,): a tree is on one of the four tiles next to the player (so it can be faced)."""
    t = tree_tiles(frames)
    c, r = PLAYER_TILE
    return t[:, r, c - 1] | t[:, r, c + 1] | t[:, r - 1, c] | t[:, r + 1, c]


def linear_probe(
    train_z: np.ndarray, train_y: np.ndarray, test_z: np.ndarray, test_y: np.ndarray
) -> dict[str, float]:
    """Class-balanced logistic regression (L-BFGS, small L2) on embeddings; test accuracies."""
    x, y = torch.from_numpy(train_z).float(), torch.from_numpy(train_y).float()
    pos = float(y.mean().clamp(1e-3, 1 - 1e-3))
    w = torch.zeros(x.shape[1], requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200)
    pos_weight = torch.tensor((1 - pos) / pos)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = x @ w + b
        loss = torch.nn.functional.binary_cross_entropy_with_logits(
            logits, y, pos_weight=pos_weight
        )
        loss = loss + 1e-3 * w.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        pred = (torch.from_numpy(test_z).float() @ w + b > 0).numpy()
    truth = test_y.astype(bool)
    tpr = float(pred[truth].mean()) if truth.any() else float("nan")
    tnr = float((~pred[~truth]).mean()) if (~truth).any() else float("nan")
    return {
        "accuracy": float((pred == truth).mean()),
        "balanced_accuracy": 0.5 * (tpr + tnr),
        "positive_rate": float(truth.mean()),
    }


def _episode_split(path: Path, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(training frames, held-out frames): the last ``fraction`` of the episodes (>= 1 if 2+)."""
    episodes = [ep.frames for ep in load_dataset(path)]
    if not episodes:
        raise ValueError(f"{path}: the dataset has no episodes")
    n_hold = max(1, round(len(episodes) * fraction)) if len(episodes) > 1 else 0
    cut = len(episodes) - n_hold
    hold = np.concatenate(episodes[cut:]) if n_hold else episodes[0][:0]
    return np.concatenate(episodes[:cut]), hold


def data_seeds(data_seed: int) -> tuple[int, int]:
    """Recording seeds of the demos and the diverse frames for ``data_seed`` (0: the recording
    defaults, 0 and 1000): each data seed plays other worlds in another order."""
    return data_seed * 10_007, 1000 + data_seed * 10_007


def ensure_frames(
    demos_dir: Path,
    diverse_dir: Path,
    *,
    env_cfg: EnvConfig | None = None,
    demo_episodes: int = DEMO_EPISODES,
    worlds: int = DIVERSE_WORLDS,
    data_seed: int = 0,
) -> None:
    """Record the demos / diverse frames (recording defaults) where a folder has no dataset, and
    finish a recording that was interrupted. Demos need the task's scripted expert; without one
    the autoencoder trains on diverse frames alone (bring demos for the methods that use them).
    ``data_seed`` draws other worlds and episodes (:func:`data_seeds`; 0: the defaults)."""
    demo_seed, diverse_seed = data_seeds(data_seed)
    env_cfg = env_cfg or TreeChopConfig()
    has_expert = env_cfg.task().expert is not None
    episodes = episodes_to_record(demos_dir, demo_episodes)
    if episodes is not None and has_expert:
        logger.info("demos at %s: recording up to %d", demos_dir, episodes)
        record_demos(demos_dir, episodes=episodes, config=env_cfg, seed=demo_seed)
    worlds_left = episodes_to_record(diverse_dir, worlds)
    if worlds_left is not None:
        logger.info("diverse frames at %s: recording up to %d worlds", diverse_dir, worlds_left)
        record_diverse(diverse_dir, worlds=worlds_left, config=env_cfg, seed=diverse_seed)


def tree_pixel_error(model: Autoencoder, frames: np.ndarray) -> float | None:
    """Reconstruction MSE on tree-tile pixels (None when ``frames`` show no tree)."""
    mask = tree_pixels(frames) if len(frames) else np.zeros(frames.shape[:3], bool)
    return reconstruction_error(model, frames, mask) if mask.any() else None


def tree_probe(model: Autoencoder, cfg: AEConfig, train: np.ndarray, hold: np.ndarray):
    """The tree-adjacent linear probe, fit on ``train`` frames, scored on ``hold`` (or None)."""
    enc = FrozenEncoder(model.encoder, cfg)
    y_train, y_hold = tree_adjacent(train), tree_adjacent(hold)
    if not (y_train.any() and (~y_train).any() and len(hold)):
        return None
    return linear_probe(enc.encode(train), y_train, enc.encode(hold), y_hold)


def heldout_world_frames(env_cfg: EnvConfig, worlds: int = 12, steps: int = 80) -> np.ndarray:
    """Frames of the first ``worlds`` held-out worlds (a noisy expert, where the task has one,
    and a random walk in each; at most ``steps`` frames of each), for scoring the encoder on
    worlds it was not trained on. Nothing is written to disk."""
    cfg = env_cfg.diverse()
    env = cfg.make(split="heldout", expert=True)
    has_expert = cfg.task().expert is not None
    frames = []
    for i, world in enumerate(cfg.heldout_seeds[:worlds]):
        rng = np.random.default_rng([i, 31])
        experts = [cfg.make_expert(env, noise=0.3, rng=rng)] if has_expert else []
        for policy in (*experts, None):
            episode = rollout(env, policy, seed=i, rng=rng, world_seed=world, max_steps=steps - 1)
            frames.append(episode.frames)
    env.close()
    return np.concatenate(frames)


def pretrain(
    out_dir: Path,
    demos_dir: Path,
    diverse_dir: Path,
    cfg: AEConfig,
    *,
    seed: int,
    holdout_episodes: float = 0.15,
    env_cfg: EnvConfig | None = None,
    progress: bool = True,
    device: str = "cpu",
) -> dict:
    """Train on all but the last ``holdout_episodes`` of each dataset; write model, report, PNG.

    The reconstruction error is also scored on frames of ``env_cfg``'s held-out worlds; on
    TreeChop (any Crafter task) the tree probe is scored on the held-out episodes and on those
    frames too.
    """
    env_cfg = env_cfg or TreeChopConfig(size=cfg.image_size)
    treechop = isinstance(env_cfg, CrafterConfig) and cfg.image_size == 64  # Crafter's trees
    div, div_hold = _episode_split(diverse_dir, holdout_episodes)
    if (demos_dir / "manifest.json").is_file():
        task, task_hold = _episode_split(demos_dir, holdout_episodes)
    else:  # no demos (an env without a scripted expert): diverse frames stand in for them
        logger.info("no demos at %s: the autoencoder trains on diverse frames only", demos_dir)
        task, task_hold = div, div_hold
    model, rep = train_autoencoder(
        task, div, cfg, seed=seed, holdout=(task_hold, div_hold), progress=progress,
        device=resolve_device(device),
    )  # fmt: skip
    t0 = time.perf_counter()
    probe_train = np.concatenate([task, div[:: max(1, len(div) // 4000)]])
    world_frames = heldout_world_frames(env_cfg)
    report = {
        "train_seconds": rep.seconds,
        "steps": rep.steps,
        "final_loss": rep.final_loss,
        "holdout_mse_task": rep.holdout_mse_task,
        "holdout_mse_diverse": rep.holdout_mse_diverse,
        "holdout_rare_colour_mse_task": rep.holdout_rare_mse_task,
        "holdout_mse_heldout_worlds": reconstruction_error(model, world_frames),
        "holdout_tree_pixel_mse_task": tree_pixel_error(model, task_hold) if treechop else None,
        "holdout_tree_pixel_mse_diverse": tree_pixel_error(model, div_hold) if treechop else None,
        "tree_adjacent_probe": tree_probe(
            model, cfg, probe_train, np.concatenate([task_hold, div_hold])
        )
        if treechop
        else None,
        "tree_adjacent_probe_heldout_worlds": None,
        "frames": {"task": len(task), "diverse": len(div)},
        "holdout_frames": {"task": len(task_hold), "diverse": len(div_hold)},
        "seed": seed,
    }
    if treechop:  # the tree detector reads Crafter's 64-px tiles
        report["tree_adjacent_probe_heldout_worlds"] = tree_probe(
            model, cfg, probe_train, world_frames
        )
        report["holdout_tree_pixel_mse_heldout_worlds"] = tree_pixel_error(model, world_frames)
    report["eval_seconds"] = time.perf_counter() - t0
    save_autoencoder(model, cfg, out_dir)
    (out_dir / REPORT_FILE).write_text(json.dumps(report, indent=2))
    shown = np.concatenate([task_hold[:: max(1, len(task_hold) // 8)][:8], div_hold[::97][:8]])
    save_reconstructions(model, shown, out_dir / RECONSTRUCTIONS_FILE)
    return report


def ensure_encoder(
    out_dir: str | Path,
    demos_dir: str | Path,
    diverse_dir: str | Path,
    cfg: AEConfig,
    seed: int,
    env_cfg: EnvConfig | None = None,
    device: str = "cpu",
    data_seed: int = 0,
) -> Path:
    """The folder of a trained encoder for ``cfg``: ``out_dir`` as is when it holds one, else
    train one there (recording the datasets first if they are missing).

    An existing folder is reused when its ``config.json`` is valid and its encoder weights load
    with the architecture of ``cfg`` (training settings may differ: they are logged). A folder
    holding an encoder that does not load, or has another architecture, is refused with a
    ``ValueError``: it is never trained over.
    """
    out, demos, diverse = Path(out_dir), Path(demos_dir), Path(diverse_dir)
    if not (out / CONFIG_FILE).exists() and not (out / ENCODER_FILE).exists():
        logger.info("no encoder in %s: training one", out)
    else:
        # Something is there: use it or refuse; never train over (and lose) a saved model.
        try:
            have = load_encoder(out, expected=cfg).cfg
        except (FileNotFoundError, ValueError) as exc:
            raise ValueError(
                f"{out}: holds an encoder this run cannot use ({exc}); point the run at"
                " another folder (--set encoder=DIR) or move this one away"
            ) from exc
        diff = {k: v for k, v in have.model_dump().items() if getattr(cfg, k) != v}
        logger.info("reusing the encoder in %s%s", out, f" (differs: {diff})" if diff else "")
        return out
    ensure_frames(demos, diverse, env_cfg=env_cfg, data_seed=data_seed)
    pretrain(out, demos, diverse, cfg, seed=seed, env_cfg=env_cfg, device=device)
    return out


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "pretrain-ae", help="pre-train the frame autoencoder (records missing datasets)"
    )
    add_env_arguments(p)
    p.add_argument("--demos", type=Path, default=None, help=f"task demos (default {DEFAULT_DEMOS})")
    p.add_argument(
        "--diverse", type=Path, default=None, help=f"diverse frames (default {DEFAULT_DIVERSE})"
    )
    p.add_argument("--out", type=Path, default=None, help=f"model + report (default {DEFAULT_OUT})")
    p.add_argument("--steps", type=int, default=AEConfig().steps, help="gradient steps")
    p.add_argument(
        "--task-fraction",
        type=float,
        default=AEConfig().task_fraction,
        help="share of each batch from the task demos",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="auto")
    p.add_argument(
        "--demo-episodes", type=int, default=DEMO_EPISODES, help="demos recorded if missing"
    )
    p.add_argument(
        "--diverse-worlds", type=int, default=DIVERSE_WORLDS, help="worlds recorded if missing"
    )
    p.set_defaults(func=_pretrain_cmd)


def _pretrain_cmd(args: argparse.Namespace) -> int:
    from dip_core.run.config import TrainConfig

    env = env_config(args.env, parse_env_kwargs(args.env_kwargs)) if args.env else None
    # The env's defaults (folders, patch size) come from the run config it would train with.
    run = TrainConfig.model_validate({"env": env.model_dump()} if env else {})
    cfg = run.ae.model_copy(update={"steps": args.steps, "task_fraction": args.task_fraction})
    demos, diverse = Path(args.demos or run.demos), Path(args.diverse or run.diverse)
    out = Path(args.out or run.encoder)
    ensure_frames(
        demos, diverse, env_cfg=run.env, demo_episodes=args.demo_episodes,
        worlds=args.diverse_worlds,
    )  # fmt: skip
    report = pretrain(out, demos, diverse, cfg, seed=args.seed, env_cfg=run.env, device=args.device)
    print(summary(report, out))
    return 0


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4f}"


def summary(report: dict, out: Path) -> str:
    """A few lines: errors, probe, time and where the files are."""

    def probe_line(probe: dict | None) -> str:
        if probe is None:
            return "n/a"
        return (
            f"acc {probe['accuracy']:.3f}, balanced {probe['balanced_accuracy']:.3f}"
            f" (positives {probe['positive_rate']:.2f})"
        )

    return "\n".join(
        [
            f"autoencoder: {report['steps']} steps in {report['train_seconds']:.1f} s -> {out}",
            f"held-out MSE task {_fmt(report['holdout_mse_task'])}, diverse"
            f" {_fmt(report['holdout_mse_diverse'])}; tree pixels task"
            f" {_fmt(report['holdout_tree_pixel_mse_task'])}, diverse"
            f" {_fmt(report['holdout_tree_pixel_mse_diverse'])}",
            f"tree-adjacent probe: held-out episodes {probe_line(report['tree_adjacent_probe'])};"
            " held-out worlds"
            f" {probe_line(report.get('tree_adjacent_probe_heldout_worlds'))}",
            f"files: {out / REPORT_FILE}, {out / RECONSTRUCTIONS_FILE}",
        ]
    )
