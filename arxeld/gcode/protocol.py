"""The host side of the Marlin line protocol as a sans-IO state machine.

Bytes from the firmware go in through :meth:`HostProtocol.receive_data`, bytes for the
firmware come out of :meth:`HostProtocol.data_to_send`, and :meth:`HostProtocol.poll`
runs the timers. Every call takes ``now`` (seconds, any monotonic clock): the machine
owns no socket, thread, sleep or clock, so the same bytes, split anywhere, give the same
events, and tests can drive hours of protocol in microseconds.

Flow control keeps the bytes of unacknowledged lines within the firmware's RX buffer, or
follows ADVANCED_OK's free-buffer count when the firmware sends it, or sends one line per
ok when asked to. A bounded history of sent lines, always larger than the window, serves
resend requests; a request outside it aborts the job rather than send a wrong line.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Iterator

from . import lines as L

# --- events --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ready:
    """The link is synchronised (M110 acknowledged); jobs may start."""


@dataclass(frozen=True)
class JobFinished:
    lines: int


@dataclass(frozen=True)
class JobAborted:
    reason: str


@dataclass(frozen=True)
class TimedOut:
    consecutive: int
    waited_s: float


@dataclass(frozen=True)
class TemperatureReport:
    readings: dict


@dataclass(frozen=True)
class FirmwareSaid:
    """An error or message worth logging; not an event the caller must act on."""

    text: str


# --- settings and stats --------------------------------------------------------------------


@dataclass
class LinkSettings:
    rx_buffer_bytes: int = 128
    flow: str = "auto"  # auto (ADVANCED_OK when seen, else RX bytes) | rx_bytes | stop_and_wait
    history_size: int = 1024
    ok_timeout_s: float = 4.0
    long_command_timeout_s: float = 1800.0
    connect_timeout_s: float = 5.0
    max_timeouts: int = 5
    max_resends_per_line: int = 20
    temperature_interval_s: float = 2.0

    def __post_init__(self) -> None:
        if self.flow not in ("auto", "rx_bytes", "stop_and_wait"):
            raise ValueError(f"flow must be auto, rx_bytes or stop_and_wait, not {self.flow!r}")
        # The history must outlast every line that can be in flight.
        self.history_size = max(self.history_size, 4 * self.rx_buffer_bytes)


@dataclass
class LinkStats:
    lines_sent: int = 0  # new numbered lines, job and host
    bytes_sent: int = 0
    resent: int = 0  # lines transmitted again
    resend_requests: int = 0
    resend_requests_ignored: int = 0
    timeouts: int = 0
    oks: int = 0
    job_lines_sent: int = 0  # distinct job lines put on the wire


@dataclass
class _InFlight:
    n: int
    size: int
    long: bool


# --- the machine ---------------------------------------------------------------------------

CONNECTING, SYNCING, READY, PRINTING, HALTED, CLOSED = "connecting", "syncing", "ready", "printing", "halted", "closed"


@dataclass
class HostProtocol:
    settings: LinkSettings = field(default_factory=LinkSettings)

    def __post_init__(self) -> None:
        self.state = CONNECTING
        self.stats = LinkStats()
        self.capabilities: dict[str, bool] = {}
        self.temperatures: dict = {}
        self.abort_reason: str | None = None
        self._rx = bytearray()
        self._out = bytearray()  # raw bytes that bypass flow control (resync, M112, heaters off)
        self._next_n = 1
        self._history: dict[int, tuple[str, bytes]] = {}  # n -> (command, numbered line)
        self._in_flight: deque[_InFlight] = deque()
        self._host_queue: deque[str] = deque()
        self._job: Iterator[str] | None = None
        self._job_peek: str | None = None
        self._job_count = 0
        self._resend_from: int | None = None  # next history line to transmit again
        self._sent_upto = 0  # highest line number transmitted so far
        self._dup_line: int | None = None
        self._dup_budget = 0
        self._resend_counts: dict[int, int] = {}
        self._confirmed = 0  # highest line number the firmware is known to have executed
        self._last_job_n = 0
        self._m105_sent: deque[int] = deque()  # numbers of M105 lines, in sending order
        self._expect_resend_ok = False
        self._popped_at_resend = False
        self._resend_followers = [0, 0]  # replies right after a resend request: [not ok, ok]
        self._advanced = False
        self._t_start: float | None = None
        self._t_rx = 0.0
        self._t_temp = 0.0
        self._consecutive_timeouts = 0
        self._long_in_flight = 0
        self._autoreport = False

    # -- the caller's API ------------------------------------------------------------------

    def connect(self, now: float) -> None:
        """The port is open: wait for ``start`` or ``ok``, then resynchronise."""
        self.state = CONNECTING
        self._t_start = self._t_rx = now

    def start_job(self, commands: Iterable[str], now: float) -> None:
        """Queue a job; comments and blank lines are dropped here."""
        if self.state not in (READY, PRINTING):
            raise RuntimeError(f"cannot start a job while {self.state}")
        self._job = (c for c in (L.clean(x) for x in commands) if c)
        self._job_peek = None
        self._job_count = 0
        self.abort_reason = None
        self.state = PRINTING
        self._t_rx = max(self._t_rx, now)

    def send_command(self, command: str) -> None:
        """Queue a host command (numbered, ahead of job lines)."""
        command = L.clean(command)
        if command:
            self._host_queue.append(command)

    def cancel(self, reason: str = "cancelled") -> list:
        """Stop the job now: no further job lines, heaters off."""
        return self._abort(reason)

    def emergency_stop(self) -> bytes:
        """M112 out of band, numbered, then heaters off; the link is halted afterwards."""
        data = L.numbered(self._next_n, "M112") + b"M104 S0\nM140 S0\n"
        self._abort("emergency stop (M112)", heaters_off=False)
        self.state = HALTED
        return data

    def connection_lost(self, why: str) -> list:
        """The port went away: the job ends, and nothing can be commanded."""
        events = self._abort(f"serial port lost: {why}", heaters_off=False)
        self.state = CLOSED
        return events

    # -- bytes in ------------------------------------------------------------------------

    def receive_data(self, data: bytes, now: float) -> list:
        """Feed bytes from the firmware; return the events they complete."""
        events: list = []
        self._rx += data
        while True:
            i = self._rx.find(b"\n")
            if i < 0:
                break
            raw = bytes(self._rx[:i])
            del self._rx[:i + 1]
            for reply in L.parse_reply(raw.decode("utf-8", "replace")):
                events += self._on_reply(reply, now)
        if len(self._rx) > 4096:  # a firmware that never sends a newline
            del self._rx[:-1024]
        return events

    def _on_reply(self, reply, now: float) -> list:
        events: list = []
        if self._expect_resend_ok:
            self._expect_resend_ok = False
            followed_by_ok = isinstance(reply, L.Ok)
            self._resend_followers[followed_by_ok] += 1
            if not followed_by_ok and not self._popped_at_resend:
                self._pop_ack()  # no ok came with the resend request: count the rejected line now
        if isinstance(reply, (L.Ok, L.Resend, L.LineError, L.Busy, L.Wait, L.Start)):
            # Replies that show the command stream moving; autoreported temperatures
            # arrive whatever happens to oks, so they do not count.
            self._t_rx = now
            self._consecutive_timeouts = 0
        match reply:
            case L.Ok():
                events += self._on_ok(reply, now)
            case L.Resend(line=n):
                events += self._on_resend(n)
            case L.LineError(text=text):
                events.append(FirmwareSaid(text))
            case L.Busy():
                pass  # a long command runs; the reply timer was reset above
            case L.Wait():
                # The firmware is idle with nothing queued: any line still counted in
                # flight lost its ok on the way back.
                self._clear_in_flight()
                events += self._check_done()
            case L.Start():
                if self.state == PRINTING:
                    events += self._abort("the firmware restarted mid-job (it sent 'start'); its state is lost")
                if self.state != HALTED:
                    self._resync(now)
            case L.Halted(text=text):
                events += self._abort(f"the firmware halted: {text}", heaters_off=False)
                self.state = HALTED
            case L.Temperatures(readings=r):
                self.temperatures.update(r)
                events.append(TemperatureReport(r))
            case L.Capability(name=name, enabled=on):
                self.capabilities[name] = on
                if name == "AUTOREPORT_TEMP" and on and not self._autoreport:
                    self._autoreport = True
                    self.send_command(f"M155 S{max(1, round(self.settings.temperature_interval_s))}")
            case L.FirmwareError(text=text) | L.Message(text=text):
                events.append(FirmwareSaid(text))
        return events

    def _on_ok(self, ok: L.Ok, now: float) -> list:
        self.stats.oks += 1
        events: list = []
        if self.state == CONNECTING:
            self._resync(now)
            return events
        if ok.line is not None and self.settings.flow == "auto":
            self._advanced = True
        if self._advanced and ok.line is not None:
            while self._in_flight and self._in_flight[0].n <= ok.line:
                self._pop_ack()
        else:
            self._pop_ack()
        if ok.report and self._m105_sent:
            # Only an executed M105 answers "ok T:"; lines are accepted and run in order,
            # so the oldest unanswered M105 and everything before it have run.
            self._confirmed = max(self._confirmed, self._m105_sent.popleft())
        if self.state == SYNCING:
            # The first ok answers the first M110; the second M110's ok (if the firmware
            # does not drop it as a duplicate) is counted like any other.
            self.state = READY
            self.send_command("M115")
            events.append(Ready())
        events += self._check_done()
        return events

    def _on_resend(self, n: int) -> list:
        self.stats.resend_requests += 1
        self._expect_resend_ok = True
        # Marlin follows a resend request with ok; some firmwares do not. Learn which from
        # what usually follows, and count the rejected line at once on the latter.
        not_ok, ok = self._resend_followers
        self._popped_at_resend = not_ok > ok
        if self._popped_at_resend:
            self._pop_ack()
        if n >= self._next_n or n < 1:
            self.stats.resend_requests_ignored += 1  # a line never sent: nothing to resend
            return []
        if n == self._dup_line and self._dup_budget > 0:
            self._dup_budget -= 1  # the echo of a line already rewound over
            self.stats.resend_requests_ignored += 1
            return []
        if n not in self._history:
            return self._abort(f"the firmware asked for line {n}, which is older than the resend history "
                               f"({self.settings.history_size} lines); stopping rather than send a wrong line")
        count = self._resend_counts.get(n, 0) + 1
        self._resend_counts[n] = count
        if count > self.settings.max_resends_per_line:
            return self._abort(f"line {n} was rejected {count - 1} times; the link is too noisy to go on")
        self._dup_line = n
        self._dup_budget = max(0, self._sent_upto - n)
        self._resend_from = n
        self._sent_upto = n - 1
        return []

    # -- bytes out -----------------------------------------------------------------------

    def data_to_send(self, now: float) -> bytes:
        """Everything that may go on the wire now."""
        out = bytes(self._out)
        self._out.clear()
        if self.state not in (SYNCING, READY, PRINTING):
            return out
        chunks = [out]
        was_idle = not self._in_flight
        while True:
            item = self._next_line()
            if item is None:
                break
            n, command, data, job, resend = item
            if not self._window_allows(len(data)):
                break
            self._commit(item)
            chunks.append(data)
            long = L.is_long(command)
            self._in_flight.append(_InFlight(n, len(data), long))
            self._long_in_flight += long
            self._sent_upto = max(self._sent_upto, n)
            self.stats.bytes_sent += len(data)
            if resend:
                self.stats.resent += 1
        if was_idle and self._in_flight:
            self._t_rx = now  # the reply timer starts with the first line in flight
        return b"".join(chunks)

    def _next_line(self):
        """What would be sent next, (n, command, bytes, is_job, is_resend), without committing it."""
        if self._resend_from is not None:
            n = self._resend_from
            return (n, *self._history[n], False, True)
        if self._host_queue:
            cmd = self._host_queue[0]
            return self._next_n, cmd, L.numbered(self._next_n, cmd), False, False
        if self.state == PRINTING and self._job is not None:
            if self._job_peek is None:
                self._job_peek = next(self._job, None)
                if self._job_peek is None:
                    self._job = None
                    return None
            return self._next_n, self._job_peek, L.numbered(self._next_n, self._job_peek), True, False
        return None

    def _commit(self, item) -> None:
        n, command, data, job, resend = item
        if L.command_word(command) == "M105":
            self._m105_sent.append(n)
        if resend:
            self._resend_from = n + 1 if n + 1 < self._next_n else None
            return
        if job:
            self._last_job_n = n
            self._job_peek = None
            self._job_count += 1
            self.stats.job_lines_sent += 1
        else:
            self._host_queue.popleft()
        self._history[n] = (command, data)
        old = n - self.settings.history_size
        if old in self._history:
            del self._history[old]
            self._resend_counts.pop(old, None)
        self._next_n = n + 1
        self.stats.lines_sent += 1

    def _window_allows(self, size: int) -> bool:
        if not self._in_flight:
            return True
        if self.settings.flow == "stop_and_wait" or self.state == SYNCING:
            return False
        in_flight = sum(f.size for f in self._in_flight)
        return in_flight + size <= self.settings.rx_buffer_bytes - 1

    # -- timers ----------------------------------------------------------------------------

    def next_deadline(self) -> float | None:
        """When :meth:`poll` next has work to do, for the I/O loop's select timeout."""
        times = []
        if self.state == CONNECTING and self._t_start is not None:
            times.append(self._t_start + self.settings.connect_timeout_s)
        if self._in_flight:
            times.append(self._t_rx + self._timeout_now())
        if self.state in (READY, PRINTING) and not self._autoreport:
            times.append(self._t_temp + self.settings.temperature_interval_s)
        return min(times) if times else None

    def _timeout_now(self) -> float:
        return self.settings.long_command_timeout_s if self._long_in_flight else self.settings.ok_timeout_s

    def poll(self, now: float) -> list:
        """Run the timers: connect timeout, reply timeout, temperature polling."""
        events: list = []
        if self.state == CONNECTING and self._t_start is not None and now - self._t_start >= self.settings.connect_timeout_s:
            self._resync(now)  # no 'start' (the board did not reset on open): resync anyway
        if self._in_flight and now - self._t_rx >= self._timeout_now():
            waited = now - self._t_rx
            self._consecutive_timeouts += 1
            self.stats.timeouts += 1
            events.append(TimedOut(self._consecutive_timeouts, waited))
            if self._consecutive_timeouts >= self.settings.max_timeouts:
                events += self._abort(f"no reply from the firmware after {self._consecutive_timeouts} timeouts "
                                      f"of {self._timeout_now():g} s", heaters_off=True)
                self.state = CLOSED
                return events
            # Silence with lines in flight: their oks were lost. Count them as done and poke.
            self._clear_in_flight()
            if self.state == SYNCING:
                self._resync(now)
            else:
                self.send_command("M105")
            self._t_rx = now
            events += self._check_done()
        if self.state in (READY, PRINTING) and not self._autoreport and now - self._t_temp >= self.settings.temperature_interval_s:
            self._t_temp = now
            if "M105" not in self._host_queue:
                self.send_command("M105")
        return events

    # -- helpers ---------------------------------------------------------------------------

    def _resync(self, now: float) -> None:
        """``N0 M110 N0`` twice: line numbers restart at 1 after it."""
        self._clear_in_flight()
        self._history.clear()
        self._resend_counts.clear()
        self._m105_sent.clear()
        self._confirmed = self._last_job_n = 0
        self._resend_from = None
        self._dup_line, self._dup_budget = None, 0
        self._next_n = 1
        self._sent_upto = 0
        self._host_queue.clear()
        sync = L.numbered(0, "M110 N0")
        self._out += sync + sync
        self._in_flight.extend([_InFlight(0, len(sync), False)] * 2)
        self.stats.bytes_sent += 2 * len(sync)
        self.state = SYNCING
        self._t_rx = now

    def _pop_ack(self) -> None:
        if not self._in_flight:
            return
        f = self._in_flight.popleft()
        if f.long:
            self._long_in_flight -= 1

    def _clear_in_flight(self) -> None:
        self._in_flight.clear()
        self._long_in_flight = 0

    def _check_done(self) -> list:
        if not (self.state == PRINTING and self._job is None and self._job_peek is None and not self._in_flight
                and self._resend_from is None):
            return []
        if self._confirmed >= self._last_job_n:
            self.state = READY
            return [JobFinished(self._job_count)]
        # Every ok is in, but an ok also follows a rejected line whose resend request may
        # have been lost, and ADVANCED_OK acks lines when read, not run: prove the last
        # line ran with an M105 sent after it.
        if "M105" not in self._host_queue:
            self.send_command("M105")
        return []

    def _abort(self, reason: str, heaters_off: bool = True) -> list:
        if self.state != PRINTING:
            return []
        self._job = None
        self._job_peek = None
        self.abort_reason = reason
        self.state = READY
        if heaters_off:
            self._out += b"M104 S0\nM140 S0\n"  # unnumbered: accepted whatever the line count
        return [JobAborted(reason)]
