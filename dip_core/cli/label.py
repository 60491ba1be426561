"""``dip-rl label`` (the labeler web UI on a store another process may write), ``dip-rl invite``
(remote labellers' links) and ``dip-rl report``."""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

from dip_core.cli.store import STORE_HELP, store_location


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
    parser.add_argument(
        "--store", type=store_location, required=True, help=f"preference store: {STORE_HELP}"
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to bind (default 127.0.0.1: this machine only). Any other address is"
        " invite-only: see dip-rl invite",
    )
    parser.add_argument("--port", type=int, default=8080, help="TCP port (default 8080)")
    parser.add_argument(
        "--invites", action="store_true", help="invite-only on 127.0.0.1 too (e.g. behind a proxy)"
    )
    parser.add_argument(
        "--metrics", type=Path, default=None, help="the run's metrics JSONL for the status panel"
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of the side randomisation")
    parser.set_defaults(func=run)

    invite = subparsers.add_parser(
        "invite",
        help="personal invite links for remote labellers (create, list, revoke)",
        description=(
            "Give a person a personal link to an invite-only labeler (dip-rl label --host ...). "
            "The token is shown once; the store keeps only its SHA-256 digest. A new invite for a "
            "name replaces the old link. Labels carry the invite's name."
        ),
    )
    invite.add_argument("name", nargs="?", help="the person (a labeler name) to invite")
    invite.add_argument(
        "--store", type=store_location, required=True, help=f"preference store: {STORE_HELP}"
    )
    invite.add_argument("--url", default="http://HOST:8080",
                        help="the labeler's address as people reach it (for the printed link)")  # fmt: skip
    invite.add_argument("--revoke", metavar="NAME", help="revoke NAME's invite (labels stay)")
    invite.add_argument("--list", action="store_true", help="list invites (never their tokens)")
    invite.set_defaults(func=_invite)

    report = subparsers.add_parser(
        "report",
        help="what people did with a store: answers, pace, agreement, position bias",
        description=(
            "Per person: answers, skips, undos, seconds per answer, agreement with the auto "
            "label, and position bias from the view log beside the store; agreement between "
            "people; with --metrics the reward model's accuracy on people per round."
        ),
    )
    report.add_argument("store", type=store_location, help=f"preference store: {STORE_HELP}")
    report.add_argument("--metrics", type=Path, default=None, help="the run's metrics.jsonl")
    report.add_argument("--png", type=Path, default=None, help="also write a plot (matplotlib)")
    report.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from labeler.report import run_report

    print(run_report(args.store, args.metrics, args.png))
    if args.png is not None:
        print(f"plot: {args.png}")
    return 0


def _invite(args: argparse.Namespace) -> int:
    from dip_core.store import PreferenceStore
    from labeler.names import check_name

    if (args.name is not None) + (args.revoke is not None) + args.list != 1:
        raise ValueError("dip-rl invite: give a NAME to invite, or --revoke NAME, or --list")
    with PreferenceStore.open(args.store, create=False) as store:
        if args.list:
            for r in store.invites():
                state = "active" if r.active else "revoked"
                print(
                    f"{r.name:<24} {state:<8} created {time.strftime('%Y-%m-%d %H:%M', time.localtime(r.created_at))}"
                )
            return 0
        if args.revoke is not None:
            if not store.revoke(args.revoke):
                raise ValueError(f"{store.path}: {args.revoke!r} has no active invite")
            print(f"revoked {args.revoke}'s invite; their open tabs close within seconds")
            return 0
        name = check_name(args.name)
        token = store.invite(name)
    print(f"invite for {name} (shown once; a new invite replaces it):")
    print(f"  {args.url.rstrip('/')}/?invite={token}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted."""
    from labeler.server import LabelerServer  # viser import is slow: only for this command

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    server = LabelerServer(
        args.store, args.host, args.port, args.metrics, seed=args.seed,
        invites=True if args.invites else None,
    )  # fmt: skip
    server.start()
    try:
        threading.Event().wait()
    finally:
        server.stop()
    return 0
