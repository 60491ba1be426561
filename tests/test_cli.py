"""The ``dip-rl`` command line loads only the module of the command it runs."""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dip_core.cli import COMMAND_MODULES, build_parser
from dip_core.store.pgcluster import free_port

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("module", list(COMMAND_MODULES))
def test_each_module_adds_exactly_the_commands_listed_for_it(module: str) -> None:
    parser = argparse.ArgumentParser()
    subparsers = parser.add_subparsers()
    importlib.import_module(module).register(subparsers)
    assert tuple(subparsers.choices) == COMMAND_MODULES[module]


def test_the_full_parser_knows_every_command() -> None:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    listed = [c for commands in COMMAND_MODULES.values() for c in commands]
    assert sorted(action.choices) == sorted(listed)


def test_a_store_command_starts_without_torch_or_the_envs(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "from dip_core.cli import main\n"
        f"rc = main(['report', {str(tmp_path / 'none.sqlite')!r}])\n"
        "print(rc, sorted(m for m in ('torch', 'crafter', 'viser') if m in sys.modules))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert done.stdout.strip() == "2 []", done.stdout + done.stderr
    assert "no preference store here" in done.stderr


def test_a_misspelt_command_lists_them_all(capsys) -> None:
    with pytest.raises(SystemExit):
        build_parser(["trian"]).parse_args(["trian"])
    err = capsys.readouterr().err
    assert "invalid choice: 'trian'" in err and "pretrain-ae" in err and "report" in err


@pytest.mark.parametrize(
    ("worlds", "said"), [(100, "(100 worlds never"), (20, "(20 of 100 worlds")]
)
def test_the_summary_says_how_many_held_out_worlds_were_played(worlds: int, said: str) -> None:
    from dip_core.cli.train import format_summary
    from dip_core.run.config import TrainConfig

    ev = {"mean_logs": 3.5, "success": 0.8, "episodes": worlds, "worlds": worlds}
    summary = {
        "seconds": 60.0, "run_dir": "runs/x", "training_episodes": 10,
        "training_mean_logs": 2.0, "training_max_logs": 4.0,
        "eval_heldout_sampled": ev, "eval_heldout_greedy": ev,
    }  # fmt: skip
    text = format_summary(summary, TrainConfig(eval_episodes=worlds))
    assert said in text and "seeds 1000000-1000099" in text


@pytest.mark.parametrize("store", ["url", "corrupt"])
def test_train_refuses_a_store_it_cannot_open_before_preparing_anything(tmp_path, store) -> None:
    # no demos, frames or encoder here: preparing them would record and train for minutes
    if store == "url":
        where, said = f"postgresql://nobody@127.0.0.1:{free_port()}/x", "cannot connect"
    else:
        (tmp_path / "bad.sqlite").write_text("not a store")
        where, said = "bad.sqlite", "not a SQLite preference store"
    code = f"from dip_core.cli import main\nprint(main(['train', '--store', {where!r}]))"
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.stdout.strip() == "2", done.stdout + done.stderr
    assert said in done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == (["bad.sqlite"] if store != "url" else [])


def _config_error(path: Path, capsys) -> tuple[int, str]:
    """What ``dip-rl train --config PATH`` says before anything runs (nothing else is set up:
    the config is read first)."""
    from dip_core.cli import main

    rc = main(["train", "--config", str(path), "--run-dir", str(path.parent / "run")])
    err = capsys.readouterr().err
    return rc, err


@pytest.mark.parametrize(
    ("content", "said"),
    [
        (b"[1, 2]", "holds a JSON array; expected a JSON object"),
        (b'"dip"', "holds a JSON string; expected a JSON object"),
        (b"method: dip\nseed: 3\n", "not valid JSON (Expecting value at line 1, column 1)"),
        (b'{"method": "dip", "se', "not valid JSON (Unterminated string"),
        (b"", "the file is empty; expected a JSON object"),
        (b"  \n", "the file is empty"),
        (b"\xff\xfe{}", "not UTF-8 text (byte 0)"),
        (b'{"config": [1]}', "field 'config' is a JSON array, expected an object"),
    ],
)
def test_a_bad_config_file_gets_one_line_naming_it(tmp_path, capsys, content, said) -> None:
    path = tmp_path / "my config.yaml"
    path.write_bytes(content)
    rc, err = _config_error(path, capsys)
    assert rc == 2 and err.count("\n") == 1, err
    assert err.startswith(f"error: --config {path}: ") and said in err, err
    assert "TrainConfig" in err or "config" in said
    assert sorted(p.name for p in tmp_path.iterdir()) == ["my config.yaml"]  # nothing written


def test_a_config_folder_or_missing_file_gets_one_line(tmp_path, capsys) -> None:
    run = tmp_path / "old-run"
    run.mkdir()
    rc, err = _config_error(run, capsys)
    assert rc == 2 and err.count("\n") == 1 and "is a folder, not a file" in err, err
    (run / "config.json").write_text("{}")
    rc, err = _config_error(run, capsys)
    assert f"that run's config is --config {run / 'config.json'}" in err, err
    rc, err = _config_error(tmp_path / "none.json", capsys)
    assert rc == 2 and err.count("\n") == 1 and "none.json: no such file" in err, err


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    content=st.one_of(
        st.binary(max_size=40),
        st.recursive(
            st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
            lambda kids: (
                st.lists(kids, max_size=3)
                | st.dictionaries(
                    st.sampled_from(["config", "env", "seed", "method", "x"]), kids, max_size=3
                )
            ),  # fmt: skip
            max_leaves=8,
        ).map(lambda v: json.dumps(v).encode()),
    )
)
def test_any_config_file_gives_a_config_or_one_line_naming_the_file(tmp_path, content) -> None:
    from dip_core.cli.train import build_config

    path = tmp_path / "cfg.json"
    path.write_bytes(content)
    args = build_parser(["train"]).parse_args(["train", "--config", str(path), "--env", "x-v0"])
    try:
        build_config(args)
    except (ValueError, FileNotFoundError) as exc:
        first = str(exc).splitlines()[0]
        assert first.startswith(f"--config {path}:") or "invalid run config" in first, first


@pytest.mark.parametrize("command", [["train"], ["demos", "record"], ["pretrain-ae"]])
@pytest.mark.parametrize("env", ["", "  ", " TreeChop"])
def test_an_empty_or_padded_env_id_is_refused(tmp_path, capsys, monkeypatch, command, env) -> None:
    from dip_core.cli import main

    monkeypatch.chdir(tmp_path)  # what it would record or train lands here
    with pytest.raises(SystemExit) as exit_:
        main([*command, "--env", env])
    err = capsys.readouterr().err
    assert exit_.value.code == 2
    assert f"argument --env: {env!r}: " in err and ("expected an env id" in err or "spaces" in err)
    assert list(tmp_path.iterdir()) == []


def _demos(root: Path, seeds, **settings) -> None:
    """Two TreeChop demos of noise frames in worlds ``seeds``, as dip-rl's recorder labels
    them (``settings``: env settings other than the defaults)."""
    import numpy as np

    from dip_core.data.demos import DemoWriter, Episode
    from dip_core.envs.treechop.env import TreeChopConfig

    cfg = TreeChopConfig(**settings)
    writer = DemoWriter(
        root, kind="task", env_id=cfg.id,
        env_config=cfg.model_dump(mode="json") | cfg.demo_identity(),
        obs_shape=cfg.obs_shape, action_names=cfg.task().action_names,
    )  # fmt: skip
    rng = np.random.default_rng(0)
    for seed in seeds:
        episode = Episode(
            frames=rng.integers(0, 256, (4, *cfg.obs_shape), dtype=np.uint8),
            actions=np.array([1, 2, 5]),
            task_reward=np.array([0, 0, 1], np.float32),
            terminated=True,
            truncated=False,
        )
        writer.append(episode, world_seed=seed, source="noisy-expert")


@pytest.mark.parametrize("bad", ["corrupt episode", "other settings", "held-out world"])
def test_train_refuses_bad_demos_before_preparing_anything(tmp_path, bad) -> None:
    from dip_core.envs.treechop.env import TreeChopConfig

    # Nothing else here: no world cache, no diverse frames, no encoder. Preparing them takes
    # minutes, so a refusal in seconds can only come from checking the demos first.
    cfg = TreeChopConfig()
    seeds = [
        cfg.train_seeds[0],
        cfg.heldout_seeds[3] if bad == "held-out world" else cfg.train_seeds[7],
    ]
    _demos(tmp_path / "demos", seeds, **({"logs_target": 3} if bad == "other settings" else {}))
    if bad == "corrupt episode":
        episode = tmp_path / "demos" / "episodes" / "episode_000001.npz"
        data = bytearray(episode.read_bytes())
        data[len(data) // 2] ^= 0xFF  # same size: only reading the file finds it
        episode.write_bytes(bytes(data))
    (tmp_path / "cfg.json").write_text(json.dumps({"demos": str(tmp_path / "demos")}))
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    done = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "train", "--config", "cfg.json", "--method",
         "sqil", "--run-dir", "run"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    said = {
        "corrupt episode": "episode_000001.npz: field 'sha256' does not match",
        "other settings": "field 'env_config.logs_target' is 3, expected 4",
        "held-out world": "a held-out world",
    }[bad]
    assert done.returncode == 2 and said in done.stderr, done.stderr[-3000:]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
