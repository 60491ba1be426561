"""``dip-rl demos import-minari`` / ``export-minari``: Minari datasets in and out.

:func:`register` adds both actions to the ``dip-rl demos`` sub-parsers. Errors are raised as
``ValueError`` / ``FileNotFoundError`` / ``FileExistsError`` (the main CLI prints them as
``error: ...``); ``minari`` itself is imported only when an action runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dip_core.data.minari_export import export_minari
from dip_core.data.minari_io import import_minari


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``import-minari`` and ``export-minari`` to the ``dip-rl demos`` actions."""
    imp = sub.add_parser(
        "import-minari",
        help="convert a local Minari dataset (image observations, discrete actions) to a dataset",
    )
    imp.add_argument(
        "source",
        help="local Minari dataset id (namespace/name-vN, looked up under MINARI_DATASETS_PATH;"
        " never downloaded) or the dataset's folder",
    )
    imp.add_argument("--out", type=Path, required=True, help="dataset folder to write")
    imp.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    imp.add_argument(
        "--image-key", default=None, help="Dict observations: the key holding the RGB frames"
    )
    imp.add_argument(
        "--action-names",
        default=None,
        help="comma-separated names of the actions (default: stored by export-minari, else a0..)",
    )
    imp.set_defaults(func=_import_minari)

    exp = sub.add_parser("export-minari", help="write a dataset as a Minari dataset")
    exp.add_argument("dataset", type=Path, help="dataset folder (manifest.json + episodes)")
    exp.add_argument("--id", required=True, dest="dataset_id", help="Minari id, namespace/name-vN")
    exp.add_argument(
        "--root", type=Path, default=None, help="Minari root (default: MINARI_DATASETS_PATH)"
    )
    exp.add_argument("--overwrite", action="store_true", help="replace a Minari dataset of this id")
    exp.set_defaults(func=_export_minari)


def _import_minari(args: argparse.Namespace) -> int:
    names = None
    if args.action_names is not None:
        names = tuple(a.strip() for a in args.action_names.split(","))
    entries = import_minari(
        args.source,
        args.out,
        overwrite=args.overwrite,
        action_names=names,
        image_key=args.image_key,
    )
    steps = sum(e.length for e in entries)
    print(
        f"imported {len(entries)} episodes ({steps} steps) from Minari dataset"
        f" {entries[0].source_file} into {args.out}"
    )
    return 0


def _export_minari(args: argparse.Namespace) -> int:
    path = export_minari(args.dataset, args.dataset_id, root=args.root, overwrite=args.overwrite)
    print(f"exported {args.dataset} as Minari dataset {args.dataset_id} at {path}")
    return 0
