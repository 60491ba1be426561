"""Import of files written by ``crafter.Recorder`` itself."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import crafter
import numpy as np
import pytest

from dip_core.data.demos import DatasetError, load_dataset
from dip_core.envs.treechop.crafter_import import import_crafter
from dip_core.envs.treechop.expert import TreeChopExpert

SLEEP = crafter.constants.actions.index("sleep")
PLACE_STONE = crafter.constants.actions.index("place_stone")


def _record(
    directory: Path, seed: int, extra_actions: dict[int, int], length: int, size: int = 64
) -> None:
    """Play Crafter (full game) with our expert, injecting full-game actions at given steps."""
    env = crafter.Recorder(
        crafter.Env(seed=seed, length=length, size=(size, size)),
        directory,
        save_stats=False,
        save_video=False,
    )
    env.reset()
    world = env._env._env._world  # Recorder -> EpisodeRecorder -> EpisodeName -> Env
    ids = {k: v for k, v in world._mat_ids.items() if k is not None}
    expert = TreeChopExpert(ids, rng=np.random.default_rng(seed))
    info = None
    for t in range(length):
        if t in extra_actions:
            action = extra_actions[t]
        elif info is None:
            action = 0
        else:
            action = expert.plan(info["semantic"], info["player_pos"], env._env._env._player.facing)
        _, _, done, info = env.step(action)
        if done:
            break


@pytest.fixture()
def recordings(tmp_path: Path) -> Path:
    src = tmp_path / "crafter"
    _record(src / "clean", seed=1, extra_actions={}, length=150)
    _record(src / "dirty", seed=2, extra_actions={3: SLEEP, 5: PLACE_STONE}, length=60)
    return src


def test_import_clean_recording(recordings: Path, tmp_path: Path) -> None:
    report = import_crafter(recordings / "clean", tmp_path / "out", progress=False)
    assert report.imported == 1 and not report.unmapped_steps
    ds = load_dataset(tmp_path / "out")
    ep = ds.episode(0)
    raw = np.load(next((recordings / "clean").glob("*.npz")))
    wood = raw["achievement_collect_wood"]
    # cut at the step of the 4th log, frames and actions line up with the recording
    end = int(np.flatnonzero(wood >= 4)[0]) if wood.max() >= 4 else len(wood) - 1
    assert ep.length == end
    np.testing.assert_array_equal(ep.frames, raw["image"][: end + 1])
    np.testing.assert_array_equal(ep.actions, raw["action"][1 : end + 1])
    assert ep.logs == min(4, int(wood[end]))
    assert ep.terminated == (wood.max() >= 4)


def test_unmapped_actions_refused_by_default(recordings: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=r"sleep.*place_stone|place_stone.*sleep"):
        import_crafter(recordings / "dirty", out, progress=False)
    assert not out.exists()


def test_unmapped_actions_noop_or_drop(recordings: Path, tmp_path: Path) -> None:
    report = import_crafter(
        recordings / "dirty", tmp_path / "noop", on_unmapped="noop", progress=False
    )
    assert report.replaced_with_noop == 2 and report.unmapped_steps == {
        "sleep": 1,
        "place_stone": 1,
    }
    ep = load_dataset(tmp_path / "noop").episode(0)
    assert ep.actions[3] == 0 and ep.actions[5] == 0  # the injected steps became noop
    for f in (recordings / "clean").glob("*.npz"):
        (recordings / "dirty" / f.name).write_bytes(f.read_bytes())
    report = import_crafter(
        recordings / "dirty", tmp_path / "drop", on_unmapped="drop-episode", progress=False
    )
    assert report.imported == 1 and len(report.dropped) == 1


def test_not_a_recording(tmp_path: Path) -> None:
    src = tmp_path / "bad"
    src.mkdir()
    np.savez(src / "x.npz", image=np.zeros((3, 8, 8, 3), np.uint8))
    with pytest.raises(DatasetError, match="'action' is missing"):
        import_crafter(src, tmp_path / "out", progress=False)
    (src / "x.npz").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="not a readable Crafter recording"):
        import_crafter(src, tmp_path / "out", progress=False)


def test_mixed_sizes_are_refused_before_anything_is_written(recordings: Path, tmp_path) -> None:
    _record(recordings / "clean", seed=3, extra_actions={}, length=20, size=128)
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=r"\(128, 128, 3\), but .* has \(64, 64, 3\)"):
        import_crafter(recordings / "clean", out, progress=False)
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["crafter"]


def test_importing_a_folder_again_adds_only_new_files(recordings: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    import_crafter(recordings / "clean", out, progress=False)
    manifest = (out / "manifest.json").read_bytes()
    (name,) = [p.name for p in (recordings / "clean").glob("*.npz")]
    assert load_dataset(out).manifest.episodes[0].source_file == name
    again = import_crafter(recordings / "clean", out, progress=False)
    assert (again.imported, again.already_imported) == (0, (name,))
    assert (out / "manifest.json").read_bytes() == manifest  # unchanged, not doubled
    _record(recordings / "clean", seed=4, extra_actions={}, length=30)
    more = import_crafter(recordings / "clean", out, progress=False)
    assert (more.imported, more.already_imported) == (1, (name,))
    ds = load_dataset(out)
    assert len(ds) == 2 and ds.manifest.episodes[0].source_file == name
    ds.episode(1)  # checksums of the new episode hold


def test_cli_error_starts_its_own_line_after_the_progress_bar(recordings: Path, tmp_path) -> None:
    done = subprocess.run(  # refused while reading: unmapped actions
        [sys.executable, "-m", "dip_core.cli", "demos", "import-crafter",
         str(recordings / "dirty"), "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith("error: ")


def test_importing_into_a_dataset_of_another_env_names_the_folder_and_the_flag(
    recordings: Path, tmp_path: Path, capsys
) -> None:
    from dip_core.cli import main
    from dip_core.data.recording import record_demos
    from dip_core.envs.treechop.env import TreeChopConfig
    from dip_core.registration import TREECHOP_ID

    out = tmp_path / "crafter_import"
    record_demos(out, episodes=1, config=TreeChopConfig(worlds="fixed"), progress=False)
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    argv = ["demos", "import-crafter", str(recordings / "clean"), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert f"error: {out / 'manifest.json'}: field 'env_id' is {TREECHOP_ID!r}" in err, err
    assert "replace the dataset with --overwrite" in err, err
    assert ".importing-" not in err and "pass overwrite" not in err, err
    assert {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crafter", "crafter_import"]
    assert main([*argv, "--overwrite"]) == 0  # the flag it names does replace it
    assert load_dataset(out).manifest.env_id == "crafter/Recorder"
