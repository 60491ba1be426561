"""Autoencoder: rare-pixel weighting, a short training run, save/load of the frozen encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from dip_core.autoencoder import (
    AEConfig,
    FrozenEncoder,
    load_autoencoder,
    load_encoder,
    pixel_weights,
    reconstruction_error,
    save_autoencoder,
    save_reconstructions,
    train_autoencoder,
)

torch.set_num_threads(1)
TINY = AEConfig(num_filters=8, num_layers=3, batch_size=16, steps=150, task_fraction=0.5)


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


def test_wrong_config_errors_clearly(trained, tmp_path) -> None:
    model, _ = trained
    save_autoencoder(model, TINY, tmp_path)
    with pytest.raises(ValueError, match="latent_dim=50 \\(expected 32\\)"):
        load_encoder(tmp_path, expected=TINY.model_copy(update={"latent_dim": 32}))
    meta = json.loads((tmp_path / "config.json").read_text())
    meta["config"]["num_filters"] = 16
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="encoder.pt: weight 'convs.0.weight'.*num_filters=16"):
        load_encoder(tmp_path)
    meta["config"]["bogus"] = 1
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="config.json: invalid field"):
        load_encoder(tmp_path)
    (tmp_path / "encoder.pt").unlink()
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_encoder(tmp_path / "missing")
    with pytest.raises(ValueError, match="uint8 frames"):
        FrozenEncoder(model.encoder, TINY).encode(np.zeros((2, 32, 32, 3), np.uint8))
