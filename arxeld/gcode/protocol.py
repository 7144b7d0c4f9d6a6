"""The host side of the Marlin line protocol as a sans-IO state machine, in the manner of h11.

Bytes from the firmware go in through :meth:`HostProtocol.receive_data`; every byte for the
firmware, in band or not, comes out of :meth:`HostProtocol.data_to_send`; :meth:`HostProtocol.poll`
runs the timers. Every call takes ``now`` (seconds, any monotonic clock): the machine owns
no socket, thread, sleep or clock, so the same bytes, split anywhere, give the same events,
and tests can drive hours of protocol in microseconds.

The link's state is a :class:`LinkState`; it changes only in :meth:`HostProtocol._transition`,
which consults the one table :data:`TRANSITIONS` and reports each change as a
:class:`StateChanged` event. Every public method returns the events it caused.

Flow control keeps the bytes of unacknowledged lines within the firmware's RX buffer, or
follows ADVANCED_OK's line numbers when the firmware sends them, or sends one line per ok
when asked to. On top of that, a congestion window in lines: Marlin drains its RX buffer at
every line error, so each line behind a rejected one costs another error (or arrives cut, as
a fragment that does not start with ``N``). After a line error or a resend request one line
at a time goes, as stop-and-wait; runs of clean oks widen the window again a line at a time,
longer runs after each error that comes while it is wider, and a new link starts at one line
(TCP's slow start and back-off, in lines).

A lost ok leaves its line counted in flight, never the other way round: after a silence or
a ``wait`` the window is held and an M105 poke, whose ``ok T:`` can only come once every
line before it has run, tells which lines are done. A bounded history of sent
lines, always larger than the window, serves resend requests; a request outside it aborts the
job rather than send a wrong line.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Iterable, Iterator

from . import lines as L

# --- states and the one transition table ---------------------------------------------------


class LinkState(StrEnum):
    CLOSED = "closed"  # no port, or the port is gone, or the link gave up
    SYNCING = "syncing"  # the M110 handshake is out, repeated until an ok answers
    READY = "ready"  # synchronised, no job
    PRINTING = "printing"  # job lines are fed
    PAUSED = "paused"  # a job is loaded but not fed; lines in flight complete
    HALTED = "halted"  # the firmware was killed (M112 or its own error): nothing can be commanded


S = LinkState
# (state, trigger) -> new state. Anything not listed is a bug in the caller or in the machine.
TRANSITIONS: dict[tuple[LinkState, str], LinkState] = {
    **{(s, "connect"): S.SYNCING for s in (S.CLOSED, S.READY, S.HALTED)},
    **{(s, "resync"): S.SYNCING for s in (S.SYNCING, S.READY)},  # a 'start': the firmware rebooted
    (S.SYNCING, "synced"): S.READY,
    (S.READY, "start_job"): S.PRINTING,
    (S.PRINTING, "pause"): S.PAUSED,
    (S.PAUSED, "resume"): S.PRINTING,
    (S.PRINTING, "job_done"): S.READY,
    **{(s, "abort"): S.READY for s in (S.PRINTING, S.PAUSED)},
    **{(s, "halt"): S.HALTED for s in (S.SYNCING, S.READY, S.PRINTING, S.PAUSED)},
    **{(s, "give_up"): S.CLOSED for s in (S.SYNCING, S.READY, S.PRINTING, S.PAUSED)},
    **{(s, "lost"): S.CLOSED for s in S},
}
_JOB_STATES = (S.PRINTING, S.PAUSED)
_LINKED = (S.SYNCING, S.READY, S.PRINTING, S.PAUSED)  # states in which lines go out

# --- events --------------------------------------------------------------------------------


@dataclass(frozen=True)
class StateChanged:
    old: LinkState
    new: LinkState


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
    handshake_interval_s: float = 1.0  # the M110 handshake is repeated this often until an ok answers
    connect_timeout_s: float = 30.0  # give up when no handshake is answered for this long
    max_timeouts: int = 5
    max_resends_per_line: int = 20
    # After a line error the window is one line; a run of this many clean oks widens it by one line
    # (a run twice as long after each error that comes while it is wider: see HostProtocol._back_off).
    widen_after_oks: int = 64
    # A line asked for again is resent only after this long, doubled at each further request (see _on_resend).
    resend_holdoff_s: float = 0.01
    # A line the firmware never answers (thrown away by its drain at a line error, or a handshake
    # copy it dropped) holds a one-line window for good: after a silence of this long, or of the
    # measured reply time and four deviations if longer, a poke tells which lines are done (see _poll_held).
    resend_settle_s: float = 0.1
    slow_start: bool = True  # a link starts with one line in flight and widens as after an error
    temperature_interval_s: float = 2.0

    def __post_init__(self) -> None:
        if self.flow not in ("auto", "rx_bytes", "stop_and_wait"):
            raise ValueError(f"flow must be auto, rx_bytes or stop_and_wait, not {self.flow!r}")
        if self.widen_after_oks < 1:
            raise ValueError(f"widen_after_oks must be at least 1, not {self.widen_after_oks}")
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
    pokes: int = 0  # M105 sent to find out which lines are done after a silence or 'wait'
    oks: int = 0
    job_lines_sent: int = 0  # distinct lines of the current (or last) job put on the wire: a job's progress
    line_errors: int = 0  # "Error:" replies about a bad line (checksum, line number, ...)
    backoffs: int = 0  # times a line error or a resend request closed the window to one line


@dataclass
class _InFlight:
    n: int | None  # None: an unnumbered out-of-band line (its ok still comes, in order)
    size: int
    long: bool = False
    job: bool = False
    m105: bool = False
    sent_at: float | None = None  # for the reply time (see HostProtocol._sample_reply_time)


_SYNC = L.numbered(0, "M110 N0")
# Sent twice: a partial line left in the firmware's RX buffer can spoil the first.
_HANDSHAKE = _SYNC + _SYNC
_HEATERS_OFF = b"M104 S0\nM140 S0\n"  # unnumbered: accepted whatever the line count
_MAX_WIDEN_AFTER = 4096  # clean oks: on the noisiest links the window stays at one line for good
POKE = b"M105\n"  # unnumbered, for the same reason: see HostProtocol._poke_now
# Commands Marlin's emergency parser acts on as the bytes arrive (M112 has its own path).
EMERGENCY_COMMANDS = frozenset({"M108", "M410"})


# --- the machine ---------------------------------------------------------------------------


@dataclass
class HostProtocol:
    settings: LinkSettings = field(default_factory=LinkSettings)

    def __post_init__(self) -> None:
        self.state = LinkState.CLOSED
        self.stats = LinkStats()
        self.capabilities: dict[str, bool] = {}
        self.firmware: dict[str, str] = {}  # M115's fields: FIRMWARE_NAME, PROTOCOL_VERSION, ...
        self.temperatures: dict = {}
        self.abort_reason: str | None = None
        self._events: list = []
        self._rx = bytearray()
        self._out = bytearray()  # bytes that bypass the job queue (handshake, M112, heaters off, M108)
        self._next_n = 1
        self._history: dict[int, tuple[str, bytes, bool]] = {}  # n -> (command, numbered line, is job)
        self._in_flight: deque[_InFlight] = deque()
        self._host_queue: deque[str] = deque()
        self._job: Iterator[str] | None = None
        self._job_peek: str | None = None
        self._job_count = 0
        self._resend_from: int | None = None  # next history line to transmit again
        self._resend_not_before = 0.0  # when a line asked for again may go (see _on_resend)
        self._srtt: float | None = None  # smoothed reply time of a line, and its mean deviation (TCP's SRTT, RTTVAR)
        self._rttvar = 0.0
        self._sent_upto = 0  # highest line number transmitted so far
        self._dup_line: int | None = None
        self._dup_budget = 0
        self._resend_counts: dict[int, int] = {}
        self._confirmed = 0  # highest line number the firmware is known to have executed
        self._last_job_n = 0
        self._expect_resend_ok = False
        self._sent_since_resend = False  # a line went out after the resend request: an ok next may be its own
        self._error_last_line: int | None = None  # "Last Line:" of a line error just before a resend request
        self._popped_at_resend = False
        self._resend_followers = [0, 0]  # replies right after a resend request: [not ok, ok]
        self._advanced = False
        self._poke: _InFlight | None = None  # the M105 poke in flight; the window is held until it is answered
        self._replied_since_poke = False
        self._t_sync = 0.0  # when the handshake was last sent
        self._t_sync_start = 0.0  # when the current handshake attempt began
        self._t_rx = 0.0
        self._t_temp = 0.0
        self._consecutive_timeouts = 0
        self._long_in_flight = 0
        self._autoreport = False
        self._heaters_off_when_synced = False  # a reboot mid-job: heaters off again once in step
        self._heaters_off_sent = False  # and they went out: answered once nothing is in flight
        # The congestion window, in lines in flight (None: only the byte window counts).
        # Marlin empties its RX buffer at every line error (gcode_line_error), so every
        # line behind a rejected one is lost, and the part of one that had arrived turns
        # the rest into a line of its own. One line in flight after an error spoils none.
        self._cwnd: int | None = None
        self._clean_oks = 0  # oks since the last error, towards widening the window
        self._widen_after = self.settings.widen_after_oks  # the run of clean oks that widens the window now
        self._cwnd_held = False  # the congestion window, not the bytes, held a line back during this run
        self._reset_window()
        # Host commands (not job lines) as their oks are counted, oldest first: a console
        # takes them from here to know that a command's replies are complete.
        self.acknowledged_commands: deque[str] = deque(maxlen=1024)

    def _transition(self, trigger: str) -> None:
        """The only place the state changes: by the table, with an event for each change."""
        new = TRANSITIONS.get((self.state, trigger))
        if new is None:
            raise RuntimeError(f"{trigger!r} is not allowed while the link is {self.state}")
        if new != self.state:
            self._events.append(StateChanged(self.state, new))
            self.state = new

    def _take_events(self) -> list:
        events, self._events = self._events, []
        return events

    # -- the caller's API ------------------------------------------------------------------

    def connect(self, now: float) -> list:
        """The port is open: send the handshake at once; it is repeated until an ok answers.

        A board that resets on open loses it in its bootloader and says ``start`` later,
        which sends it again; a board that does not reset (most with native USB) answers
        it at once, so no fixed wait comes before the first line.
        """
        self._transition("connect")
        self._t_sync_start = now
        self._sync(now, fresh=True)
        return self._take_events()

    def start_job(self, commands: Iterable[str], now: float) -> list:
        """Queue a job; comments and blank lines are dropped here."""
        if self.state != S.READY:
            raise RuntimeError(f"cannot start a job while {self.state}")
        self._job = (c for c in (L.clean(x) for x in commands) if c)
        self._job_peek = None
        self._job_count = 0
        self.stats.job_lines_sent = 0  # the daemon keeps one link for job after job
        self.abort_reason = None
        self._transition("start_job")
        self._t_rx = max(self._t_rx, now)
        return self._take_events()

    def pause(self) -> list:
        """Stop feeding job lines at a line boundary; lines in flight complete, host commands still go."""
        self._transition("pause")
        return self._take_events()

    def resume(self) -> list:
        """Feed job lines again from where :meth:`pause` stopped."""
        self._transition("resume")
        self._check_done()
        return self._take_events()

    @property
    def owes_heaters_off(self) -> bool:
        """A firmware that rebooted mid-job is still owed its heaters off: not yet sent once
        the link was in step again, or sent and not yet answered (with whatever else is in
        flight). Whoever drives the link after such an abort goes on until this is false."""
        return self._heaters_off_when_synced or (self._heaters_off_sent and bool(self._in_flight or self._host_queue))

    @property
    def paused(self) -> bool:
        return self.state == S.PAUSED

    def send_command(self, command: str) -> list:
        """Queue a host command, numbered and ahead of job lines.

        M108 and M410 go out of band, at once and unnumbered, when the firmware reported
        ``Cap:EMERGENCY_PARSER:1``: its parser acts on them as the bytes arrive, whatever is
        queued ahead. Without it they would only sit in the RX buffer, so they queue normally.
        """
        command = L.clean(command)
        if not command:
            return []
        if L.command_word(command) in EMERGENCY_COMMANDS and self.capabilities.get("EMERGENCY_PARSER"):
            data = command.encode("ascii") + b"\n"
            self._out += data
            # The line is still read and answered with an ok after what is ahead of it.
            self._in_flight.append(_InFlight(None, len(data)))
            self.stats.bytes_sent += len(data)
        else:
            self._host_queue.append(command)
        return []

    def cancel(self, reason: str = "cancelled") -> list:
        """Stop the job now: no further job lines, heaters off."""
        self._abort(reason)
        return self._take_events()

    def emergency_stop(self) -> list:
        """M112 out of band, raw and numbered, then heaters off; the link is halted afterwards.

        The raw M112 is taken even while the firmware waits for a resend (which would
        reject the numbered one); the numbered one is caught by checksum if noise hit the
        raw one. Either kills the firmware.
        """
        if self.state in (S.CLOSED, S.HALTED):
            return []
        self._out += b"M112\n" + L.numbered(self._next_n, "M112") + _HEATERS_OFF
        self._abort("emergency stop (M112)", heaters_off=False)
        self._transition("halt")
        return self._take_events()

    def connection_lost(self, why: str) -> list:
        """The port went away: the job ends, and nothing can be commanded."""
        self._abort(f"serial port lost: {why}", heaters_off=False)
        self._transition("lost")
        return self._take_events()

    def job_progress(self) -> tuple[int, int]:
        """(job lines acknowledged, job lines sent): acknowledged means neither in flight nor due for resending."""
        open_lines = {f.n for f in self._in_flight if f.job}
        if self._resend_from is not None:
            open_lines.update(n for n in range(self._resend_from, self._next_n) if self._history[n][2])
        sent = self.stats.job_lines_sent
        return max(0, sent - len(open_lines)), sent

    # -- bytes in ------------------------------------------------------------------------

    def receive_data(self, data: bytes, now: float) -> list:
        """Feed bytes from the firmware; return the events they complete."""
        self._rx += data
        while True:
            i = self._rx.find(b"\n")
            if i < 0:
                break
            raw = bytes(self._rx[:i])
            del self._rx[:i + 1]
            for reply in L.parse_reply(raw.decode("utf-8", "replace")):
                self._on_reply(reply, now)
        if len(self._rx) > 4096:  # a firmware that never sends a newline
            del self._rx[:-1024]
        return self._take_events()

    def _on_reply(self, reply, now: float) -> None:
        answers_resend = False
        if self._expect_resend_ok:
            self._expect_resend_ok = False
            followed_by_ok = isinstance(reply, L.Ok) and not reply.report  # "ok T:" answers an M105, never a resend
            answers_resend = followed_by_ok
            if not (followed_by_ok and self._sent_since_resend):  # else it may be the next line's ok: learn nothing
                self._resend_followers[followed_by_ok] += 1
            if not followed_by_ok and not self._popped_at_resend:
                self._pop_ack()  # no ok came with the resend request: count the rejected line now
        if isinstance(reply, (L.Ok, L.Resend, L.LineError, L.Busy, L.Wait, L.Start)):
            # Replies that show the command stream moving; autoreported temperatures
            # arrive whatever happens to oks, so they do not count.
            self._t_rx = now
            self._consecutive_timeouts = 0
            self._replied_since_poke = True
        error_last_line, self._error_last_line = self._error_last_line, None
        match reply:
            case L.Ok():
                self._on_ok(reply, now)
                if not answers_resend:
                    self._widen()
            case L.Resend(line=n):
                self._on_resend(self._checked_resend(n, error_last_line), now)
            case L.LineError(text=text, last_line=last):
                self._error_last_line = last
                self.stats.line_errors += 1
                self._back_off()
                self._events.append(FirmwareSaid(text))
            case L.Busy():
                pass  # a long command runs; the reply timer was reset above
            case L.Wait():
                # The firmware is idle with nothing queued, so any line still counted in
                # flight lost its ok, or was lost itself. Which, a poke will tell.
                if self._in_flight and self.state != S.SYNCING:
                    self._poke_now()
                self._check_done()
            case L.Start():
                if self.state in _JOB_STATES:
                    self._abort("the firmware restarted mid-job (it sent 'start'); its state is lost")
                    # Lines still in flight reach the rebooted firmware as line errors, and
                    # Marlin's drain at each may take the heaters-off just sent with them:
                    # they are commanded again, numbered, once the link is in step.
                    self._heaters_off_when_synced, self._heaters_off_sent = True, False
                if self.state in (S.SYNCING, S.READY):
                    self._transition("resync")
                    self._t_sync_start = now
                    self._sync(now, fresh=True)
            case L.Halted(text=text):
                if self.state in _LINKED:
                    self._abort(f"the firmware halted: {text}", heaters_off=False)
                    self._transition("halt")
            case L.Temperatures(readings=r):
                self.temperatures.update(r)
                self._events.append(TemperatureReport(r))
            case L.FirmwareInfo(fields=info):
                self.firmware.update(info)
            case L.Capability(name=name, enabled=on):
                self.capabilities[name] = on
                if name == "AUTOREPORT_TEMP" and on and not self._autoreport:
                    self._autoreport = True
                    self.send_command(f"M155 S{max(1, round(self.settings.temperature_interval_s))}")
            case L.FirmwareError(text=text) | L.Message(text=text):
                self._events.append(FirmwareSaid(text))

    def _on_ok(self, ok: L.Ok, now: float) -> None:
        self.stats.oks += 1
        if ok.line is not None and self.settings.flow == "auto":
            self._advanced = True
        if ok.line is not None and ok.line >= self._next_n:
            ok = L.Ok()  # a line never sent: noise on a digit (replies carry no checksum); count it as a plain ok
        if self._advanced and ok.line is not None:
            # Every line up to N was read; an unnumbered one at the head went before them.
            while self._in_flight and (self._in_flight[0].n is None or self._in_flight[0].n <= ok.line):
                self._pop_ack()
        elif ok.report and any(f.m105 for f in self._in_flight):
            # Only an executed M105 answers "ok T:", and lines run in order: the oldest M105
            # in flight and every line before it are done, whether or not their oks came.
            # This is where a count of oks that lost some lines up again.
            while True:
                f = self._pop_ack()
                if f.m105:
                    if f.n is not None:  # a numbered M105 ran, so every line before it was accepted
                        self._confirmed = max(self._confirmed, f.n)
                    break
        else:
            f = self._pop_ack()
            if f is not None and f.sent_at is not None:
                self._sample_reply_time(now - f.sent_at)
        if self.state == S.SYNCING:
            # The first ok answers the first M110; the second M110's ok (if the firmware
            # does not drop it as a duplicate) is counted like any other.
            self._transition("synced")
            if self._heaters_off_when_synced:
                self._heaters_off_when_synced, self._heaters_off_sent = False, True
                for command in _HEATERS_OFF.decode().splitlines():
                    self.send_command(command)
            self.send_command("M115")
            self._events.append(Ready())
        self._check_done()

    def _checked_resend(self, n: int, error_last_line: int | None) -> int:
        """The line a resend request asks for, cross-checked with the error line before it.

        Replies carry no checksum: noise on one digit of ``Resend: n`` would ask for a line
        far outside the history and end the job. Marlin prints ``Last Line: n-1`` just
        before; when the two disagree, the one that names a line in the history wins (the
        earlier if both do: resending more is safe), and neither means noise: ignored (0).
        """
        if error_last_line is None or error_last_line + 1 == n:
            return n
        candidates = [m for m in (n, error_last_line + 1) if m in self._history]
        return min(candidates) if candidates else 0

    def _on_resend(self, n: int, now: float) -> None:
        self.stats.resend_requests += 1
        self._expect_resend_ok = True
        self._sent_since_resend = False
        # Marlin follows a resend request with ok (gcode/queue.cpp, flush_and_request_resend:
        # "Resend: n", then "ok"; 1.x's FlushSerialRequestResend did the same); a firmware may
        # leave the ok out. Learn which from what usually follows, and on the latter count
        # the rejected line at once.
        not_ok, ok = self._resend_followers
        self._popped_at_resend = not_ok > ok
        if self._popped_at_resend:
            self._pop_ack()
        if n >= self._next_n or n < 1:
            self.stats.resend_requests_ignored += 1  # a line never sent: nothing to resend
            return
        self._back_off()  # (its error line did so already, if the firmware sent one)
        if n == self._dup_line and self._dup_budget > 0:
            self._dup_budget -= 1  # the echo of a line already rewound over
            self.stats.resend_requests_ignored += 1
            return
        if n not in self._history:
            self._abort(f"the firmware asked for line {n}, which is older than the resend history "
                        f"({self.settings.history_size} lines); stopping rather than send a wrong line")
            return
        count = self._resend_counts.get(n, 0) + 1
        self._resend_counts[n] = count
        if count > self.settings.max_resends_per_line:
            self._abort(f"line {n} was rejected {count - 1} times; the link is too noisy to go on")
            return
        self._dup_line = n
        self._dup_budget = max(0, self._sent_upto - n)
        self._resend_from = n
        self._sent_upto = n - 1
        # A line rejected again may be meeting the tail of an earlier copy: noise that makes
        # a newline splits one line in two, two replies come for it, and a resend sent at
        # the second lands in the RX buffer just as the firmware rejects the tail and drains
        # it, cut into another tail. Sent at once every time, that repeats for good. Waiting a
        # little longer at each request for the same line lets the stray tails come first.
        self._resend_not_before = now + (min(0.5, self.settings.resend_holdoff_s * 2 ** (count - 2))
                                         if count >= 2 else 0.0)

    # -- the congestion window -----------------------------------------------------------

    def _back_off(self) -> None:
        """A line error or a resend request: one line in flight until a run of clean oks.

        Every line already behind the rejected one is spoiled (thrown away by the
        firmware's drain, or rejected, or cut into a fragment) and costs another error;
        a noisy link keeps erring, so sending one line at a time keeps each error to
        itself, as stop-and-wait does. Lines already in flight still count: the window
        opens again only as they are answered.
        """
        if self._cwnd != 1:
            # An error while more than one line was in flight: the run that widened the
            # window was too short for this link. Ask for twice as long a run next time.
            self.stats.backoffs += 1
            self._widen_after = min(2 * self._widen_after, _MAX_WIDEN_AFTER)
        self._cwnd = 1
        self._clean_oks = 0
        self._cwnd_held = False

    def _reset_window(self) -> None:
        """A new link (or a rebooted firmware) starts with one line in flight, as TCP's slow start.

        The first error then spoils no line behind it; a clean link is fully open after
        about three runs of clean oks (some 200 lines): 0.3 % of a 5,000-line job's time
        in the virtual-time simulation, a few tens of milliseconds in all.
        """
        self._cwnd = 1 if self.settings.slow_start else None
        self._clean_oks = 0
        self._widen_after = self.settings.widen_after_oks
        self._cwnd_held = False

    def _widen(self) -> None:
        """One more line in flight after each run of clean oks (``widen_after_oks``, doubled per failed widening).

        Additive, as TCP grows after a loss: a link that errs again soon stays near one
        line, where an error spoils nothing else. Once the byte window, not this one, was
        what held lines back during a run, this one is lifted: a clean link loses nothing.
        """
        self._clean_oks += 1
        if self._clean_oks < self._widen_after:
            return
        self._clean_oks = 0
        if self._cwnd is None:
            # A whole run clean with the window open: the link has got better; widen sooner next time.
            self._widen_after = max(self.settings.widen_after_oks, self._widen_after // 2)
            return
        self._cwnd = self._cwnd + 1 if self._cwnd_held else None
        self._cwnd_held = False

    # -- bytes out -----------------------------------------------------------------------

    def data_to_send(self, now: float) -> bytes:
        """Everything that may go on the wire now: out-of-band bytes first, then numbered lines."""
        out = bytes(self._out)
        self._out.clear()
        if self.state not in _LINKED:
            return out
        chunks = [out]
        was_idle = not self._in_flight
        while True:
            item = self._next_line()
            if item is None:
                break
            kind, n, command, data = item
            if kind == "resend" and now < self._resend_not_before:
                break
            if not self._window_allows(len(data), kind):
                break
            job = self._commit(item)
            chunks.append(data)
            self._sent_since_resend = True
            entry = _InFlight(n, len(data), L.is_long(command), job, L.command_word(command) == "M105", now)
            self._in_flight.append(entry)
            self._long_in_flight += entry.long
            self._sent_upto = max(self._sent_upto, n)
            self.stats.bytes_sent += len(data)
        if was_idle and self._in_flight:
            self._t_rx = now  # the reply timer starts with the first line in flight
        return b"".join(chunks)

    def _next_line(self) -> tuple[str, int, str, bytes] | None:
        """What would be sent next, (kind, n, command, bytes), without committing it.

        Kinds in order of precedence: resend, host, job.
        """
        if self._resend_from is not None:
            n = self._resend_from
            return "resend", n, *self._history[n][:2]
        n = self._next_n
        if self._host_queue:
            cmd = self._host_queue[0]
            return "host", n, cmd, L.numbered(n, cmd)
        if self.state == S.PRINTING and self._job is not None:
            if self._job_peek is None:
                self._job_peek = next(self._job, None)
                if self._job_peek is None:
                    self._job = None
                    return None
            return "job", n, self._job_peek, L.numbered(n, self._job_peek)
        return None

    def _commit(self, item: tuple[str, int, str, bytes]) -> bool:
        """Account for a line about to go out; True when it is a job line."""
        kind, n, command, data = item
        if kind == "resend":
            self._resend_from = n + 1 if n + 1 < self._next_n else None
            self.stats.resent += 1
            return self._history[n][2]
        job = kind == "job"
        if job:
            self._last_job_n = n
            self._job_peek = None
            self._job_count += 1
            self.stats.job_lines_sent += 1
        else:
            self._host_queue.popleft()
        self._history[n] = (command, data, job)
        old = n - self.settings.history_size
        if old in self._history:
            del self._history[old]
            self._resend_counts.pop(old, None)
        self._next_n = n + 1
        self.stats.lines_sent += 1
        return job

    def _window_allows(self, size: int, kind: str) -> bool:
        """Room in the firmware's RX buffer, by the bytes of the lines in flight.

        Every line leaves room for one poke. While a poke is unanswered the window is
        held: only resends go (the firmware is answering, so they are due).
        """
        if not self._in_flight:
            return True
        if self.settings.flow == "stop_and_wait" or self.state == S.SYNCING:
            return False
        if self._poke is not None and kind != "resend":
            return False
        in_flight = sum(f.size for f in self._in_flight)
        if in_flight + size + len(POKE) > self.settings.rx_buffer_bytes - 1:
            return False
        if kind != "host" and self._cwnd is not None and len(self._in_flight) >= self._cwnd:
            # Host commands are few and may not wait: an M108 must reach a firmware
            # that heats for minutes with the line before it in flight.
            self._cwnd_held = True
            return False
        return True

    # -- timers ----------------------------------------------------------------------------

    def next_deadline(self) -> float | None:
        """When :meth:`poll` next has work to do, for the I/O loop's select timeout."""
        if self.state == S.SYNCING:
            return min(self._t_sync + self.settings.handshake_interval_s,
                       self._t_sync_start + self.settings.connect_timeout_s)
        times = []
        if self.state in _LINKED and self._held_by_cwnd():
            times.append(self._t_rx + self._quiet_limit())
        if self._resend_from is not None and self.state in _LINKED:
            if self._resend_not_before > self._t_rx:  # a hold-off, which began at the request (a reply)
                times.append(self._resend_not_before)
        if self._in_flight and self.state in _LINKED:
            times.append(self._t_rx + self._timeout_now())
        if self.state in (S.READY, *_JOB_STATES) and not self._autoreport:
            times.append(self._t_temp + self.settings.temperature_interval_s)
        return min(times) if times else None

    def _timeout_now(self) -> float:
        return self.settings.long_command_timeout_s if self._long_in_flight else self.settings.ok_timeout_s

    def poll(self, now: float) -> list:
        """Run the timers: handshake repeats, reply timeout, temperature polling."""
        if self.state == S.SYNCING:
            self._poll_syncing(now)
        elif self.state in _LINKED and self._in_flight and now - self._t_rx >= self._timeout_now():
            self._timed_out(now)
        elif self.state in _LINKED and self._held_by_cwnd() and now - self._t_rx >= self._quiet_limit():
            self._poke_now()  # see _held_by_cwnd
        if self.state in (S.READY, *_JOB_STATES) and not self._autoreport and \
                now - self._t_temp >= self.settings.temperature_interval_s:
            self._t_temp = now
            if "M105" not in self._host_queue:
                self.send_command("M105")
        return self._take_events()

    def _held_by_cwnd(self) -> bool:
        """The one-line window (or stop-and-wait) holds a resend or a job line back behind lines that may never be answered.

        A line behind a rejected one that the firmware's drain threw away whole gets no
        reply at all, nor does a handshake copy the firmware dropped; counted in flight,
        either would hold a one-line window until the ok timeout. After a silence longer
        than a reply takes (:meth:`_quiet_limit`), a poke tells exactly which lines are
        done. Not while a long command runs: its silence is expected.
        """
        if self._poke is not None or self._long_in_flight or not self._in_flight:
            return False
        item = self._next_line()
        if item is None:
            return False
        if self.settings.flow == "stop_and_wait":
            return True  # one line at a time, host commands too
        return self._cwnd is not None and len(self._in_flight) >= self._cwnd and item[0] != "host"

    def _quiet_limit(self) -> float:
        """How long a silence means "never answered": TCP's SRTT + 4 RTTVAR, at least resend_settle_s."""
        measured = self._srtt + 4 * self._rttvar if self._srtt is not None else 0.0
        return min(max(self.settings.resend_settle_s, measured), self.settings.ok_timeout_s)

    def _sample_reply_time(self, seconds: float) -> None:
        """One reply time, from a line sent to its plain ok, smoothed as TCP smooths round trips (RFC 6298)."""
        if self._srtt is None:
            self._srtt, self._rttvar = seconds, seconds / 2
        else:
            self._rttvar = 0.75 * self._rttvar + 0.25 * abs(self._srtt - seconds)
            self._srtt = 0.875 * self._srtt + 0.125 * seconds

    def _poll_syncing(self, now: float) -> None:
        if now - self._t_sync_start >= self.settings.connect_timeout_s:
            self.abort_reason = (f"the firmware answered none of the M110 handshakes sent over "
                                 f"{self.settings.connect_timeout_s:g} s; check the port and the baud rate")
            self._transition("give_up")
        elif now - self._t_sync >= self.settings.handshake_interval_s:
            in_flight = sum(f.size for f in self._in_flight)
            if in_flight + len(_HANDSHAKE) <= self.settings.rx_buffer_bytes - 1:
                self._sync(now, fresh=False)  # unanswered handshakes stay counted: their oks may yet come
            else:
                self._t_sync = now  # a busy firmware holds them in its RX buffer: do not overfill it

    def _timed_out(self, now: float) -> None:
        waited = now - self._t_rx
        self._consecutive_timeouts += 1
        self.stats.timeouts += 1
        self._events.append(TimedOut(self._consecutive_timeouts, waited))
        if self._consecutive_timeouts >= self.settings.max_timeouts:
            reason = (f"no reply from the firmware after {self._consecutive_timeouts} timeouts "
                      f"of {self._timeout_now():g} s")
            self._abort(reason, heaters_off=True)
            self.abort_reason = reason
            self._transition("give_up")
            return
        # Silence with lines in flight: their oks were lost, or the firmware has stopped
        # reading. They stay counted (so nothing can overfill its buffer) until a poke
        # tells which.
        if self._poke is not None and self._replied_since_poke:
            # Answered around but not itself: noise took the poke or its reply. Forget it.
            self._in_flight.remove(self._poke)
            self._poke = None
        self._poke_now()
        self._t_rx = now

    # -- helpers ---------------------------------------------------------------------------

    def _sync(self, now: float, fresh: bool) -> None:
        """Send the handshake, ``N0 M110 N0`` twice: line numbers restart at 1 after it.

        A fresh handshake (on connecting, or after a reboot) forgets every line: none of
        them can be answered any more. A repeat keeps the handshakes still in flight.
        """
        if fresh:
            self._clear_in_flight()
            self._history.clear()
            self._resend_counts.clear()
            self._confirmed = self._last_job_n = 0
            self._resend_from = None
            self._dup_line, self._dup_budget = None, 0
            self._next_n = 1
            self._sent_upto = 0
            self._host_queue.clear()
            self._poke = None
            self._reset_window()
        self._out += _HANDSHAKE
        self._in_flight.extend([_InFlight(0, len(_SYNC)), _InFlight(0, len(_SYNC))])
        self.stats.bytes_sent += len(_HANDSHAKE)
        self._t_sync = self._t_rx = now

    def _poke_now(self) -> None:
        """Send an M105 poke; the window holds until the latest poke is answered.

        The poke is unnumbered: the firmware takes it even while it waits for a resend, and
        its ``ok T:`` comes only once every line before it has been read, so it tells which
        lines in flight are done whatever their oks did. Every line leaves room for one.
        Another poke goes while one is unanswered only if it fits even when nothing in
        flight has been read: the firmware may have stopped reading, or the first poke's
        reply may have been lost to noise, and silence cannot tell which.
        """
        in_flight = sum(f.size for f in self._in_flight)
        if self._poke is not None and in_flight + len(POKE) > self.settings.rx_buffer_bytes - 1:
            return
        self._out += POKE
        self._poke = _InFlight(None, len(POKE), m105=True)
        self._replied_since_poke = False
        self._in_flight.append(self._poke)
        self.stats.pokes += 1
        self.stats.bytes_sent += len(POKE)

    def _pop_ack(self) -> _InFlight | None:
        if not self._in_flight:
            return None
        f = self._in_flight.popleft()
        if f.long:
            self._long_in_flight -= 1
        if f.n and not f.job and f.n in self._history:
            self.acknowledged_commands.append(self._history[f.n][0])
        if f is self._poke:
            self._poke = None
        return f

    def _clear_in_flight(self) -> None:
        self._in_flight.clear()
        self._long_in_flight = 0

    def _check_done(self) -> None:
        if not (self.state == S.PRINTING and self._job is None and self._job_peek is None and not self._in_flight
                and self._resend_from is None):
            return
        if self._confirmed >= self._last_job_n:
            self._transition("job_done")
            self._events.append(JobFinished(self._job_count))
            return
        # Every ok is in, but an ok also follows a rejected line whose resend request may
        # have been lost, and ADVANCED_OK acks lines when read, not run: prove the last
        # line ran with an M105 sent after it.
        if "M105" not in self._host_queue:
            self.send_command("M105")

    def _abort(self, reason: str, heaters_off: bool = True) -> None:
        if self.state not in _JOB_STATES:
            return
        self._job = None
        self._job_peek = None
        self.abort_reason = reason
        self._transition("abort")
        if heaters_off:
            self._out += _HEATERS_OFF
        self._events.append(JobAborted(reason))
