"""The labeler's Viser server, built quietly and, behind the invite gate, locked to the gate.

Viser always listens on a TCP port. On an invite-only labeler that port is on 127.0.0.1, and
without more it would serve the whole page and a websocket to anyone on the host, token or
not. :func:`start_viser` with a ``secret`` makes that port answer only requests that carry the
secret in the :data:`~labeler.gate.SECRET_HEADER` header: the gate (:mod:`labeler.gate`) adds it to every
request it forwards, and the secret lives in this process's memory only, so every listening
socket of the labeler refuses a visitor without an invite.

Viser has no request hook of its own. It starts its server with
``websockets.asyncio.server.serve`` (in its own thread, before ``ViserServer()`` returns);
while one is built here that function is wrapped so the server it starts checks the secret
before Viser's own handler sees the request (page files and websocket upgrades alike). If a
Viser version ever started its server another way the check would not be installed:
:func:`start_viser` then stops that server and raises rather than serve an open port.

Viser also prints a panel with its address when it starts, and its server logs the address
it listens on; neither is shown (the labeler prints the address people use, which behind the
gate is the gate's).
"""

from __future__ import annotations

import contextlib
import hmac
import http
import logging
import threading

import rich
import viser
import websockets.asyncio.server as ws_server

from labeler.gate import SECRET_HEADER

_REFUSAL = "This port serves the labeler's invite gate only.\n"
_QUIET = logging.getLogger(__name__ + ".websockets")
"""The Viser server's websockets logger: warnings only (its info lines name its address)."""
_QUIET.setLevel(logging.WARNING)
_building = threading.Lock()
"""One Viser server built at a time: the wrapped ``serve`` is the module's, for that while."""


def _checked(secret: str, inner):
    """A ``process_request`` that refuses requests without ``secret``, then runs ``inner``."""
    expected = secret.encode()

    def process_request(connection, request):
        given = request.headers.get(SECRET_HEADER, "").encode()
        if not hmac.compare_digest(given, expected):
            return connection.respond(http.HTTPStatus.FORBIDDEN, _REFUSAL)
        return None if inner is None else inner(connection, request)

    return process_request


@contextlib.contextmanager
def _servers_check(secret: str | None, started: list[int]):
    """While entered, servers started through ``websockets.asyncio.server.serve`` log quietly
    and, with ``secret``, check it; ``started`` counts them."""
    original = ws_server.serve

    def serve(*args, process_request=None, **kwargs):
        started.append(1)
        if secret is not None:
            process_request = _checked(secret, process_request)
        kwargs.setdefault("logger", _QUIET)
        return original(*args, process_request=process_request, **kwargs)

    ws_server.serve = serve
    try:
        yield
    finally:
        ws_server.serve = original


def start_viser(host: str, port: int, secret: str | None = None) -> viser.ViserServer:
    """A started Viser server on ``host:port`` (0: a free port), without its address panel;
    with ``secret``, one that refuses every request not carrying it (see the module
    docstring)."""
    started: list[int] = []
    console = rich.get_console()  # Viser prints its panel through rich's console
    with _building:
        quiet, console.quiet = console.quiet, True
        try:
            with _servers_check(secret, started):
                server = viser.ViserServer(host=host, port=port, verbose=False)
        finally:
            console.quiet = quiet
    if secret and not started:
        server.stop()
        raise RuntimeError(
            "this Viser version does not start its server through websockets' serve(), so the"
            " labeler cannot lock it to the invite gate; refusing to serve it"
        )
    return server
