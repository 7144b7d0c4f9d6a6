"""Who may use the TCP listener: a client that sends the token, or the web page's session cookie.

Scripts and slicers send the token in a header (``X-Api-Key`` or ``Authorization: Bearer``).
A browser cannot add that header to an ``EventSource`` or a download link, and the token must
never travel in a URL, so the page trades the token once (``POST /session``) for a cookie.
The cookie is an HMAC of the token: nothing to store, it survives a restart of the daemon,
and a new token invalidates every old cookie. It is ``HttpOnly`` (page scripts cannot read
it) and ``SameSite=Strict`` (other sites' pages do not send it). A state change made with
the cookie must also carry ``X-Requested-With: arxeld``, a header that a foreign page can only
send after a CORS preflight, which this server never grants.

The Unix socket needs none of this: access there is by group membership.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
import time
from collections import OrderedDict, deque
from typing import TYPE_CHECKING

from ..errors import HttpError

if TYPE_CHECKING:
    from .api import Request

COOKIE = "arxeld_session"
PAGE_HEADER = ("x-requested-with", "arxeld")
SAFE_METHODS = frozenset({"GET", "HEAD"})
# Wrong tokens from one address, in a header or at POST /session, before the listener answers
# 429 to that address: a guesser gets 10 tries a minute, a person who mistypes never notices,
# and a guesser elsewhere cannot lock the owner out. At most MAX_PEERS addresses are remembered.
MAX_FAILURES, FAILURE_WINDOW_S, MAX_PEERS = 10, 60.0, 1024


class Guesses:
    """Wrong tokens per client address over the last ``FAILURE_WINDOW_S``: one count for the
    header and the login, so a guesser cannot spend ten tries on each."""

    def __init__(self) -> None:
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()
        self._lock = threading.Lock()

    def _recent(self, peer: str, now: float) -> deque[float]:
        failures = self._failures.setdefault(peer, deque())
        self._failures.move_to_end(peer)
        while failures and now - failures[0] > FAILURE_WINDOW_S:
            failures.popleft()
        while len(self._failures) > MAX_PEERS:
            self._failures.popitem(last=False)
        return failures

    def check(self, peer: str, given: bytes, token: str) -> bool:
        """Whether ``given`` is ``token`` (in constant time), counting a wrong one against
        ``peer``; a 429 while ``peer`` has used up its tries, before comparing anything."""
        now = time.monotonic()
        with self._lock:
            failures = self._recent(peer, now)
            if len(failures) >= MAX_FAILURES:
                raise HttpError(429, f"{MAX_FAILURES} wrong tokens from this address in the last minute; "
                                "wait a minute and try again")
            if hmac.compare_digest(given, token.encode()):
                return True
            failures.append(now)
            return False


def _header_token(headers: dict[str, str]) -> str | None:
    """The token the request sends in a header, or None if it sends none."""
    given = headers.get("x-api-key")
    if given is None:
        scheme, _, value = headers.get("authorization", "").partition(" ")
        given = value.strip() if scheme.lower() == "bearer" else None
    return given


def session_value(token: str) -> str:
    """The cookie's value for ``token``: it proves the token was given, without being it."""
    return hmac.new(token.encode(), b"arxeld web session v1", hashlib.sha256).hexdigest()


def _sessions(headers: dict[str, str]) -> list[str]:
    """Every value of our cookie in the request: a page on another port of the same host can
    set one with a longer path, which the browser then sends first (cookies know no ports)."""
    values = []
    for part in headers.get("cookie", "").split(";"):
        name, sep, value = part.strip().partition("=")
        if sep and name == COOKIE:
            values.append(value)
    return values


def authorise(headers: dict[str, str], method: str, token: str, peer: str, guesses: Guesses) -> None:
    """Refuse a request on the TCP listener that has neither the token nor a valid session.
    A token in a header counts against ``peer``'s tries when it is wrong."""
    given = _header_token(headers)
    if given is not None and guesses.check(peer, given.encode("utf-8", "surrogatepass"), token):
        return
    valid = session_value(token).encode()
    if any(hmac.compare_digest(value.encode(), valid) for value in _sessions(headers)):
        if method not in SAFE_METHODS and headers.get(PAGE_HEADER[0]) != PAGE_HEADER[1]:
            raise HttpError(403, "a change made with the page's session needs the header X-Requested-With: arxeld")
        return
    raise HttpError(401, "this listener needs the daemon's token: X-Api-Key: <token> or "
                    "Authorization: Bearer <token> (the web page asks for it once)")


def refuse_foreign_page(headers: dict[str, str], method: str) -> None:
    """Refuse a change that a browser sends without the page's header, on every listener.

    A browser names the page a request comes from (``Origin``, ``Sec-Fetch-Site``); arxelctl
    and slicers send neither. Through an SSH tunnel to the Unix socket no token is asked,
    so without this any site the person visits could post a plain-text body to
    ``http://localhost:8750/printer/gcode``; the page itself always sends X-Requested-With.
    """
    if method in SAFE_METHODS or not ("origin" in headers or "sec-fetch-site" in headers):
        return
    if headers.get(PAGE_HEADER[0]) != PAGE_HEADER[1]:
        raise HttpError(403, "a change from a browser needs the header X-Requested-With: arxeld (the page sends it)")


def set_cookie(token: str | None) -> str:
    """The ``Set-Cookie`` value that logs the page in with ``token``, or out (None)."""
    value, age = (session_value(token), 400 * 24 * 3600) if token else ("", 0)
    return f"{COOKIE}={value}; Path=/; Max-Age={age}; HttpOnly; SameSite=Strict"


class Logins:
    """``POST /session``: the token for a cookie, with a cap on wrong guesses per address."""

    def __init__(self, guesses: Guesses) -> None:
        self.guesses = guesses

    def login(self, req: Request) -> str:
        """The Set-Cookie header for a right token; an HttpError for a wrong one.

        The body must be ``application/json``: a page of another site can send a plain-text
        body without asking, but not that type, so it cannot spend this address's tries.
        """
        if req.headers.get("content-type", "").split(";")[0].strip().lower() != "application/json":
            raise HttpError(415, "send the token as Content-Type: application/json")
        body = req.json()
        if set(body) != {"token"} or not isinstance(body["token"], str):
            raise HttpError(400, 'give {"token": "<the daemon\'s token>"}')
        token = req.listener_token
        if token is None:
            return set_cookie(None)  # the Unix socket: nothing to prove
        if self.guesses.check(req.peer, body["token"].encode("utf-8", "surrogatepass"), token):
            return set_cookie(token)
        raise HttpError(401, "wrong token: it is in the daemon's --token-file")
