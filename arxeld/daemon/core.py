"""``arxeld``: the host daemon next to the printer, put together from its components.

Each concern has its module: ``intake`` (uploads become jobs), ``jobs`` (their rows, folders
and logs), ``planner`` (a worker process at lower priority), ``printer`` (the serial link),
``jobqueue`` (what plans and prints next, the bed between jobs), ``manual`` (console, home,
jog, presets), ``history``, ``events`` (the live stream), ``routes`` (the API) over ``api``
(the server) and ``store`` (SQLite). This module builds them, runs the main loop and the ``arxeld``
command.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import typer

from .. import memory
from ..errors import ArxelError
from ..job import PlanLimits
from ..profile import load_profile
from . import paths
from .api import ApiServer, ServerLimits, tcp_listener, unix_listener
from .auth import Guesses
from .config import DEFAULT_PATH, DaemonConfig, load_config, read_token
from .events import EventBus, StreamLimits
from .intake import Intake
from .jobqueue import JobQueue
from .jobs import Jobs
from .manual import Manual
from .planner import Planner
from .printer import Printer
from .routes import routes
from .sdnotify import Notifier
from .store import JobStore


class Daemon:
    def __init__(self, state_dir: Path, runtime_dir: Path, config: DaemonConfig = DaemonConfig()):
        os.umask(0o027)  # files 0640, folders 0750, under systemd or not
        state_dir.mkdir(parents=True, exist_ok=True)
        os.chmod(state_dir, 0o750)
        self._lock_file = self._take_lock(state_dir)  # before anything else is touched
        self.profile = load_profile(config.profile, base_dir=Path.cwd(), key="profile")
        self.token = read_token(config.token_file) if config.listen else None
        self.guesses = Guesses()  # wrong tokens per address, for the API's header and the page's login
        self._tcp = None
        if config.listen:
            try:
                self._tcp = tcp_listener(config.listen, ServerLimits.backlog)
            except (OSError, ValueError) as exc:
                raise ArxelError(None, "--listen", f"cannot listen on {config.listen}: {exc}",
                                 "give HOST:PORT of this machine with a free port, e.g. 0.0.0.0:8750") from None
        self.state_dir = state_dir
        self.jobs_dir = state_dir / "jobs"
        self.spool_dir = state_dir / "spool"
        self.jobs_dir.mkdir(exist_ok=True)
        shutil.rmtree(self.spool_dir, ignore_errors=True)  # uploads cut short by a crash
        self.spool_dir.mkdir(mode=0o700)
        if not runtime_dir.exists():  # an existing one is the operator's: its mode stays theirs
            runtime_dir.mkdir(mode=0o750, parents=True)
        self.socket = runtime_dir / "arxeld.sock"
        self.store = JobStore(state_dir / "arxeld.sqlite3")
        limits = PlanLimits(config.max_cells, config.max_leaves)
        self.server_limits = ServerLimits(max_connections=config.max_connections,
                                          header_timeout_s=config.request_timeout_s,
                                          idle_timeout_s=config.request_timeout_s)
        self.notify = Notifier()
        # A plain flag, not a threading.Event: stop() runs in a signal handler, on the main
        # thread, which may be inside Event.wait() holding the Event's lock: set() would then
        # wait for that lock forever (a SIGTERM that hung the daemon, seen in a test run).
        self._stopping = False
        max_cmd_size = self.profile.firmware.max_cmd_size
        self.events = EventBus(StreamLimits(max_clients=config.max_event_clients))
        self.jobs = Jobs(self.store, self.jobs_dir, self.spool_dir)
        self.jobs.on_change.append(lambda job_id, state, reason: self.events.publish(
            "job", {"id": job_id, "state": state, "reason": reason}))
        self.intake = Intake(self.jobs, state_dir, limits, max_cmd_size)
        self.planner = Planner(self.jobs, limits, max_cmd_size, config.max_memory_mb or memory.default_mb())
        self.printer = Printer(config.printer, config.baud or self.profile.firmware.baud, self.profile, self.jobs,
                               self.notify, self.events)
        self.queue = JobQueue(self.jobs, self.planner, self.printer, self.events, config.auto_next)
        self.manual = Manual(self.printer, self.profile)

    @staticmethod
    def _take_lock(state_dir: Path):
        """One daemon per state directory: a second one must not touch the first's socket or jobs."""
        f = open(state_dir / "arxeld.lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            pid = f.read().strip() or "?"
            f.close()
            raise ArxelError(state_dir, None, f"another arxeld (pid {pid}) is already running on this state directory",
                             "stop it first, or give this one its own --state-dir and --runtime-dir") from None
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        return f

    def status(self) -> dict:
        """The daemon, its printer (state and reason, firmware, temperatures with targets), the
        current job, and whether the next one waits for the bed to be cleared."""
        bed_clear = self.queue.bed_clear
        return {"printer": self.printer.url, "profile": self.profile.name, "link": self.printer.link_status(),
                "printing": self.printer.job_id, "planning": self.planner.job_id, "progress": self.printer.progress(),
                "bed_clear": bed_clear, "auto_next": self.queue.auto_next, "event_clients": self.events.clients,
                "next_job": self.queue.waiting(), "presets": {name: p.model_dump() for name, p in
                                                              self.profile.heat_presets.items()}}

    def serve(self) -> None:
        interrupted = self.store.recover()
        for job_id in interrupted:
            self.jobs.log_line(job_id, "interrupted: the daemon stopped during the print; the heaters are commanded "
                               "off when the printer's port opens")
        self.printer.start(heaters_off_for=interrupted)
        self.socket.unlink(missing_ok=True)  # ours: the state lock says no other daemon runs here
        listener = unix_listener(self.socket, self.server_limits.backlog)
        listeners = [(listener, None)] + ([(self._tcp, self.token)] if self._tcp else [])
        server = ApiServer(listeners, routes(self), self.spool_dir, self.server_limits, self.guesses)
        api = threading.Thread(target=server.serve_forever, name="api", daemon=True)
        api.start()
        self.notify.send(READY="1", STATUS=f"listening on {self.socket}"
                         + (f"; {len(interrupted)} print(s) marked interrupted" if interrupted else ""))
        try:
            while not self._stopping:
                self.queue.tick(accept_new=True)
                if self.printer.healthy():
                    self.notify.watchdog()
                time.sleep(0.1)
        finally:
            self.notify.send(STOPPING="1", STATUS="stopping")
            self.printer.shutdown()
            self.planner.shutdown()
            self.events.shutdown()
            server.shutdown()
            api.join(timeout=5)
            for sock, _ in listeners:
                sock.close()
            self.socket.unlink(missing_ok=True)
            self.store.close()

    def stop(self) -> None:
        self._stopping = True


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main_command(config_file: Path = typer.Option(None, "--config", help=f"settings in YAML (default: {DEFAULT_PATH} "
                                                  "if it exists); flags override it"),
                 printer: str = typer.Option(None, "--printer", envvar="ARXELD_PRINTER",
                                             help="serial device or pyserial URL of the printer"),
                 baud: int = typer.Option(None, "--baud", min=1, help="(default: the profile's firmware.baud)"),
                 profile: str = typer.Option(None, "--profile", envvar="ARXELD_PROFILE",
                                             help="printer profile (default: generic-marlin-delta)"),
                 state_dir: Path = typer.Option(None, "--state-dir", help="(default: $STATE_DIRECTORY or XDG state)"),
                 runtime_dir: Path = typer.Option(None, "--runtime-dir",
                                                  help="(default: $RUNTIME_DIRECTORY, $XDG_RUNTIME_DIR/arxeld, "
                                                       "else run/ in the state directory)"),
                 listen: str = typer.Option(None, "--listen", help="HOST:PORT: also serve the API over TCP, "
                                            "to clients that send the token"),
                 token_file: Path = typer.Option(None, "--token-file", help="the TCP listener's token (mode 0600)"),
                 max_cells: int = typer.Option(None, "--max-cells", min=1,
                                               help=f"largest base grid a plan may allocate, nx·ny·nz "
                                                    f"(default: {PlanLimits.max_cells})"),
                 max_leaves: int = typer.Option(None, "--max-leaves", min=1,
                                                help=f"most arxels a plan may have after subdivision "
                                                     f"(default: {PlanLimits.max_leaves})"),
                 max_memory: int = typer.Option(None, "--max-memory", min=1,
                                                help="MB a plan may use; past it the plan fails with one line, "
                                                     "the daemon goes on (default: 60 % of this machine's memory)"),
                 max_connections: int = typer.Option(None, "--max-connections", min=1,
                                                     help="open API connections; at the cap the oldest idle one is "
                                                          f"closed (default: {ServerLimits.max_connections})"),
                 request_timeout: float = typer.Option(None, "--request-timeout", min=0.1,
                                                       help="seconds a client has to send a request's head (and to "
                                                            "keep its body moving) "
                                                            f"(default: {ServerLimits.header_timeout_s})"),
                 auto_next: bool = typer.Option(None, "--auto-next/--wait-for-bed-clear",
                                                help="after a print, start the next job at once, or wait for "
                                                     "arxelctl bed-clear (default: wait)")) -> None:
    """Run the arxeld host daemon: job queue, planner and printer link, API on a Unix socket."""
    flags = {"printer": printer, "baud": baud, "profile": profile, "state_dir": state_dir, "runtime_dir": runtime_dir,
             "listen": listen, "token_file": token_file, "max_cells": max_cells, "max_leaves": max_leaves,
             "max_memory_mb": max_memory,
             "max_connections": max_connections, "request_timeout_s": request_timeout, "auto_next": auto_next}
    try:
        base = load_config(config_file)
        config = base.model_copy(update={k: v for k, v in flags.items() if v is not None})
        if config.listen and not config.token_file:
            raise ArxelError(None, "--listen", "a TCP listener needs a token", "pass --token-file PATH")
        state = config.state_dir or paths.state_dir()
        daemon = Daemon(state, config.runtime_dir or paths.runtime_dir(state), config)
    except ArxelError as exc:
        typer.echo("\n".join(f"error: {line}" for line in str(exc).splitlines()), err=True)
        raise typer.Exit(2) from None
    except OSError as exc:
        typer.echo(f"error: {exc.filename}: {exc.strerror} (fix: give --state-dir and --runtime-dir "
                   "folders this user can create and write)", err=True)
        raise typer.Exit(2) from None
    signal.signal(signal.SIGTERM, lambda *_: daemon.stop())
    signal.signal(signal.SIGINT, lambda *_: daemon.stop())
    typer.echo(f"arxeld: listening on {daemon.socket}" + (f" and {config.listen}" if config.listen else ""), err=True)
    daemon.serve()


def main() -> None:
    app()
