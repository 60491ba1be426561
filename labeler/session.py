"""One browser tab's labeling session: its query, its player and its buttons.

Every tab gets its own :class:`LabelSession`, built in ``on_client_connect`` on ``client.gui`` (never
the shared ``server.gui``). A session shows no pair until the person gives a name (the labeler
id its answers are stored under) or, on an invite-only labeler, an invite. The session saves
either in the browser's storage and asks for it when a tab connects (:meth:`LabelSession.recall`):
a reload, a new tab and a restarted server know the person before showing anything. Before that
the session has a one-off ``unnamed-<random>`` id that never labels, so no generated identity is
ever reused.
Viser runs callbacks on a thread pool, so all session state sits behind ``self._lock``.

Each shown query gets a fresh *token* and freshly created answer buttons bound to it; a click whose
token is not the current one (a double click, a click racing a new query) does nothing. The label is
committed to the store before the next query is leased and shown.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import viser

from dip_core.store import Query, StoreError
from labeler.clips import PairFrames
from labeler.context import SessionContext
from labeler.header import ENDED, MIRROR, PHASE_HEADLINES, RESEARCH_BUTTON, header_html
from labeler.names import check_name, generated_id
from labeler.page_script import (
    ANSWERS,
    INVITE_BUTTON,
    INVITE_FIELD,
    INVITE_STORAGE_KEY,
    NAME_BUTTON,
    NAME_FIELD,
    NAME_STORAGE_KEY,
    REVEAL_BUTTON,
    SHORTCUT_HELP,
    UNDO_BUTTON,
    page_script_html,
)
from labeler.player import AUTO_PAUSE_LOOPS, BASE_FPS, SLIDER_EVERY_S, SPEEDS, clip_html
from labeler.status import researcher_markdown, status_markdown
from labeler.viewlog import ViewRecord

logger = logging.getLogger(__name__)

ANSWER_GUARD_S = 0.3
"""A new pair takes no answer in its first 0.3 s: the second click of a double click (~100-200 ms
apart at human speed) must not answer a pair the person has not seen."""
FAREWELL_TIMEOUT_S = 3.0
"""How long a stopping server waits for a tab to confirm it has the last message."""
MAIN_WIDTH_PX, STATUS_WIDTH_PX = 2200, 1000
"""Widths asked for the left panel (clips and answers) and the status panel on the right: more
than any screen, so Viser shares the window between them in this ratio (at 1280 px: ~800 and
~360) and keeps only its minimum strip of 3-D viewport, which the page draws as a gutter."""


@dataclasses.dataclass
class Shown:
    """The query on screen."""

    query: Query
    token: int
    flipped: bool
    frames: PairFrames
    shown_at: float
    auto_revealed: bool = False
    shown_monotonic: float = dataclasses.field(default_factory=time.monotonic)
    """When the pair appeared (monotonic clock), for the answer guard."""


class LabelSession:
    """The GUI and state of one tab (see the module docstring)."""

    def __init__(self, ctx: SessionContext, client: viser.ClientHandle) -> None:
        self.ctx = ctx
        self.client = client
        self.labeler_id = generated_id()
        """Until the person gives a name: a one-off id that never labels (no pair is shown)."""
        self.identified = False
        """Whether the person gave a name; nobody answers before that."""
        self._invite: str | None = None
        """Invite-only: the token this person came in with (checked again at each answer)."""
        self._lock = threading.RLock()
        self._token = 0
        self._shown: Shown | None = None
        self._per_query: list = []
        self._playing = True
        self._position = self._played = 0.0
        self._auto_paused = False
        self._last_tick = time.monotonic()
        self._slider_at = 0.0
        self._closed = False
        self._last_feedback = ""
        self.dropped_clicks = 0
        """Clicks that answered nothing: meant for a pair no longer shown, or too soon."""
        self._phase_note = ""
        """Where the run stands, when no further reward round will use new answers."""
        self._phase = "training"
        """The run's phase as the metrics file last said (``run/phase``)."""
        self._ended: str | None = None
        """Once the server is stopping: what the page says instead of a pair."""
        self._build()

    # ------------------------------------------------------------------ layout

    def _build(self) -> None:
        gui = self.client.gui
        gui.configure_theme(show_share_button=False, control_width="large", show_logo=False)
        gui.main_panel.dock_left()
        gui.main_panel.set_width(MAIN_WIDTH_PX)
        question = self.ctx.question
        gui.add_markdown(f"**DIP-RL labeler**: {question[:1].lower()}{question[1:]}")
        invites = self.ctx.invites
        gui.add_html(
            f'<div class="dip-keys" style="font-size:0.85em;color:#555">{SHORTCUT_HELP}</div>'
            + page_script_html(invites)
        )
        if invites:
            self.gui_name = gui.add_text(
                INVITE_FIELD, initial_value="", hint="From your invite link (filled in for you)"
            )
            self.gui_set_name = gui.add_button(INVITE_BUTTON, color="gray")
            self.gui_set_name.on_click(self._on_invite)
        else:
            self.gui_name = gui.add_text(
                NAME_FIELD, initial_value="", hint="Your name: your answers are stored under it"
            )
            self.gui_set_name = gui.add_button(NAME_BUTTON, color="gray")
            self.gui_set_name.on_click(self._on_rename)
        self.gui_header = gui.add_html("")
        self.gui_clip = gui.add_html("")
        # The per-query buttons' place (no box of its own: the answers people press are under
        # the clips); shown once the person is known, playback only while a pair is shown.
        self.gui_answers = gui.add_folder(None, visible=False)
        self.gui_playback = gui.add_folder("Playback", visible=False)
        with self.gui_playback:
            self.gui_play = gui.add_button("Pause", color="gray")
            self.gui_frame = gui.add_slider("Frame", min=1, max=2, step=1, initial_value=1)
            self.gui_speed = gui.add_dropdown("Speed", tuple(SPEEDS), initial_value="1x")
        self.gui_play.on_click(self._on_play)
        self.gui_frame.on_update(self._on_seek)
        self.gui_speed.on_update(self._on_speed)
        self._build_status_panel()

    def _build_status_panel(self) -> None:
        gui = self.client.gui
        panel = gui.add_panel()
        self._status_tab = panel.add_tab("Status")
        with self._status_tab:
            self.gui_status = gui.add_markdown("")
            # A button, not a folder: a closed folder reads as an empty text box.
            self.gui_research_toggle = gui.add_button(RESEARCH_BUTTON[False], color="gray")
            self.gui_research_toggle.on_click(self._on_research)
            self.gui_research = gui.add_markdown("", visible=False)
        self.gui_plot: viser.GuiUplotHandle | None = None
        """The training run's metric per episode; made by a periodic refresh, not while the
        page is first drawn (:meth:`refresh_status`)."""
        panel.dock_right()
        panel.set_width(STATUS_WIDTH_PX)

    def _make_plot(self) -> viser.GuiUplotHandle:
        metric = self.ctx.metric
        with self._status_tab:
            return self.client.gui.add_uplot(
                data=(np.zeros(1), np.zeros(1)),
                series=({"label": "episode"}, {"label": metric, "stroke": "#2f9e44", "width": 2}),
                title=f"{metric.capitalize()} per training episode",
                scales={"x": {"time": False}},
                axes=({"label": "episode"}, {"label": metric}),
                aspect=1.6,
            )

    # ------------------------------------------------------------------ queries

    def show_next(self) -> None:
        """Lease the next query for this labeler and show it (or the empty state)."""
        with self._lock:
            if self._closed:
                return
            if not self.identified:
                self._show(None)
                return
            try:
                query = self.ctx.store.next_query(
                    self.labeler_id, self.ctx.lease_seconds, with_clips=True
                )
            except StoreError as exc:
                logger.warning("next_query for %s failed: %s", self.labeler_id, exc)
                query = None
            self._show(query)

    def _show(self, query: Query | None) -> None:
        self._token += 1
        token = self._token
        flipped = False if query is None else self.ctx.flipped(self.labeler_id, query.pair_id)
        if query is None:
            self._shown = None
        else:
            first, second = (query.right, query.left) if flipped else (query.left, query.right)
            task = self.ctx.task()
            frames = PairFrames.build(
                first.clip, second.clip, first.actions, second.actions,
                () if task is None else task.action_names,
            )  # fmt: skip
            self._shown = Shown(query, token, flipped, frames, time.time())
            self._position = self._played = 0.0
            if self._auto_paused:  # only the person's own pause holds for the next pair
                self._playing, self._auto_paused = True, False
                self.gui_play.label = "Pause"
        with self.client.atomic():
            for handle in self._per_query:
                handle.remove()
            self._per_query = self._make_buttons(token)
            self._render_header()
            if self._shown is not None:
                self.gui_frame.max = max(len(self._shown.frames), 2)
                self._render_clip()
            else:
                self.gui_clip.content = ""
            self._set_visible(self.gui_answers, self.identified)
            self._set_visible(self.gui_playback, self._shown is not None)

    @staticmethod
    def _set_visible(handle, visible: bool) -> None:
        if handle.visible != visible:
            handle.visible = visible

    def _make_buttons(self, token: int) -> list:
        gui = self.client.gui
        made = []
        with self.gui_answers:
            if not self.identified:
                return made
            if self._shown is not None:
                for label, choice in ANSWERS:
                    # the two real answers stand out; equal and skip are secondary
                    secondary = choice in ("equal", "skip")
                    # Disabled until the guard has passed (``tick`` enables them), so the
                    # browser drops a double click's second click however slow the server is.
                    # The page hides them behind the buttons under the clips, which press them.
                    button = gui.add_button(
                        label, color="gray" if secondary else None, disabled=True
                    )
                    button.on_click(self._answer_callback(token, choice))
                    made.append(button)
                if self._shown.query.auto_choice is not None:
                    reveal = gui.add_button(REVEAL_BUTTON, color="gray")
                    reveal.on_click(self._guarded(token, self._reveal_auto))
                    made.append(reveal)
            undo = gui.add_button(UNDO_BUTTON, color="gray")
            undo.on_click(self._guarded(token, self._undo))
            made.append(undo)
        return made

    def _guarded(self, token: int, action: Callable[[], None]) -> Callable[[object], None]:
        """A click handler that runs ``action`` only while ``token`` is the current query."""

        def handler(_event: object) -> None:
            with self._lock:
                if token == self._token and not self._closed:
                    action()
                else:
                    self.dropped_clicks += 1

        return handler

    def _answer_callback(self, token: int, choice_shown: str) -> Callable[[object], None]:
        return self._guarded(token, lambda: self._answer(choice_shown))

    # ------------------------------------------------------------------ answers

    def _answer(self, choice_shown: str) -> None:
        shown = self._shown
        if shown is None or choice_shown not in MIRROR:
            return
        if time.monotonic() - shown.shown_monotonic < ANSWER_GUARD_S:
            self.dropped_clicks += 1  # e.g. the second click of a double click
            return
        if self.ctx.invites and self.ctx.store.invitee(self._invite) != self.labeler_id:
            self._leave("Your invite was revoked or replaced: this answer was not recorded.")
            return
        choice = MIRROR[choice_shown] if shown.flipped else choice_shown
        answered_at = time.time()
        try:
            label_id = self.ctx.store.submit_label(
                shown.query.pair_id,
                choice,
                source="human",
                labeler_id=self.labeler_id,
                shown_at=shown.shown_at,
                answered_at=answered_at,
            )
        except StoreError as exc:  # e.g. the lease expired and another labeler took the pair
            logger.info("label refused for %s: %s", self.labeler_id, exc)
            self.client.add_notification(
                "Not recorded", "This pair was taken by another labeler.", auto_close_seconds=4
            )
            self.show_next()
            return
        self._log_view(shown, label_id, choice_shown, choice, answered_at)
        self._last_feedback = self._feedback(shown, choice_shown)
        self.show_next()
        self.refresh_status()

    def _log_view(
        self, shown: Shown, label_id: int, choice_shown: str, choice: str, answered_at: float
    ) -> None:
        demo = shown.query.demo_side
        demo_shown = None if demo is None else (MIRROR[demo] if shown.flipped else demo)
        self.ctx.views.append(
            ViewRecord(
                label_id=label_id,
                pair_id=shown.query.pair_id,
                labeler=self.labeler_id,
                kind=shown.query.kind,
                flipped=shown.flipped,
                demo_shown=demo_shown,
                choice_shown=choice_shown,
                choice=choice,
                auto_revealed=shown.auto_revealed,
                shown_at=shown.shown_at,
                answered_at=answered_at,
            )
        )

    def _feedback(self, shown: Shown, choice_shown: str) -> str:
        text = f"Recorded for pair {shown.query.pair_id}: {choice_shown}"
        auto = shown.query.auto_choice
        if auto is not None:
            auto_shown = MIRROR[auto] if shown.flipped else auto
            verdict = "agree" if auto_shown == choice_shown else "disagree"
            text += f" (auto label: {auto_shown}, the demo side; you {verdict})"
        return text

    def _undo(self) -> None:
        if self.ctx.invites and self.ctx.store.invitee(self._invite) != self.labeler_id:
            self._leave("Your invite was revoked or replaced: nothing was undone.")
            return
        undone = self.ctx.store.undo_last(self.labeler_id, lease_seconds=self.ctx.lease_seconds)
        self._last_feedback = (
            "Undone: the pair is shown again." if undone is not None else "Nothing to undo."
        )
        self.show_next()
        self.refresh_status()

    def _reveal_auto(self) -> None:
        shown = self._shown
        if shown is None:
            return
        shown.auto_revealed = True
        for handle in [h for h in self._per_query if getattr(h, "label", None) == REVEAL_BUTTON]:
            handle.remove()  # its button under the clips hides itself with it
            self._per_query.remove(handle)
        self._render_header()

    # ------------------------------------------------------------------ rendering

    def _render_header(self) -> None:
        self.gui_header.content = header_html(
            feedback=self._last_feedback, phase_note=self._phase_note, ended=self._ended,
            identified=self.identified, invites=self.ctx.invites, shown=self._shown,
        )  # fmt: skip

    def _render_clip(self) -> None:
        """Draw the shown pair at the current step, playing or held (:mod:`labeler.player`)."""
        shown = self._shown
        if shown is None:
            return
        fps = BASE_FPS * SPEEDS.get(self.gui_speed.value, 1.0)
        self.gui_clip.content = clip_html(
            shown.frames, pair_id=shown.query.pair_id, position=self._position,
            playing=self._playing, fps=fps, reveal=shown.query.auto_choice is not None,
        )  # fmt: skip
        self._slider_at = time.monotonic()
        self.gui_frame.value = shown.frames.clamp(int(self._position)) + 1

    def tick(self, now: float) -> None:
        """Advance playback (called by the server's player thread)."""
        if not self._lock.acquire(blocking=False):
            return  # an answer is being handled; skip this tick
        try:
            elapsed, self._last_tick = now - self._last_tick, now
            shown = self._shown
            if shown is not None and now - shown.shown_monotonic >= ANSWER_GUARD_S:
                for handle in self._per_query:
                    if handle.disabled:
                        handle.disabled = False
            if shown is None or not self._playing or self._closed:
                return
            steps = elapsed * BASE_FPS * SPEEDS.get(self.gui_speed.value, 1.0)
            self._position = (self._position + steps) % len(shown.frames)
            self._played += steps
            if self._played >= AUTO_PAUSE_LOOPS * len(shown.frames):  # rewound, held
                self._playing, self._auto_paused, self._position = False, True, 0.0
                self.gui_play.label = "Play"
                self._render_clip()
            elif now - self._slider_at >= SLIDER_EVERY_S:  # the page plays the clip itself
                self._slider_at = now
                self.gui_frame.value = int(self._position) + 1
        finally:
            self._lock.release()

    # ------------------------------------------------------------------ controls

    def _on_play(self, _event: object) -> None:
        with self._lock:
            self._playing, self._auto_paused, self._played = not self._playing, False, 0.0
            self.gui_play.label = "Pause" if self._playing else "Play"
            self._last_tick = time.monotonic()
            self._render_clip()

    def _on_speed(self, _event: object) -> None:
        with self._lock:
            self._render_clip()

    def _on_seek(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return  # our own update from the player
        with self._lock:
            if self._shown is None:
                return
            self._playing = self._auto_paused = False
            self.gui_play.label = "Play"
            self._position = float(self.gui_frame.value - 1)
            self._render_clip()

    def _on_research(self, _event: object) -> None:
        with self._lock:
            shown = not self.gui_research.visible
            self.gui_research.visible = shown
            self.gui_research_toggle.label = RESEARCH_BUTTON[shown]

    def _on_rename(self, _event: object) -> None:
        with self._lock:
            try:
                name = check_name(self.gui_name.value.strip())
            except ValueError as exc:
                self.client.add_notification("Name not changed", str(exc), color="red")
                # the name in use, or nothing: a tab's generated id is never offered as a name
                self.gui_name.value = self.labeler_id if self.identified else ""
                return
            if name == self.labeler_id and self.identified:
                return
            self.ctx.store.release(self.labeler_id)
            self.labeler_id = name
            self.identified = True
            self.client.local_storage.set_item(NAME_STORAGE_KEY, name)
            self.show_next()
            self.refresh_status()

    def recall(self, saved: str | None) -> None:
        """Identify a returning person from what their browser saved (:func:`saved_identity`:
        the name or invite token this server or an earlier one stored), before anything is
        shown."""
        if saved is None:
            return
        key = INVITE_STORAGE_KEY if self.ctx.invites else NAME_STORAGE_KEY
        with self._lock:
            if self.identified:  # the person was quicker
                return
            if self.ctx.invites:
                name = self.ctx.store.invitee(saved)
                if name is None:
                    self.client.local_storage.remove_item(key)
                    return
                self.labeler_id, self._invite = name, saved
            else:
                try:
                    self.labeler_id = check_name(saved)
                except ValueError:
                    return
            self.identified = True
            self.gui_name.value = "" if self.ctx.invites else self.labeler_id

    def _on_invite(self, _event: object) -> None:
        with self._lock:
            token = self.gui_name.value.strip()
            self.gui_name.value = ""  # the code is a secret: not left on screen
            if self.identified and token in ("", self._invite):
                return  # the page pressed again while the answer was on its way
            name = self.ctx.store.invitee(token)
            if name is None:
                self._leave("This invite is not valid (revoked or replaced); ask for a new link.")
                return
            if name != self.labeler_id:
                self.ctx.store.release(self.labeler_id)
            self.labeler_id, self._invite, self.identified = name, token, True
            self.client.local_storage.set_item(INVITE_STORAGE_KEY, token)
            self.show_next()
            self.refresh_status()

    def _leave(self, why: str) -> None:
        """Invite-only: stop labelling here (no pair, no buttons) and say why."""
        self.client.add_notification("Not admitted", why, color="red", auto_close_seconds=8)
        if self.identified:
            self.ctx.store.release(self.labeler_id)
        self.client.local_storage.remove_item(INVITE_STORAGE_KEY)
        self.identified, self._invite = False, None
        self.labeler_id = generated_id()
        self._show(None)

    # ------------------------------------------------------------------ status and lifetime

    def refresh_status(self, plot: bool = True) -> None:
        """Redraw the status panel from the store and the metrics file. ``plot=False`` (a tab
        just connected) leaves the episode plot to the next periodic refresh: drawing a plot
        (Viser's uPlot) made a returning labeller's first pair appear ~90 ms later."""
        training = self.ctx.metrics.poll() if self.ctx.metrics is not None else None
        person = self.ctx.person_counts(self.labeler_id)
        stats = self.ctx.stats()
        # a tab's generated id is never shown: it is nobody's name
        text = status_markdown(
            self.labeler_id if self.identified else None, person, stats, training
        )
        research = researcher_markdown(stats, training)
        phase_note = "" if training is None else PHASE_HEADLINES.get(training.phase, "")
        with self._lock:
            if self._closed:
                return
            self._phase = "training" if training is None else training.phase
            self.gui_status.content = text
            self.gui_research.content = research
            if phase_note != self._phase_note:
                self._phase_note = phase_note
                self._render_header()
            logs = training.episode_returns if training is not None else ()
            if len(logs) >= 2 and (plot or self.gui_plot is not None):
                if self.gui_plot is None:
                    self.gui_plot = self._make_plot()
                x = np.arange(1, len(logs) + 1, dtype=np.float64)
                self.gui_plot.data = (x, np.asarray(logs, np.float64))

    def poll(self) -> None:
        """Periodic work: show a query if idle, renew a lease that is getting old."""
        with self._lock:
            if self._closed or not self.identified:
                return
            shown = self._shown
            if shown is None:
                query = self.ctx.store.next_query(
                    self.labeler_id, self.ctx.lease_seconds, with_clips=True
                )
                if query is not None:  # idle tabs keep their buttons until a pair arrives
                    self._show(query)
            elif time.time() > shown.query.lease_expires - self.ctx.lease_seconds / 2:
                renewed = self.ctx.store.next_query(
                    self.labeler_id, self.ctx.lease_seconds, with_clips=True
                )
                if renewed is None or renewed.pair_id != shown.query.pair_id:
                    self._show(renewed)
                else:
                    shown.query = renewed

    def farewell(self) -> bool:
        """The server is stopping: put on the page that it has gone and why (:data:`ENDED`: the
        run finished, or the labeler was stopped), with no pair and no buttons, and wait until
        the browser has it: a round trip through its storage, answered after every message sent
        before it. Then the page keeps saying so once the connection is gone, not only that the
        server cannot be reached. ``False`` if the tab did not answer in time."""
        with self._lock:
            if self._closed:
                return False
            self._ended = ENDED["finished" if self._phase == "finished" else "stopped"]
            self._shown = None
            with self.client.atomic():
                for handle in self._per_query:
                    handle.remove()
                self._per_query = []
                self.gui_clip.content = ""
                self._render_header()
                self._set_visible(self.gui_answers, False)
                self._set_visible(self.gui_playback, False)
            self._closed = True
        key = INVITE_STORAGE_KEY if self.ctx.invites else NAME_STORAGE_KEY
        try:
            self.client.local_storage.get_item(key, timeout=FAREWELL_TIMEOUT_S)
        except (RuntimeError, TimeoutError):
            return False
        return True

    def close(self) -> None:
        """The tab went away: release its lease so another labeler can take the pair."""
        with self._lock:
            self._closed = True
            labeler_id = self.labeler_id
        try:
            self.ctx.store.release(labeler_id)
        except StoreError as exc:
            logger.warning("release for %s failed: %s", labeler_id, exc)
