"""Labeler latency in real headless Chromium: page load to ready, and click to next pair visible.

Builds a store of real TreeChop clips (64x64, 20-step segments), serves it with
:class:`labeler.server.LabelerServer`, and drives Debian's /usr/bin/chromium with Playwright.

* load: from the navigation's start until the answer buttons and the clip picture are on the
  page, timed inside the page (``performance.now()`` in a MutationObserver installed before the
  page's own scripts run), so Playwright's polling of its locators (which added 0.3-0.5 s) is not
  counted;
* click: measured inside the page (``performance.now()``), from a button's ``click()`` to the
  moment the next pair's header and clip are in the DOM (a MutationObserver watches for the next
  query token), so Playwright's own round trips are not counted. The label is committed to the
  store before the next pair is sent;
* Viser's floor: the same load timing for a bare Viser server whose page shows one line of text
  (no labeler), in the same run: what any Viser app's page costs on this machine before the
  labeler's own work (JSON key ``viser_bare_load_p50_ms``).

Usage::

    python benchmarks/labeler_latency.py [--clicks 200] [--loads 5]

Prints a table, then as the very last line one JSON object with the figures (milliseconds).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from _common import CHROMIUM, CHROMIUM_ARGS, give_name
from playwright.sync_api import sync_playwright

from dip_core.sample_store import record_segments
from dip_core.store import PreferenceStore
from labeler.server import LabelerServer
from labeler.session import ANSWER_GUARD_S

TARGET_P50_MS = 150.0

_CLICK_JS = """async ([name, timeoutMs]) => {
  const head = document.querySelector('[data-token]');
  const token = Number(head.dataset.token);
  const button = [...document.querySelectorAll('button')].find(b => b.innerText.trim() === name);
  const shown = () => {
    const h = document.querySelector(`[data-token="${token + 1}"]`);
    if (!h) return false;
    const clip = document.querySelector(`.dip-pair[data-pair-id="${h.dataset.pairId}"] .dip-sprite`);
    return clip !== null;
  };
  return await new Promise((resolve, reject) => {
    const t0 = performance.now();
    const obs = new MutationObserver(() => {
      if (shown()) { obs.disconnect(); resolve(performance.now() - t0); }
    });
    obs.observe(document.body, {childList: true, subtree: true, attributes: true});
    setTimeout(() => { obs.disconnect(); reject(new Error('next pair not shown')); }, timeoutMs);
    button.click();
  });
}"""


def build_store(path: Path, n_pairs: int, seed: int) -> None:
    """``n_pairs`` auto pairs reusing a few recorded real segments."""
    demos, agents = record_segments(6, 12, seed=seed)
    with PreferenceStore.open(path) as store:
        for start in range(0, n_pairs, 6):
            k = min(6, n_pairs - start)
            store.add_auto_pairs(demos[:k], agents[start % 12 : start % 12 + k])


def _ready_js(condition: str) -> str:
    """An init script that records in ``window.__dipReadyMs`` when ``condition`` (a JS
    expression) first holds (milliseconds since the navigation started)."""
    return f"""(() => {{
  const ready = () => {condition};
  const watch = new MutationObserver(() => {{
    if (window.__dipReadyMs === undefined && ready()) {{
      window.__dipReadyMs = performance.now();
      watch.disconnect();
    }}
  }});
  watch.observe(document, {{childList: true, subtree: true, attributes: true}});
}})();"""


_READY_JS = _ready_js(
    "[...document.querySelectorAll('button')].some(b => b.textContent.trim() === 'Left better')"
    " && document.querySelector('.dip-pair .dip-sprite')"
)
"""The page first shows a pair with its answers."""


def measure(url: str, clicks: int, loads: int) -> tuple[list[float], list[float]]:
    load_ms: list[float] = []
    click_ms: list[float] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        # A returning labeller: the browser remembers the name given on the first visit.
        context = browser.new_context(viewport={"width": 1280, "height": 900})
        first = context.new_page()
        first.goto(url)
        give_name(first, "bench")
        first.get_by_role("button", name="Left better", exact=True).wait_for(timeout=60_000)
        first.close()
        context.add_init_script(_READY_JS)
        for _ in range(loads):
            page = context.new_page()
            page.goto(url)
            page.get_by_role("button", name="Left better", exact=True).wait_for(timeout=60_000)
            page.locator(".dip-pair .dip-sprite").first.wait_for(timeout=60_000)
            page.wait_for_function("window.__dipReadyMs !== undefined", timeout=60_000)
            load_ms.append(float(page.evaluate("window.__dipReadyMs")))
            if len(load_ms) < loads:
                page.close()
        for i in range(clicks):
            name = ("Left better", "Right better", "Equal")[i % 3]
            page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)  # a new pair takes no answer sooner
            click_ms.append(float(page.evaluate(_CLICK_JS, [name, 10_000])))
        browser.close()
    return load_ms, click_ms


_BARE_TEXT = "bare-viser-page"
_BARE_READY_JS = _ready_js(
    f"document.body !== null && document.body.innerText.includes('{_BARE_TEXT}')"
)


def measure_bare_viser(loads: int) -> list[float]:
    """Navigation start to the first text of a Viser server that shows one line, per load (the
    first, uncached load is not counted, as for the labeler)."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.on_client_connect(lambda client: client.gui.add_markdown(_BARE_TEXT))
    url = f"http://127.0.0.1:{server.get_port()}"
    out: list[float] = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            context = browser.new_context(viewport={"width": 1280, "height": 900})
            context.add_init_script(_BARE_READY_JS)
            for i in range(loads + 1):
                page = context.new_page()
                page.goto(url)
                page.wait_for_function("window.__dipReadyMs !== undefined", timeout=60_000)
                if i:
                    out.append(float(page.evaluate("window.__dipReadyMs")))
                page.close()
            browser.close()
    finally:
        server.stop()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clicks", type=int, default=200, help="answers to time")
    parser.add_argument("--loads", type=int, default=5, help="page loads to time")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "prefs.sqlite"
        build_store(path, args.clicks + args.loads + 2, args.seed)
        server = LabelerServer(path, port=0, seed=args.seed)
        url = server.start()
        try:
            load_ms, click_ms = measure(url, args.clicks, args.loads)
        finally:
            server.stop()
    bare = np.asarray(measure_bare_viser(args.loads))
    click = np.asarray(click_ms)
    load = np.asarray(load_ms)
    result = {
        "clip": "64x64, 20 steps",
        "clicks": len(click_ms),
        "click_to_next_p50_ms": round(float(np.percentile(click, 50)), 1),
        "click_to_next_p95_ms": round(float(np.percentile(click, 95)), 1),
        "click_to_next_max_ms": round(float(click.max()), 1),
        "loads": len(load_ms),
        "load_to_ready_p50_ms": round(float(np.percentile(load, 50)), 1),
        "load_to_ready_max_ms": round(float(load.max()), 1),
        "viser_bare_load_p50_ms": round(float(np.percentile(bare, 50)), 1),
        "target_p50_ms": TARGET_P50_MS,
        "meets_target": bool(np.percentile(click, 50) <= TARGET_P50_MS),
    }
    print(f"{'measure':<28}{'n':>5}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}")
    print(
        f"{'click -> next pair visible':<28}{len(click):>5}"
        f"{np.percentile(click, 50):>10.1f}{np.percentile(click, 95):>10.1f}{click.max():>10.1f}"
    )
    print(
        f"{'page load -> ready':<28}{len(load):>5}"
        f"{np.percentile(load, 50):>10.1f}{np.percentile(load, 95):>10.1f}{load.max():>10.1f}"
    )
    print(
        f"{'bare Viser page load':<28}{len(bare):>5}"
        f"{np.percentile(bare, 50):>10.1f}{np.percentile(bare, 95):>10.1f}{bare.max():>10.1f}"
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
