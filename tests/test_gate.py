"""Invite-only labeler: no page, script or websocket without a valid invite (raw HTTP and
websocket clients against a real server), revocation closes open connections, the CLI."""

from __future__ import annotations

import asyncio
import http.client
import ipaddress
import logging
import os
import time
from urllib.parse import urlsplit

import pytest
import websockets
from websockets.asyncio.client import connect

from dip_core.cli import main
from dip_core.store import PreferenceStore
from labeler.gate import COOKIE, is_loopback
from labeler.server import LabelerServer


@pytest.fixture
def served(tmp_path):
    path = tmp_path / "run.sqlite"
    with PreferenceStore.open(path) as store:
        token = store.invite("carol")
    server = LabelerServer(path, port=0, invites=True, poll_seconds=0.5)
    server.start()
    server._gate.recheck_seconds = 0.2
    yield server, token, path
    server.stop()


def _get(url: str, path: str, headers: dict[str, str] | None = None):
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    conn.request("GET", path, headers=headers or {})
    response = conn.getresponse()
    body = response.read()
    conn.close()
    return response, body


def _ws(url: str, cookie: str | None):
    parts = urlsplit(url)
    headers = {"Cookie": f"{COOKIE}={cookie}"} if cookie else None
    return connect(f"ws://{parts.hostname}:{parts.port}/", additional_headers=headers,
                   subprotocols=[f"viser-v{_viser_version()}"], open_timeout=30)  # fmt: skip


def _viser_version() -> str:
    import viser

    return viser.__version__


def test_without_a_valid_invite_nothing_is_served(served) -> None:
    server, token, _ = served
    for path, headers in (("/", None), ("/?invite=guess-guess-guess-guess", None),
                          ("/index.html", {"Cookie": f"{COOKIE}=nope"})):  # fmt: skip
        response, body = _get(server.url, path, headers)
        assert response.status == 403, path
        assert b"<html" not in body.lower() and b"invitation only" in body
        assert response.getheader("Set-Cookie") is None

    async def refused() -> None:
        with pytest.raises(websockets.InvalidStatus) as exc:
            async with _ws(server.url, None):
                pass
        assert exc.value.response.status_code == 403
        with pytest.raises(websockets.InvalidStatus):
            async with _ws(server.url, "forged"):
                pass

    asyncio.run(refused())
    assert server._gate.refused >= 5


def test_an_invite_link_admits_its_person_and_sets_a_cookie(served) -> None:
    server, token, _ = served
    response, body = _get(server.url, f"/?invite={token}")
    assert response.status == 200 and b"<html" in body.lower()
    cookie = response.getheader("Set-Cookie")
    assert cookie.startswith(f"{COOKIE}={token};") and "HttpOnly" in cookie
    # later requests (a reload, the page's files) come with the cookie alone
    again, same = _get(server.url, "/", {"Cookie": f"{COOKIE}={token}"})
    assert again.status == 200 and same == body and again.getheader("Set-Cookie") is None
    missing, _ = _get(server.url, "/no-such-file.js", {"Cookie": f"{COOKIE}={token}"})
    assert missing.status == 404  # Viser's answer, passed on

    async def admitted() -> bytes:
        async with _ws(server.url, token) as ws:
            return await asyncio.wait_for(ws.recv(), timeout=30)  # Viser's first messages

    assert len(asyncio.run(admitted())) > 0


def _listening_tcp() -> set[tuple[str, int]]:
    """(host, port) of every TCP socket this process listens on (from /proc: the sockets named
    in its file descriptors, looked up in the kernel's TCP tables)."""
    mine = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            mine.add(target[8:-1])
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            rows = [line.split() for line in f.readlines()[1:]]
        for row in rows:
            local, state, inode = row[1], row[3], row[9]
            if state != "0A" or inode not in mine:  # 0A: LISTEN
                continue
            address, port = local.split(":")
            raw = bytes.fromhex(address)
            # the kernel writes each 32-bit word of the address in host (little-endian) order
            packed = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            host = str(ipaddress.ip_address(packed))
            found.add(("127.0.0.1" if host in ("0.0.0.0", "::") else host, int(port, 16)))
    return found


def test_every_listening_port_refuses_a_visitor_without_an_invite(tmp_path, capfd, caplog) -> None:
    """Not only the gate: the Viser server behind it listens too (on loopback), and answers
    neither a page nor a websocket without the gate's secret; the terminal never names it."""
    path = tmp_path / "run.sqlite"
    with PreferenceStore.open(path) as store:
        token = store.invite("carol")
    caplog.set_level(logging.INFO)  # as a training run logs
    before = _listening_tcp()
    server = LabelerServer(path, port=0, invites=True, poll_seconds=0.5)
    server.start()
    try:
        ports = _listening_tcp() - before
        upstream = server._server.get_port()
        gate = int(urlsplit(server.url).port)
        assert {port for _, port in ports} == {gate, upstream}, ports
        admitted = set()
        for host, port in sorted(ports):
            url = f"http://{host}:{port}"
            for path_asked in ("/", "/index.html", "/?invite=guess-guess-guess-guess"):
                response, body = _get(url, path_asked)
                assert response.status == 403 and b"<html" not in body.lower(), (port, path_asked)
            if _get(url, f"/?invite={token}")[0].status == 200:
                admitted.add(port)

            async def refused(url=url, port=port) -> None:
                for cookie in (None, "forged", token):
                    try:
                        async with _ws(url, cookie) as ws:
                            await asyncio.wait_for(ws.recv(), timeout=30)
                    except websockets.InvalidStatus as exc:
                        assert exc.response.status_code == 403
                    else:
                        assert cookie == token and port == gate, (port, cookie)

            asyncio.run(refused())
        assert admitted == {gate}, "the invite opens the gate, and nothing else"
    finally:
        server.stop()
    printed = capfd.readouterr()
    assert f":{upstream}" not in printed.out + printed.err + caplog.text
    assert f":{gate}" in printed.out


def test_revoking_an_invite_closes_its_open_connection(served) -> None:
    server, token, path = served

    async def run() -> float:
        async with _ws(server.url, token) as ws:
            await asyncio.wait_for(ws.recv(), timeout=30)
            with PreferenceStore.open(path) as store:
                assert store.revoke("carol")
            t0 = time.monotonic()
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await asyncio.wait_for(ws.recv(), timeout=30)
            return time.monotonic() - t0

    # closed (the recv raised, well before its 30 s timeout): the gate rechecks its open
    # connections every few seconds
    assert asyncio.run(run()) < 25
    response, body = _get(server.url, f"/?invite={token}")
    assert response.status == 403 and b"no longer valid" in body, "the refusal says why"
    response, body = _get(server.url, "/dip-invite-check", {"Cookie": f"{COOKIE}={token}"})
    assert response.status == 403 and b"revoked, or replaced" in body
    assert b"no longer valid" not in _get(server.url, "/")[1], "no token: the plain refusal"


def test_loopback_stays_open_and_other_addresses_need_invites() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")
    assert not is_loopback("labeler.example.org")
    assert LabelerServer("x.sqlite", host="0.0.0.0").invites
    assert not LabelerServer("x.sqlite").invites


def test_invite_cli_creates_lists_and_revokes(tmp_path, capsys) -> None:
    path = tmp_path / "run.sqlite"
    PreferenceStore.open(path).close()
    assert main(["invite", "dana", "--store", str(path), "--url", "http://lab.example:8080/"]) == 0
    link = capsys.readouterr().out.strip().splitlines()[-1].strip()
    assert link.startswith("http://lab.example:8080/?invite=")
    token = link.split("invite=", 1)[1]
    with PreferenceStore.open(path) as store:
        assert store.invitee(token) == "dana"
    assert main(["invite", "--list", "--store", str(path)]) == 0
    listed = capsys.readouterr().out
    assert "dana" in listed and "active" in listed and token not in listed
    assert main(["invite", "--revoke", "dana", "--store", str(path)]) == 0
    assert main(["invite", "--revoke", "dana", "--store", str(path)]) == 2
    assert "no active invite" in capsys.readouterr().err
    assert main(["invite", "<b>", "--store", str(path)]) == 2  # not a labeler name
    assert main(["invite", "x", "--store", str(tmp_path / "missing.sqlite")]) == 2
