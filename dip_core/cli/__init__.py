"""The ``dip-rl`` command line.

Each command lives in the module of its concept; that module exposes ``register(subparsers)``,
which adds its sub-command and sets ``func`` on the parser. This file only lists the modules.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Modules that provide ``register(subparsers)``. Add a line here for a new command group.
COMMAND_MODULES: tuple[str, ...] = (
    "dip_core.cli.demos",
    "dip_core.cli.store",
    "dip_core.cli.label",
    "dip_core.cli.ae",
    "dip_core.cli.train",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dip-rl",
        description="Demonstration-Inferred Preference RL: train from demos, label preferences.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
