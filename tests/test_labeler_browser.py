"""End-to-end tests of the labeler in real headless Chromium (Debian ``chromium``).

Run ``.ci/install_chromium.sh`` first; these tests FAIL (not skip) without /usr/bin/chromium.
Each test gets a fresh copy of a small store with real TreeChop clips and its own server.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from dip_core.data.sample_store import record_segments
from dip_core.envs.treechop.env import TreeChopConfig
from dip_core.store import PreferenceStore
from labeler.player import CHROME_PX
from labeler.server import LabelerServer
from labeler.session import ANSWER_GUARD_S
from labeler.viewlog import ViewLog, views_path

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
READY_TIMEOUT_MS = 30_000
VIEWPORT = {"width": 1280, "height": 900}


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: run .ci/install_chromium.sh (apt-get chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture(autouse=True)
def close_pages(browser) -> Iterator[None]:
    """Close every page a test opened: a page left open keeps drawing and keeps reconnecting
    to its stopped server, and a module's worth of them took a core from the other tests."""
    yield
    for context in list(browser.contexts):
        context.close()


TREECHOP_TASK = TreeChopConfig().task()


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> dict[str, Path]:
    """Two store files: 'mixed' (3 agent-vs-agent + 3 auto pairs) and 'auto' (3 auto pairs)."""
    demos, agents = record_segments(3, 9, seed=1)
    folder = tmp_path_factory.mktemp("stores")
    out = {}
    for name, n_query in (("mixed", 3), ("auto", 0)):
        with PreferenceStore.open(folder / f"{name}.sqlite") as store:
            store.set_task(TREECHOP_TASK)  # as a training run writes it: names, question
            store.add_auto_pairs(demos, agents[:3])
            ids = store.add_segments(agents[3 : 3 + 2 * n_query])
            store.add_pairs(list(zip(ids[0::2], ids[1::2], strict=True)), "query")
        out[name] = folder / f"{name}.sqlite"
    return out


def _serve(template: Path, tmp_path: Path, metrics: Path | None = None) -> LabelerServer:
    path = tmp_path / "prefs.sqlite"
    shutil.copy(template, path)
    server = LabelerServer(path, port=0, metrics_path=metrics, seed=0, poll_seconds=0.5)
    server.start()
    return server


@pytest.fixture
def mixed(template, tmp_path) -> Iterator[LabelerServer]:
    metrics = tmp_path / "metrics.jsonl"
    now = time.time()
    lines = [{"step": 100 * i, "episode/logs": i % 4} for i in range(1, 8)]
    lines.append(
        {"step": 900, "reward/acc_human": 0.625, "reward/human_pairs": 8,
         "reward/retrained_at": now - 5}
    )  # fmt: skip
    metrics.write_text("".join(json.dumps(x) + "\n" for x in lines))
    server = _serve(template["mixed"], tmp_path, metrics)
    yield server
    server.stop()


@pytest.fixture
def auto_only(template, tmp_path) -> Iterator[LabelerServer]:
    server = _serve(template["auto"], tmp_path)
    yield server
    server.stop()


_STEP_SHOWN_JS = """() => {
  const img = document.querySelector('.dip-pair img.dip-sprite');
  const frame = img.parentElement.getBoundingClientRect().height;
  const y = new DOMMatrix(getComputedStyle(img).transform).m42;
  const names = document.querySelector('.act-left');
  const line = names.parentElement.getBoundingClientRect().height;
  const ny = new DOMMatrix(getComputedStyle(names).transform).m42;
  return [Math.round(-y / frame), Math.round(-ny / line),
          getComputedStyle(img).animationDuration];
}"""
"""(step the picture shows, step the action names show, the animation's period)."""

_CLIP_JS = """() => {
  const e = document.querySelector('.dip-pair img.dip-sprite');
  return [e.src.slice(0, 30), e.naturalWidth, e.naturalHeight, e.getBoundingClientRect().width];
}"""


def _open(browser, url: str, context=None, name: str | None = "tester"):
    """A new tab on ``url``; with ``name``, the person gives it (nobody answers before)."""
    page = context.new_page() if context is not None else browser.new_page(viewport=VIEWPORT)
    page.goto(url)
    if name is None:
        page.get_by_text("Who is labelling?").wait_for(timeout=READY_TIMEOUT_MS)
        return page
    _name_field(page).wait_for(timeout=READY_TIMEOUT_MS)
    _set_name(page, name)
    _button(page, "Undo last answer").wait_for(timeout=READY_TIMEOUT_MS)
    return page


def _button(page, name: str):
    """The button named ``name``: the one under the clips where the page has both it and the
    server's button it presses (until the page's script hides the latter, both show)."""
    return page.get_by_role("button", name=name, exact=True).first


def _set_name(page, name: str) -> None:
    _name_field(page).fill(name)
    _button(page, "Use this name").click()


def _rename(page, name: str) -> None:
    """Give a new name while a pair is shown; wait until the page shows the pair leased under it
    (renaming re-leases the pair and redraws it with a new token)."""
    _, token = _current(page)
    _set_name(page, name)
    page.wait_for_function(_LATER_QUERY_JS, arg=token, timeout=READY_TIMEOUT_MS)


def _name_field(page):
    row = page.locator(".mantine-Flex-root", has=page.locator("label", has_text="Labeler name"))
    return row.locator("input").first


def _current(page) -> tuple[int, int]:
    """(pair id, token) of the query on screen."""
    head = page.locator("[data-token]").first
    head.wait_for(timeout=READY_TIMEOUT_MS)
    return int(head.get_attribute("data-pair-id")), int(head.get_attribute("data-token"))


def _answer(page, name: str) -> tuple[int, int] | None:
    """Click an answer button and wait for the next query; return the new (pair id, token), or
    ``None`` when the page says nothing is left to label."""
    empty = page.get_by_text("Nothing to label right now")
    if empty.count():  # e.g. an undo from the empty state: wait for the pair to come back
        _button(page, name).click()
        page.locator("[data-token]").first.wait_for(timeout=READY_TIMEOUT_MS)
        return _current(page)
    _, token = _current(page)
    page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)  # a new pair takes no answer before this
    _button(page, name).click()
    # Any later query, or the empty state (checked in the page: a render may follow another
    # faster than a locator polls).
    page.wait_for_function(_LATER_QUERY_JS, arg=token, timeout=READY_TIMEOUT_MS)
    return None if empty.count() else _current(page)


_LATER_QUERY_JS = """(token) => {
  const head = document.querySelector('[data-token]');
  if (head && Number(head.getAttribute('data-token')) > token) return true;
  return document.body.innerText.includes('Nothing to label right now');
}"""


def _human_labels(store_path: Path) -> list[tuple]:
    with sqlite3.connect(store_path) as conn:
        return conn.execute(
            "SELECT id, pair_id, kind, choice, labeler, shown_at, answered_at FROM labels"
            " WHERE source = 'human' ORDER BY id"
        ).fetchall()


def _live_human_labels(store_path: Path) -> list[tuple]:
    """Human labels not undone: (id, pair_id, kind, choice, labeler)."""
    with sqlite3.connect(store_path) as conn:
        return conn.execute(
            "SELECT id, pair_id, kind, choice, labeler FROM live_labels WHERE source = 'human'"
        ).fetchall()


def _leases(store_path: Path) -> dict[str, int]:
    with sqlite3.connect(store_path) as conn:
        return {lab: pid for pid, lab in conn.execute("SELECT pair_id, labeler FROM leases")}


def _wait_for(predicate, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.05)


def test_page_shows_two_clips_and_records_named_label(browser, mixed) -> None:
    page = _open(browser, mixed.url)
    pair_id, _ = _current(page)
    page.locator(".dip-pair .dip-sprite").first.wait_for(timeout=READY_TIMEOUT_MS)
    src, width, height, shown_width = page.evaluate(_CLIP_JS)
    steps = page.locator(".dip-step > div").count()
    assert src.startswith("data:image/png;base64,") and steps > 1
    assert (width, height) == (132, 64 * steps), "both 64x64 clips side by side, every step"
    assert shown_width > 400, "scaled up on the page"
    # Action names and the question come from the store's task record (no env code).
    names = set(TREECHOP_TASK.action_names) | {"-"}
    for side in ("left", "right"):
        shown = page.locator(f".act-{side} b").all_inner_texts()
        assert len(shown) == steps and set(shown) <= names, shown
        captions = page.locator(f".act-{side} > div").all_inner_texts()
        assert all(c.startswith("action: ") for c in captions), "an action, not a side"
    assert page.get_by_text("which clip is closer to chopping trees well?").count() == 1
    assert "agent vs agent" in page.locator("[data-token]").inner_text(), "query pairs first"
    assert page.get_by_role("button", name="Show auto label").count() == 0
    # Headless Chromium renders WebGL in software: Viser's notice about it is closed (the page
    # draws no 3-D scene), so it does not cover the status panel.
    _wait_for(lambda: page.get_by_text("Software WebGL rendering detected").count() == 0)

    # wait for the redraw under the new name, or the answer below would read it as "the next pair"
    _rename(page, "alice")
    _wait_for(lambda: _leases(mixed.store_path).get("alice") == pair_id)
    assert _current(page)[0] == pair_id
    before = time.time()
    next_pair, _ = _answer(page, "Left better")
    labels = _human_labels(mixed.store_path)  # committed before the next pair was shown
    assert len(labels) == 1 and next_pair != pair_id
    _, labelled, kind, choice, labeler, shown_at, answered_at = labels[0]
    assert (labelled, kind, labeler) == (pair_id, "label", "alice")
    assert shown_at < answered_at and before - 1 <= answered_at <= time.time()
    (view,) = ViewLog(views_path(mixed.store_path)).read()
    assert view.choice_shown == "left"
    saved = page.locator(".dip-feedback").inner_text()
    assert saved == f"✓ Recorded for pair {pair_id}: left", "a clear confirmation of the answer"
    assert choice == ("right" if view.flipped else "left"), "screen side mapped to store side"

    page.get_by_text("Your answers (alice): 1").wait_for(timeout=READY_TIMEOUT_MS)
    panel = page.locator("body").inner_text()
    assert "Your answers last used: the reward model retrained at" in panel and "s ago" in panel
    assert "agrees with people" not in panel, "the reward model's figures are folded away"
    _button(page, "For the researcher: the reward model ▸").click()  # a button, not a box
    page.get_by_text("The reward model agrees with people: 62% of 8 answered pairs").wait_for(
        timeout=READY_TIMEOUT_MS
    )
    page.get_by_text("Logs per training episode").wait_for(timeout=READY_TIMEOUT_MS)
    assert page.get_by_text("Logs per training episode").count() == 1


def test_nobody_answers_before_giving_a_valid_name(browser, mixed) -> None:
    page = _open(browser, mixed.url, name=None)
    assert (
        _button(page, "Left better").count() == 0 and _button(page, "Undo last answer").count() == 0
    )
    # the name prompt alone: no empty answer box, no playback controls with nothing to play
    assert page.get_by_text("Playback", exact=True).count() == 0
    assert page.get_by_text("Your answer", exact=True).count() == 0
    assert _button(page, "Pause").count() == 0 and page.get_by_role("slider").count() == 0
    page.keyboard.press("1")  # shortcuts press buttons: there are none yet
    assert _leases(mixed.store_path) == {}, "no pair is leased to an unnamed tab"
    _set_name(page, "<b>x</b> y")
    page.get_by_text("Name not changed").wait_for(timeout=READY_TIMEOUT_MS)
    assert _button(page, "Left better").count() == 0
    _set_name(page, "fay")
    _answer(page, "Equal")
    assert [row[4] for row in _human_labels(mixed.store_path)] == ["fay"]


def test_no_generated_id_is_shown_or_becomes_a_name(browser, mixed) -> None:
    """An unnamed tab's one-off ``unnamed-…`` id never appears on the page, is never put into
    the name field after a refused name, and is refused when typed or pressed as a name."""
    page = _open(browser, mixed.url, name=None)
    page.get_by_text("Your answers: none yet").wait_for(timeout=READY_TIMEOUT_MS)
    tab_id = _session(mixed).labeler_id
    assert tab_id.startswith("unnamed-") and tab_id not in page.locator("body").inner_text()
    _set_name(page, "not a name!")  # refused: the field is emptied, not refilled with an id
    page.get_by_text("Name not changed").first.wait_for(timeout=READY_TIMEOUT_MS)
    _wait_for(lambda: _name_field(page).input_value() == "")
    _button(page, "Use this name").click()  # "Use this name" on what the page left there
    generated = "unnamed-0123456789ab"  # and one typed in the generated ids' form
    _set_name(page, generated)
    _wait_for(lambda: _name_field(page).input_value() == "")
    assert page.get_by_text("Who is labelling?").count() == 1
    assert _button(page, "Undo last answer").count() == 0 and _leases(mixed.store_path) == {}
    assert tab_id not in page.locator("body").inner_text()
    _set_name(page, "kit")
    page.get_by_text("Your answers (kit): 0").wait_for(timeout=READY_TIMEOUT_MS)
    _answer(page, "Equal")
    assert {row[4] for row in _human_labels(mixed.store_path)} == {"kit"}


def test_name_survives_reload_and_a_new_tab(browser, mixed) -> None:
    context = browser.new_context(viewport=VIEWPORT)
    page = _open(browser, mixed.url, context, name="gus")
    _answer(page, "Left better")
    page.reload()  # the browser remembers the name and gives it before any pair is shown
    _button(page, "Undo last answer").wait_for(timeout=READY_TIMEOUT_MS)
    assert _name_field(page).input_value() == "gus"
    page.get_by_text("Your answers (gus): 1").wait_for(timeout=READY_TIMEOUT_MS)
    other = context.new_page()
    other.goto(mixed.url)  # known at once: nobody is asked again
    _button(other, "Undo last answer").wait_for(timeout=READY_TIMEOUT_MS)
    assert _name_field(other).input_value() == "gus", "a new tab of the same browser too"
    assert {row[4] for row in _human_labels(mixed.store_path)} == {"gus"}
    context.close()


def test_name_survives_a_server_restart_and_undo_stays_personal(
    browser, template, tmp_path
) -> None:
    first = _serve(template["mixed"], tmp_path)
    port = int(first.url.rsplit(":", 1)[1])
    try:
        other = _open(browser, first.url, name="hal")  # another person, another browser
        _answer(other, "Right better")
        context = browser.new_context(viewport=VIEWPORT)
        page = _open(browser, first.url, context, name="ivy")
        _answer(page, "Left better")
        saved = page.locator(".dip-feedback").inner_text().removeprefix("✓ ")
    finally:
        first.stop()
    # While the server is down the page says so (it was stopped), and which answer was saved.
    outage = page.locator("#dip-outage")
    outage.wait_for(timeout=READY_TIMEOUT_MS)
    assert "The labeler has stopped" in outage.inner_text() and "comes back" in outage.inner_text()
    assert f"Saved: {saved}." in outage.inner_text()
    second = LabelerServer(first.store_path, port=port, seed=0, poll_seconds=0.5)
    second.start()  # a new process would start the same way: same store, same port
    try:
        # The page reconnects by itself to a new session, which asks the browser whom it
        # remembers before it shows anything: ivy, with her one answer.
        outage.wait_for(state="detached", timeout=3 * READY_TIMEOUT_MS)  # gone once reconnected
        # the new session's first pair (token 1): shown only to someone it knows
        page.locator('[data-token="1"]').first.wait_for(timeout=READY_TIMEOUT_MS)
        _wait_for(lambda: _name_field(page).input_value() == "ivy")
        page.get_by_text("Your answers (ivy): 1").wait_for(timeout=READY_TIMEOUT_MS)
        _button(page, "Undo last answer").wait_for(timeout=READY_TIMEOUT_MS)
        assert page.get_by_text("Who is labelling?").count() == 0
        _answer(page, "Undo last answer")
        _wait_for(lambda: {r[4] for r in _live_human_labels(second.store_path)} == {"hal"})
        time.sleep(ANSWER_GUARD_S + 0.1)
        _button(page, "Undo last answer").click()  # ivy has nothing left to undo
        page.get_by_text("Nothing to undo.").wait_for(timeout=READY_TIMEOUT_MS)  # handled
        assert {r[4] for r in _live_human_labels(second.store_path)} == {"hal"}, (
            "undo never touches another person's labels"
        )
        context.close()
    finally:
        second.stop()


def test_two_tabs_get_different_pairs_and_disconnect_releases(browser, mixed) -> None:
    context = browser.new_context(viewport=VIEWPORT)
    first = _open(browser, mixed.url, context, name="jo")
    second = _open(browser, mixed.url, browser.new_context(viewport=VIEWPORT), name="kim")
    pair_a, _ = _current(first)
    pair_b, _ = _current(second)
    assert pair_a != pair_b
    _wait_for(lambda: len(_leases(mixed.store_path)) == 2)
    second.close()
    _wait_for(lambda: sorted(_leases(mixed.store_path).values()) == [pair_a])
    first.reload()  # a reload is a new session: the old one's lease is released, nothing is lost
    _button(first, "Undo last answer").wait_for(timeout=READY_TIMEOUT_MS)
    _answer(first, "Skip")
    _answer(first, "Right better")
    labels = _human_labels(mixed.store_path)
    assert len(labels) == 2 and len({row[1] for row in labels}) == 2, "no duplicate labels"
    context.close()


def test_override_auto_label_changes_effective_label(browser, auto_only) -> None:
    page = _open(browser, auto_only.url)
    pair_id, _ = _current(page)
    header = page.locator("[data-token]")
    assert "hidden until you answer" in header.inner_text()
    _button(page, "Show auto label").click()
    header.get_by_text("Auto label:").wait_for(timeout=READY_TIMEOUT_MS)
    auto_shown = header.locator("b").nth(1).inner_text()  # "left" or "right" on screen
    disagree = "Right better" if auto_shown == "left" else "Left better"
    with PreferenceStore.open(auto_only.store_path) as store:
        before = store.preference_data()
        row = list(before.pair_ids).index(pair_id)
        assert before.label_source[row] == "auto"
        _answer(page, disagree)
        after = store.preference_data()
        assert after.label_source[row] == "human"
        assert after.target[row] == 1.0 - before.target[row], "the human override wins"
        (view,) = ViewLog(views_path(auto_only.store_path)).read()
        assert view.auto_revealed and view.demo_shown == auto_shown


def test_undo_shows_the_pair_again_and_restores_auto_label(browser, auto_only) -> None:
    page = _open(browser, auto_only.url)
    pair_id, _ = _current(page)
    _answer(page, "Equal")
    again, _ = _answer(page, "Undo last answer")
    assert again == pair_id
    with PreferenceStore.open(auto_only.store_path) as store:
        kinds = [(r.kind, r.source, r.undone) for r in store.history(pair_id)]
        assert kinds == [
            ("label", "auto", False),
            ("label", "human", True),
            ("undo", "human", False),
        ]
        data = store.preference_data()
        assert data.label_source[list(data.pair_ids).index(pair_id)] == "auto"
    assert "Undone" in page.locator("body").inner_text()


def _session(server: LabelerServer):
    _wait_for(lambda: len(server._sessions) == 1)
    return next(iter(server._sessions.values()))


_DOUBLE_CLICK = """([label, gap]) => new Promise((done) => {
  const find = () => [...document.querySelectorAll("button")]
    .find((b) => b.textContent.trim() === label);
  find().click();
  setTimeout(() => { find().click(); done(); }, gap);
})"""
"""Click the button named ``label``, and again ``gap`` ms later, as a person's double click."""


@pytest.mark.parametrize("gap_ms", [60, 140])  # double clicks at human speed
def test_double_click_records_one_label(browser, mixed, gap_ms) -> None:
    page = _open(browser, mixed.url)
    _session(mixed)  # the tab is connected
    pair_id, token = _current(page)
    page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)
    # Both clicks from inside the page, gap_ms apart by the browser's clock (a driver's own
    # round trips would stretch the gap on a busy machine). The second lands on the old pair's
    # button (dropped by the server) or on the new pair's, still disabled (dropped by the
    # browser); past the guard nothing more may arrive.
    page.evaluate(_DOUBLE_CLICK, ["Left better", gap_ms])
    page.wait_for_timeout(1000 * ANSWER_GUARD_S + 500)
    labels = _human_labels(mixed.store_path)
    assert [row[1] for row in labels] == [pair_id]
    assert _current(page)[1] == token + 1, "the second click did not answer the new pair"


def test_pair_added_by_trainer_reaches_an_idle_tab(browser, tmp_path) -> None:
    path = tmp_path / "empty.sqlite"
    PreferenceStore.open(path).close()
    server = LabelerServer(path, port=0, poll_seconds=0.5)
    server.start()
    try:
        page = _open(browser, server.url)
        page.get_by_text("Nothing to label right now").wait_for(timeout=READY_TIMEOUT_MS)
        demos, agents = record_segments(1, 1, seed=2)
        with PreferenceStore.open(path) as trainer_store:  # the trainer's own connection
            (pair_id,) = trainer_store.add_auto_pairs(demos, agents)
        _button(page, "Left better").wait_for(timeout=READY_TIMEOUT_MS)
        assert _current(page)[0] == pair_id
    finally:
        server.stop()


@pytest.fixture
def clipless(template, tmp_path) -> Iterator[LabelerServer]:
    """The 'auto' store plus two auto pairs without clips, ahead of the others in the queue."""
    path = tmp_path / "prefs.sqlite"
    shutil.copy(template["auto"], path)
    demos, agents = record_segments(2, 2, seed=3)
    bare = [dataclasses.replace(s, clip=None) for s in demos + agents]
    with PreferenceStore.open(path) as store:
        store.add_auto_pairs(bare[:2], bare[2:], priority=10.0)
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text(json.dumps({"step": 100, "episode/logs": 1}) + "\n")
    server = LabelerServer(path, port=0, metrics_path=metrics, seed=0, poll_seconds=0.5)
    server.start()
    yield server
    server.stop()


def test_a_person_never_gets_a_pair_without_clips(browser, clipless) -> None:
    page = _open(browser, clipless.url)
    with PreferenceStore.open(clipless.store_path) as store:
        with_clips = {
            p.id for p in store.pairs()
            if store.segment(p.left_id, with_clip=True).clip is not None
        }  # fmt: skip
    seen, shown = [], _current(page)
    while shown is not None:
        seen.append(shown[0])
        page.locator(".dip-pair .dip-sprite").first.wait_for(timeout=READY_TIMEOUT_MS)
        shown = _answer(page, "Equal")
    assert sorted(seen) == sorted(with_clips) and len(with_clips) == 3


PAIRS_UNDONE = 4
"""Pairs answered, undone and answered again per run: were the sides drawn afresh after an undo,
all of them keeping their sides in both runs would have chance 1/2**8."""


@pytest.mark.parametrize("side_seed", [1, 2])
def test_undo_brings_a_pair_back_with_the_same_sides(browser, template, tmp_path, side_seed):
    path = tmp_path / "prefs.sqlite"
    shutil.copy(template["mixed"], path)
    mixed = LabelerServer(path, port=0, seed=side_seed, poll_seconds=0.5)
    mixed.start()
    try:
        _undo_keeps_sides(browser, mixed)
    finally:
        mixed.stop()


def _undo_keeps_sides(browser, mixed: LabelerServer) -> None:
    page = _open(browser, mixed.url, name="dana")
    _wait_for(lambda: "dana" in _leases(mixed.store_path))
    for _ in range(PAIRS_UNDONE):
        pair_id, _ = _current(page)
        _answer(page, "Left better")
        assert _answer(page, "Undo last answer")[0] == pair_id
        _answer(page, "Left better")
    views = ViewLog(views_path(mixed.store_path)).read()
    by_pair: dict[int, list] = {}
    for view in views:
        by_pair.setdefault(view.pair_id, []).append(view)
    assert len(by_pair) == PAIRS_UNDONE and all(len(v) == 2 for v in by_pair.values())
    for first, second in by_pair.values():
        assert first.flipped == second.flipped, "the clips stayed where they were"
        assert first.choice == second.choice, "the same button gives the same answer"


def test_counts_leave_out_undone_answers_and_rates_show_counts(browser, mixed) -> None:
    page = _open(browser, mixed.url)
    _rename(page, "erin")
    _wait_for(lambda: "erin" in _leases(mixed.store_path))
    _answer(page, "Left better")
    _answer(page, "Right better")
    _answer(page, "Undo last answer")
    page.get_by_text("Your answers (erin): 1").wait_for(timeout=READY_TIMEOUT_MS)
    panel = page.locator("body").inner_text()
    assert "All people's answers: 1 by 1 person" in panel
    page.get_by_text("For the researcher: the reward model").click()
    page.get_by_text("of 8 answered pairs it trained on").wait_for(timeout=READY_TIMEOUT_MS)


def test_the_page_says_when_the_run_will_not_use_answers(browser, clipless) -> None:
    page = _open(browser, clipless.url)
    assert page.locator(".dip-phase").count() == 0
    metrics = clipless.metrics_path
    with metrics.open("a") as f:
        f.write(json.dumps({"step": 200, "run/phase": "last_round_done"}) + "\n")
    page.get_by_text("This run has had its last reward round").wait_for(timeout=READY_TIMEOUT_MS)
    assert "will not train on them" in page.locator(".dip-phase").inner_text()
    with metrics.open("a") as f:
        f.write(json.dumps({"step": 200, "run/phase": "finished"}) + "\n")
    page.get_by_text("This run has finished").first.wait_for(timeout=READY_TIMEOUT_MS)
    assert "stored for the next run or an export" in page.locator("body").inner_text()


def test_a_live_run_that_ends_tells_its_page_so(browser, mixed, capfd) -> None:
    """A training run's labeler stops the moment training returns (``dip-rl train --labeler``);
    before it goes, each open page is told the run has finished, and says so (not that the
    server cannot be reached) once the connection is gone."""
    page = _open(browser, mixed.url, name="lee")
    _answer(page, "Left better")
    saved = page.locator(".dip-feedback").inner_text().removeprefix("✓ ")
    with mixed.metrics_path.open("a") as f:  # the trainer's last lines: evaluation, the end
        f.write(json.dumps({"step": 1000, "run/phase": "evaluating"}) + "\n")
        f.write(json.dumps({"step": 1000, "run/phase": "finished"}) + "\n")
    mixed.stop()  # as the train command does right after
    assert "1 of 1 open tab(s) told so" in capfd.readouterr().out
    outage = page.locator("#dip-outage")
    outage.wait_for(timeout=READY_TIMEOUT_MS)
    text = outage.inner_text()
    assert "This run has finished and its labeler has stopped" in text, text
    assert "cannot be reached" not in text and f"Saved: {saved}." in text
    assert "close this tab" in page.locator(".dip-ended").inner_text()
    assert page.locator("button.dip-proxy").count() == 0, "no answer buttons left to press"
    assert _button(page, "Left better").count() == 0 and page.locator(".dip-pair").count() == 0


_LAYOUT_JS = """() => {
  const box = (e) => { const r = e.getBoundingClientRect();
    return {left: r.left, right: r.right, top: r.top, bottom: r.bottom, width: r.width,
            height: r.height}; };
  const shown = (e) => e.getClientRects().length > 0;
  const buttons = [...document.querySelectorAll('button')];
  const proxy = (w) => buttons.find((b) => b.classList.contains('dip-proxy') &&
                                         b.textContent.trim() === w);
  const real = (w) => buttons.filter((b) => !b.classList.contains('dip-proxy') &&
                                           b.textContent.trim() === w);
  const names = ['Left better', 'Right better', 'Equal', 'Skip'];
  const canvas = document.querySelector('canvas[data-engine]');
  const status = [...document.querySelectorAll('*')].find((e) => e.children.length === 0 &&
    e.textContent.trim() === 'Status');
  return {
    clip: box(document.querySelector('.dip-pair img.dip-sprite').parentElement),
    pane: box(document.querySelector('.dip-pair').parentElement),
    proxies: Object.fromEntries(names.map((w) => [w, box(proxy(w))])),
    realShown: names.filter((w) => real(w).some(shown)),
    realCount: names.map((w) => real(w).length),
    canvasHidden: canvas === null || canvas.getClientRects().length === 0,
    speed: box([...document.querySelectorAll('label')].find((e) =>
      e.textContent.trim() === 'Speed').closest('.mantine-Flex-root')),
    statusLeft: status ? box(status).left : null,
    window: [innerWidth, innerHeight],
  };
}"""
"""Where the clips, the answer buttons under them and the panels are on the page."""


@pytest.mark.parametrize("size", [(1280, 800), (1280, 900), (1920, 1080)])
def test_answer_buttons_sit_under_their_clips(browser, mixed, size) -> None:
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.goto(mixed.url)
    _name_field(page).wait_for(timeout=READY_TIMEOUT_MS)
    _set_name(page, "tester")
    page.locator(".dip-pair .dip-sprite").first.wait_for(timeout=READY_TIMEOUT_MS)
    _wait_for(lambda: page.evaluate(_LAYOUT_JS)["realShown"] == [])
    at = page.evaluate(_LAYOUT_JS)
    clip, proxies = at["clip"], at["proxies"]
    middle = (clip["left"] + clip["right"]) / 2
    left, right = proxies["Left better"], proxies["Right better"]
    assert clip["left"] - 1 <= left["left"] and left["right"] < middle < right["left"]
    assert right["right"] <= clip["right"] + 1, "each answer under its own clip"
    assert left["top"] > clip["bottom"] and right["top"] == left["top"]
    for minor in ("Equal", "Skip"):
        box = proxies[minor]
        assert box["top"] > left["bottom"] and box["height"] < left["height"], "secondary"
        assert box["width"] < left["width"] / 2
    # the answers and the playback controls fit the window; the clips use the room left
    assert proxies["Skip"]["bottom"] <= at["speed"]["bottom"] <= size[1], at
    assert clip["width"] > 0.5 * size[0] or clip["height"] >= size[1] - CHROME_PX - 1, at
    # the server's own answer buttons (which the ones above press) are hidden, not gone
    assert at["realCount"] == [1, 1, 1, 1]
    # no empty white viewport between the panels: Viser's minimum strip is a grey gutter
    assert at["canvasHidden"] and at["statusLeft"] - at["pane"]["right"] < 200, at
    assert clip["right"] <= at["pane"]["right"] and clip["left"] >= at["pane"]["left"]

    # the buttons under the clips answer, through the server's buttons and their guard
    # (and a new pair's buttons are disabled in its first moments, then enabled)
    pair_id, token = _current(page)
    page.evaluate(_WATCH_NEXT_PAIR_JS, pair_id)
    page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)
    _button(page, "Right better").click()
    page.wait_for_function(_LATER_QUERY_JS, arg=token, timeout=READY_TIMEOUT_MS)
    (view,) = ViewLog(views_path(mixed.store_path)).read()
    assert (view.pair_id, view.choice_shown) == (pair_id, "right")
    page.wait_for_function("() => window.__dipFirstSeen !== null", timeout=READY_TIMEOUT_MS)
    assert page.evaluate("window.__dipFirstSeen") == [True] * 4
    _wait_for(lambda: page.evaluate(f"({_PROXIES_DISABLED_JS})()") == [False] * 4)
    # with the last answer's line above the pair, the playback controls still fit
    page.locator(".dip-feedback", has_text="Recorded").wait_for(timeout=READY_TIMEOUT_MS)
    assert page.evaluate(_LAYOUT_JS)["speed"]["bottom"] <= size[1]


_PROXIES_DISABLED_JS = """(root) => ['Left better', 'Right better', 'Equal', 'Skip'].map((w) =>
  [...(root || document).querySelectorAll('button.dip-proxy')]
    .find((b) => b.textContent.trim() === w).disabled)"""
_WATCH_NEXT_PAIR_JS = (
    """(pairId) => { window.__dipFirstSeen = null; const iv = setInterval(() => {
  const pair = document.querySelector('.dip-pair');
  if (pair && Number(pair.getAttribute('data-pair-id')) !== pairId &&
      pair.querySelectorAll('button.dip-proxy:not([data-optional])').length === 4) {
    window.__dipFirstSeen = ("""
    + _PROXIES_DISABLED_JS
    + """)(pair); clearInterval(iv); } }, 5); }"""
)
"""Record whether the answer buttons were disabled when the next pair first showed."""


def test_keyboard_shortcuts_answer_undo_and_pause(browser, mixed) -> None:
    page = _open(browser, mixed.url)
    assert "Keys: ← or 1 left" in page.locator(".dip-keys").inner_text()
    pair_id, token = _current(page)
    page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)
    page.keyboard.press("ArrowLeft")
    page.locator(f'[data-token="{token + 1}"]').first.wait_for(timeout=READY_TIMEOUT_MS)
    (view,) = ViewLog(views_path(mixed.store_path)).read()
    assert (view.pair_id, view.choice_shown) == (pair_id, "left")
    _, token = _current(page)
    page.keyboard.press("u")  # undo: the pair comes back
    page.locator(f'[data-token="{token + 1}"]').first.wait_for(timeout=READY_TIMEOUT_MS)
    assert _current(page)[0] == pair_id
    _, token = _current(page)
    page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)
    page.keyboard.press("e")
    page.locator(f'[data-token="{token + 1}"]').first.wait_for(timeout=READY_TIMEOUT_MS)
    assert [v.choice_shown for v in ViewLog(views_path(mixed.store_path)).read()] == [
        "left",
        "equal",
    ]
    page.keyboard.press(" ")
    _button(page, "Play").wait_for(timeout=READY_TIMEOUT_MS)  # paused
    page.wait_for_timeout(1000 * ANSWER_GUARD_S + 50)
    _name_field(page).press("r")  # typing into the name field answers nothing
    # the arrow keys on the frame slider move the slider and answer nothing
    _, token = _current(page)
    frame = int(page.locator(".dip-pair").get_attribute("data-frame"))
    page.get_by_role("slider").first.focus()
    page.keyboard.press("ArrowLeft" if frame > 0 else "ArrowRight")
    moved = frame - 1 if frame > 0 else 1
    page.locator(f'.dip-pair[data-frame="{moved}"]').wait_for(timeout=READY_TIMEOUT_MS)
    assert _current(page)[1] == token, "the same pair: no answer was given"
    page.evaluate("document.activeElement.blur()")
    page.keyboard.press(" ")
    _button(page, "Pause").wait_for(timeout=READY_TIMEOUT_MS)
    assert len(_human_labels(mixed.store_path)) == 3  # left, its undo... and equal


@pytest.fixture
def invited(template, tmp_path) -> Iterator[tuple[LabelerServer, str, Path]]:
    """An invite-only labeler on the 'mixed' store, carol's invite token, the store's path."""
    path = tmp_path / "prefs.sqlite"
    shutil.copy(template["mixed"], path)
    with PreferenceStore.open(path) as store:
        token = store.invite("carol")
    server = LabelerServer(path, port=0, seed=0, poll_seconds=0.5, invites=True)
    server.start()
    server._gate.recheck_seconds = 0.5
    yield server, token, path
    server.stop()


def test_an_invite_link_is_the_only_way_in(browser, invited) -> None:
    server, token, path = invited
    context = browser.new_context(viewport=VIEWPORT)
    stranger = context.new_page()
    stranger.goto(server.url)  # no invite: a line of text, no page
    assert "invitation only" in stranger.locator("body").inner_text()
    assert stranger.locator("button").count() == 0 and stranger.locator("canvas").count() == 0
    page = context.new_page()
    page.goto(f"{server.url}/?invite={token}")
    _button(page, "Undo last answer").wait_for(timeout=READY_TIMEOUT_MS)
    assert "invite=" not in page.evaluate("location.href"), "token out of the address bar"
    page.get_by_text("Your answers (carol): 0").wait_for(timeout=READY_TIMEOUT_MS)
    assert page.get_by_text("Use this name").count() == 0, "no typed names"
    _answer(page, "Left better")
    page.reload()  # the cookie lets the page in, the browser's storage names the person
    page.get_by_text("Your answers (carol): 1").wait_for(timeout=READY_TIMEOUT_MS)
    assert [row[4] for row in _human_labels(path)] == ["carol"]


def test_a_revoked_invitee_is_told_so_and_the_tab_stops_retrying(browser, invited) -> None:
    """Revoking an invite closes its tab's connection; the tab, refused by the gate as it tries
    to reconnect, says the invite was revoked or replaced, and no script is left to retry."""
    server, token, path = invited
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(f"{server.url}/?invite={token}")
    _button(page, "Undo last answer").wait_for(timeout=READY_TIMEOUT_MS)
    _answer(page, "Left better")
    with PreferenceStore.open(path) as store:
        assert store.revoke("carol")
    page.get_by_text("no longer valid: it was revoked, or replaced").wait_for(
        timeout=READY_TIMEOUT_MS
    )
    assert "cannot be reached" not in page.locator("body").inner_text()
    # the gate's plain-text line: no page script, no Viser client, so nothing reconnects
    assert page.evaluate("[document.contentType, document.scripts.length]") == ["text/plain", 0]
    assert [row[4] for row in _human_labels(path)] == ["carol"], "the answer given stays"


def test_a_labeler_on_a_postgresql_store_serves_the_trainers_pairs(
    browser, pg_cluster, tmp_path, monkeypatch
) -> None:
    """The labeler on a postgresql:// store: a pair another process adds reaches the idle tab,
    and the answer is committed to the database and logged in ``<database>.views.jsonl``."""
    from conftest import new_database

    monkeypatch.chdir(tmp_path)  # a PostgreSQL store's view log is kept where the labeler runs
    url = new_database(pg_cluster, "browser")
    PreferenceStore.open(url).close()
    server = LabelerServer(url, port=0, seed=0, poll_seconds=0.5)
    server.start()
    try:
        page = _open(browser, server.url, name="alice")
        page.get_by_text("Nothing to label right now").wait_for(timeout=READY_TIMEOUT_MS)
        demos, agents = record_segments(1, 1, seed=2)
        with PreferenceStore.open(url) as trainer_store:  # the trainer, on another connection
            (pair_id,) = trainer_store.add_auto_pairs(demos, agents)
        _button(page, "Left better").wait_for(timeout=READY_TIMEOUT_MS)
        assert _current(page)[0] == pair_id
        assert _answer(page, "Left better") is None  # nothing else to label
        with PreferenceStore.open(url) as store:
            (label,) = [h for h in store.history(pair_id) if h.source == "human"]
        (view,) = ViewLog(views_path(url)).read()
        assert (label.labeler, label.kind, view.label_id) == ("alice", "label", label.id)
        assert label.choice == ("right" if view.flipped else "left")
        assert views_path(url) == Path(f"{url.rsplit('/', 1)[1]}.views.jsonl")
    finally:
        server.stop()


def test_play_pause_slider_and_speed(browser, mixed) -> None:
    """The page plays the clip itself; pause holds a step, the slider seeks, speed slows it."""
    page = _open(browser, mixed.url)
    page.locator(".dip-pair .dip-sprite").first.wait_for(timeout=READY_TIMEOUT_MS)
    # 10 steps a second: reads 70 ms apart (in the page, so a slow test machine cannot space
    # them a whole cycle apart) see different steps, the names always on the picture's step
    reads = page.evaluate(
        f"async () => {{ const out = []; for (let i = 0; i < 12; i++) {{"
        f" out.push(({_STEP_SHOWN_JS})()); await new Promise(r => setTimeout(r, 70)); }}"
        " return out; }"
    )
    assert all(picture == names for picture, names, _ in reads), reads
    assert len({picture for picture, _, _ in reads}) >= 3, reads
    _button(page, "Pause").click()
    page.locator('.dip-pair[data-playing="0"]').wait_for(timeout=READY_TIMEOUT_MS)
    held = page.evaluate(_STEP_SHOWN_JS)
    page.wait_for_timeout(400)
    assert page.evaluate(_STEP_SHOWN_JS) == held, "paused: the same step stays"
    frame = int(page.locator(".dip-pair").get_attribute("data-frame"))
    assert held[0] == frame
    slider = page.get_by_role("slider").first
    assert slider.get_attribute("aria-valuenow") == str(frame + 1), "the slider shows it too"
    slider.focus()
    _, token = _current(page)
    moved = frame - 1 if frame > 0 else 1  # one step back (or on from the first)
    page.keyboard.press("ArrowLeft" if frame > 0 else "ArrowRight")
    page.locator(f'.dip-pair[data-frame="{moved}"]').wait_for(timeout=READY_TIMEOUT_MS)
    assert page.evaluate(_STEP_SHOWN_JS)[:2] == [moved, moved], "the slider seeks"
    assert _current(page)[1] == token, "the slider's arrow keys answered nothing"
    period_1x = float(page.evaluate(_STEP_SHOWN_JS)[2].rstrip("s"))
    page.get_by_role("textbox", name="Speed").or_(page.locator("input[value='1x']")).first.click()
    page.get_by_role("option", name="0.25x").click()
    _wait_for(lambda: float(page.evaluate(_STEP_SHOWN_JS)[2].rstrip("s")) > 3.9 * period_1x)
    _button(page, "Play").click()
    page.locator('.dip-pair[data-playing="1"]').wait_for(timeout=READY_TIMEOUT_MS)


def test_clips_hold_after_playing_through_and_the_next_pair_plays(browser, template, tmp_path,
                                                                   monkeypatch) -> None:  # fmt: skip
    """After ``AUTO_PAUSE_LOOPS`` times through, a pair's clips hold at their first step (the
    button says Play); Play starts them again, and the next pair plays by itself."""
    monkeypatch.setattr("labeler.session.AUTO_PAUSE_LOOPS", 2)
    server = _serve(template["mixed"], tmp_path)
    try:
        page = _open(browser, server.url)
        first = _current(page)
        page.locator('.dip-pair[data-playing="1"]').wait_for(timeout=READY_TIMEOUT_MS)
        page.locator('.dip-pair[data-playing="0"]').wait_for(timeout=READY_TIMEOUT_MS)
        steps = len(page.locator(".dip-step > div").all())
        # held only once the session has played both loops (its own count of steps played,
        # not a clock read from here)
        assert _session(server)._played >= 2 * steps
        assert page.locator(".dip-pair").get_attribute("data-frame") == "0"
        _button(page, "Play").wait_for(timeout=READY_TIMEOUT_MS)
        held = page.evaluate(_STEP_SHOWN_JS)
        page.wait_for_timeout(300)
        assert page.evaluate(_STEP_SHOWN_JS) == held and held[0] == 0, "held at the first step"
        _button(page, "Play").click()
        page.locator('.dip-pair[data-playing="1"]').wait_for(timeout=READY_TIMEOUT_MS)
        page.locator('.dip-pair[data-playing="0"]').wait_for(timeout=READY_TIMEOUT_MS)
        assert _answer(page, "Left better") not in (None, first)
        page.locator('.dip-pair[data-playing="1"]').wait_for(timeout=READY_TIMEOUT_MS)
        _button(page, "Pause").wait_for(timeout=READY_TIMEOUT_MS)
    finally:
        server.stop()
