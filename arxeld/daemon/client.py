"""The client side of the daemon's API: JSON over HTTP on a Unix socket."""

from __future__ import annotations

import base64
import http.client
import json
import re
import socket
from pathlib import Path

import yaml

from ..errors import ArxelError
from ..job import load_job
from ..profile import builtin_names


class _UnixConnection(http.client.HTTPConnection):
    def __init__(self, path: Path, timeout: float = 30.0):
        super().__init__("localhost", timeout=timeout)
        self._path = str(path)

    def connect(self) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(self.timeout)
        self.sock.connect(self._path)


def call(sock: Path, method: str, path: str, body: dict | None = None):
    """One API call; a daemon that is not running is a clear error."""
    conn = _UnixConnection(sock)
    try:
        data = json.dumps(body).encode() if body is not None else None
        conn.request(method, path, body=data, headers={"Content-Type": "application/json"} if data else {})
        resp = conn.getresponse()
        payload = json.loads(resp.read() or b"null")
    except (FileNotFoundError, ConnectionRefusedError) as exc:
        raise ArxelError(sock, None, f"no arxeld listening ({exc.strerror})",
                         "start it (systemctl start arxeld, or run arxeld) or pass --socket") from None
    except PermissionError:
        raise ArxelError(sock, None, "permission denied", "add yourself to the daemon's group (arxeld)") from None
    except (http.client.HTTPException, ConnectionError, TimeoutError) as exc:
        raise ArxelError(sock, None, f"the daemon did not answer properly ({exc})", "see its log: journalctl -u arxeld") from None
    finally:
        conn.close()
    if resp.status >= 400:
        message = payload.get("error", f"HTTP {resp.status}") if isinstance(payload, dict) else str(payload)
        raise ArxelError(None, None, message, "see `arxelctl jobs`" if resp.status == 404 else None)
    return payload


def _upload_name(i: int, path: Path) -> str:
    return f"f{i}-" + re.sub(r"[^A-Za-z0-9._-]", "_", path.name)[:100]


def upload_for(file: Path) -> dict:
    """The request body for ``file``: a G-code file as is, or a job with every file it names.

    Paths in the job are rewritten to the names of the uploaded copies, so that the daemon
    never sees, let alone opens, a path on the client.
    """
    if file.suffix.lower() in (".gcode", ".gco", ".g"):
        if not file.is_file():
            raise ArxelError(file, None, "file not found", "check the path of the G-code file")
        return {"name": file.name, "gcode": file.read_text(encoding="ascii", errors="replace")}
    loaded = load_job(file)  # every problem is reported here, before anything is sent
    data = yaml.safe_load(file.read_text(encoding="utf-8"))
    files: dict[str, str] = {}

    def attach(relative: str) -> str:
        path = loaded.resolve(relative)
        name = _upload_name(len(files), path)
        files[name] = base64.b64encode(path.read_bytes()).decode()
        return name

    data["mesh"] = attach(data["mesh"])
    for region in data.get("regions") or []:
        if isinstance(region.get("mesh"), dict):
            region["mesh"]["path"] = attach(region["mesh"]["path"])
    if data.get("profile") and data["profile"] not in builtin_names():
        data["profile"] = attach(data["profile"])
    return {"name": f"{file.resolve().parent.name}/{file.name}", "job": yaml.safe_dump(data, sort_keys=False), "files": files}
