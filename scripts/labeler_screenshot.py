"""Render ``docs/labeler.png``: the labeler on real TreeChop clips, with a fake training run.

Usage::

    python scripts/labeler_screenshot.py [docs/labeler.png] [--run runs/<run>]

Without ``--run`` it builds a sample store (:mod:`dip_core.data.sample_store`) and a metrics file with a
few episodes; with ``--run`` it uses a copy of that training run's store and its metrics (the run
itself is not changed). It answers pairs as ``alice`` in headless Chromium and saves a
screenshot of the next pair.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

from dip_core.data.sample_store import make_sample_store
from labeler.server import LabelerServer

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]


def _fake_metrics(path: Path) -> None:
    logs = [0, 1, 0, 1, 2, 1, 2, 3, 2, 4, 3, 4, 4, 3, 4]
    lines = [{"step": 250 * (i + 1), "episode/logs": n} for i, n in enumerate(logs)]
    lines.append({"step": 4000, "reward/acc_human": 0.83, "reward/retrained_at": time.time() - 42})
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))


def _label_and_shoot(url: str, out: Path, viewport: dict[str, int]) -> None:
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(viewport=viewport)
        page.goto(url)
        row = page.locator(".mantine-Flex-root", has=page.locator("label", has_text="Labeler name"))
        row.locator("input").first.fill("alice")
        page.get_by_role("button", name="Use this name", exact=True).click()
        page.get_by_role("button", name="Left better", exact=True).wait_for(timeout=60_000)
        page.get_by_text("Your answers (alice)").wait_for(timeout=10_000)
        time.sleep(0.5)  # the renamed pair takes no answer in its first 0.3 s
        for name in ("Left better", "Skip", "Right better"):
            page.get_by_role("button", name=name, exact=True).click()
            time.sleep(0.8)
        reveal = page.get_by_role("button", name="Show auto label", exact=True)
        if reveal.count():  # auto pairs only; a real run serves its queries first
            reveal.click()
        time.sleep(2.5)  # status refresh and a few frames of playback
        for close in page.locator(".mantine-Notification-closeButton").all():
            close.click()  # the "software WebGL" notice of a GPU-less browser
        page.mouse.move(1, 1)  # no button drawn hovered
        time.sleep(0.5)
        out.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(out))
        browser.close()


def _copy_run(run: Path, tmp: Path) -> tuple[Path, Path]:
    """A consistent copy of a run's store (SQLite backup API) and its metrics file."""
    src = run / "store.sqlite"
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no preference store in this run folder")
    store_path, metrics = tmp / "store.sqlite", tmp / "metrics.jsonl"
    with sqlite3.connect(f"file:{src}?mode=ro", uri=True) as a, sqlite3.connect(store_path) as b:
        a.backup(b)
    shutil.copyfile(run / "metrics.jsonl", metrics)
    return store_path, metrics


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render the labeler screenshot.")
    parser.add_argument("out", nargs="?", type=Path, default=Path("docs/labeler.png"))
    parser.add_argument("--run", type=Path, default=None, help="a training run folder to show")
    parser.add_argument("--size", default="1280x900", help="browser window, WIDTHxHEIGHT")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    out = args.out
    width, height = (int(x) for x in args.size.lower().split("x"))
    viewport = {"width": width, "height": height}
    with tempfile.TemporaryDirectory() as tmp:
        if args.run is not None:
            store_path, metrics = _copy_run(args.run, Path(tmp))
        else:
            store_path = make_sample_store(
                Path(tmp) / "prefs.sqlite", n_auto=4, n_query=2, seed=3
            ).path
            metrics = Path(tmp) / "metrics.jsonl"
            _fake_metrics(metrics)
        server = LabelerServer(store_path, port=0, metrics_path=metrics, seed=1, poll_seconds=1)
        try:
            _label_and_shoot(server.start(), out, viewport)
        finally:
            server.stop()
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
