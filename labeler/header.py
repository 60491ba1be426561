"""What the page says above the clips: who is labelling, the pair and what it asks, the last
answer's feedback, the run's phase, and the notice once the server has gone."""

from __future__ import annotations

import html
from typing import Any

from labeler.page_script import INVITE_BUTTON, INVITE_FIELD, NAME_BUTTON, NAME_FIELD

PHASE_HEADLINES = {
    "last_round_done": "This run has had its last reward round: your answers are stored for the "
    "next run or an export, but this run will not train on them.",
    "evaluating": "This run is in its final evaluation: your answers are stored for the next run "
    "or an export, but this run will not train on them.",
    "finished": "This run has finished: your answers are stored for the next run or an export.",
}
ENDED = {
    "finished": "This run has finished and its labeler has stopped. Every answer this page "
    "confirmed as Recorded is in the store; there is nothing left to do here, and you can close "
    "this tab.",
    "stopped": "The labeler has stopped. Every answer this page confirmed as Recorded is in the "
    "store. This page comes back by itself if the labeler is started again.",
}
"""What a tab says once the server has gone (``LabelSession.farewell``), by whether the run had
finished."""
RESEARCH_BUTTON = {
    False: "For the researcher: the reward model ▸",
    True: "For the researcher: the reward model ▾",
}
"""The status panel's button that shows (``False``: the figures are hidden) or hides them."""
MIRROR = {"left": "right", "right": "left", "equal": "equal", "skip": "skip"}
KIND_TEXT = {
    "query": "agent vs agent, two clips of the learner: which gets closer to the goal?",
    "added": "a pair added by hand: which gets closer to the goal?",
    "auto": "the agent vs a demo, one clip each: which gets closer to the goal?",
}
"""What each kind of pair asks, in plain words (the task's own question is above the clips)."""


def header_html(
    *,
    feedback: str,
    phase_note: str,
    ended: str | None,
    identified: bool,
    invites: bool,
    shown: Any,
) -> str:
    """The header of a tab: ``shown`` is the session's pair on screen (``query``, ``token``,
    ``flipped``, ``auto_revealed``) or None."""
    saved = feedback.startswith("Recorded")
    style = (
        "background:#d3f9d8;color:#2b8a3e;padding:3px 6px;border-radius:4px"
        if saved
        else "color:#555"
    )
    note = (
        f'<div class="dip-feedback" style="{style};font-size:0.9em">'
        f"{'&#10003; ' if saved else ''}{html.escape(feedback)}</div>"
    )
    if phase_note:
        note = (
            '<div class="dip-phase" style="background:#fff3bf;padding:4px 6px;'
            f'border-radius:4px;margin-bottom:4px">{html.escape(phase_note)}</div>' + note
        )
    if ended is not None:
        return (
            '<div class="dip-ended" style="background:#e7f5ff;color:#1864ab;padding:6px 8px;'
            f'border-radius:4px;margin-bottom:4px">{html.escape(ended)}</div>'
            + (note if saved else "")
        )
    if not identified:
        return (
            '<p class="dip-who"><b>Who is labelling?</b> Open your personal invite link, or'
            f' paste its code under "{INVITE_FIELD}" and press <i>{INVITE_BUTTON}</i>. Your'
            " answers are stored under the invite's name.</p>"
            if invites
            else '<p class="dip-who"><b>Who is labelling?</b> Type your name under'
            f' "{NAME_FIELD}" and press <i>{NAME_BUTTON}</i> to start. Your answers are'
            " stored under it; this browser remembers it.</p>"
        )
    if shown is None:
        return (
            f"{note}<p><b>Nothing to label right now.</b> New pairs appear here as the "
            "trainer adds them.</p>"
        )
    query = shown.query
    auto = "Auto label hidden until you answer."
    if query.auto_choice is None:
        auto = "No auto label: agent vs agent."
    elif shown.auto_revealed:
        auto_shown = MIRROR[query.auto_choice] if shown.flipped else query.auto_choice
        auto = f"Auto label: <b>{auto_shown}</b> is better (the demo is on the {auto_shown})."
    return (
        f'{note}<div data-pair-id="{query.pair_id}" data-token="{shown.token}">'
        f"<b>Pair {query.pair_id}</b> &middot; {KIND_TEXT.get(query.kind, query.kind)}"
        f'<br><span style="font-size:0.9em">{auto}</span></div>'
    )
