"""``dip-rl label`` (the labeler web UI on a store another process may write) and ``dip-rl report``."""

from __future__ import annotations

import argparse
import threading
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``label`` command."""
    parser = subparsers.add_parser(
        "label",
        help="serve the preference labeler web UI on a store",
        description=(
            "Serve the labeler (a Viser web page) on a preference store. Each browser tab is one "
            "labeler session. The store may be written by a training run at the same time."
        ),
    )
    parser.add_argument("--store", type=Path, required=True, help="preference store file")
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to bind (default 127.0.0.1: this machine only; 0.0.0.0 exposes it)",
    )
    parser.add_argument("--port", type=int, default=8080, help="TCP port (default 8080)")
    parser.add_argument(
        "--metrics", type=Path, default=None, help="the run's metrics JSONL for the status panel"
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of the side randomisation")
    parser.set_defaults(func=run)

    report = subparsers.add_parser(
        "report",
        help="what people did with a store: answers, pace, agreement, position bias",
        description=(
            "Per person: answers, skips, undos, seconds per answer, agreement with the auto "
            "label, and position bias from the view log beside the store; agreement between "
            "people; with --metrics the reward model's accuracy on people per round."
        ),
    )
    report.add_argument("store", type=Path, help="preference store file")
    report.add_argument("--metrics", type=Path, default=None, help="the run's metrics.jsonl")
    report.add_argument("--png", type=Path, default=None, help="also write a plot (matplotlib)")
    report.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from labeler.report import run_report

    print(run_report(args.store, args.metrics, args.png))
    if args.png is not None:
        print(f"plot: {args.png}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted."""
    from labeler.server import LabelerServer  # viser import is slow: only for this command

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    server = LabelerServer(args.store, args.host, args.port, args.metrics, seed=args.seed)
    server.start()
    try:
        threading.Event().wait()
    finally:
        server.stop()
    return 0
