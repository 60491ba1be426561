from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dip_core.data.demos import DatasetError, load_dataset, load_manifest
from dip_core.data.recording import record_demos, record_diverse
from dip_core.envs.treechop.env import TreeChopConfig


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demos") / "treechop"
    record_demos(out, episodes=25, progress=False)
    return out


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_expert_succeeds_in_all_25_demos(demos: Path) -> None:
    ds = load_dataset(demos, kind="task", env_config=TreeChopConfig().model_dump())
    assert len(ds) == 25
    assert all(e.success and e.logs == 4 for e in ds.manifest.episodes)
    assert max(e.length for e in ds.manifest.episodes) < TreeChopConfig().max_steps


def test_round_trip(demos: Path) -> None:
    ds = load_dataset(demos)
    ep = ds.episode(3)
    entry = ds.manifest.episodes[3]
    assert ep.frames.shape == (entry.length + 1, 64, 64, 3) and ep.frames.dtype == np.uint8
    assert ep.actions.dtype == np.int64 and ep.task_reward.dtype == np.float32
    assert ep.logs == 4 and ep.terminated and not ep.truncated
    assert ds.frames().shape[0] == ds.manifest.total_steps + len(ds)
    # recording is reproducible: same seed, same episode
    again = load_dataset(record_again(demos.parent / "again"))
    np.testing.assert_array_equal(again.episode(0).actions, ds.episode(0).actions)


def record_again(out: Path, episodes: int = 1) -> Path:
    record_demos(out, episodes=episodes, progress=False)
    return out


def test_resume_appends_and_mismatch_refuses(tmp_path: Path) -> None:
    out = tmp_path / "d"
    record_demos(out, episodes=2, progress=False)
    record_demos(out, episodes=3, progress=False)
    assert len(load_dataset(out)) == 3
    before = _tree_digest(out)
    with pytest.raises(DatasetError, match="env_config.world_seed"):
        record_demos(out, episodes=4, config=TreeChopConfig(world_seed=3), progress=False)
    assert _tree_digest(out) == before


def test_an_interrupted_recording_is_known_and_finished_where_it_stopped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dip_core.data.recording as recording
    from dip_core.cli.ae import ensure_frames

    out, calls, real = tmp_path / "d", [], recording.rollout

    def stops_at_the_second(*args, **kwargs):  # Ctrl-C while the second episode plays
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(recording, "rollout", stops_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        record_demos(out, episodes=3, progress=False)
    monkeypatch.undo()
    manifest = load_manifest(out)
    assert len(manifest.episodes) == 1 and manifest.planned == 3 and manifest.unfinished
    assert recording.episodes_to_record(out, 25) == 3  # the plan, not the caller's default
    assert recording.episodes_to_record(tmp_path / "none", 25) == 25
    # what dip-rl train and pretrain-ae do first: finish it (diverse frames: none yet, recorded)
    ensure_frames(out, tmp_path / "diverse", worlds=1)
    done = load_dataset(out)
    assert len(done) == 3 and not done.manifest.unfinished
    assert recording.episodes_to_record(out, 25) is None  # complete: used as it is
    np.testing.assert_array_equal(
        done.episode(2).actions,
        load_dataset(record_again(tmp_path / "fresh", 3)).episode(2).actions,
    )  # the same episodes as a recording that was never interrupted
    assert len(load_dataset(tmp_path / "diverse")) == 1


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        ("truncate", "truncated"),
        ("flip", "sha256"),
        ("delete", "missing"),
        ("manifest-json", "not valid JSON"),
        ("schema", "schema_version"),
        ("ill-typed", "episodes.0.length"),
        ("no-manifest", "no dataset manifest"),
    ],
)
def test_corrupt_files_raise_named_errors(
    demos: Path, tmp_path: Path, damage: str, match: str
) -> None:
    root = _copy(demos, tmp_path / "copy")
    ep_file = root / "episodes" / "episode_000000.npz"
    manifest = root / "manifest.json"
    if damage == "truncate":
        ep_file.write_bytes(ep_file.read_bytes()[:-100])
    elif damage == "flip":
        data = bytearray(ep_file.read_bytes())
        data[len(data) // 2] ^= 0xFF
        ep_file.write_bytes(bytes(data))
    elif damage == "delete":
        ep_file.unlink()
    elif damage == "manifest-json":
        manifest.write_text(manifest.read_text()[:50])
    elif damage in ("schema", "ill-typed"):
        raw = json.loads(manifest.read_text())
        if damage == "schema":
            raw["schema_version"] = 99
        else:
            raw["episodes"][0]["length"] = "long"
        manifest.write_text(json.dumps(raw))
    else:
        manifest.unlink()
    before = _tree_digest(root)
    with pytest.raises(DatasetError, match=match) as err:
        ds = load_dataset(root)
        ds.episode(0)
    assert str(root) in str(err.value)
    assert _tree_digest(root) == before


def test_mismatched_expectations(demos: Path) -> None:
    with pytest.raises(DatasetError, match="'kind' is 'task', expected 'diverse'"):
        load_dataset(demos, kind="diverse")
    with pytest.raises(DatasetError, match="obs_shape"):
        load_dataset(demos, obs_shape=(128, 128, 3))
    with pytest.raises(DatasetError, match="env_config.max_steps"):
        load_dataset(demos, env_config={"max_steps": 100})


def test_diverse_frames(tmp_path: Path) -> None:
    entries = record_diverse(tmp_path / "div", worlds=2, max_steps=30, progress=False)
    assert len({e.world_seed for e in entries}) == 2
    ds = load_dataset(tmp_path / "div", kind="diverse")
    assert ds.frames().shape == (62, 64, 64, 3)
    cfg = TreeChopConfig()
    assert load_manifest(tmp_path / "div").env_config["worlds"] == "procedural"
    assert all(e.world_seed in cfg.train_seeds for e in entries)  # never a held-out world


def test_demos_each_in_its_own_training_world(demos: Path) -> None:
    from dip_core.data.demos import check_demo_worlds

    ds = load_dataset(demos)
    cfg = TreeChopConfig()
    seeds = [e.world_seed for e in ds.manifest.episodes]
    assert len(set(seeds)) == len(seeds) == 25
    assert all(s in cfg.train_seeds for s in seeds)
    check_demo_worlds(ds, cfg.train_seeds, cfg.heldout_seeds)  # accepted as they are
    # a run whose pool leaves out some demo worlds refuses the dataset, naming the episode
    small = TreeChopConfig(train_worlds=5)
    with pytest.raises(DatasetError, match=r"episodes\[\d+\]\.world_seed.*outside the training"):
        check_demo_worlds(ds, small.train_seeds, small.heldout_seeds)
    # a demo in a held-out world would leak the evaluation set: refused
    moved = TreeChopConfig(
        heldout_seed_start=seeds[0], heldout_worlds=1, train_seed_start=0, train_worlds=seeds[0]
    )
    with pytest.raises(DatasetError, match="episodes\\[0\\].world_seed.*a held-out world"):
        check_demo_worlds(ds, moved.train_seeds, moved.heldout_seeds)


def test_cli_record_and_show(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    cmd = [
        sys.executable,
        "-m",
        "dip_core.cli",
        "demos",
        "record",
        "--out",
        str(out),
        "--episodes",
        "2",
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, check=True)
    assert "success 2/2" in run.stdout
    show = [sys.executable, "-m", "dip_core.cli", "demos", "show", str(out), "--rows", "2"]
    run = subprocess.run(show, capture_output=True, text=True, check=True)
    assert (out / "contact_sheet.png").stat().st_size > 0
    bad = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "demos", "show", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no dataset manifest" in bad.stderr


def _record_cli(capsys, *argv: str) -> tuple[int, str, str]:
    from dip_core.cli import main

    rc = main(["demos", "record", "--worlds", "fixed", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_an_expert_that_fails_is_refused_unless_kept_with_a_warning(tmp_path, capsys) -> None:
    # Random play (noise 1) in 15 steps never chops 4 logs: the recording stops once half of
    # the 6 planned demos can no longer succeed, and keeps nothing.
    out = tmp_path / "failing"
    failing = ("--noise", "1", "--max-steps", "15", "--episodes", "6", "--out", str(out))
    rc, _, err = _record_cli(capsys, *failing)
    assert rc == 2 and err.count("error:") == 1, err
    err = err[err.index("error:") :]  # after the progress bar
    assert "in 0 of 4 episodes (0%) (stopped there, out of 6 planned)" in err, err
    assert "at least 50% must" in err and "--keep-failing" in err, err
    assert not out.exists()
    rc, printed, err = _record_cli(capsys, *failing, "--keep-failing")
    assert rc == 0 and "in 0 of 6 episodes (0%)" in printed, printed
    assert f"\nwarning: {out}: fewer than 50% of the demos reach the goal" in err, err
    assert len(load_dataset(out)) == 6
    rc, printed, err = _record_cli(capsys, "--episodes", "2", "--out", str(tmp_path / "good"))
    assert rc == 0 and "the demos reach the goal (logs >= 4) in 2 of 2 episodes (100%)" in printed
    assert "warning" not in err


def _three_demos(root: Path, cfg) -> None:
    """Three noise-frame demos with 0, 2 and 4 logs (4: the goal)."""
    from dip_core.data.demos import DemoWriter, Episode

    writer = DemoWriter(
        root, kind="task", env_id=cfg.env.id, env_config={}, obs_shape=cfg.env.obs_shape,
        action_names=cfg.env.task().action_names,
    )  # fmt: skip
    for logs in (0, 2, 4):
        rewards = np.zeros(5, np.float32)
        rewards[:logs] = 1
        writer.append(
            Episode(
                frames=np.zeros((6, *cfg.env.obs_shape), np.uint8),
                actions=np.zeros(5, np.int64),
                task_reward=rewards,
                terminated=logs == 4,
                truncated=logs != 4,
            )
        )


def test_the_summary_shows_the_demos_own_score(tmp_path) -> None:
    from dip_core.cli.train import format_summary
    from dip_core.data.demos import demo_score
    from dip_core.data.recording import success_line
    from dip_core.run.config import TrainConfig
    from dip_core.run.results import TrainResult

    cfg = TrainConfig(eval_episodes=0)
    _three_demos(tmp_path / "demos", cfg)
    score = demo_score(load_manifest(tmp_path / "demos"), cfg.env.task())
    assert score == {"episodes": 3, "mean_logs": 2.0, "max_logs": 4.0, "success": 1 / 3}
    assert success_line(score, cfg.env.task()).endswith("in 1 of 3 episodes (33%)")
    result = TrainResult(
        run_dir=Path("runs/x"), task=cfg.env.task(), episodes=1, mean_return=0.0,
        max_return=0.0, evals={}, worlds={}, seconds=1.0, demos=score,
    )  # fmt: skip
    summary = result.summary()
    assert summary["demos"] == score
    text = format_summary(summary, cfg)
    assert "  demos             : 3 episodes, mean 2.00 logs, 33% reach 4" in text, text
    without = format_summary(summary | {"demos": None}, cfg)  # SAC: no demos
    assert "demos   " not in without
