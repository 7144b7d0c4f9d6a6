"""``arxeld``: the host daemon next to the printer.

It keeps jobs in SQLite (``store.py``), serves a local JSON API over HTTP on a Unix socket
in the runtime directory, plans jobs in a worker process at lower priority so that the
serial loop never stalls, and prints G-code through the serial link. Clients upload the
job and every file it names; the daemon never opens a client-side path.
"""

from __future__ import annotations

import base64
import json
import multiprocessing
import os
import re
import signal
import threading
from pathlib import Path

import typer

from ..errors import ArxelError
from ..gcode.lines import commands
from ..gcode.protocol import LinkSettings
from ..job import load_job
from ..profile import load_profile
from ..serial_link import SerialLink, open_port
from . import paths
from .api import ApiServer, ApiHandler
from .sdnotify import Notifier
from .store import JobStore

_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,120}$")


def _plan_worker(job_file: str, out_dir: str) -> None:
    """Child process: plan at low priority; a one-line error goes to error.txt."""
    from ..pipeline import run
    from ..pluginmanager import make_plugin_manager

    os.nice(10)
    try:
        run(load_job(job_file), make_plugin_manager(), Path(out_dir))
    except ArxelError as exc:
        Path(out_dir, "error.txt").write_text(str(exc) + "\n")
        raise SystemExit(2) from None


class Daemon:
    def __init__(self, state_dir: Path, runtime_dir: Path, printer: str | None, profile: str):
        self.state_dir = state_dir
        self.jobs_dir = state_dir / "jobs"
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        runtime_dir.mkdir(parents=True, exist_ok=True)
        os.chmod(runtime_dir, 0o750)  # access to the API is by group membership
        self.socket = runtime_dir / "arxeld.sock"
        self.store = JobStore(state_dir / "arxeld.sqlite3")
        self.printer = printer
        self.profile = load_profile(profile, base_dir=Path.cwd(), key="--profile")
        self.notify = Notifier()
        self._stop = threading.Event()
        self._planning: tuple[int, multiprocessing.Process] | None = None
        self._printing: tuple[int, SerialLink] | None = None
        self._lock = threading.Lock()

    # -- jobs ------------------------------------------------------------------------------

    def job_dir(self, job_id: int) -> Path:
        return self.jobs_dir / str(job_id)

    def submit(self, body: dict) -> dict:
        """Store an upload as a new queued job; raise ArxelError for anything malformed."""
        name = str(body.get("name") or "job")
        autostart = bool(body.get("print", True))
        if "gcode" in body:
            job_id = self.store.create(name, "gcode", autostart)
            d = self.job_dir(job_id)
            d.mkdir(parents=True)
            (d / "print.gcode").write_text(str(body["gcode"]), encoding="ascii", errors="replace")
            self.store.set_state(job_id, "ready")
            return self.store.get(job_id)
        if "job" not in body:
            raise ArxelError(name, None, "upload has neither 'job' nor 'gcode'", "use arxelctl submit")
        files = {}
        for fname, data in (body.get("files") or {}).items():
            if not _SAFE_NAME.match(fname):
                raise ArxelError(name, f"files.{fname}", "not a plain file name", "use arxelctl submit, which renames uploads")
            files[fname] = base64.b64decode(data, validate=True)  # before any job exists
        job_id = self.store.create(name, "plan", autostart)
        inp = self.job_dir(job_id) / "input"
        inp.mkdir(parents=True)
        for fname, data in files.items():
            (inp / fname).write_bytes(data)
        (inp / "job.yaml").write_text(str(body["job"]), encoding="utf-8")
        try:
            load_job(inp / "job.yaml")
        except ArxelError as exc:
            self.store.set_state(job_id, "failed", str(exc).replace(str(inp) + "/", ""))
            raise ArxelError(name, exc.key, exc.problem, exc.fix) from None
        return self.store.get(job_id)

    def start(self, job_id: int) -> dict:
        """Print a ready job as soon as the printer is free."""
        job = self.store.get(job_id)
        if job is None:
            raise KeyError(job_id)
        if job["state"] not in ("queued", "planning", "ready"):
            raise ArxelError(f"job {job_id}", "state", f"is {job['state']}; only a queued, planning or ready job "
                             "can be started", "submit it again")
        if not self.printer:
            raise ArxelError(f"job {job_id}", "--printer", "this daemon has no printer", "start arxeld with --printer")
        self.store.set_autostart(job_id, True)
        return self.store.get(job_id)

    def cancel(self, job_id: int) -> dict:
        job = self.store.get(job_id)
        if job is None:
            raise KeyError(job_id)
        with self._lock:
            if self._printing and self._printing[0] == job_id:
                self._printing[1].cancel("cancelled through the API")
            elif self._planning and self._planning[0] == job_id:
                self._planning[1].terminate()
        self.store.set_state(job_id, "cancelled", "cancelled through the API", only_from=("queued", "planning", "ready", "printing"))
        return self.store.get(job_id)

    def describe(self, job: dict) -> dict:
        d = self.job_dir(job["id"])
        out = dict(job, artifacts=sorted(p.name for p in (d / "out").iterdir()) if (d / "out").is_dir() else [])
        report = d / "out" / "report.json"
        if report.is_file():
            out["report"] = json.loads(report.read_text())
        return out

    # -- the scheduler -----------------------------------------------------------------------

    def _schedule(self) -> None:
        with self._lock:
            if self._planning is not None:
                job_id, proc = self._planning
                if proc.exitcode is not None:
                    self._planning = None
                    self._planned(job_id, proc.exitcode)
            if self._planning is None:
                job = self.store.next_in("queued", kind="plan")
                if job is not None and self.store.set_state(job["id"], "planning", only_from=("queued",)):
                    d = self.job_dir(job["id"])
                    ctx = multiprocessing.get_context("spawn")
                    proc = ctx.Process(target=_plan_worker, args=(str(d / "input" / "job.yaml"), str(d / "out")),
                                       daemon=True)
                    proc.start()
                    self._planning = (job["id"], proc)
            if self._printing is None and self.printer:
                job = self.store.next_in("ready", autostart_only=True)
                if job is not None and self.store.set_state(job["id"], "printing", only_from=("ready",)):
                    try:
                        port = open_port(self.printer, self.profile.firmware.baud)
                    except ArxelError as exc:
                        self.store.set_state(job["id"], "failed", str(exc), only_from=("printing",))
                        return
                    link = SerialLink(port, LinkSettings(rx_buffer_bytes=self.profile.firmware.rx_buffer_bytes))
                    self._printing = (job["id"], link)
                    threading.Thread(target=self._print, args=(job["id"], link), daemon=True).start()

    def _planned(self, job_id: int, exitcode: int) -> None:
        out = self.job_dir(job_id) / "out"
        if exitcode != 0:
            err = out / "error.txt"
            reason = err.read_text().strip() if err.is_file() else f"the planner exited with code {exitcode}"
            self.store.set_state(job_id, "failed", reason, only_from=("planning",))
        elif (out / "print.gcode").is_file():
            (out / "print.gcode").replace(self.job_dir(job_id) / "print.gcode")
            self.store.set_state(job_id, "ready", only_from=("planning",))
        else:
            self.store.set_state(job_id, "done", "planned; no toolpath plugin produced G-code, so there is "
                                 "nothing to print", only_from=("planning",))

    def _print(self, job_id: int, link: SerialLink) -> None:
        lines = commands((self.job_dir(job_id) / "print.gcode").read_text(encoding="ascii", errors="replace"))
        self.notify.send(STATUS=f"printing job {job_id}")
        result = link.run_job(lines, on_progress=lambda stats: self.notify.watchdog())
        link.port.close()
        if result.finished:
            self.store.set_state(job_id, "done", only_from=("printing",))
        elif not link.cancelled:
            self.store.set_state(job_id, "failed", result.reason, only_from=("printing",))
        with self._lock:
            self._printing = None
        self.notify.send(STATUS="idle")

    # -- the API --------------------------------------------------------------------------

    def serve(self) -> None:
        interrupted = self.store.recover()
        if self.socket.exists():
            self.socket.unlink()
        server = ApiServer(str(self.socket), ApiHandler)
        server.daemon_ref = self
        os.chmod(self.socket, 0o660)
        threading.Thread(target=server.serve_forever, name="api", daemon=True).start()
        self.notify.send(READY="1", STATUS=f"listening on {self.socket}"
                         + (f"; {len(interrupted)} print(s) marked interrupted" if interrupted else ""))
        try:
            while not self._stop.is_set():
                self._schedule()
                self.notify.watchdog()
                self._stop.wait(0.1)
        finally:
            server.shutdown()
            server.server_close()
            self.socket.unlink(missing_ok=True)

    def stop(self) -> None:
        self._stop.set()


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main_command(printer: str = typer.Option(None, "--printer", envvar="ARXELD_PRINTER",
                                             help="serial device or pyserial URL of the printer"),
                 profile: str = typer.Option("generic-marlin-delta", "--profile", envvar="ARXELD_PROFILE"),
                 state_dir: Path = typer.Option(None, "--state-dir", help="[default: $STATE_DIRECTORY or XDG state]"),
                 runtime_dir: Path = typer.Option(None, "--runtime-dir", help="[default: $RUNTIME_DIRECTORY or XDG runtime]")) -> None:
    """Run the arxeld host daemon: job queue, planner and printer link, API on a Unix socket."""
    state, runtime = state_dir or paths.state_dir(), runtime_dir or paths.runtime_dir()
    try:
        daemon = Daemon(state, runtime, printer, profile)
    except ArxelError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    except OSError as exc:
        typer.echo(f"error: {exc.filename}: {exc.strerror} (fix: give --state-dir and --runtime-dir "
                   "folders this user can create and write)", err=True)
        raise typer.Exit(2) from None
    signal.signal(signal.SIGTERM, lambda *_: daemon.stop())
    signal.signal(signal.SIGINT, lambda *_: daemon.stop())
    typer.echo(f"arxeld: listening on {daemon.socket}", err=True)
    daemon.serve()


def main() -> None:
    app()
