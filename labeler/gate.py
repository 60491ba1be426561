"""Invite-only access to the labeler: a gate in front of the Viser server for remote labellers.

When the labeler serves another address than loopback, Viser binds a free port on 127.0.0.1
(answering only requests that carry a secret the gate adds, :mod:`labeler.upstream`) and
:class:`InviteGate` listens on the public address. Every request must carry a valid invite
token (``dip_core.store.invites``): the link's ``?invite=TOKEN`` on the first visit, after which
the gate sets an HTTP-only cookie, or that cookie. Without one the gate answers ``403`` with a
line of text and nothing else: no page, no script, no websocket, so no clip and no label reaches
the visitor (a token that no invite has, or no longer has, gets a line saying so). With one, page requests are fetched from Viser and websocket messages relayed both
ways. Open connections are re-checked every ``recheck_seconds``: revoking an invite closes its
tabs, and such a tab, finding the gate's ``403`` while it tries to reconnect, reloads into
that line and stops (:mod:`labeler.page_script`). The token also identifies the person: the page hands it to its session, which asks the
store whose it is (:mod:`labeler.session`), so the name a label carries is the invite's.

The gate speaks plain HTTP; for use over the internet put it behind a TLS reverse proxy
(docs/labelling.md, "Remote labellers").
"""

from __future__ import annotations

import asyncio
import http
import http.client
import ipaddress
import logging
import threading
from collections.abc import Callable
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlsplit

import websockets
from websockets.asyncio.client import connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

logger = logging.getLogger(__name__)

COOKIE = "dip_invite"
QUERY = "invite"
REFUSAL = (
    b"This labeler is open by invitation only. Open the personal link you were given (it ends"
    b" in ?invite=...); ask the researcher for one (dip-rl invite NAME --store STORE).\n"
)
NOT_VALID = (
    b"This labeler is open by invitation only, and the invite this browser carries is no longer"
    b" valid: it was revoked, or replaced by a newer link. Ask the researcher for a new link"
    b" (dip-rl invite NAME --store STORE); every answer the labeler confirmed is stored.\n"
)
"""The refusal of a request that carries a token no invite has (any more)."""
_PASSED_HEADERS = ("Content-Type", "Content-Encoding", "Cache-Control", "Last-Modified", "ETag")
SECRET_HEADER = "X-Dip-Gate"
"""The request header that carries the gate's secret to the Viser server behind it
(:mod:`labeler.upstream`)."""
MAX_MESSAGE = 50 * 2**20
"""Largest websocket message relayed (Viser's own limit)."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine only (127.x, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: treat it as reachable from elsewhere
        return False


def request_token(request: Request) -> tuple[str | None, bool]:
    """The invite token a request carries and whether it came in the URL (not the cookie)."""
    query = parse_qs(urlsplit(request.path).query).get(QUERY)
    if query:
        return query[0], True
    jar = SimpleCookie()
    try:
        jar.load(request.headers.get("Cookie", ""))
    except Exception:  # a malformed cookie header carries no token
        return None, False
    morsel = jar.get(COOKIE)
    return (morsel.value if morsel else None), False


class InviteGate:
    """Serves ``host:port``; admits requests whose token ``check`` maps to a name.

    Args:
        check: token -> the invitee's name, or ``None`` (e.g. ``PreferenceStore.invitee``).
        host, port: the public address (``port=0``: a free port, see :attr:`port`).
        upstream_port: the Viser server's port on 127.0.0.1.
        recheck_seconds: how often open websockets are checked against ``check``.
        upstream_secret: sent to Viser with every forwarded request
            (:data:`SECRET_HEADER`): the Viser server answers nothing else.
    """

    def __init__(
        self,
        check: Callable[[str], str | None],
        host: str,
        port: int,
        upstream_port: int,
        *,
        recheck_seconds: float = 5.0,
        upstream_secret: str | None = None,
    ) -> None:
        self.check = check
        self._upstream_headers = {} if upstream_secret is None else {SECRET_HEADER: upstream_secret}
        self.host, self.port = host, int(port)
        self.upstream_port = int(upstream_port)
        self.recheck_seconds = float(recheck_seconds)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stopped: asyncio.Event | None = None
        self.refused = 0
        """Requests turned away (no or an invalid token)."""

    def start(self) -> int:
        """Start serving in a background thread; return the bound port."""
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            try:
                asyncio.run(self._serve(ready))
            except BaseException as exc:  # reported to start() if it happens before ready
                failure.append(exc)
                ready.set()

        self._thread = threading.Thread(target=run, name="labeler-gate", daemon=True)
        self._thread.start()
        ready.wait()
        if failure:
            raise failure[0]
        return self.port

    def stop(self) -> None:
        """Stop serving and close every relayed connection."""
        if self._loop is not None and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._thread = None

    async def _serve(self, ready: threading.Event) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        async with serve(
            self._relay,
            self.host,
            self.port,
            process_request=self._process_request,
            select_subprotocol=lambda _conn, offered: offered[0] if offered else None,
            max_size=MAX_MESSAGE,
            compression=None,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            ready.set()
            await self._stopped.wait()

    def _name(self, token: str | None) -> str | None:
        return None if token is None else self.check(token)

    async def _process_request(self, _conn: ServerConnection, request: Request) -> Response | None:
        token, from_url = request_token(request)
        name = await asyncio.to_thread(self._name, token)
        if name is None:
            self.refused += 1
            return Response(
                http.HTTPStatus.FORBIDDEN,
                "Forbidden",
                Headers({"Content-Type": "text/plain; charset=utf-8", "Cache-Control": "no-store"}),
                REFUSAL if token is None else NOT_VALID,
            )
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return None  # accepted: _relay takes the connection
        response = await asyncio.to_thread(self._fetch, request)
        if from_url:
            response.headers["Set-Cookie"] = (
                f"{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict; Max-Age=31536000"
            )
        return response

    def _fetch(self, request: Request) -> Response:
        """The Viser server's answer to a page request (static files)."""
        conn = http.client.HTTPConnection("127.0.0.1", self.upstream_port, timeout=30)
        try:
            wanted = {k: request.headers[k] for k in ("Accept-Encoding",) if k in request.headers}
            wanted.update(self._upstream_headers)
            conn.request("GET", urlsplit(request.path).path or "/", headers=wanted)
            got = conn.getresponse()
            body = got.read()
            headers = Headers({k: v for k in _PASSED_HEADERS if (v := got.getheader(k))})
            return Response(got.status, got.reason, headers, body)
        finally:
            conn.close()

    async def _relay(self, browser: ServerConnection) -> None:
        """Relay one admitted websocket to Viser until either side closes or the invite goes."""
        token, _ = request_token(browser.request)
        protocols = [browser.subprotocol] if browser.subprotocol else None
        async with connect(
            f"ws://127.0.0.1:{self.upstream_port}{urlsplit(browser.request.path).path}",
            subprotocols=protocols,
            additional_headers=self._upstream_headers,
            max_size=MAX_MESSAGE,
            compression=None,
            open_timeout=30,
        ) as viser_side:

            async def pump(src, dst) -> None:
                try:
                    async for message in src:
                        await dst.send(message)
                except websockets.ConnectionClosed:
                    pass

            async def watch() -> None:
                while await asyncio.to_thread(self._name, token) is not None:
                    await asyncio.sleep(self.recheck_seconds)
                logger.info("labeler gate: an invite was revoked; closing its tab")

            tasks = [
                asyncio.create_task(pump(browser, viser_side)),
                asyncio.create_task(pump(viser_side, browser)),
                asyncio.create_task(watch()),
            ]
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in tasks:
                task.cancel()
            await browser.close()
