"""Autoencoder: rare-pixel weighting, a short training run, save/load of the frozen encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from dip_core.cli.ae import tree_pixels
from dip_core.encoding.autoencoder import (
    AEConfig,
    Autoencoder,
    load_autoencoder,
    load_encoder,
    pixel_weights,
    reconstruction_error,
    save_autoencoder,
    save_reconstructions,
    train_autoencoder,
)
from dip_core.envs.treechop.env import TreeChopEnv
from dip_core.envs.treechop.expert import TreeChopExpert

torch.set_num_threads(1)
TINY = AEConfig(
    arch="conv",
    num_filters=8,
    num_layers=3,
    downsample_layers=1,
    batch_size=16,
    steps=150,
    task_fraction=0.5,
)


def scenes(n: int, rng: np.random.Generator, trees: bool = True):
    """64x64 frames: textured background, two 14-px squares, three 6-px "tree" blobs.

    Returns ``(frames uint8 (n, 64, 64, 3), tree_mask bool (n, 64, 64))``.
    """
    bases = np.array([[70, 150, 60], [200, 190, 120], [60, 90, 200]])
    base = bases[rng.choice(3, size=n, p=[0.6, 0.2, 0.2])]
    tex = rng.normal(0, 12, (n, 16, 16, 1)).repeat(4, 1).repeat(4, 2)
    img = base[:, None, None, :] + tex + rng.normal(0, 4, (n, 64, 64, 3))
    mask = np.zeros((n, 64, 64), bool)
    for i in range(n):
        for _ in range(2):
            x, y = rng.integers(0, 50, 2)
            img[i, y : y + 14, x : x + 14] = [[150, 150, 150], [120, 80, 40]][rng.integers(2)]
        for _ in range(3 if trees else 0):
            x, y = rng.integers(2, 56, 2)
            img[i, y : y + 6, x : x + 6] = [20, 70, 20]
            img[i, y + 2 : y + 4, x + 2 : x + 4] = [140, 40, 160]
            mask[i, y : y + 6, x : x + 6] = True
    return np.clip(img, 0, 255).astype(np.uint8), mask


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    task, _ = scenes(120, rng)
    diverse, _ = scenes(120, rng, trees=False)
    hold, hold_mask = scenes(24, np.random.default_rng(9))
    return task, diverse, hold, hold_mask


@pytest.fixture(scope="module")
def trained(data):
    task, diverse, _, _ = data
    return train_autoencoder(task, diverse, TINY, seed=0, progress=False)


def test_rarity_weights_emphasise_trees(data) -> None:
    _, _, hold, mask = data
    w = pixel_weights(torch.from_numpy(hold), AEConfig())[:, 0].numpy()
    assert w.mean() == pytest.approx(1.0, rel=0.05)
    # measured 1.6x on this set: the colour-rarity weighting is mild on textured backgrounds
    assert w[mask].mean() > 1.3 * w[~mask].mean()
    flat = pixel_weights(torch.from_numpy(hold), AEConfig(loss_weighting="mse"))
    assert torch.equal(flat, torch.ones_like(flat))


def crafter_frames(n: int) -> np.ndarray:
    """Real TreeChop frames along a noisy expert's path (the paper's world, where trees are rare)."""
    env = TreeChopEnv(semantic_info=True, worlds="fixed")
    expert = TreeChopExpert.for_env(env, noise=0.3, rng=np.random.default_rng(0))
    obs, info = env.reset(seed=0)
    frames = [obs]
    while len(frames) < n:
        obs, _, done, truncated, info = env.step(expert.act(info))
        frames.append(obs)
        if done or truncated:
            obs, info = env.reset(seed=len(frames))
    return np.stack(frames)


def test_rarity_weights_favour_crafter_trees() -> None:
    frames = crafter_frames(64)
    trees = tree_pixels(frames)
    assert trees.mean() > 0.005  # the frames do show trees
    for power, factor in ((0.5, 3.0), (1.0, 6.0)):  # measured: 3.7x and ~9x
        cfg = AEConfig(loss_weighting="rarity", rarity_power=power)
        w = pixel_weights(torch.from_numpy(frames), cfg)[:, 0].numpy()
        assert w[trees].mean() > factor * w[~trees].mean()


@pytest.mark.parametrize("size", [64, 128])
@pytest.mark.parametrize("down", [1, 2, 3])
def test_strided_architectures_reconstruct_full_frames(size: int, down: int) -> None:
    cfg = AEConfig(arch="conv", image_size=size, num_filters=4, downsample_layers=down)
    z, rec = Autoencoder(cfg)(torch.zeros(2, size, size, 3, dtype=torch.uint8))
    assert z.shape == (2, 50) and rec.shape == (2, 3, size, size)
    assert cfg.conv_sizes[0] == size and len(cfg.conv_sizes) == cfg.num_layers + 1
    with pytest.raises(ValueError, match="downsample_layers=5 exceeds num_layers=4"):
        AEConfig(downsample_layers=5)


def test_short_training_beats_mean_frame(data, trained, tmp_path) -> None:
    task, _, hold, _ = data
    model, report = trained
    mean_frame = task.astype(np.float32).mean(0) / 255.0
    baseline = float(((hold.astype(np.float32) / 255.0 - mean_frame) ** 2).mean())
    assert report.holdout_mse_task is not None and report.holdout_mse_diverse is not None
    assert reconstruction_error(model, hold) < 0.8 * baseline
    png = save_reconstructions(model, hold, tmp_path / "rec.png")
    assert Image.open(png).size == (64 * 16, 128)


def test_save_load_round_trip(data, trained, tmp_path) -> None:
    _, _, hold, _ = data
    model, _ = trained
    save_autoencoder(model, TINY, tmp_path)
    enc = load_encoder(tmp_path, expected=TINY)
    z = enc.encode(hold)
    assert z.dtype == np.float32 and z.shape == (len(hold), 50)
    with torch.inference_mode():
        direct = model.eval().encoder(torch.from_numpy(hold)).numpy()
    assert np.array_equal(z, direct)
    assert not any(p.requires_grad for p in enc.net.parameters())
    small_batches = AEConfig(**(TINY.model_dump() | {"encode_batch": 5}))
    assert np.array_equal(load_encoder(tmp_path, small_batches).encode(hold), z)
    back = load_autoencoder(tmp_path)
    assert np.array_equal(back.reconstruct(hold[:4]), model.reconstruct(hold[:4]))
    meta = json.loads((tmp_path / "config.json").read_text())
    del meta["config"]["arch"]  # schema 2 predates it: the conv architecture
    (tmp_path / "config.json").write_text(json.dumps(meta | {"schema_version": 2}))
    assert np.array_equal(load_encoder(tmp_path, expected=TINY).encode(hold), z)
    del meta["config"]["downsample_layers"]  # schema 1 predates it: one stride-2 layer
    (tmp_path / "config.json").write_text(json.dumps(meta | {"schema_version": 1}))
    assert np.array_equal(load_encoder(tmp_path, expected=TINY).encode(hold), z)


@pytest.mark.parametrize(("size", "patch"), [(64, 7), (128, 14), (64, 8)])
def test_patch_architecture_codes_each_patch_on_its_own(size: int, patch: int) -> None:
    cfg = AEConfig(image_size=size, patch_size=patch, patch_latent=3, num_filters=4)
    model = Autoencoder(cfg)
    frames = torch.zeros(2, size, size, 3, dtype=torch.uint8)
    z, rec = model(frames)
    assert z.shape == (2, cfg.embedding_dim) == (2, (size // patch) ** 2 * 3)
    assert rec.shape == (2, 3, size, size)
    # changing one patch changes that patch's code only
    changed = frames.clone()
    changed[1, patch : 2 * patch, 2 * patch : 3 * patch] = 200  # patch (row 1, column 2)
    with torch.no_grad():
        z0, z1 = model.encoder(frames), model.encoder(changed)
    codes = (z1 - z0).view(2, 3, size // patch, size // patch).abs().sum(1)
    assert codes[0].sum() == 0 and codes[1, 1, 2] > 0
    codes[1, 1, 2] = 0
    assert codes[1].sum() == 0
    with pytest.raises(ValueError, match="patch_size=80 exceeds image_size=64"):
        AEConfig(patch_size=80)


def test_patch_autoencoder_keeps_trees_on_unseen_worlds() -> None:
    from dip_core.cli.ae import heldout_world_frames
    from dip_core.envs.treechop.env import TreeChopConfig

    train = crafter_frames(300)  # the paper's world
    unseen = heldout_world_frames(TreeChopConfig(), worlds=2, steps=40)
    trees = tree_pixels(unseen)
    assert trees.any()
    errors = {}
    for arch in ("patch", "conv"):
        cfg = AEConfig(arch=arch, batch_size=16, steps=300)
        model, _ = train_autoencoder(train, None, cfg, seed=0, progress=False)
        errors[arch] = reconstruction_error(model, unseen, trees)
    # the whole-frame bottleneck blurs the trees away; per-patch codes keep them
    assert errors["patch"] < 0.3 * errors["conv"], errors


def test_tree_probe_on_held_out_worlds() -> None:
    """The frozen patch embedding tells "a tree is next to the player" on worlds it never saw."""
    from dip_core.cli.ae import heldout_world_frames, tree_probe
    from dip_core.envs.treechop.env import TreeChopConfig

    # frames of ten other worlds (seeds 20000-20009) to train the encoder and fit the probe on
    train = heldout_world_frames(TreeChopConfig(heldout_seed_start=20_000), worlds=10, steps=40)
    unseen = heldout_world_frames(TreeChopConfig(), worlds=6, steps=40)
    cfg = AEConfig(batch_size=16, steps=400)
    model, _ = train_autoencoder(train, None, cfg, seed=0, progress=False)
    probe = tree_probe(model, cfg, train, unseen)
    assert 0.1 < probe["positive_rate"] < 0.5  # both classes are well represented
    assert probe["balanced_accuracy"] >= 0.9, probe  # measured 0.975 (the conv model: 0.77)
