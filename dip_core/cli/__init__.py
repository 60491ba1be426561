"""The ``dip-rl`` command line.

Each command lives in the module of its concept; that module exposes ``register(subparsers)``,
which adds its sub-commands and sets ``func`` on each parser. This file only lists the modules
and the commands each adds. A command imports only its own module: ``dip-rl report`` or
``dip-rl export`` start in about a second, without loading torch or the envs.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Modules that provide ``register(subparsers)``, with the commands each adds. Add a line here for
# a new command group.
COMMAND_MODULES: dict[str, tuple[str, ...]] = {
    "dip_core.cli.demos": ("demos",),
    "dip_core.cli.store": ("export", "import"),
    "dip_core.cli.label": ("label", "invite", "report"),
    "dip_core.cli.ae": ("pretrain-ae",),
    "dip_core.cli.train": ("train", "eval"),
}


def _modules_for(argv: list[str]) -> list[str]:
    """The command modules a command line needs: the one adding its command, or all of them
    (no command yet, ``--help``, a misspelt command: the full list of commands is shown)."""
    command = next((a for a in argv if not a.startswith("-")), None)
    for module, commands in COMMAND_MODULES.items():
        if command in commands:
            return [module]
    return list(COMMAND_MODULES)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``dip-rl`` parser; given ``argv``, with only the commands that line needs."""
    parser = argparse.ArgumentParser(
        prog="dip-rl",
        description="Demonstration-Inferred Preference RL: train from demos, label preferences.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = list(COMMAND_MODULES) if argv is None else _modules_for(argv)
    for name in modules:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        # Boundary errors carry their own explanation (file, field, fix); no traceback needed.
        for line in str(exc).splitlines() or [type(exc).__name__]:
            print(f"error: {line}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
