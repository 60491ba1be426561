"""Where a preference store lives: a SQLite file path or a ``postgresql://`` URL, and how every
message shows a URL (its password masked, whatever the scheme)."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import quote, unquote, urlsplit

from dip_core.store.records import StoreError

URL_SCHEMES = ("postgresql", "postgres")


def is_url(location: object) -> bool:
    """Whether ``location`` names a PostgreSQL database (``postgresql://...``)."""
    return isinstance(location, str) and location.split("://", 1)[0] in URL_SCHEMES


def parse_location(text: str) -> str | Path:
    """A ``--store`` value: a ``postgresql://`` URL (kept as text) or a SQLite file path."""
    if "://" in text and not is_url(text):
        raise StoreError(
            f"{display(text)}: --store takes a SQLite file path or a postgresql:// URL "
            "(postgresql://USER:PASSWORD@HOST:PORT/DATABASE), not a "
            f"{text.split('://', 1)[0]!r} URL"
        )
    if is_url(text):
        check_url(text)
        return text
    return Path(text)


def check_url(url: str) -> None:
    """Refuse a ``postgresql://`` URL that names no database (the server would pick one named
    after the user, which is seldom what was meant) or whose password would be cut short."""
    reserved = reserved_in_password(url)
    if reserved is not None:
        raise StoreError(
            f"{display(url)}: the password holds {reserved!r}, which ends a URL's password;"
            f" write it percent-encoded ({reserved!r} is {quote(reserved, safe='')})"
        )
    try:
        database = database_name(url)
    except ValueError as exc:  # e.g. an unencoded '[' in the password: "Invalid IPv6 URL"
        raise StoreError(
            f"{display(url)}: not a URL that can be read ({exc}); write any of"
            " @ / ? # [ ] in the user name or password percent-encoded (e.g. '[' is %5B)"
        ) from None
    if database == "" and "dbname=" not in url.partition("?")[2]:
        raise StoreError(
            f"{display(url)}: the URL names no database; add one after the host, as in"
            " postgresql://USER:PASSWORD@HOST:PORT/DATABASE (create it first with createdb"
            " DATABASE)"
        )


def _password_span(url: str) -> tuple[int, int] | None:
    """Where the password of ``scheme://user:password@host...`` lies in ``url`` (None: it has
    none). Read generously, so that a password written with characters a URL reserves (``@``,
    ``/``, ``?``, ``#``, unencoded) is still all of it. It runs from the first ``:`` after the
    user to an ``@`` that a host follows (text up to the next ``/``, ``?``, ``#`` or the end
    that holds no ``@``): of those that leave a password at all, the last that leaves one with
    no ``/`` in it (a ``/`` after the host starts the path, whose query may hold an ``@``), else
    the first."""
    scheme = url.find("://")
    if scheme < 0:
        return None
    start = scheme + 3
    colon = url.find(":", start)
    if colon < 0 or any(c in url[start:colon] for c in "@/?#"):
        return None  # no colon in the user part: no password (a ':' later is host:port)
    slash = url.find("/", colon)
    first_at = url.find("@", colon)
    if first_at < 0 or (slash >= 0 and url[colon + 1 : slash].isdigit() and first_at > slash):
        return None  # host:port/..., an '@' only in the path or query
    hosts = []  # each '@' that a host follows
    at = first_at
    while at >= 0:
        if "@" not in re.split(r"[/?#]", url[at + 1 :], maxsplit=1)[0]:
            hosts.append(at)
        at = url.find("@", at + 1)
    some = [a for a in hosts if a > colon + 1] or hosts  # an empty password only if nothing else
    plain = [a for a in some if "/" not in url[colon + 1 : a]]
    return colon + 1, (plain[-1] if plain else some[0])


def display(url: str) -> str:
    """The URL with its password written ``***``: how every message shows a store URL (any
    scheme: a ``mysql://`` URL given by mistake is masked too)."""
    span = _password_span(url)
    if span is None or span[0] == span[1]:
        return url
    return f"{url[: span[0]]}***{url[span[1] :]}"


def scrub(text: str, url: str) -> str:
    """``text`` (e.g. a driver's error message about ``url``) with ``url`` shown by
    :func:`display` and its password, as written or percent-decoded, replaced by ``***``."""
    text = text.replace(url, display(url))
    span = _password_span(url)
    if span is None or span[0] == span[1]:
        return text
    password = url[span[0] : span[1]]
    for secret in sorted({password, unquote(password, errors="replace")}, key=len, reverse=True):
        if secret:
            text = text.replace(secret, "***")
    return text


def reserved_in_password(url: str) -> str | None:
    """A character of the password that the server's URL parser would cut it at (``@`` or
    ``/`` unencoded), or None: libpq would then take part of the password for the host or
    port, and could echo that part in its error."""
    span = _password_span(url)
    password = url[span[0] : span[1]] if span is not None else ""
    return next((c for c in "@/" if c in password), None)


def database_name(url: str) -> str:
    """The database a URL names ("" if none: the path after the host is empty)."""
    span = _password_span(url)
    if span is not None:  # read the rest without the password, which may hold '/' or '?'
        url = url[: span[0]] + url[span[1] :]
    return unquote(urlsplit(url).path.lstrip("/"))
