"""The daemon's JSON API: HTTP on a Unix socket, one handler per request thread."""

from __future__ import annotations

import json
import socketserver
from http.server import BaseHTTPRequestHandler
from typing import TYPE_CHECKING

from ..errors import ArxelError

if TYPE_CHECKING:
    from .core import Daemon

MAX_UPLOAD = 512 * 1024 * 1024


class ApiServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True
    daemon_ref: "Daemon"


class ApiHandler(BaseHTTPRequestHandler):
    server: ApiServer

    def address_string(self) -> str:
        return "unix-socket"

    def log_message(self, fmt: str, *args) -> None:
        pass

    def _reply(self, code: int, data) -> None:
        body = json.dumps(data).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _job_id(self, part: str) -> int | None:
        return int(part) if part.isdigit() else None

    def do_GET(self) -> None:
        d = self.server.daemon_ref
        parts = [p for p in self.path.split("?")[0].split("/") if p]
        if parts == ["jobs"]:
            return self._reply(200, d.store.list())
        if len(parts) == 2 and parts[0] == "jobs" and (job_id := self._job_id(parts[1])) is not None:
            job = d.store.get(job_id)
            return self._reply(200, d.describe(job)) if job else self._reply(404, {"error": f"no job {job_id}"})
        if parts == ["status"]:
            return self._reply(200, {"printer": d.printer, "profile": d.profile.name,
                                     "printing": d._printing[0] if d._printing else None,
                                     "planning": d._planning[0] if d._planning else None})
        self._reply(404, {"error": f"no such endpoint: {self.path}"})

    def do_POST(self) -> None:
        d = self.server.daemon_ref
        parts = [p for p in self.path.split("?")[0].split("/") if p]
        length = int(self.headers.get("Content-Length") or 0)
        if length > MAX_UPLOAD:
            return self._reply(413, {"error": f"upload larger than {MAX_UPLOAD} bytes"})
        try:
            body = json.loads(self.rfile.read(length) or b"{}")
        except json.JSONDecodeError as exc:
            return self._reply(400, {"error": f"request body is not JSON: {exc}"})
        try:
            if parts == ["jobs"]:
                return self._reply(201, d.submit(body))
            if len(parts) == 3 and parts[0] == "jobs" and (job_id := self._job_id(parts[1])):
                if parts[2] == "cancel":
                    return self._reply(200, d.cancel(job_id))
                if parts[2] == "start":
                    return self._reply(200, d.start(job_id))
        except ArxelError as exc:
            return self._reply(400, {"error": str(exc)})
        except KeyError as exc:
            return self._reply(404, {"error": f"no job {exc}"})
        except (ValueError, TypeError, AttributeError) as exc:  # base64, types: a malformed upload
            return self._reply(400, {"error": f"malformed request: {exc}"})
        self._reply(404, {"error": f"no such endpoint: {self.path}"})
