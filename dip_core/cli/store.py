"""``dip-rl export`` and ``dip-rl import``: preference store <-> dataset folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from dip_core.store.export import export_store, import_export
from dip_core.store.records import StoreError
from dip_core.store.urls import parse_location

STORE_HELP = "a SQLite file or a postgresql://USER:PASSWORD@HOST:PORT/DATABASE URL"


def store_location(text: str) -> Path | str:
    """``--store`` and store arguments: a SQLite file path, or a ``postgresql://`` URL."""
    try:
        return parse_location(text)
    except StoreError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` and ``import`` commands."""
    exp = subparsers.add_parser(
        "export", help="write a preference store to a dataset folder (pairs, segments, clips)"
    )
    exp.add_argument("store", type=store_location, help=f"preference store: {STORE_HELP}")
    exp.add_argument("out", type=Path, help="new (or empty) export folder")
    exp.add_argument(
        "--format",
        dest="fmt",
        choices=("jsonl", "parquet"),
        default="jsonl",
        help="table format of pairs and segments (parquet needs pyarrow)",
    )
    exp.set_defaults(func=_export)

    imp = subparsers.add_parser("import", help="read an export folder into a new preference store")
    imp.add_argument("export_dir", type=Path, help="folder written by `dip-rl export`")
    imp.add_argument(
        "store",
        type=store_location,
        help="new store to create: a new SQLite file, or the URL of an empty PostgreSQL database",
    )
    imp.set_defaults(func=_import)


def _export(args: argparse.Namespace) -> int:
    summary = export_store(args.store, args.out, fmt=args.fmt)
    print("\n".join(summary.lines()))
    return 0


def _import(args: argparse.Namespace) -> int:
    summary = import_export(args.export_dir, args.store)
    print("\n".join(summary.lines()))
    return 0
