"""Minari import/export: datasets recorded with Minari's own DataCollector on a tiny image env.

Everything is local (``MINARI_DATASETS_PATH`` points into ``tmp_path``); nothing is downloaded.
"""

from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

minari = pytest.importorskip("minari")
pytest.importorskip("h5py")
pytest.importorskip("jax")  # DataCollector needs it (minari[create])

import gymnasium as gym  # noqa: E402
from gymnasium.envs.registration import EnvSpec  # noqa: E402

from dip_core.cli.minari import register  # noqa: E402
from dip_core.data import minari_io  # noqa: E402
from dip_core.data.demos import DatasetError, DemoWriter, Episode, load_dataset  # noqa: E402
from dip_core.data.minari_export import export_minari  # noqa: E402
from dip_core.data.minari_io import import_minari, validate_dataset_id  # noqa: E402

SIZE = 16


class ImageEnv(gym.Env):
    """16x16 RGB frames that depend on the step, the last action and the seeded RNG; Discrete(3);
    reward 1 for action 1; terminates after 2-5 steps (drawn at reset)."""

    def __init__(self, obs: str = "box", size: int = SIZE) -> None:
        self.size, self.kind = size, obs
        image = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        if obs == "box":
            self.observation_space: gym.Space = image
        elif obs == "dict":
            step = gym.spaces.Box(0.0, 100.0, (1,), np.float32)
            self.observation_space = gym.spaces.Dict({"image": image, "step": step})
        else:  # "flat": not an image
            self.observation_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.action_space = gym.spaces.Discrete(3)

    def _obs(self) -> Any:
        if self.kind == "flat":
            return np.full(4, self._t / 10, np.float32)
        frame = self.np_random.integers(0, 40, (self.size, self.size, 3), dtype=np.uint8)
        frame[self._t % self.size, :, self._last] = 255
        if self.kind == "dict":
            return {"image": frame, "step": np.array([self._t], np.float32)}
        return frame

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self._t, self._last = 0, 0
        self._length = int(self.np_random.integers(2, 6))
        return self._obs(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self._t += 1
        self._last = int(action)
        return self._obs(), float(action == 1), self._t >= self._length, False, {}


def _image(obs: Any) -> np.ndarray:
    return obs["image"] if isinstance(obs, dict) else obs


def collect(
    dataset_id: str,
    obs: str = "box",
    seeds: tuple[int | None, ...] = (3, None, 11),
    *,
    cut_short: int | None = 1,
    spec: EnvSpec | None = None,
) -> list[dict[str, Any]]:
    """Record one episode per seed with ``minari.DataCollector`` (episode ``cut_short`` is left
    after one step, so Minari marks it truncated) and return what the env actually produced."""
    env = ImageEnv(obs)
    env.spec = spec
    collector = minari.DataCollector(env)
    rng = np.random.default_rng(0)
    expected = []
    for i, seed in enumerate(seeds):
        if seed is None:
            first, _ = collector.reset(options={"minari_autoseed": False})
        else:
            first, _ = collector.reset(seed=seed)
        frames, actions, rewards = [_image(first)], [], []
        terminated = False
        while not terminated:
            action = int(rng.integers(3))
            o, r, terminated, _, _ = collector.step(action)
            frames.append(_image(o))
            actions.append(action)
            rewards.append(r)
            if i == cut_short:
                break
        expected.append(
            {
                "frames": np.stack(frames),
                "actions": np.array(actions, np.int64),
                "task_reward": np.array(rewards, np.float32),
                "terminated": bool(terminated),
                "truncated": not terminated,
                "seed": seed,
            }
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # unset author/permalink/... notices
        collector.create_dataset(dataset_id, algorithm_name="random")
    collector.close()
    return expected


@pytest.fixture
def minari_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def assert_matches(out: Path, expected: list[dict[str, Any]]) -> None:
    ds = load_dataset(out)
    assert len(ds) == len(expected)
    for i, (ep, want) in enumerate(zip(ds, expected, strict=True)):
        for key in ("frames", "actions", "task_reward"):
            got = getattr(ep, key)
            assert got.dtype == want[key].dtype, (i, key)
            np.testing.assert_array_equal(got, want[key], err_msg=f"episode {i} {key}")
        assert (ep.terminated, ep.truncated) == (want["terminated"], want["truncated"]), i
        assert ds.manifest.episodes[i].world_seed == want["seed"], i


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_import_box_dataset_gives_what_the_collector_recorded(
    tmp_path: Path, minari_root: Path
) -> None:
    spec = EnvSpec("DipTest/Image-v0", entry_point="dip_tests:ImageEnv", kwargs={"size": SIZE})
    expected = collect("diptest/image-v0", spec=spec)
    assert expected[1]["truncated"] and expected[0]["terminated"]  # both ends are exercised
    entries = import_minari("diptest/image-v0", tmp_path / "demos", progress=False)

    assert_matches(tmp_path / "demos", expected)
    m = load_dataset(tmp_path / "demos").manifest
    assert m.kind == "task"
    assert m.env_id == "DipTest/Image-v0"
    assert m.env_config == {"size": SIZE, "minari_dataset": "diptest/image-v0"}
    assert m.obs_shape == (SIZE, SIZE, 3)
    assert m.action_names == ("a0", "a1", "a2")
    assert [e.source for e in entries] == ["minari-import"] * 3
    assert {e.source_file for e in entries} == {"diptest/image-v0"}
    assert [e.logs for e in entries] == [int(x["task_reward"].sum()) for x in expected]


def test_import_dict_observation_from_a_folder(tmp_path: Path, minari_root: Path) -> None:
    expected = collect("diptest/dict-v0", obs="dict", seeds=(1, 2), cut_short=None)
    names = ("left", "stay", "right")
    import_minari(
        minari_root / "diptest" / "dict-v0", tmp_path / "demos", progress=False, action_names=names
    )
    assert_matches(tmp_path / "demos", expected)
    m = load_dataset(tmp_path / "demos").manifest
    assert m.env_id == "minari:diptest/dict-v0"  # the collector's env had no spec
    assert m.env_config == {"minari_dataset": "diptest/dict-v0"}
    assert m.action_names == names
    with pytest.raises(ValueError, match="action_names"):
        import_minari("diptest/dict-v0", tmp_path / "x", progress=False, action_names=("a", "b"))


def make_demos(root: Path) -> list[tuple[Episode, int | None]]:
    """Our own dataset with 32x32 noise frames (large enough for Minari's default JPEG path)."""
    rng = np.random.default_rng(7)
    names = ("noop", "left", "right", "up", "down", "do")
    writer = DemoWriter(
        root,
        kind="task",
        env_id="dip-rl/TreeChop-v0",
        env_config={"size": 32, "world_seed": None, "logs_target": 4},
        obs_shape=(32, 32, 3),
        action_names=names,
    )
    episodes = []
    for length, term, seed in ((5, True, 5), (3, False, None), (8, True, 7)):
        ep = Episode(
            frames=rng.integers(0, 256, (length + 1, 32, 32, 3), dtype=np.uint8),
            actions=rng.integers(0, len(names), length).astype(np.int64),
            task_reward=rng.choice([0.0, 1.0, 0.25], length).astype(np.float32),
            terminated=term,
            truncated=not term,
        )
        writer.append(ep, world_seed=seed)
        episodes.append((ep, seed))
    return episodes


def test_export_then_import_is_lossless(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "elsewhere"))
    episodes = make_demos(tmp_path / "ours")
    root = tmp_path / "mroot"
    path = export_minari(tmp_path / "ours", "dip-rl/roundtrip-v0", root=root, progress=False)
    assert path == root / "dip-rl" / "roundtrip-v0"
    assert os.environ["MINARI_DATASETS_PATH"] == str(tmp_path / "elsewhere")  # restored
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # staging removed

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    mds = minari.load_dataset("dip-rl/roundtrip-v0")  # a normal Minari dataset
    assert mds.observation_space == gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)
    assert mds.action_space == gym.spaces.Discrete(6)
    assert mds.total_episodes == 3 and mds.total_steps == 16
    assert "dip-rl/roundtrip-v0" in minari.list_local_datasets()

    import_minari("dip-rl/roundtrip-v0", tmp_path / "back", progress=False)
    back = load_dataset(tmp_path / "back")
    orig = load_dataset(tmp_path / "ours").manifest
    assert back.manifest.action_names == orig.action_names
    assert back.manifest.env_id == orig.env_id
    assert back.manifest.env_config == {**orig.env_config, "minari_dataset": "dip-rl/roundtrip-v0"}
    assert back.manifest.obs_shape == orig.obs_shape
    for i, (got, (want, seed)) in enumerate(zip(back, episodes, strict=True)):
        for key in ("frames", "actions", "task_reward"):
            a, b = getattr(got, key), getattr(want, key)
            assert a.dtype == b.dtype and a.shape == b.shape, (i, key)
            np.testing.assert_array_equal(a, b, err_msg=f"episode {i} {key}")
        assert (got.terminated, got.truncated) == (want.terminated, want.truncated), i
        assert back.manifest.episodes[i].world_seed == seed

    with pytest.raises(FileExistsError, match="already exists"):
        export_minari(tmp_path / "ours", "dip-rl/roundtrip-v0", root=root, progress=False)

    # The CLI actions, overwriting both sides.
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    for argv in (
        ["export-minari", str(tmp_path / "ours"), "--id", "dip-rl/roundtrip-v0", "--overwrite"],
        ["import-minari", "dip-rl/roundtrip-v0", "--out", str(tmp_path / "back"), "--overwrite"],
    ):
        args = parser.parse_args(argv)
        assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "exported" in out and "imported 3 episodes (16 steps)" in out
    np.testing.assert_array_equal(
        load_dataset(tmp_path / "back").episode(2).frames, episodes[2][0].frames
    )


def test_non_image_dataset_is_refused(tmp_path: Path, minari_root: Path) -> None:
    collect("diptest/flat-v0", obs="flat", seeds=(1,), cut_short=None)
    with pytest.raises(DatasetError) as err:
        import_minari("diptest/flat-v0", tmp_path / "demos", progress=False)
    message = str(err.value)
    assert "diptest/flat-v0" in message and "observation_space" in message
    assert "Box(-1.0, 1.0, (4,), float32)" in message and "AddRenderObservation" in message
    assert not (tmp_path / "demos").exists()


@pytest.mark.parametrize(
    "bad", ["no version", "name-without-version", "ns/name-vx", "/x-v0", "x/short-ns-v0"]
)
def test_invalid_dataset_id_is_refused(tmp_path: Path, minari_root: Path, bad: str) -> None:
    with pytest.raises(ValueError, match="not a valid Minari dataset id"):
        import_minari(bad, tmp_path / "demos", progress=False)
    make_demos(tmp_path / "ours")
    with pytest.raises(ValueError, match="not a valid Minari dataset id"):
        export_minari(tmp_path / "ours", bad, root=minari_root, progress=False)
    assert not (tmp_path / "demos").exists()


def test_valid_ids_agree_with_minari_and_missing_ones_are_not_downloaded(
    tmp_path: Path, minari_root: Path
) -> None:
    from minari.dataset.minari_dataset import parse_dataset_id

    for ok in ("name-v0", "dip-rl/treechop-v3", "a/b/c_d-v12"):
        assert validate_dataset_id(ok) == ok
        parse_dataset_id(ok)  # Minari accepts it too
    with pytest.raises(FileNotFoundError, match="not in the local Minari root"):
        import_minari("diptest/missing-v0", tmp_path / "demos", progress=False)


def test_failed_import_leaves_the_existing_dataset_unchanged(
    tmp_path: Path, minari_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    collect("diptest/image-v0")
    collect("diptest/flat-v0", obs="flat", seeds=(1,), cut_short=None)
    out = tmp_path / "demos"
    import_minari("diptest/image-v0", out, progress=False)
    before = snapshot(out)

    with pytest.raises(DatasetError, match="observation_space"):
        import_minari("diptest/flat-v0", out, overwrite=True, progress=False)
    with pytest.raises(FileExistsError, match="overwrite"):
        import_minari("diptest/image-v0", out, progress=False)

    calls = []
    real_append = DemoWriter.append

    def failing_append(self: DemoWriter, *args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return real_append(self, *args, **kwargs)

    monkeypatch.setattr(minari_io.DemoWriter, "append", failing_append)
    with pytest.raises(RuntimeError, match="disk full"):
        import_minari("diptest/image-v0", out, overwrite=True, progress=False)
    assert len(calls) == 2  # it did get as far as writing
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos", "minari"]  # no temp folders


def test_minari_is_optional(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import subprocess
    import sys

    code = (
        "import sys, dip_core.data.minari_io, dip_core.cli.minari; print('minari' in sys.modules)"
    )
    repo = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=repo
    )
    assert done.stdout.strip() == "False"  # not imported until a function runs
    monkeypatch.setitem(sys.modules, "minari", None)  # as if not installed
    with pytest.raises(ValueError, match=r"pip install 'dip-rl\[minari\]'"):
        import_minari("diptest/image-v0", tmp_path / "demos", progress=False)


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from dip_core.cli import main

    rc = main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("damage", ["half", "no tail", "random bytes", "empty"])
def test_a_damaged_episode_file_is_one_line_by_folder_and_by_id(
    tmp_path: Path, minari_root: Path, capsys: pytest.CaptureFixture[str], damage: str
) -> None:
    collect("diptest/image-v0")
    data = minari_root / "diptest" / "image-v0" / "data"
    h5 = data / "main_data.hdf5"
    whole = h5.read_bytes()
    h5.write_bytes(
        {
            "half": whole[: len(whole) // 2],
            "no tail": whole[:-100],
            "random bytes": np.random.default_rng(0).bytes(len(whole)),
            "empty": b"",
        }[damage]
    )
    for source in ("diptest/image-v0", str(minari_root / "diptest" / "image-v0")):
        rc, err = _cli(["demos", "import-minari", source, "--out", str(tmp_path / "demos")], capsys)
        assert rc == 2 and err.count("\n") == 1, err
        assert err.startswith("error: Minari dataset ") and str(data) in err, err
        assert "main_data.hdf5" in err and "cannot be read" in err and "damaged" in err, err
        assert not (tmp_path / "demos").exists()


@pytest.mark.parametrize(
    ("cut", "said"),
    [
        (lambda text: text[:90], "not valid JSON (Unterminated string"),
        (lambda text: "", "not valid JSON (Expecting value at line 1, column 1)"),
        (lambda text: "[1, 2]", "holds a JSON list"),
        (lambda text: "\xff", "not UTF-8 text"),
    ],
)
def test_a_damaged_metadata_file_is_named(
    tmp_path: Path, minari_root: Path, capsys: pytest.CaptureFixture[str], cut: Any, said: str
) -> None:
    collect("diptest/image-v0")
    meta = minari_root / "diptest" / "image-v0" / "data" / "metadata.json"
    text = cut(meta.read_text())
    meta.write_bytes(text.encode("latin-1") if text == "\xff" else text.encode())
    for source in ("diptest/image-v0", str(minari_root / "diptest" / "image-v0")):
        rc, err = _cli(["demos", "import-minari", source, "--out", str(tmp_path / "demos")], capsys)
        assert rc == 2 and err.count("\n") == 1, err
        assert err.startswith(f"error: {meta}: ") and said in err and "damaged" in err, err
        assert not (tmp_path / "demos").exists()


def _treechop_demos(root: Path, cfg: Any, seeds: list[int | None], **manifest: Any) -> None:
    """Demos of TreeChop ``cfg`` in worlds ``seeds`` (noise frames), labelled as dip-rl's
    recorder labels them unless ``manifest`` says otherwise (``source``, ``env_config``)."""
    from dip_core.registration import TREECHOP_ID

    rng = np.random.default_rng(1)
    source = manifest.pop("source", "noisy-expert")
    writer = DemoWriter(
        root,
        kind="task",
        env_id=TREECHOP_ID,
        env_config=manifest.pop("env_config", cfg.model_dump(mode="json") | cfg.demo_identity()),
        obs_shape=cfg.obs_shape,
        action_names=cfg.task().action_names,
    )
    for seed in seeds:
        ep = Episode(
            frames=rng.integers(0, 256, (4, *cfg.obs_shape), dtype=np.uint8),
            actions=rng.integers(0, 6, 3).astype(np.int64),
            task_reward=np.array([0, 0, 1], np.float32),
            terminated=True,
            truncated=False,
        )
        writer.append(ep, world_seed=seed, source=source)


def test_round_tripped_demos_are_checked_like_recorded_ones(
    tmp_path: Path, minari_root: Path
) -> None:
    from dip_core.data.demos import open_run_demos
    from dip_core.envs.treechop.env import TreeChopConfig

    cfg = TreeChopConfig(train_worlds=10, heldout_worlds=4)
    train, held = list(cfg.train_seeds), list(cfg.heldout_seeds)

    def round_trip(name: str, seeds: list[int | None], **manifest: Any) -> Path:
        _treechop_demos(tmp_path / name, cfg, seeds, **manifest)
        export_minari(tmp_path / name, f"dip-rl/{name}-v0", progress=False)
        import_minari(f"dip-rl/{name}-v0", tmp_path / f"{name}-back", progress=False)
        return tmp_path / f"{name}-back"

    good = round_trip("good", train[:2])
    assert load_dataset(good).manifest.source_kinds() == {"minari-import"}
    assert len(open_run_demos(good, cfg)) == 2
    with pytest.raises(DatasetError, match=r"field 'env_config.logs_target' is 4, expected 5"):
        open_run_demos(good, cfg.model_copy(update={"logs_target": 5}))
    moved = cfg.model_copy(update={"train_seed_start": train[0] + 5})
    with pytest.raises(DatasetError, match="env_config.train_seed_start"):
        open_run_demos(good, moved)
    leak = round_trip("leak", [train[0], held[1]])
    with pytest.raises(DatasetError, match=r"episodes\[1\].world_seed' is \d+, a held-out world"):
        open_run_demos(leak, cfg)

    # Made elsewhere (no dip-rl settings), with seeds: only a world the run evaluates on is
    # refused; seeds of the other dataset's own numbering, or none, are kept.
    foreign = {"source": "minari-import", "env_config": {"minari_dataset": "them/x-v0"}}
    _treechop_demos(tmp_path / "theirs", cfg, [None, 10**9, train[3]], **dict(foreign))
    assert len(open_run_demos(tmp_path / "theirs", cfg)) == 3
    _treechop_demos(tmp_path / "theirs-held", cfg, [None, held[0]], **dict(foreign))
    with pytest.raises(DatasetError, match=r"episodes\[1\].world_seed' is \d+, a held-out world"):
        open_run_demos(tmp_path / "theirs-held", cfg)
    val = cfg.validation_seeds[2]
    _treechop_demos(tmp_path / "theirs-val", cfg, [val], **dict(foreign))
    with pytest.raises(DatasetError, match=r"is \d+, a validation world of this run"):
        open_run_demos(tmp_path / "theirs-val", cfg)
