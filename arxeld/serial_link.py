"""The serial I/O loop: a thin layer that moves bytes between pyserial and HostProtocol.

Any pyserial URL works: ``/dev/ttyACM0``, ``socket://host:port``, ``rfc2217://`` and
arxeld's own ``mock://?...`` (a simulated Marlin on a fresh pseudo-terminal).
"""

from __future__ import annotations

import select
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import serial

from .errors import ArxelError
from .gcode.protocol import (FirmwareSaid, HostProtocol, JobAborted, JobFinished, LinkSettings, LinkStats, Ready,
                             TimedOut)

if "arxeld.mock" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("arxeld.mock")


def open_port(url: str, baud: int, write_timeout: float = 10.0) -> serial.SerialBase:
    """Open ``url`` exclusively, with explicit timeouts and low latency where the adapter has it."""
    try:
        port = serial.serial_for_url(url, do_not_open=True, baudrate=baud, timeout=0, write_timeout=write_timeout,
                                     exclusive=True)
        port.open()
    except (serial.SerialException, ValueError, OSError) as exc:
        raise ArxelError(None, "--port", f"cannot open {url}: {exc}",
                         "check the path, that no other program holds it, and that you are in group dialout") from None
    try:
        port.set_low_latency_mode(True)  # FTDI-style adapters: fewer ms per round trip
    except (AttributeError, OSError, ValueError, NotImplementedError):
        pass  # a pty, a socket or an adapter without ASYNC_LOW_LATENCY
    return port


@dataclass
class JobResult:
    finished: bool
    reason: str | None
    lines: int
    seconds: float  # streaming: from the first job line to the last ok
    connect_seconds: float  # opening, 'start' and the M110 resync before that
    stats: LinkStats


class SerialLink:
    """Drive one HostProtocol over one open port."""

    def __init__(self, port: serial.SerialBase, settings: LinkSettings | None = None,
                 log: Callable[[str], None] | None = None):
        self.port = port
        self.protocol = HostProtocol(settings or LinkSettings())
        self.log = log or (lambda text: None)
        self._lock = threading.Lock()  # the protocol and the port, shared with emergency_stop
        self._cancel: str | None = None

    def _write(self, data: bytes) -> None:
        """Write all of ``data``; pyserial may take it in parts."""
        view = memoryview(data)
        while view:
            n = self.port.write(view)
            view = view[n if n is not None else len(view):]

    def cancel(self, reason: str = "cancelled by the user") -> None:
        """Ask the loop to stop the job (thread-safe): no more job lines, heaters off."""
        self._cancel = reason

    @property
    def cancelled(self) -> bool:
        return self._cancel is not None

    def emergency_stop(self) -> None:
        """M112 now, ahead of everything queued, from any thread."""
        with self._lock:
            self._write(self.protocol.emergency_stop())

    def _wait_readable(self, timeout: float) -> None:
        try:
            fd = self.port.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException):
            time.sleep(min(timeout, 0.001))
            return
        select.select([fd], [], [], timeout)

    def run_job(self, commands: Iterable[str], on_progress: Callable[[LinkStats], None] | None = None) -> JobResult:
        """Connect, resynchronise, stream ``commands`` and return how it ended."""
        proto = self.protocol
        t0 = time.monotonic()
        proto.connect(t0)
        started = False
        t_job = None
        outcome: tuple[bool, str | None] | None = None
        try:
            while outcome is None:
                now = time.monotonic()
                with self._lock:
                    if self._cancel is not None:
                        proto.cancel(self._cancel)
                        outcome = (False, self._cancel)
                    out = proto.data_to_send(now)
                    if out:
                        self._write(out)
                    deadline = proto.next_deadline()
                self._wait_readable(0.05 if deadline is None else min(max(deadline - now, 0.0), 0.05))
                waiting = self.port.in_waiting
                data = self.port.read(waiting) if waiting else b""
                now = time.monotonic()
                with self._lock:
                    events = proto.receive_data(data, now) + proto.poll(now)
                for event in events:
                    if isinstance(event, Ready) and not started:
                        started = True
                        t_job = now
                        with self._lock:
                            proto.start_job(commands, now)
                    elif isinstance(event, JobFinished):
                        outcome = (True, None)
                    elif isinstance(event, JobAborted):
                        outcome = (False, event.reason)
                    elif isinstance(event, TimedOut):
                        self.log(f"no reply for {event.waited_s:.1f} s (timeout {event.consecutive}); poking with M105")
                    elif isinstance(event, FirmwareSaid):
                        self.log(event.text)
                if outcome is None and proto.state in ("halted", "closed"):
                    outcome = (False, proto.abort_reason or f"link {proto.state}")
                if on_progress is not None:
                    on_progress(proto.stats)
            with self._lock:
                out = proto.data_to_send(time.monotonic())  # heaters off after an abort
                if out:
                    self._write(out)
                    self.port.flush()  # drain: a close right after must not drop these bytes
        except (serial.SerialException, OSError) as exc:
            proto.connection_lost(str(exc))
            outcome = (False, proto.abort_reason or f"serial port lost: {exc}")
        t_end = time.monotonic()
        t_job = t_job if t_job is not None else t_end
        return JobResult(outcome[0], outcome[1], proto.stats.job_lines_sent, t_end - t_job, t_job - t0, proto.stats)
