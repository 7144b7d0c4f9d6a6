"""The printer: one serial link, kept open from the daemon's start, and its state with a reason.

A supervisor thread opens the port, runs the link's I/O loop until the port is lost (a
board unplugged, reset or replugged) or the link gives up, and opens it again with backoff,
so a printer switched on after the daemon, or a USB cable pulled and put back, comes back
by itself. Temperatures are read all along: M155 autoreport when M115 says
``Cap:AUTOREPORT_TEMP:1``, else M105 polls, slower when idle.

Jobs print on the link that is open: one starts only on a ready link, and one cut short by
a lost link ends ``interrupted``, its heaters commanded off as soon as the link is back.
The loop's callbacks here only update memory and publish events (never blocking); the rare
job-state changes are the only disk writes in the loop, one per job end.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections import deque
from typing import Callable

from ..errors import ArxelError
from ..facts import FINAL_STATES, PRINTER_STATES
from ..gcode.protocol import (JobAborted, JobFinished, LinkSettings, LinkState, Ready, StateChanged,
                              TemperatureReport)
from ..profile import Profile
from ..serial_link import HEATERS_OFF, Reply, SerialLink, open_port
from . import gcodefile
from .api import HttpError
from .events import EventBus
from .jobs import Jobs
from .sdnotify import Notifier

STALL_S = 30.0  # a serial loop silent this long stops the watchdog pings: systemd restarts us
BACKOFF_S = (0.5, 5.0)  # first and longest wait between attempts to open the port
AUTOREPORT_S = 1.0  # M155 S1 where the firmware reports by itself: it costs the link nothing
POLL_PRINTING_S = 2.0  # M105 polling (firmware without autoreport), while a job prints
POLL_IDLE_S = 5.0  # ... and while idle: a graph needs no more, and the wire stays quiet
HISTORY_S = 20 * 60  # temperature history kept for GET /printer/temperatures
SAMPLE_S = 1.0  # at most one sample a second: 1,200 in 20 minutes, as Moonraker keeps
PROGRESS_EVERY_S = 0.25
COUNT_NOW_BYTES = 1024 * 1024  # a G-code file this small is counted at once (milliseconds)

_LINK_TO_PRINTER = {LinkState.CLOSED: "disconnected", LinkState.SYNCING: "connecting", LinkState.READY: "ready",
                    LinkState.PRINTING: "printing", LinkState.PAUSED: "paused", LinkState.HALTED: "error"}
assert set(_LINK_TO_PRINTER.values()) <= set(PRINTER_STATES)


def _temperatures(readings: dict) -> dict:
    """The protocol's {"T": (actual, target), "B": ...} as {"hotend": {...}, "bed": {...}}."""
    return {name: {"actual": readings[key][0], "target": readings[key][1] or 0.0}
            for name, key in (("hotend", "T"), ("bed", "B")) if key in readings}


def _chatter(line: str) -> bool:
    """Lines the console stream leaves out: oks, temperature reports (they have their own
    event) and busy notes, many a second while printing."""
    return line == "ok" or line.startswith(("T:", "ok T:", "echo:busy")) or (
        line.startswith("ok ") and line[3:4] in "NPB")


class Printer:
    def __init__(self, url: str | None, baud: int, profile: Profile, jobs: Jobs, notify: Notifier, events: EventBus):
        self.url = url
        self.baud = baud
        self.profile = profile
        self.jobs = jobs
        self.notify = notify
        self.events = events
        # (job id, progress at the end): a print left the link, so something may be on the bed
        self.on_print_end: list[Callable[[int, dict | None], None]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._link: SerialLink | None = None
        self.state, self.reason = "disconnected", "no printer configured (start arxeld with --printer)"
        self._job: dict | None = None  # {"id", "t0", "estimate_s", "cancelled"} of the job on the link
        self._heaters_off_for: list[int] = []  # jobs cut by a lost link: heaters off once it is back
        self._history: deque[dict] = deque(maxlen=int(HISTORY_S / SAMPLE_S))
        self._last_sample = 0.0
        self._last_progress = 0.0
        self._halt_reason = "the firmware halted (kill() called)"
        self._ready_once = False  # the current connection got as far as ready

    # -- the supervisor ----------------------------------------------------------------------

    def start(self, heaters_off_for: list[int]) -> None:
        """Open the printer and keep it; ``heaters_off_for``: jobs a crash cut short."""
        self._heaters_off_for = list(heaters_off_for)
        if self.url is None:
            return
        self._set_state("connecting", f"opening {self.url}")
        self._thread = threading.Thread(target=self._supervise, name="printer", daemon=True)
        self._thread.start()

    def _supervise(self) -> None:
        wait = BACKOFF_S[0]
        while not self._stop.is_set():
            try:
                port = open_port(self.url, self.baud, write_timeout=2.0)
            except ArxelError as exc:
                self._set_state("disconnected", f"{exc.problem}; trying again in {wait:g} s")
                self._stop.wait(wait)
                wait = min(wait * 2, BACKOFF_S[1])
                continue
            was_ready = self._run(port)
            if was_ready:
                wait = BACKOFF_S[0]
            if not self._stop.is_set():
                self._stop.wait(wait)
                wait = min(wait * 2, BACKOFF_S[1])

    def _run(self, port) -> bool:
        """One connection, from open to loss; True if it got as far as ready."""
        if self._heaters_off_for:
            try:  # first thing, raw: a board with native USB did not reset, its heaters may still be on
                port.write(HEATERS_OFF)
            except Exception:
                pass
        settings = LinkSettings(rx_buffer_bytes=self.profile.firmware.rx_buffer_bytes,
                                temperature_interval_s=AUTOREPORT_S)
        link = SerialLink(port, settings, log=self._job_log)
        self._ready_once = False
        self._halt_reason = "the firmware halted (kill() called)"
        with self._lock:
            self._link = link
        self._set_state("connecting", f"handshake with the firmware on {self.url}")
        try:
            why = link.serve(self._stop, self._on_event, self._on_line)
        except Exception as exc:  # a bug: the port is closed and opened again, the daemon lives on
            traceback.print_exc(file=sys.stderr)
            why = f"internal error in the serial loop: {exc}"
        finally:
            try:
                port.close()
            except Exception:
                pass
        with self._lock:
            self._link = None
            job = self._job
        if job is not None:  # the loop ended under a job: it ran its JobAborted, unless a bug ended it
            self._heaters_off_for.append(job["id"])
            self._end_job("interrupted", f"the serial loop ended mid-print: {why}")
        if not self._stop.is_set():
            lost = why.startswith("serial port lost")
            self._set_state("disconnected" if lost else "error",
                            f"{why}; {'' if lost else 'reset the printer if this repeats; '}reconnecting")
        return self._ready_once

    # -- the loop's callbacks (in the serial thread: memory and events only) ------------------

    def _on_event(self, event: object) -> None:
        link = self._link
        if isinstance(event, StateChanged):
            if link is not None and event.new != link.protocol.state:
                return  # a step the link has already gone past (an abort on its way to a halt)
            job, why = self._job, link.protocol.abort_reason if link else None
            reason = {LinkState.SYNCING: f"handshake with the firmware on {self.url}", LinkState.READY: "",
                      LinkState.PRINTING: f"job {job['id']}" if job else "", LinkState.PAUSED: f"job {job['id']}"
                      if job else "", LinkState.HALTED: why or self._halt_reason,
                      LinkState.CLOSED: why or "the link closed"}[event.new]
            state = _LINK_TO_PRINTER[event.new]
            if event.new == LinkState.CLOSED and not reason.startswith("serial port lost"):
                state = "error"  # the port is open but the firmware does not answer: the link gave up
            self._set_state(state, reason)
        elif isinstance(event, Ready):
            self._ready_once = True
            if self._heaters_off_for:
                for command in ("M104 S0", "M140 S0"):
                    link.send_command(command)
                for job_id in self._heaters_off_for:
                    self.jobs.log_line(job_id, "the link is back: the heaters were commanded off")
                self._heaters_off_for = []
        elif isinstance(event, TemperatureReport):
            self._sample()
        elif isinstance(event, JobFinished):
            self._end_job("done", None)
        elif isinstance(event, JobAborted):
            with self._lock:
                job = self._job
            if job is None:
                return
            if job["ending"] == "cancelled":
                self._end_job(None, None)  # the queue (or estop) has set its final state
            elif job["ending"] == "stopping":
                self._end_job("interrupted", "the daemon was stopped during the print; no further lines were "
                              "sent and the heaters were commanded off")
            elif event.reason.startswith("serial port lost"):
                self._heaters_off_for.append(job["id"])
                self._end_job("interrupted", f"the link to the printer was lost mid-print ({event.reason}); "
                              "no further lines were sent; the heaters are commanded off once the link is back")
            else:
                self._end_job("failed", event.reason)

    def _on_line(self, line: str) -> None:
        now = time.monotonic()
        if self._job is not None and now - self._last_progress >= PROGRESS_EVERY_S:
            self._last_progress = now
            progress = self.progress()
            if progress is not None:
                self.events.publish("progress", progress)
        if not _chatter(line):
            self.events.publish("console", {"line": line})

    def _sample(self) -> None:
        """One temperature sample a second at most, into the history and the event stream."""
        now = time.monotonic()
        if now - self._last_sample < SAMPLE_S * 0.95:
            return
        self._last_sample = now
        link = self._link
        if link is None:
            return
        if not link.protocol.capabilities.get("AUTOREPORT_TEMP"):  # known by now: M115 went before the polls
            link.protocol.settings.temperature_interval_s = POLL_PRINTING_S if self._job else POLL_IDLE_S
        temps = _temperatures(link.protocol.temperatures)
        sample = {"time": round(time.time(), 3), **temps}
        with self._lock:  # a reader copies the deque: an append during its copy would break it
            self._history.append(sample)
        self.events.publish("temperatures", sample)

    def _job_log(self, text: str) -> None:
        job = self._job
        if job is not None:
            self.jobs.log_line(job["id"], text)

    def _set_state(self, state: str, reason: str) -> None:
        with self._lock:
            if (state, reason) == (self.state, self.reason):
                return
            self.state, self.reason = state, reason
        self.notify.send(STATUS=f"printer {state}" + (f": {reason}" if reason else ""))
        self.events.publish("printer", {"state": state, "reason": reason})

    # -- jobs ----------------------------------------------------------------------------------

    @property
    def job_id(self) -> int | None:
        """The job on the link (printing or paused), or None."""
        with self._lock:
            return self._job["id"] if self._job else None

    def job_still_on(self, wait_s: float = 2.0) -> int | None:
        """The job on the link, or None. A job whose end is already recorded (done, cancelled,
        failed: the event is out) stays on the link for a few milliseconds more, until its end
        is complete (``_end_job``): wait up to ``wait_s`` for it to leave rather than refuse
        what a client sends on that event."""
        deadline = time.monotonic() + wait_s
        while (job_id := self.job_id) is not None and time.monotonic() < deadline and \
                (self.jobs.store.get(job_id) or {}).get("state") in FINAL_STATES:
            time.sleep(0.01)
        return self.job_id

    def can_print(self) -> bool:
        """Whether a job may start now: a ready link and no job on it."""
        with self._lock:
            return self.state == "ready" and self._job is None and self._link is not None and not self._stop.is_set()

    def print_job(self, job: dict) -> bool:
        """Feed ``job`` (already ``printing`` in the store) to the ready link; False if it is not ready.

        The lines are counted (for progress and the history) at once when the file is small,
        else in a thread of their own: the G-code of a plan of 10^6 arxels is 11 GB, and
        counting it must hold up neither the scheduler nor the print.
        """
        gcode = self.jobs.gcode_path(job["id"])
        report = self.jobs.report(job["id"]) or {}
        total = sum(1 for _ in gcodefile.file_commands(gcode)) if gcode.stat().st_size <= COUNT_NOW_BYTES else None
        with self._lock:
            link = self._link
            if link is None or self._job is not None:
                return False
            self._job = {"id": job["id"], "t0": time.monotonic(), "ending": None,
                         "estimate_s": (report.get("estimate") or {}).get("print_s")}
        if not link.start_job(gcodefile.file_commands(gcode), total):
            with self._lock:
                self._job = None
            return False
        if total is not None:
            self.jobs.store.set_lines(job["id"], None, total)
        else:
            def count() -> None:
                n = sum(1 for _ in gcodefile.file_commands(gcode))
                link.set_total(n)
                self.jobs.store.set_lines(job["id"], None, n)

            threading.Thread(target=count, name=f"count-{job['id']}", daemon=True).start()
        self.notify.send(STATUS=f"printing job {job['id']}")
        return True

    def _end_job(self, state: str | None, reason: str | None) -> None:
        """The job left the link: record how (``state`` None: the caller already did).

        The job stays on the printer until its end is recorded (the bed marked not clear,
        its lines, its state), so that no bed-clear and no next job can slip in between.
        """
        with self._lock:
            job = self._job
            if job is None or job.get("ended"):
                return
            job["ended"] = True
        progress = self.progress()
        try:
            for listener in self.on_print_end:
                listener(job["id"], progress)
            if state is not None:
                self.jobs.set(job["id"], state, reason, only_from=("printing",))
        finally:
            with self._lock:
                self._job = None
        self.events.publish("progress", {"job": job["id"], "ended": True})

    def healthy(self) -> bool:
        """The watchdog is pinged only while the serial loop (if a port is open) still turns."""
        link = self._link
        return link is None or time.monotonic() - link.heartbeat < STALL_S

    def cancel(self, job_id: int, reason: str) -> None:
        with self._lock:
            job, link = self._job, self._link
            if job is None or job["id"] != job_id:
                return
            job["ending"] = "cancelled"
        if link is not None:
            link.cancel_job(reason)

    def running_link(self, job_id: int) -> SerialLink:
        with self._lock:
            job, link = self._job, self._link
        if job is None or job["id"] != job_id or link is None:
            raise HttpError(409, f"job {job_id} is not printing")
        return link

    def pause(self, job_id: int) -> None:
        """Stop feeding at a line boundary, then park with the profile's ``gcode.pause`` lines."""
        link = self.running_link(job_id)
        link.pause()
        for command in self.profile.gcode.pause.splitlines():
            link.send_command(command)
        self.jobs.log_line(job_id, "paused through the API")

    def resume(self, job_id: int) -> None:
        """Return with the profile's ``gcode.resume`` lines, then feed the job again."""
        link = self.running_link(job_id)
        for command in self.profile.gcode.resume.splitlines():
            link.send_command(command)
        link.resume()
        self.jobs.log_line(job_id, "resumed through the API")

    def estop(self) -> None:
        """M112 out of band, then heaters off, in every state where the port is open.

        A job on the link ends failed with that reason; the firmware must then be reset
        (a board that resets on open is, when the link opens the port again).
        """
        with self._lock:
            link, job = self._link, self._job
        if link is None:
            raise HttpError(409, f"the printer's port is not open ({self.state}: {self.reason}); "
                            "nothing can reach the firmware")
        if job is not None:
            job["ending"] = "cancelled"  # its final state is set here, not from the link's abort
        self._halt_reason = "emergency stop (M112) through the API"
        link.emergency_stop()
        if job is not None:
            self.jobs.set(job["id"], "failed", "emergency stop (M112) through the API; the heaters were commanded "
                          "off and the firmware must be reset", only_from=("printing",))
            self.jobs.log_line(job["id"], "emergency stop (M112) through the API")

    def command(self, command: str) -> Reply:
        """Send one console command on the open link (the caller has checked it may go now)."""
        with self._lock:
            link = self._link
        if link is None or self.state in ("disconnected", "connecting", "error"):
            raise HttpError(409, f"the printer is {self.state}" + (f": {self.reason}" if self.reason else ""))
        return link.command(command)

    # -- what clients see ------------------------------------------------------------------------

    def progress(self) -> dict | None:
        """The running print: lines acknowledged of the total, elapsed time and an ETA.

        The ETA scales the plan's own estimate (``estimate.print_s`` in report.json) by the
        part still to print; without one it extrapolates from the time so far.
        """
        with self._lock:
            job, link = self._job, self._link
        if job is None or link is None:
            return None
        status = link.status()
        acked, total = status["job"]["acknowledged"], status["job"]["total"]
        elapsed = time.monotonic() - job["t0"]
        if job["estimate_s"] and total:
            eta = job["estimate_s"] * (1 - acked / total)
        else:
            eta = elapsed / acked * (total - acked) if acked and total else None
        return {"job": job["id"], "lines_acknowledged": acked, "lines_sent": status["job"]["sent"],
                "lines_total": total, "paused": status["paused"], "elapsed_s": round(elapsed, 1),
                "eta_s": round(eta, 1) if eta is not None else None}

    def link_status(self) -> dict:
        """The printer's state and reason, with the link's firmware and temperatures when open."""
        with self._lock:
            link, state, reason = self._link, self.state, self.reason
        out = link.status() if link is not None else {}
        out.update(state=state, reason=reason)
        return out

    def temperatures(self) -> dict:
        """The last 20 minutes of samples (at most one a second), oldest first; older ones go
        even when the link was down meanwhile and fewer samples came."""
        cutoff = time.time() - HISTORY_S
        with self._lock:
            samples = list(self._history)
        return {"period_s": HISTORY_S, "samples": [s for s in samples if s["time"] >= cutoff]}

    def shutdown(self) -> None:
        """Stop the job (heaters off; it ends interrupted), then the link and its port."""
        with self._lock:
            job, link = self._job, self._link
        if job is not None and link is not None:
            job["ending"] = "stopping"
            link.cancel_job("the daemon is stopping")
            deadline = time.monotonic() + 5
            while self.job_id is not None and time.monotonic() < deadline:
                time.sleep(0.02)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=15)
