"""The clip player's HTML: the browser plays a pair's steps itself, with no message per step.

A pair is drawn once as one picture of all its steps stacked (:meth:`PairFrames.sprite_uri`)
in a window one step high. A CSS animation of ``steps(T)`` slides the picture up one step at a
time, and the action names and the step counter under the clips move with the same
timing, so they cannot drift from the picture. Pausing, seeking and a new speed redraw the HTML
once: paused, the animation is held at the step shown (``animation-play-state: paused`` with a
negative delay). Under each clip is its answer button (:func:`answer_row_html`); the block is as
wide as the panel allows, but never so tall that the answers leave a laptop's screen. Measured with one headless Chromium tab on a 2-core machine: while a clip
played, Chromium used ~33% of a core when the server sent a new picture and slider position 10
times a second, ~18% this way (~28% moving ``background-position`` instead); paused, ~4%.

Example:
    >>> import numpy as np
    >>> from labeler.clips import PairFrames
    >>> clip = np.zeros((4, 64, 64, 3), np.uint8)
    >>> pair = PairFrames.build(clip, clip, [0, 1, 2, 1], [1, 1, 1, 0], ("stay", "go", "jump"))
    >>> html = clip_html(pair, pair_id=7, position=2, playing=False, fps=10.0)
    >>> 'data-frame="2"' in html and "paused" in html
    True
"""

from __future__ import annotations

import html

from labeler.clips import GAP_PX, PairFrames
from labeler.page_script import ANSWERS, REVEAL_BUTTON, UNDO_BUTTON

SPEEDS: dict[str, float] = {"1x": 1.0, "0.5x": 0.5, "0.25x": 0.25}
BASE_FPS = 10.0
"""Playback rate at speed 1x (the env's ``render_fps``)."""
SLIDER_EVERY_S = 1.0
"""While a clip plays (in the page), the frame slider follows it this often."""
AUTO_PAUSE_LOOPS = 6
"""A pair's clips play this many times through, then hold at their first step until the person
presses Play: a tab left open between bursts of labelling costs the machine ~4% of a core in
Chromium instead of ~15% (measured headless, software-drawn). The next pair plays again."""

KEYFRAMES = "@keyframes dip-play{from{transform:translateY(0)}to{transform:translateY(-100%)}}"
EDGE_CLIP = "clip-path:inset(1px 0)"
"""The clips' window drops its top and bottom pixel row: the picture of all steps moves by a
fraction of a pixel at most sizes (its step is not a whole number of pixels), and the browser
rounds it, so without this a line of the next (or last) step showed at the window's edge
(seen at 1920x1080)."""
LINE_EM = 1.4
"""Height of one line of the action names and of the step counter."""
CHROME_PX = 500
"""Height of the page around the clips (title, name, pair header and last answer, action names,
answers, playback controls; measured at 1280x900): the clips are made no taller than the
window minus this, so everything down to the playback controls fits the window."""
ANSWER_CSS = (
    ".dip-proxy{font:600 14px/1 sans-serif;border-radius:4px;cursor:pointer;padding:0 14px}"
    ".dip-main{flex:1;height:40px;background:#228be6;color:#fff;border:0}"
    ".dip-main:hover:not(:disabled){background:#1c7ed6}"
    ".dip-minor{height:30px;background:#fff;color:#495057;border:1px solid #ced4da;"
    "font-weight:500;min-width:90px}"
    ".dip-minor:hover:not(:disabled){background:#f1f3f5}"
    ".dip-proxy:disabled{opacity:.45;cursor:default}"
    ".dip-minor:not(.dip-aside)+.dip-aside{margin-left:16px}"
)


def answer_row_html(gap_percent: float, reveal: bool = False) -> str:
    """The answer buttons laid out for the clips: *Left better* under the left clip, *Right
    better* under the right one, *Equal* and *Skip* smaller between them underneath, and beside
    those *Undo last answer* (and, with ``reveal``, *Show auto label*). Each presses the
    server's button of the same label (:func:`labeler.page_script.page_script_html`, item 5),
    so the server's rules for a click (the query token, the answer guard) hold; the last two
    hide themselves when the server has no such button (``data-optional``)."""

    def button(label: str, kind: str, optional: bool = False) -> str:
        js = html.escape(f"dipPress({label!r})")
        return (
            f'<button type="button" class="dip-proxy {kind}" data-press="{label}"'
            f'{" data-optional" if optional else ""} onclick="{js}" disabled>{label}</button>'
        )

    (left, _), (right, _), (equal, _), (skip, _) = ANSWERS
    aside = (button(REVEAL_BUTTON, "dip-minor dip-aside", True) if reveal else "") + button(
        UNDO_BUTTON, "dip-minor dip-aside", True
    )
    return (
        f'<div class="dip-answers" style="display:flex;gap:{gap_percent:.2f}%;margin-top:6px">'
        f"{button(left, 'dip-main')}{button(right, 'dip-main')}</div>"
        '<div style="display:flex;flex-wrap:wrap;justify-content:center;gap:8px 10px;'
        f'margin-top:8px">{button(equal, "dip-minor")}{button(skip, "dip-minor")}{aside}</div>'
    )


def _animation(frames: int, position: float, playing: bool, fps: float) -> str:
    """The CSS ``animation`` that shows step ``position`` now and plays on at ``fps`` (or holds
    it): a negative delay starts the cycle part-way; ``steps(T)`` moves by whole steps."""
    if frames < 2:
        return ""
    period = frames / fps
    # mid-step when held, so rounding never shows the neighbouring step
    at = (int(position) + 0.5) if not playing else position
    delay = -(at % frames) / fps
    state = "running" if playing else "paused"
    return f"animation:dip-play {period:.4f}s steps({frames}) {delay:.4f}s infinite {state}"


def _strip(lines: list[str], animation: str, css_class: str, style: str = "") -> str:
    """A window one line high onto ``lines``, stepping with ``animation``."""
    inner = "".join(f'<div style="height:{LINE_EM}em">{line}</div>' for line in lines)
    return (
        f'<div style="height:{LINE_EM}em;line-height:{LINE_EM}em;overflow:hidden;{style}">'
        f'<div class="{css_class}" style="{animation}">{inner}</div></div>'
    )


def clip_html(
    pair: PairFrames,
    *,
    pair_id: int,
    position: float,
    playing: bool,
    fps: float,
    answers: bool = True,
    reveal: bool = False,
) -> str:
    """The two clips, the action names under each and the step counter, at step ``position``,
    playing at ``fps`` steps a second or held there; with ``answers``, the answer buttons (and
    with ``reveal`` the one that shows the auto label)."""
    n = len(pair)
    t = pair.clamp(int(position))
    anim = _animation(n, position, playing, fps)
    left = [f"action: <b>{html.escape(a or '-')}</b>" for a in pair.left_actions]
    right = [f"action: <b>{html.escape(a or '-')}</b>" for a in pair.right_actions]
    steps = [f"step {i + 1} / {n}" for i in range(n)]
    height, width = pair.picture_size
    # side padding keeps the clips and buttons clear of the panel's scrollbar
    fit = f"max-width:max(320px,calc((100vh - {CHROME_PX}px) * {width} / {height} + 16px))"
    block = f"{fit};margin:0 auto;padding:0 8px;box-sizing:border-box"
    return (
        f"<style>{KEYFRAMES}{ANSWER_CSS if answers else ''}</style>"
        f'<div class="dip-pair" data-pair-id="{pair_id}" data-frame="{t}"'
        f' data-playing="{int(playing)}" style="{block}">'
        f'<div style="position:relative;width:100%;aspect-ratio:{width}/{height};overflow:hidden;'
        f'{EDGE_CLIP}">'
        f'<img src="{pair.sprite_uri()}" alt="pair {pair_id}, {n} steps" class="dip-sprite"'
        f' style="position:absolute;left:0;top:0;width:100%;image-rendering:pixelated;{anim}">'
        "</div>"
        '<div style="display:flex;font-family:monospace;font-size:1.05em;text-align:center">'
        + _strip(left, anim, "act-left", "flex:1")
        + _strip(right, anim, "act-right", "flex:1")
        + "</div>"
        + _strip(steps, anim, "dip-step", "text-align:center;font-size:0.8em;color:#666")
        + (answer_row_html(100 * GAP_PX / width, reveal) if answers else "")
        + "</div>"
    )
