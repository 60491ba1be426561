"""The ``dip-rl`` command line loads only the module of the command it runs."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from dip_core.cli import COMMAND_MODULES, build_parser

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
