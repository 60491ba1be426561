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
* first view, new browser: a fresh browser context (no cache, no storage) from the
  navigation's start until the name prompt is on the page;
* Viser's floor: the same load timings for a bare Viser server whose page shows one line of text
  (no labeler), taken in turn with the labeler's in the same run: what any Viser app's page
  costs on this machine before the labeler's own work (``viser_bare_load_p50_ms`` returning,
  ``viser_bare_new_browser_p50_ms`` new). ``labeler_over_bare_viser_ms`` is what the labeler
  adds, ``new_browser`` and ``returning``: the median of the differences between loads taken
  in turn (target: at most 300 ms each).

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

from dip_core.data.sample_store import record_segments
from dip_core.store import PreferenceStore
from labeler.server import LabelerServer
from labeler.session import ANSWER_GUARD_S

TARGET_P50_MS = 150.0
TARGET_OVER_BARE_MS = 300.0
"""What the labeler may add to a bare Viser page's first view, new browser and returning."""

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


_PROMPT_READY_JS = _ready_js(
    "document.querySelector('.dip-who') !== null && [...document.querySelectorAll('button')]"
    ".some(b => b.textContent.trim() === 'Use this name')"
)
"""A new browser's first view: the name prompt with its button."""
_BARE_TEXT = "bare-viser-page"
_BARE_READY_JS = _ready_js(
    f"document.body !== null && document.body.innerText.includes('{_BARE_TEXT}')"
)
"""A bare Viser page's first view: its one line of text."""


def _load_ms(context, url: str, ready_js: str) -> float:
    """Open ``url`` in a new tab of ``context``; milliseconds from the navigation's start until
    ``ready_js`` (an init script from :func:`_ready_js`) saw the page ready."""
    page = context.new_page()
    page.add_init_script(ready_js)
    page.goto(url)
    page.wait_for_function("window.__dipReadyMs !== undefined", timeout=60_000)
    ms = float(page.evaluate("window.__dipReadyMs"))
    page.close()
    return ms


def measure_first_views(
    browser, labeler_url: str, bare_url: str, loads: int
) -> dict[str, list[float]]:
    """Page load to first view, for the labeler and a bare Viser page, taken in turns so both
    see the same machine: a *new browser* (a fresh browser context each load: no cache, no
    storage) until the labeler's name prompt or the bare page's text; a *returning* person (one
    context per server that visited before) until the labeler's pair with its answers or the
    bare page's text. The returning contexts' first visits are not counted."""
    viewport = {"width": 1280, "height": 900}
    returning = browser.new_context(viewport=viewport)
    first = returning.new_page()
    first.goto(labeler_url)
    give_name(first, "bench")
    first.get_by_role("button", name="Left better", exact=True).wait_for(timeout=60_000)
    first.close()
    bare_returning = browser.new_context(viewport=viewport)
    _load_ms(bare_returning, bare_url, _BARE_READY_JS)
    out: dict[str, list[float]] = {k: [] for k in ("new", "bare_new", "returning", "bare")}
    for _ in range(loads):
        for key, url, ready in (("new", labeler_url, _PROMPT_READY_JS),
                                ("bare_new", bare_url, _BARE_READY_JS)):  # fmt: skip
            fresh = browser.new_context(viewport=viewport)
            out[key].append(_load_ms(fresh, url, ready))
            fresh.close()
        out["returning"].append(_load_ms(returning, labeler_url, _READY_JS))
        out["bare"].append(_load_ms(bare_returning, bare_url, _BARE_READY_JS))
    returning.close()
    bare_returning.close()
    return out


def measure_clicks(browser, url: str, clicks: int) -> list[float]:
    """Click to the next pair on screen, ``clicks`` times, as a returning labeller."""
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    page.goto(url)
    give_name(page, "bench-clicks")
    page.get_by_role("button", name="Left better", exact=True).wait_for(timeout=60_000)
    page.locator(".dip-pair .dip-sprite").first.wait_for(timeout=60_000)
    click_ms: list[float] = []
    for i in range(clicks):
        name = ("Left better", "Right better", "Equal")[i % 3]
        page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)  # a new pair takes no answer sooner
        click_ms.append(float(page.evaluate(_CLICK_JS, [name, 10_000])))
    context.close()
    return click_ms


def bare_viser():
    """A Viser server whose page shows one line of text (no labeler): Viser's own floor."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.on_client_connect(lambda client: client.gui.add_markdown(_BARE_TEXT))
    return server


def _median_difference(a: list[float], b: list[float]) -> float:
    """The median of the differences of loads taken in turn (``a[i] - b[i]``)."""
    return round(float(np.median(np.asarray(a) - np.asarray(b))), 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clicks", type=int, default=200, help="answers to time")
    parser.add_argument("--loads", type=int, default=5, help="page loads to time, of each kind")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "prefs.sqlite"
        build_store(path, args.clicks + args.loads + 4, args.seed)
        server = LabelerServer(path, port=0, seed=args.seed)
        url = server.start()
        bare_server = bare_viser()
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                views = measure_first_views(
                    browser, url, f"http://127.0.0.1:{bare_server.get_port()}", args.loads
                )
                click_ms = measure_clicks(browser, url, args.clicks)
                browser.close()
        finally:
            bare_server.stop()
            server.stop()
    click = np.asarray(click_ms)
    load, bare = np.asarray(views["returning"]), np.asarray(views["bare"])
    new, bare_new = np.asarray(views["new"]), np.asarray(views["bare_new"])
    over = {
        "new_browser": _median_difference(views["new"], views["bare_new"]),
        "returning": _median_difference(views["returning"], views["bare"]),
    }
    result = {
        "clip": "64x64, 20 steps",
        "clicks": len(click_ms),
        "click_to_next_p50_ms": round(float(np.percentile(click, 50)), 1),
        "click_to_next_p95_ms": round(float(np.percentile(click, 95)), 1),
        "click_to_next_max_ms": round(float(click.max()), 1),
        "loads": len(load),
        "load_to_ready_p50_ms": round(float(np.percentile(load, 50)), 1),
        "load_to_ready_max_ms": round(float(load.max()), 1),
        "viser_bare_load_p50_ms": round(float(np.percentile(bare, 50)), 1),
        "new_browser_to_prompt_p50_ms": round(float(np.percentile(new, 50)), 1),
        "viser_bare_new_browser_p50_ms": round(float(np.percentile(bare_new, 50)), 1),
        "labeler_over_bare_viser_ms": over,
        "labeler_over_target_ms": TARGET_OVER_BARE_MS,
        "labeler_over_meets_target": all(v <= TARGET_OVER_BARE_MS for v in over.values()),
        "target_p50_ms": TARGET_P50_MS,
        "meets_target": bool(np.percentile(click, 50) <= TARGET_P50_MS),
    }
    print(f"{'measure':<34}{'n':>5}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}")
    for name, values in (
        ("click -> next pair visible", click),
        ("new browser -> name prompt", new),
        ("bare Viser, new browser", bare_new),
        ("returning -> pair with answers", load),
        ("bare Viser, returning", bare),
    ):
        print(
            f"{name:<34}{len(values):>5}{np.percentile(values, 50):>10.1f}"
            f"{np.percentile(values, 95):>10.1f}{values.max():>10.1f}"
        )
    print(
        f"labeler over bare Viser (median of loads taken in turn): new browser"
        f" {over['new_browser']:.1f} ms, returning {over['returning']:.1f} ms"
        f" (target <= {TARGET_OVER_BARE_MS:.0f} ms)"
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
