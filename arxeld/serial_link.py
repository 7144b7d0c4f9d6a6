"""The serial I/O loop: a thin layer that moves bytes between pyserial and HostProtocol.

Any pyserial URL works: ``/dev/ttyACM0``, ``socket://host:port``, ``rfc2217://`` and
arxeld's own ``mock://?...`` (a simulated Marlin on a fresh pseudo-terminal).
"""

from __future__ import annotations

import select
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sized

import serial

from .errors import ArxelError
from .gcode.lines import clean
from .gcode.protocol import (FirmwareSaid, HostProtocol, JobAborted, JobFinished, LinkSettings, LinkState,
                             LinkStats, Ready, TimedOut)

if "arxeld.mock" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("arxeld.mock")


def open_port(url: str, baud: int, write_timeout: float = 10.0) -> serial.SerialBase:
    """Open ``url`` exclusively, with explicit timeouts and low latency where the adapter has it."""
    try:
        port = serial.serial_for_url(url, do_not_open=True, baudrate=baud, timeout=0, write_timeout=write_timeout,
                                     exclusive=True)
        port.open()
        port.reset_input_buffer()  # bytes from before this open (an earlier session's oks) would count as replies
    except (serial.SerialException, ValueError, OSError) as exc:
        raise ArxelError(None, "--port", f"cannot open {url}: {exc}",
                         "check the path, that no other program holds it, and that you are in group dialout") from None
    try:
        port.set_low_latency_mode(True)  # FTDI-style adapters: fewer ms per round trip
    except (AttributeError, OSError, ValueError, NotImplementedError):
        pass  # a pty, a socket or an adapter without ASYNC_LOW_LATENCY
    return port


HEATERS_OFF = b"M104 S0\nM140 S0\n"  # unnumbered: the firmware takes them whatever line number it expects


class Reply:
    """What the firmware said in answer to one console command, complete once its ok came."""

    def __init__(self, command: str):
        self.command = command
        self.lines: list[str] = []
        self.error: str | None = None
        self.done = threading.Event()

    def finish(self, error: str | None) -> None:
        self.error = error
        self.done.set()


@dataclass
class JobResult:
    finished: bool
    reason: str | None
    lines: int
    seconds: float  # streaming: from the first job line to the last ok
    connect_seconds: float  # from opening to the first answered M110 handshake
    stats: LinkStats


class SerialLink:
    """Drive one HostProtocol over one open port.

    :meth:`run_job` runs the I/O loop in the calling thread. Every other method may be
    called from any thread while it runs: they take the same lock as the loop, so the
    protocol only ever sees one caller at a time.
    """

    def __init__(self, port: serial.SerialBase, settings: LinkSettings | None = None,
                 log: Callable[[str], None] | None = None):
        self.port = port
        self.protocol = HostProtocol(settings or LinkSettings())
        self.log = log or (lambda text: None)
        self._lock = threading.Lock()  # the protocol and the port, shared with the controls below
        self._cancel: str | None = None
        self._total: int | None = None
        self._pending: list = []  # events of calls made from other threads, for serve() to hand on
        self._replies: list[Reply] = []  # console commands waiting for their ok, oldest first
        self._rx_line = bytearray()
        self.heartbeat = time.monotonic()  # the last turn of serve()'s loop, for a watchdog

    def _write(self, data: bytes) -> None:
        """Write all of ``data``; pyserial may take it in parts."""
        view = memoryview(data)
        while view:
            n = self.port.write(view)
            view = view[n if n is not None else len(view):]

    def _flush_out(self) -> None:
        """Put on the wire what the protocol has for it now (call with the lock held)."""
        out = self.protocol.data_to_send(time.monotonic())
        if out:
            self._write(out)

    def cancel(self, reason: str = "cancelled by the user") -> None:
        """Ask the loop to stop the job (thread-safe): no more job lines, heaters off."""
        self._cancel = reason

    @property
    def cancelled(self) -> bool:
        return self._cancel is not None

    def pause(self) -> None:
        """Stop feeding job lines at a line boundary; the lines in flight complete.

        Host commands (temperature polls, :meth:`send_command`) still go. Does nothing
        unless a job is printing.
        """
        with self._lock:
            if self.protocol.state == LinkState.PRINTING:
                self.protocol.pause()

    def resume(self) -> None:
        """Feed the job again from the line after the last one sent; does nothing unless paused."""
        with self._lock:
            if self.protocol.state == LinkState.PAUSED:
                self.protocol.resume()

    def send_command(self, command: str) -> None:
        """Send a host command (thread-safe), numbered, ahead of the job's next line.

        M108 and M410 go out of band at once when the firmware reported EMERGENCY_PARSER;
        otherwise they wait their turn like any other line.
        """
        with self._lock:
            self.protocol.send_command(command)
            self._flush_out()

    def emergency_stop(self) -> None:
        """M112 now, ahead of everything queued, then heaters off, from any thread.

        A firmware already halted gets the raw M112 and heaters off again: harmless, and an
        emergency stop must never be the one command that does nothing.
        """
        with self._lock:
            if self.protocol.state == LinkState.HALTED:
                self._write(b"M112\n" + HEATERS_OFF)
            self._pending += self.protocol.emergency_stop()
            self._flush_out()

    # -- a link kept open (the daemon's printer) -------------------------------------------

    def start_job(self, commands: Iterable[str], total: int | None) -> bool:
        """Feed ``commands`` on a link that :meth:`serve` keeps; False unless it is ready."""
        with self._lock:
            if self.protocol.state != LinkState.READY:
                return False
            self._total = total
            self._pending += self.protocol.start_job(commands, time.monotonic())
            self._flush_out()
            return True

    def set_total(self, total: int) -> None:
        """The number of the job's commands, once counted, for :meth:`status`."""
        with self._lock:
            self._total = total

    def cancel_job(self, reason: str) -> None:
        """Stop the job that :meth:`serve` feeds: no more job lines, heaters off."""
        with self._lock:
            if self.protocol.state in (LinkState.PRINTING, LinkState.PAUSED):
                self._pending += self.protocol.cancel(reason)
                self._flush_out()

    def command(self, command: str) -> "Reply":
        """Send a console command; the :class:`Reply` collects what the firmware says until its ok."""
        reply = Reply(clean(command))
        with self._lock:
            self.protocol.send_command(command)
            self._replies.append(reply)
            self._flush_out()
        return reply

    def serve(self, stop: threading.Event, on_event: Callable[[object], None],
              on_line: Callable[[str], None]) -> str:
        """Connect and run the I/O loop until ``stop``, a lost port, a halt, or the link gives up.

        Unlike :meth:`run_job` the link outlives jobs: :meth:`start_job` feeds one, and
        temperatures are read all along. Every protocol event goes to ``on_event`` and every
        line from the firmware to ``on_line``, in this thread: both must return at once,
        or they hold up the printer. Returns why the loop ended.
        """
        proto = self.protocol
        with self._lock:
            self._pending += proto.connect(time.monotonic())
        reason = "the daemon is stopping"
        try:
            while not stop.is_set():
                now = time.monotonic()
                self.heartbeat = now
                with self._lock:
                    self._flush_out()
                    deadline = proto.next_deadline()
                self._wait_readable(0.05 if deadline is None else min(max(deadline - now, 0.0), 0.05))
                waiting = self.port.in_waiting
                self._rx_line += self.port.read(waiting) if waiting else b""
                lines = self._complete_lines()
                now = time.monotonic()
                with self._lock:  # one line at a time: each line's events follow it, as a console needs
                    earlier, self._pending = self._pending, []  # events of calls made before these lines came
                    answered = [(line, proto.receive_data(line, now), self._acknowledged()) for line in lines]
                    timers = proto.poll(now)
                self._dispatch(b"", earlier, [], on_event, on_line)
                for line, line_events, acks in answered:
                    self._dispatch(line, line_events, acks, on_event, on_line)
                self._dispatch(b"", timers, [], on_event, on_line)
                if proto.state == LinkState.CLOSED:
                    reason = proto.abort_reason or "the link gave up"
                    break
                if proto.state == LinkState.HALTED:
                    reason = proto.abort_reason or "the firmware halted"
                    break
            with self._lock:
                self._flush_out()  # heaters off after an abort
                self.port.flush()
        except (serial.SerialException, OSError) as exc:
            with self._lock:
                events = self._pending + proto.connection_lost(str(exc))
                self._pending = []
            reason = f"serial port lost: {exc}"
            self._dispatch(b"", events, [], on_event, on_line)
        for reply in self._replies:
            reply.finish(f"the link ended: {reason}")
        self._replies.clear()
        return reason

    def _complete_lines(self) -> list[bytes]:
        """The complete lines received so far, each with its newline; the rest stays buffered."""
        end = self._rx_line.rfind(b"\n")
        if end < 0:
            if len(self._rx_line) > 4096:  # a firmware that never sends a newline
                del self._rx_line[:-1024]
            return []
        lines = bytes(self._rx_line[:end + 1]).splitlines(keepends=True)
        del self._rx_line[:end + 1]
        return lines

    def _acknowledged(self) -> list[str]:
        """The host commands whose oks the protocol counted since the last call (lock held)."""
        acks = list(self.protocol.acknowledged_commands)
        self.protocol.acknowledged_commands.clear()
        return acks

    def _dispatch(self, line: bytes, events: list, acks: list[str], on_event: Callable[[object], None],
                  on_line: Callable[[str], None]) -> None:
        """Hand on one firmware line, the events it caused and the commands it acknowledged.

        The line goes to the oldest console command still waiting (the firmware answers in
        order), which is complete once the protocol counts its ok.
        """
        text = line.decode("utf-8", "replace").strip().strip("\x00")
        if text:
            if self._replies:
                self._replies[0].lines.append(text)
            on_line(text)
        for command in acks:
            for reply in self._replies:
                if reply.command == command:
                    reply.finish(None)
                    self._replies.remove(reply)
                    break
        for event in events:
            on_event(event)

    def status(self) -> dict:
        """A consistent snapshot (thread-safe) for a status API: link, firmware, temperatures, job."""
        with self._lock:
            proto = self.protocol
            acknowledged, sent = proto.job_progress()
            temps = dict(proto.temperatures)
            return {
                "state": proto.state.value,
                "firmware": {"name": proto.firmware.get("FIRMWARE_NAME"), "info": dict(proto.firmware),
                             "capabilities": dict(proto.capabilities)},
                "temperatures": {name: {"actual": temps[key][0], "target": temps[key][1]}
                                 for name, key in (("hotend", "T"), ("bed", "B")) if key in temps},
                "job": {"acknowledged": acknowledged, "sent": sent, "total": self._total},
                "paused": proto.paused,
            }

    def _wait_readable(self, timeout: float) -> None:
        try:
            fd = self.port.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException):
            time.sleep(min(timeout, 0.001))
            return
        select.select([fd], [], [], timeout)

    def _turn(self) -> list:
        """One turn of the loop: send what the protocol has, wait for the port (at most until
        the protocol's next deadline, or 50 ms), hand it what came, and return its events."""
        proto = self.protocol
        now = time.monotonic()
        with self._lock:
            self._flush_out()
            deadline = proto.next_deadline()
        self._wait_readable(0.05 if deadline is None else min(max(deadline - now, 0.0), 0.05))
        waiting = self.port.in_waiting
        data = self.port.read(waiting) if waiting else b""
        now = time.monotonic()
        with self._lock:
            return proto.receive_data(data, now) + proto.poll(now)

    def run_job(self, commands: Iterable[str], on_progress: Callable[[LinkStats], None] | None = None,
                total: int | None = None) -> JobResult:
        """Connect, resynchronise, stream ``commands`` and return how it ended.

        ``total`` is the number of commands, for :meth:`status`, when ``commands`` is a
        stream (a list gives its own length).
        """
        proto = self.protocol
        self._total = total if total is not None else (len(commands) if isinstance(commands, Sized) else None)
        t0 = time.monotonic()
        with self._lock:
            proto.connect(t0)
        started = False
        t_job = None
        outcome: tuple[bool, str | None] | None = None
        try:
            while outcome is None:
                with self._lock:
                    if self._cancel is not None:
                        proto.cancel(self._cancel)
                        outcome = (False, self._cancel)
                events = self._turn()
                now = time.monotonic()
                with self._lock:
                    if not started and any(isinstance(e, Ready) for e in events):
                        started = True
                        t_job = now
                        events += proto.start_job(commands, now)
                for event in events:
                    if isinstance(event, JobFinished):
                        outcome = (True, None)
                    elif isinstance(event, JobAborted):
                        outcome = (False, event.reason)
                    elif isinstance(event, TimedOut):
                        self.log(f"no reply for {event.waited_s:.1f} s (timeout {event.consecutive}); poking with M105")
                    elif isinstance(event, FirmwareSaid):
                        self.log(event.text)
                if outcome is None and proto.state in (LinkState.HALTED, LinkState.CLOSED):
                    outcome = (False, proto.abort_reason or f"link {proto.state}")
                if on_progress is not None:
                    on_progress(proto.stats)
            # A firmware that rebooted mid-job gets its heaters off again once back in step.
            give_up = time.monotonic() + proto.settings.connect_timeout_s
            while proto.owes_heaters_off and proto.state not in (LinkState.HALTED, LinkState.CLOSED) \
                    and time.monotonic() < give_up:
                for event in self._turn():
                    if isinstance(event, FirmwareSaid):
                        self.log(event.text)
            with self._lock:
                self._flush_out()  # heaters off after an abort
                self.port.flush()  # drain: a close right after must not drop these bytes
        except (serial.SerialException, OSError) as exc:
            with self._lock:
                proto.connection_lost(str(exc))
            outcome = (False, proto.abort_reason or f"serial port lost: {exc}")
        t_end = time.monotonic()
        t_job = t_job if t_job is not None else t_end
        return JobResult(outcome[0], outcome[1], proto.stats.job_lines_sent, t_end - t_job, t_job - t0, proto.stats)
