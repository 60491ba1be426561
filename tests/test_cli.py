"""The ``dip-rl`` command line loads only the module of the command it runs."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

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
    from dip_core.config import TrainConfig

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
