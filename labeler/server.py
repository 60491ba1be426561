"""The labeler's web server: a Viser app serving one labeling session per browser tab.

Two ways to run it, with the same behaviour (the store file is the only channel to the trainer):

* its own process, against a store another process writes::

      dip-rl label --store runs/exp1/store.sqlite [--host 127.0.0.1] [--port 8080] \
          [--metrics runs/exp1/metrics.jsonl]

* inside a training process, in background threads::

      from labeler.server import LabelerServer

      labeler = LabelerServer("runs/exp1/store.sqlite", metrics_path="runs/exp1/metrics.jsonl")
      labeler.start()          # returns at once; prints and returns the URL
      try:
          train(...)           # the trainer keeps writing pairs to the same store file
      finally:
          labeler.stop()       # releases every tab's lease, stops the web server

  ``LabelerServer`` opens its own :class:`~dip_core.store.PreferenceStore` on the path, so the
  trainer keeps its own store object; SQLite (WAL) handles the two connections. ``start()`` is
  also usable as a context manager (``with LabelerServer(...) as labeler:``).

The server binds 127.0.0.1 unless another host is asked for, and hides Viser's share button (the
only feature that would reach the internet). On any other address it is invite-only: Viser
binds a free loopback port and :class:`~labeler.gate.InviteGate` serves the address, admitting
only requests with a valid invite token (``dip-rl invite NAME --store ...``); each person is
who their invite says. The loopback port answers only requests carrying a secret the gate adds
(:mod:`labeler.upstream`), so no listening socket serves anything without an invite. ``port=0`` takes a free port (see :attr:`url`); a
port in use makes Viser try the next ones. One background thread plays every tab's clips
(10 frames/s at 1x), and every ``poll_seconds`` refreshes status panels, shows new pairs to idle
tabs and renews leases held by tabs left open. What the status panel reads from the metrics
file is listed in :mod:`labeler.metrics`; how each pair was displayed (mirrored or not, for
position-bias analysis) goes to ``<store>.views.jsonl`` (:mod:`labeler.viewlog`).
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import viser

from dip_core.store import PreferenceStore
from dip_core.store.urls import display, is_url
from dip_core.task import TaskSpec
from labeler.context import SessionContext
from labeler.gate import InviteGate, is_loopback
from labeler.metrics import MetricsTail
from labeler.names import saved_identity
from labeler.session import LabelSession
from labeler.upstream import start_viser
from labeler.viewlog import ViewLog, views_path

logger = logging.getLogger(__name__)

TICK_SECONDS = 0.05
"""Player resolution (frames advance at BASE_FPS x speed; 20 ticks/s suffice for 10 fps)."""


class LabelerServer:
    """The labeler web UI on a preference store (see the module docstring).

    Args:
        store_path: the run's preference store file (created if missing), or a
            ``postgresql://`` URL.
        host: interface to bind; ``127.0.0.1`` (this machine only) by default.
        port: TCP port; 0 picks a free one.
        metrics_path: the run's metrics JSONL (optional): reward-model accuracy on human labels,
            last retraining time and logs per training episode for the status panel.
        lease_seconds: how long a shown pair stays reserved for its tab (renewed while open).
        poll_seconds: period of status refresh, idle-tab polling and lease renewal.
        seed: seed of the generator that picks which side each pair is displayed on.
        task: the task record to write into the store (a training run's own labeler, which may
            start before the run writes it); otherwise the store's own record is shown.
        invites: admit only people with an invite link (:mod:`labeler.gate`); ``None``: on for
            any address but loopback.
    """

    def __init__(
        self,
        store_path: str | Path,
        host: str = "127.0.0.1",
        port: int = 8080,
        metrics_path: str | Path | None = None,
        *,
        lease_seconds: float = 300.0,
        poll_seconds: float = 2.0,
        seed: int | None = None,
        create: bool = False,
        task: TaskSpec | None = None,
        invites: bool | None = None,
    ) -> None:
        self.task = task
        self.invites = not is_loopback(host) if invites is None else bool(invites)
        self.store_path = store_path if is_url(store_path) else Path(store_path)
        self.store_shown = display(store_path) if is_url(store_path) else str(store_path)
        """The store as messages name it (a URL without its password)."""
        self.create = create
        """Start a new store if none exists (a training run's own labeler); else refuse."""
        self.host = host
        self.port = int(port)
        self.metrics_path = None if metrics_path is None else Path(metrics_path)
        self.lease_seconds = float(lease_seconds)
        self.poll_seconds = float(poll_seconds)
        self.seed = seed
        self._server: viser.ViserServer | None = None
        self._ctx: SessionContext | None = None
        self._sessions: dict[int, LabelSession] = {}
        self._sessions_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._gate: InviteGate | None = None

    @property
    def url(self) -> str:
        """``http://host:port`` of the running server (the gate's, when invite-only)."""
        if self._server is None:
            raise RuntimeError("LabelerServer is not running; call start() first")
        if self._gate is not None:
            return f"http://{self._gate.host}:{self._gate.port}"
        return f"http://{self._server.get_host()}:{self._server.get_port()}"

    def start(self) -> str:
        """Open the store, start the web server and the player thread; return the URL."""
        if self._server is not None:
            return self.url
        store = PreferenceStore.open(self.store_path, create=self.create)
        if self.task is not None:
            store.set_task(self.task)
        task = store.task()
        metric = "logs" if task is None else task.metric
        self._ctx = SessionContext(
            store=store,
            views=ViewLog(views_path(self.store_path)),
            metrics=None if self.metrics_path is None else MetricsTail(self.metrics_path, metric),
            rng=np.random.default_rng(self.seed),
            rng_lock=threading.Lock(),
            lease_seconds=self.lease_seconds,
            invites=self.invites,
        )
        if self.invites:
            # Viser on loopback, answering the gate only (a secret of this process's); the
            # gate serves the address asked for
            secret = secrets.token_urlsafe(32)
            server = start_viser("127.0.0.1", 0, secret)
            self._gate = InviteGate(
                store.invitee, self.host, self.port, server.get_port(), upstream_secret=secret
            )
            self._gate.start()
        else:
            server = start_viser(self.host, self.port)
        server.gui.configure_theme(show_share_button=False, control_width="large")
        server.scene.set_up_direction("+z")
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self._server = server
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="labeler-player", daemon=True)
        self._thread.start()
        if self.invites:
            active = sum(r.active for r in store.invites())
            print(f"labeler: invite-only at {self.url} (store {self.store_shown}); {active} active"
                  " invite(s): give each person their link (dip-rl invite NAME --store"
                  f" {self.store_shown} --url {self.url})", flush=True)  # fmt: skip
        else:
            print(f"labeler: open {self.url} (store {self.store_shown})", flush=True)
        return self.url

    def stop(self) -> None:
        """Tell every open tab the labeler is going (and whether the run finished), release
        their leases, stop the web server and close the store (idempotent)."""
        if self._server is None:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._sessions_lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()

        def farewell(session: LabelSession) -> bool:
            try:  # the run's last phase, then the page told the server is going, and why
                session.refresh_status()
                return session.farewell()
            except Exception:
                logger.exception("labeler: farewell to %s failed", session.labeler_id)
                return False

        with ThreadPoolExecutor(8, thread_name_prefix="labeler-farewell") as pool:
            told = sum(pool.map(farewell, sessions))
        for session in sessions:
            session.close()
        if sessions:
            print(f"labeler: stopped; {told} of {len(sessions)} open tab(s) told so", flush=True)
        if self._gate is not None:
            self._gate.stop()
            self._gate = None
        self._server.stop()
        self._server = None
        assert self._ctx is not None
        self._ctx.store.close()
        self._ctx = None

    def __enter__(self) -> LabelerServer:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        assert self._ctx is not None
        # Ask the browser whom it remembers while the page is built (a round trip saved).
        with ThreadPoolExecutor(1, thread_name_prefix="labeler-recall") as pool:
            saved = pool.submit(saved_identity, client, self._ctx.invites)
            session = LabelSession(self._ctx, client)
            with self._sessions_lock:
                self._sessions[client.client_id] = session
            session.recall(saved.result())
        session.show_next()
        session.refresh_status(plot=False)  # the plot follows with the first periodic refresh

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._sessions_lock:
            session = self._sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def _loop(self) -> None:
        """Play clips every tick; refresh status and poll queues every ``poll_seconds``."""
        next_poll = time.monotonic() + self.poll_seconds
        while not self._stop.wait(TICK_SECONDS):
            now = time.monotonic()
            assert self._server is not None
            connected = self._server.get_clients()  # skip tabs already gone, not yet cleaned up
            with self._sessions_lock:
                sessions = [s for cid, s in self._sessions.items() if cid in connected]
            for session in sessions:
                session.tick(now)
            if now < next_poll:
                continue
            next_poll = now + self.poll_seconds
            for session in sessions:
                try:
                    session.poll()
                    session.refresh_status()
                except Exception:  # keep the player alive; the next poll retries
                    logger.exception("labeler: periodic refresh of %s failed", session.labeler_id)
