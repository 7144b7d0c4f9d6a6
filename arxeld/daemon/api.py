"""The daemon's JSON API: HTTP/1.1 on a Unix socket, one request per connection.

Anyone in the daemon's group can connect, so the server assumes hostile clients. One
selector thread accepts connections and reads each request's head and body against
deadlines: an idle or slow client costs a file descriptor and a few bytes, never a thread,
and a flood of idle connections cannot starve ``arxelctl jobs``. Only complete requests go
to a small pool of worker threads. Upload bodies are streamed to a spool file, never held
in memory. Every answer, errors included, is a JSON object; the connection then closes. The
one exception is a stream (``GET /events``): its handler takes the socket over.
"""

from __future__ import annotations

import json
import os
import re
import selectors
import socket
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any, Callable

from ..errors import ArxelError, HttpError
from .auth import Guesses, authorise, refuse_foreign_page

SQLITE_MAX_ID = 2**63 - 1
UNTRUSTED_BODY = 4096  # the most a request without the token may send: a login, or a refusal's body


@dataclass(frozen=True)
class ServerLimits:
    """Resource limits of the API server; ``arxeld --help`` names the options that set them."""

    max_connections: int = 256  # open connections; at the cap the oldest idle one makes room
    backlog: int = 256  # listen(2) queue: bursts of connects wait here instead of failing
    header_timeout_s: float = 10.0  # from connect to the end of the request head
    body_rate_bytes_s: int = 64 * 1024  # slowest accepted body: deadline = head + size / rate
    idle_timeout_s: float = 10.0  # no byte of a started body for this long
    max_head_bytes: int = 16 * 1024
    max_json_bytes: int = 1024 * 1024
    max_upload_bytes: int = 512 * 1024 * 1024
    workers: int = 4


@dataclass
class Request:
    method: str
    path: str
    query: str
    headers: dict[str, str]
    body: bytes = b""
    body_file: Path | None = None  # an upload, spooled to disk
    listener_token: str | None = None  # the token of the listener it came on; None on the Unix socket
    peer: str = ""  # the client's IP address on TCP; "" on the Unix socket

    def json(self) -> dict:
        """The body as a JSON object (an empty body is ``{}``); NaN and Infinity are refused."""
        if not self.body.strip():
            return {}
        try:
            data = json.loads(self.body.decode("utf-8"), parse_constant=_no_constant)
        except UnicodeDecodeError as exc:
            raise HttpError(400, f"request body is not UTF-8 (byte {exc.start})") from None
        except RecursionError:
            raise HttpError(400, "request body nests too deeply") from None
        except ValueError as exc:  # JSONDecodeError, and integers too long to convert
            raise HttpError(400, f"request body is not JSON: {str(exc)[:120]}") from None
        if not isinstance(data, dict):
            raise HttpError(400, "request body must be a JSON object")
        return data


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


@dataclass(frozen=True)
class Route:
    method: str
    template: str  # "/jobs/{id}": {id} is a job id, {name} a plain file name
    # data: JSON, a Path to send as raw bytes, or a callable that takes the socket over (a stream)
    handler: Callable[[Request, dict], tuple[int, Any]]
    summary: str
    upload: bool = False  # the body is an upload (spooled), not a small JSON object
    public: bool = False  # served without the token on TCP: the web page's files and its login

    @property
    def pattern(self) -> re.Pattern:
        pattern = re.escape(self.template).replace(r"\{id\}", "(?P<id>[0-9]+)")
        pattern = pattern.replace(r"\{name\}", "(?P<name>[A-Za-z0-9][A-Za-z0-9._-]{0,120})")
        return re.compile("^" + pattern + r"\Z", re.ASCII)


@dataclass(frozen=True)
class Reply:
    """An answer that is not plain JSON: a page file, or JSON with headers (a cookie)."""

    body: bytes
    content_type: str = "application/json"
    headers: dict[str, str] = field(default_factory=dict)


def route_for(routes: list[Route], method: str, path: str) -> tuple[Route, dict]:
    """The route serving ``method path`` and its parameters, or the HttpError to answer."""
    allowed = []
    for r in routes:
        m = r.pattern.match(path)
        if m:
            if r.method == method:
                params: dict[str, Any] = dict(m.groupdict())
                if "id" in params:
                    params["id"] = int(m["id"])
                    if params["id"] > SQLITE_MAX_ID:
                        raise HttpError(404, f"no job {m['id']}")
                return r, params
            allowed.append(r.method)
    if allowed:
        raise HttpError(405, f"{method} is not allowed on {path}; use {', '.join(sorted(allowed))}")
    raise HttpError(404, f"no such endpoint: {path}")


def _response(status: int, data: Any, extra: dict[str, str] | None = None, content_type: str = "application/json",
              ) -> bytes:
    body = data if isinstance(data, bytes) else json.dumps(data).encode()
    reason = HTTPStatus(status).phrase if status in HTTPStatus._value2member_map_ else ""
    length = [] if status == 304 else [f"Content-Length: {len(body)}"]  # a 304's would be the file's (RFC 9110)
    head = [f"HTTP/1.1 {status} {reason}", f"Content-Type: {content_type}", *length,
            "Connection: close"] + [f"{k}: {v}" for k, v in (extra or {}).items()]
    return ("\r\n".join(head) + "\r\n\r\n").encode("ascii") + body


def _file_head(path: Path) -> bytes:
    head = ["HTTP/1.1 200 OK", "Content-Type: application/octet-stream", f"Content-Length: {path.stat().st_size}",
            f'Content-Disposition: attachment; filename="{path.name}"', "Connection: close"]
    return ("\r\n".join(head) + "\r\n\r\n").encode("ascii")


@dataclass
class _Conn:
    sock: socket.socket
    deadline: float
    buf: bytearray = field(default_factory=bytearray)
    request: Request | None = None
    route: Route | None = None
    params: dict = field(default_factory=dict)
    remaining: int = 0
    spool: Any = None  # an open spool file for an upload body
    error: HttpError | None = None  # answer this once the body has been read (and dropped)
    last_byte: float = 0.0
    token: str | None = None  # what this connection's requests must carry (TCP), or None (the Unix socket)
    peer: str = ""
    trusted: bool = False  # the Unix socket, or a request that carried the token or session


class ApiServer:
    """The selector loop and the worker pool; ``routes`` is the API."""

    def __init__(self, listeners: list[tuple[socket.socket, str | None]], routes: list[Route], spool_dir: Path,
                 limits: ServerLimits = ServerLimits(), guesses: Guesses | None = None):
        """``listeners``: (listening socket, the token its clients must send, or None for none);
        ``guesses``: the wrong tokens per address, shared with the routes' login."""
        self.listeners = {sock: token for sock, token in listeners}
        for sock in self.listeners:
            sock.setblocking(False)
        self.routes = routes
        self.spool_dir = spool_dir
        self.limits = limits
        self.guesses = guesses or Guesses()
        self._sel = selectors.DefaultSelector()
        self._conns: dict[int, _Conn] = {}
        self._pool = ThreadPoolExecutor(limits.workers, thread_name_prefix="api")
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)

    # -- the loop ----------------------------------------------------------------------------

    def serve_forever(self) -> None:
        for sock in self.listeners:
            self._sel.register(sock, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        while not self._stop.is_set():
            for key, _ in self._sel.select(timeout=0.5):
                if key.fileobj in self.listeners:
                    self._accept(key.fileobj)
                elif key.fileobj is self._wake_r:
                    self._wake_r.recv(64)
                else:
                    self._readable(key.data)
            self._expire(time.monotonic())
        for conn in list(self._conns.values()):
            self._drop(conn)
        self._sel.close()
        self._pool.shutdown(wait=True, cancel_futures=True)  # here: only this thread submits to the pool

    def shutdown(self) -> None:
        """Ask the loop to stop (from any thread); join the thread running serve_forever."""
        self._stop.set()
        self._wake_w.send(b"x")

    def _accept(self, listener: socket.socket) -> None:
        for _ in range(64):  # a burst: take what is queued, then serve the others
            try:
                sock, address = listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE and friends: keep serving the connections we have
                print(f"arxeld: accept failed: {exc}", file=sys.stderr)
                return
            sock.setblocking(False)
            token = self.listeners[listener]
            # TCP clients share three quarters of the slots: a flood from the network never
            # locks out arxelctl on the Unix socket.
            tcp = [c for c in self._conns.values() if c.token is not None]
            full = len(self._conns) >= self.limits.max_connections or (
                token is not None and len(tcp) >= max(1, self.limits.max_connections * 3 // 4))
            if full and not self._evict_idle(tcp if token is not None else list(self._conns.values())):
                self._send_now(sock, _response(503, {"error": "too many connections; try again"}))
                continue
            now = time.monotonic()
            conn = _Conn(sock, now + self.limits.header_timeout_s, last_byte=now, token=token,
                         peer=address[0] if isinstance(address, tuple) else "", trusted=token is None)
            self._conns[sock.fileno()] = conn
            self._sel.register(sock, selectors.EVENT_READ, conn)

    def _evict_idle(self, among: list[_Conn]) -> bool:
        """Make room by closing the oldest of ``among`` that has not sent a request head yet,
        or else one that is not trusted and still sending a body (a refusal, or a login).

        Connections that hold a slot without asking anything are the cheapest to lose: a
        client that means it sends its head at once. So a flood of idle connections, or of
        slow bodies without the token, cannot lock out a real request.
        """
        for idle in (lambda c: c.request is None, lambda c: not c.trusted):
            for conn in among:  # oldest first
                if idle(conn):
                    self._drop(conn)
                    return True
        return False

    def _send_now(self, sock: socket.socket, data: bytes) -> None:
        """Best effort, never blocking: for refusals the loop cannot wait on."""
        try:
            sock.send(data)
        except OSError:
            pass
        sock.close()

    def _drop(self, conn: _Conn) -> None:
        self._conns.pop(conn.sock.fileno(), None)
        try:
            self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        self._discard_spool(conn)
        conn.sock.close()

    def _discard_spool(self, conn: _Conn) -> None:
        if conn.spool is not None:
            conn.spool.close()
            Path(conn.spool.name).unlink(missing_ok=True)
            conn.spool = None

    def _refuse(self, conn: _Conn, err: HttpError, extra: dict | None = None) -> None:
        self._conns.pop(conn.sock.fileno(), None)
        self._sel.unregister(conn.sock)
        self._discard_spool(conn)
        self._pool.submit(self._write_and_close, conn.sock, _response(err.status, {"error": str(err)}, extra))

    def _expire(self, now: float) -> None:
        for conn in [c for c in self._conns.values() if now > c.deadline
                     or (c.request is not None and now - c.last_byte > self.limits.idle_timeout_s)]:
            self._refuse(conn, HttpError(408, "request not received in time"))

    # -- reading a request ---------------------------------------------------------------------

    def _readable(self, conn: _Conn) -> None:
        try:
            data = conn.sock.recv(256 * 1024)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(conn)  # the client went away
            return
        conn.last_byte = time.monotonic()
        try:
            if conn.request is None:
                conn.buf += data
                end = conn.buf.find(b"\r\n\r\n")
                if end < 0:
                    if len(conn.buf) > self.limits.max_head_bytes:
                        raise HttpError(431, f"request head larger than {self.limits.max_head_bytes} bytes")
                    return
                head, rest = bytes(conn.buf[:end]), bytes(conn.buf[end + 4:])
                conn.buf = bytearray()
                self._parse_head(conn, head)
                data = rest
            self._body(conn, data)
        except HttpError as err:
            extra = {"Allow": self._allow(conn)} if err.status == 405 else None
            self._refuse(conn, err, {"WWW-Authenticate": "Bearer"} if err.status == 401 else extra)

    def _allow(self, conn: _Conn) -> str:
        path = conn.request.path if conn.request else ""
        return ", ".join(sorted({r.method for r in self.routes if r.pattern.match(path)}))

    def _parse_head(self, conn: _Conn, head: bytes) -> None:
        if len(head) > self.limits.max_head_bytes:
            raise HttpError(431, f"request head larger than {self.limits.max_head_bytes} bytes")
        try:
            text = head.decode("ascii")
        except UnicodeDecodeError:
            raise HttpError(400, "the request head is not ASCII; percent-encode the path") from None
        lines = text.split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1.") or not parts[1].startswith("/"):
            raise HttpError(400, "malformed request line")
        method, target = parts[0], parts[1]
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if not sep or not name or name != name.strip():
                raise HttpError(400, "malformed header line")
            headers[name.lower()] = value.strip()
        path, _, query = target.partition("?")
        conn.request = Request(method, path, query, headers, listener_token=conn.token, peer=conn.peer)
        conn.deadline = time.monotonic() + self.limits.header_timeout_s
        if "transfer-encoding" in headers:
            raise HttpError(411, "chunked bodies are not accepted; send Content-Length")
        raw = headers.get("content-length", "0")
        if not re.fullmatch(r"[0-9]{1,15}", raw, re.ASCII):
            raise HttpError(400, f"Content-Length must be a non-negative whole number of bytes, not {raw!r}")
        length = int(raw)
        expect = headers.get("expect", "").lower() == "100-continue"
        try:
            # Before the route: a client without the token learns nothing, not even which paths exist.
            public = any(r.public and r.method == method and r.pattern.match(path) for r in self.routes)
            refuse_foreign_page(headers, method)
            if conn.token is not None and not public:
                authorise(headers, method, conn.token, conn.peer, self.guesses)
                conn.trusted = True
            conn.route, conn.params = route_for(self.routes, method, path)
        except HttpError as err:
            if length > UNTRUSTED_BODY or expect:  # answered at once: such a body is never read
                raise
            conn.error = err  # read and drop the (small) body first, so that the client sees the answer
        if conn.trusted:
            limit = self.limits.max_upload_bytes if conn.route and conn.route.upload else self.limits.max_json_bytes
        else:
            limit = UNTRUSTED_BODY  # a login, or a page file: small, whoever sends it
        if length > limit:
            raise HttpError(413, f"request body larger than {limit} bytes")
        conn.remaining = length
        conn.deadline += length / self.limits.body_rate_bytes_s
        if conn.route is not None and conn.route.upload and conn.error is None:
            spooling = sum(c.remaining for c in self._conns.values() if c.spool is not None)
            if spooling + length > 2 * self.limits.max_upload_bytes:  # the disk is shared with the jobs
                raise HttpError(503, "too many uploads at once; try again when they are done")
            conn.spool = tempfile.NamedTemporaryFile(dir=self.spool_dir, prefix="upload-", delete=False)
            conn.request.body_file = Path(conn.spool.name)
        if conn.error is None and length and expect:
            try:  # curl asks before a large body and otherwise waits a second for this
                conn.sock.send(b"HTTP/1.1 100 Continue\r\n\r\n")
            except OSError:
                pass

    def _body(self, conn: _Conn, data: bytes) -> None:
        take = data[:conn.remaining]
        conn.remaining -= len(take)
        if conn.error is None:
            if conn.spool is not None:
                conn.spool.write(take)
            else:
                conn.request.body += take
        if conn.remaining > 0:
            return
        if conn.error is not None:
            raise conn.error
        self._conns.pop(conn.sock.fileno(), None)
        self._sel.unregister(conn.sock)
        if conn.spool is not None:
            conn.spool.close()
            conn.spool = None
        self._pool.submit(self._handle, conn)

    # -- answering -------------------------------------------------------------------------------

    def _handle(self, conn: _Conn) -> None:
        req = conn.request
        try:
            status, data = conn.route.handler(req, conn.params)
        except HttpError as err:
            status, data = err.status, {"error": str(err)}
        except ArxelError as exc:
            status, data = 400, {"error": str(exc)}
        except Exception:  # a bug: the client still gets an answer, the journal the traceback
            traceback.print_exc(file=sys.stderr)
            status, data = 500, {"error": "internal error in arxeld; see its log (journalctl -u arxeld)"}
        finally:
            if req.body_file is not None:
                req.body_file.unlink(missing_ok=True)
        if callable(data):  # a stream (GET /events): it takes the socket over, or refuses
            try:
                data(conn.sock)
                return
            except HttpError as err:
                status, data = err.status, {"error": str(err)}
        if isinstance(data, Reply):
            self._write_and_close(conn.sock, _response(status, data.body, data.headers, data.content_type))
        elif isinstance(data, Path):
            self._write_and_close(conn.sock, _file_head(data), data)
        else:
            self._write_and_close(conn.sock, _response(status, data))

    def _write_and_close(self, sock: socket.socket, data: bytes, file: Path | None = None) -> None:
        try:
            sock.setblocking(True)
            sock.settimeout(self.limits.idle_timeout_s)
            sock.sendall(data)
            if file is not None:
                with file.open("rb") as f:
                    sock.sendfile(f)
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        finally:
            sock.close()


def tcp_listener(address: str, backlog: int) -> socket.socket:
    """A listening TCP socket at ``HOST:PORT`` (``[v6]:PORT`` for IPv6)."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isascii() or not port.isdigit() or not host:
        raise ValueError(f"{address!r} is not HOST:PORT")
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, int(port)))
    sock.listen(backlog)
    return sock


def unix_listener(path: Path, backlog: int) -> socket.socket:
    """A listening Unix socket at ``path``, group read/write (access is by group membership)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o117)  # created 0660 from the start: no window where others could connect
    try:
        sock.bind(str(path))
    finally:
        os.umask(old)
    sock.listen(backlog)
    return sock
