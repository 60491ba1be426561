"""``dip-rl pretrain-ae`` end to end (tiny budgets), the tree detector, the probe, ensure_encoder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dip_core.cli.ae import (
    PLAYER_TILE,
    ensure_encoder,
    linear_probe,
    tree_adjacent,
    tree_pixels,
    tree_tiles,
)
from dip_core.data.demos import load_dataset
from dip_core.encoding.autoencoder import AEConfig, load_encoder
from dip_core.envs.treechop.env import TreeChopEnv
from dip_core.envs.treechop.expert import TreeChopExpert

TINY = AEConfig(num_filters=8, num_layers=3, downsample_layers=2, batch_size=8, steps=3)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """Run the command on empty folders: it records tiny datasets, trains 5 steps, reports."""
    root = tmp_path_factory.mktemp("ae_cli")
    args = ["--demos", root / "demos", "--diverse", root / "diverse", "--out", root / "ae"]
    args += ["--steps", "5", "--demo-episodes", "3", "--diverse-worlds", "2", "--seed", "1"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "pretrain-ae", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    return root, proc


def test_cli_records_trains_and_reports(cli_run) -> None:
    root, proc = cli_run
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(load_dataset(root / "demos")) == 3 and len(load_dataset(root / "diverse")) == 2
    report = json.loads((root / "ae" / "report.json").read_text())
    assert report["steps"] == 5 and report["seed"] == 1 and report["train_seconds"] > 0
    assert report["holdout_frames"]["task"] > 0 and report["holdout_frames"]["diverse"] > 0
    # the reported errors are those of the saved model on the held-out (last) episodes
    from dip_core.cli.ae import _episode_split
    from dip_core.encoding.autoencoder import load_autoencoder, reconstruction_error

    model = load_autoencoder(root / "ae")
    for name, folder in (("task", "demos"), ("diverse", "diverse")):
        _, held = _episode_split(root / folder, 0.15)
        want = reconstruction_error(model, held)
        assert report[f"holdout_mse_{name}"] == pytest.approx(want, rel=1e-5)
    assert "tree pixels task" in proc.stdout and "tree-adjacent probe" in proc.stdout
    enc = load_encoder(root / "ae", expected=AEConfig(steps=5))
    assert enc.cfg.steps == 5 and enc.cfg == AEConfig(steps=5)
    width, height = Image.open(root / "ae" / "reconstructions.png").size
    assert height == 128 and width % 64 == 0


def test_cli_reports_bad_dataset_without_traceback(tmp_path) -> None:
    (tmp_path / "demos").mkdir()
    (tmp_path / "demos" / "manifest.json").write_text("{}")
    proc = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "pretrain-ae", "--demos", str(tmp_path / "demos")]
        + ["--diverse", str(tmp_path / "demos"), "--out", str(tmp_path / "ae"), "--steps", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "manifest.json" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_tree_tiles_match_the_semantic_map() -> None:
    env = TreeChopEnv(semantic_info=True)
    tree_id = env.material_ids["tree"]
    expert = TreeChopExpert.for_env(env, rng=np.random.default_rng(0))
    obs, info = env.reset(seed=0)
    seen = 0
    for _ in range(12):
        (px, py), (c, r) = info["player_pos"], PLAYER_TILE
        sem = np.pad(info["semantic"], 9, constant_values=-1)  # outside the world: no tree
        local = sem[px - c + 9 : px - c + 18, py - r + 9 : py - r + 16].T == tree_id  # (row, col)
        got = tree_tiles(obs[None])[0]
        assert np.array_equal(got, local)
        seen += int(local.sum())
        assert tree_pixels(obs[None]).sum() == 49 * local.sum()
        assert tree_adjacent(obs[None])[0] == bool(
            local[r, c - 1] | local[r, c + 1] | local[r - 1, c] | local[r + 1, c]
        )
        obs, _, done, _, info = env.step(expert.act(info))
    assert seen > 0  # the test looked at trees


def test_linear_probe_separates_only_what_is_separable() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(size=(600, 10)).astype(np.float32)
    y = z[:, 3] + 0.1 * z[:, 5] > 1.0  # ~16% positives, linear
    good = linear_probe(z[:400], y[:400], z[400:], y[400:])
    assert good["balanced_accuracy"] > 0.9
    assert good["positive_rate"] == pytest.approx(y[400:].mean())
    noise = rng.random(600) < 0.2
    bad = linear_probe(z[:400], noise[:400], z[400:], noise[400:])
    assert bad["balanced_accuracy"] < 0.65


def test_ensure_encoder_reuses_valid_folders_only(cli_run, tmp_path) -> None:
    root, proc = cli_run
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = tmp_path / "enc"
    path = ensure_encoder(out, root / "demos", root / "diverse", TINY, seed=0)
    assert path == out and load_encoder(out, expected=TINY).cfg == TINY
    assert json.loads((out / "report.json").read_text())["steps"] == TINY.steps
    stamp = (out / "encoder.pt").stat().st_mtime_ns
    more_steps = TINY.model_copy(update={"steps": 4})  # training settings only: reuse
    assert ensure_encoder(out, root / "demos", root / "diverse", more_steps, seed=0) == out
    assert (out / "encoder.pt").stat().st_mtime_ns == stamp
    wider = TINY.model_copy(update={"num_filters": 4})  # another architecture: refuse, keep
    with pytest.raises(ValueError, match="cannot use"):
        ensure_encoder(out, root / "demos", root / "diverse", wider, seed=0)
    (out / "config.json").write_text("{not json")  # a corrupt folder is not trained over either
    with pytest.raises(ValueError, match="--set encoder=DIR"):
        ensure_encoder(out, root / "demos", root / "diverse", TINY, seed=0)
    assert (out / "encoder.pt").stat().st_mtime_ns == stamp
    fresh = ensure_encoder(tmp_path / "enc2", root / "demos", root / "diverse", wider, seed=0)
    assert load_encoder(fresh, expected=wider).cfg.num_filters == 4
