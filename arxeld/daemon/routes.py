"""The API's routes: each endpoint, the component that serves it and its summary.

``openapi.OPERATIONS`` describes the same routes for clients; a test checks the two agree.
"""

from __future__ import annotations

import socket
from typing import TYPE_CHECKING, Callable

from . import octoprint_status, openapi
from .api import HttpError, Reply, Request, Route
from .auth import Logins, set_cookie
from .history import history, parse_limit
from .octoprint import VERSION, SlicerUpload
from .webpage import INDEX, WebPage

if TYPE_CHECKING:
    from .core import Daemon


def _body_then(fn):
    """A handler for a POST that takes no fields: a malformed body is still refused."""
    def handler(req: Request, params: dict) -> tuple[int, dict]:
        req.json()
        return 200, fn(*params.values())
    return handler


def _json_to(fn):
    """A handler for a POST whose JSON object goes to ``fn``."""
    def handler(req: Request, params: dict) -> tuple[int, dict]:
        return 200, fn(req.json())
    return handler


def routes(d: "Daemon") -> list[Route]:
    """Every endpoint the daemon serves."""
    q, jobs, printer, manual = d.queue, d.jobs, d.printer, d.manual
    page, logins = WebPage(), Logins(d.guesses)
    slicer = SlicerUpload(d.intake)

    def pause(job_id: int) -> dict:
        printer.pause(job_id)
        return q.describe(jobs.get(job_id))

    def resume(job_id: int) -> dict:
        printer.resume(job_id)
        return q.describe(jobs.get(job_id))

    def estop() -> dict:
        printer.estop()
        return d.status()

    def events(req: Request, params: dict) -> tuple[int, Callable[[socket.socket], None]]:
        if req.query:
            raise HttpError(400, "GET /events takes no query parameters")
        status = d.status()
        first = [("printer", {"state": status["link"]["state"], "reason": status["link"]["reason"]}),
                 ("status", status)]
        return 200, lambda sock: d.events.attach(sock, first)

    def no_query(fn):
        def handler(req: Request, params: dict):
            if req.query:
                raise HttpError(400, f"{req.path} takes no query parameters")
            return 200, fn()
        return handler

    def login(req: Request, params: dict) -> tuple[int, Reply]:
        cookie = logins.login(req)
        return 200, Reply(b'{"session": true}', headers={"Set-Cookie": cookie})

    def logout(req: Request, params: dict) -> tuple[int, Reply]:
        return 200, Reply(b'{"session": false}', headers={"Set-Cookie": set_cookie(None)})

    return [
        Route("GET", "/", lambda req, p: page.serve(req, INDEX), "the web page", public=True),
        Route("GET", "/ui/{name}", lambda req, p: page.serve(req, p["name"]), "a file of the web page",
              public=True),
        Route("POST", "/session", login, "the token for the page's session cookie", public=True),
        Route("DELETE", "/session", logout, "end the page's session", public=True),
        Route("GET", "/jobs", lambda req, p: (200, q.list()), "list jobs"),
        Route("POST", "/jobs", lambda req, p: (201, d.intake.submit(req.body_file)), "submit a job (a tar upload)",
              upload=True),
        Route("GET", "/jobs/{id}", lambda req, p: (200, q.describe(jobs.get(p["id"]))), "one job"),
        Route("DELETE", "/jobs/{id}", lambda req, p: (200, q.delete(p["id"])), "remove a finished job"),
        Route("POST", "/jobs/{id}/start", _body_then(q.start), "print a job"),
        Route("POST", "/jobs/{id}/cancel", _body_then(q.cancel), "cancel a job"),
        Route("POST", "/jobs/{id}/pause", _body_then(pause), "pause a print at a line boundary"),
        Route("POST", "/jobs/{id}/resume", _body_then(resume), "resume a paused print"),
        Route("POST", "/printer/estop", _body_then(estop), "emergency stop (M112), heaters off"),
        Route("POST", "/printer/gcode", _json_to(manual.gcode), "send G-code lines, return the firmware's replies"),
        Route("POST", "/printer/home", _body_then(manual.home), "home (G28)"),
        Route("POST", "/printer/jog", _json_to(manual.jog), "relative moves"),
        Route("POST", "/printer/preheat/{name}", _body_then(manual.preheat), "heat to a preset of the profile"),
        Route("POST", "/printer/cooldown", _body_then(manual.cooldown), "heaters off"),
        Route("POST", "/printer/bed-clear", _body_then(q.confirm_bed_clear), "the bed is clear: the next job may print"),
        Route("GET", "/printer/temperatures", no_query(printer.temperatures), "the last 20 minutes of temperatures"),
        Route("GET", "/history", lambda req, p: (200, history(jobs, parse_limit(req.query))), "finished prints"),
        Route("GET", "/events", events, "Server-Sent Events: printer, job, progress, temperatures, console"),
        Route("GET", "/jobs/{id}/log", lambda req, p: (200, jobs.log(p["id"])), "a job's log"),
        Route("GET", "/jobs/{id}/artifacts", lambda req, p: (200, {
            name: path.stat().st_size for name, path in jobs.artifacts(p["id"]).items()}),
            "a job's files and their sizes"),
        Route("GET", "/jobs/{id}/artifacts/{name}", lambda req, p: (200, jobs.artifact(p["id"], p["name"])),
              "download one file of a job (raw bytes)"),
        Route("GET", "/status", lambda req, p: (200, d.status()), "the daemon and its printer"),
        Route("GET", "/openapi.json", lambda req, p: (200, openapi.document()), "this API, described"),
        Route("GET", "/api/version", lambda req, p: (200, VERSION), "OctoPrint's version answer, for slicers"),
        Route("POST", "/api/files/local", slicer.upload, "a slicer's G-code upload (OctoPrint API)", upload=True),
        Route("GET", "/api/printer", lambda req, p: octoprint_status.printer(d.status()),
              "the printer's state and temperatures, as OctoPrint answers (for slicers)"),
        Route("GET", "/api/job", lambda req, p: octoprint_status.job(d.status(), lambda i: jobs.get(i)["name"]),
              "the running print, as OctoPrint answers (for slicers)"),
        Route("GET", "/api/settings", lambda req, p: octoprint_status.settings(),
              "what Cura reads of OctoPrint's settings: no SD card, no webcam"),
        Route("GET", "/api/printerprofiles", lambda req, p: octoprint_status.printer_profiles(d.profile),
              "the printer's volume and extruder, as OctoPrint answers"),
    ]
