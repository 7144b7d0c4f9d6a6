"""The sans-IO host protocol, h11-style: every reply form, every split, every fault path."""

import pytest
from hypothesis import given, settings, strategies as st

from arxeld.gcode import lines as L
from arxeld.gcode.protocol import (POKE, TRANSITIONS, FirmwareSaid, HostProtocol, JobAborted, JobFinished, LinkSettings,
                                   LinkState, Ready, StateChanged, TemperatureReport, TimedOut)
from arxeld.mock.firmware import MockMarlin, MockSettings

from simulate import executed_moves, moves, simulate

SYNC = b"N0 M110 N0*125\n"


# --- lines ---------------------------------------------------------------------------------

# Checksums from the definition, "the XOR of every byte before the *", and from public
# pages; literals, so that a wrong checksum function cannot agree with itself.
PUBLISHED_CHECKSUMS = [
    # By hand: N 4E ^ 0 30 ^ ' ' 20 ^ M 4D ^ 1 31 ^ 1 31 ^ 0 30 ^ ' ' 20 ^ N 4E ^ 0 30 = 0x7D.
    ("N0 M110 N0", 125),
    # By hand: N 4E ^ 3 33 ^ ' ' 20 ^ T 54 ^ 0 30 = 0x39; also the RepRap wiki's G-code page example "N3 T0*57".
    ("N3 T0", 57),
    # https://3dprinting.stackexchange.com/questions/3118 (a host's log: "N0 M106*36", "N1 G28*18", "N2 M107*39").
    ("N0 M106", 36),
    ("N1 G28", 18),
    ("N2 M107", 39),
    # https://hubs.com/talk/t/error-message-bed-heater-doesnt-exist/7401/2, worked byte by byte there.
    ("N10 G92 X0 Y0 Z0 A0 B0", 107),
]


@pytest.mark.parametrize("body, cs", PUBLISHED_CHECKSUMS)
def test_checksum_matches_published_values(body, cs):
    assert L.checksum(body.encode()) == cs
    n, command = body[1:].split(" ", 1)
    assert L.numbered(int(n), command) == f"{body}*{cs}\n".encode()


def test_line_format_and_comments():
    assert L.numbered(0, "M110 N0") == SYNC == b"N0 M110 N0*125\n"
    assert L.clean("  G1 X1 ; travel ") == "G1 X1" and L.clean("; only a comment") == ""


def test_too_long_lines_counts_the_numbered_line_against_max_cmd_size():
    fits = "M117 " + "a" * 76  # 81 bytes + "N99999999 " + "*255\n" = 96
    assert len(f"N99999999 {fits}*255\n") == 96
    text = ["G28", "; a comment " + "x" * 200, "", fits + "   ; comment", fits + "b", "G1 X1"]
    assert list(L.too_long_lines(text, 96)) == [(5, 97)]
    assert list(L.too_long_lines(iter(["G1 " + "X1 " * 40]), 96)) == [(1, 137)]
    assert list(L.too_long_lines(text, 200)) == []


@pytest.mark.parametrize("text, expected", [
    ("ok", [L.Ok()]),
    ("ok N42 P15 B3", [L.Ok(42, 15, 3)]),
    ("ok T:200.5 /210.0 B:60.0 /60.0 @:127 B@:0", [L.Ok(report=True), L.Temperatures({"T": (200.5, 210.0), "B": (60.0, 60.0)})]),
    ("T:200.5 /210.0 B:60.0 /60.0 @:127 B@:0ok", [L.Temperatures({"T": (200.5, 210.0), "B": (60.0, 60.0)}), L.Ok(report=True)]),
    (" T:21.0 /0.0 B:20.5 /0.0 @:0 B@:0", [L.Temperatures({"T": (21.0, 0.0), "B": (20.5, 0.0)})]),
    ("Resend: 17", [L.Resend(17)]),
    ("Resend:17", [L.Resend(17)]),
    ("rs N17", [L.Resend(17)]),
    ("rs 17", [L.Resend(17)]),
    ("Error:checksum mismatch, Last Line: 16", [L.LineError("checksum", 16, "Error:checksum mismatch, Last Line: 16")]),
    ("Error:Line Number is not Last Line Number+1, Last Line: 16",
     [L.LineError("line_number", 16, "Error:Line Number is not Last Line Number+1, Last Line: 16")]),
    ("Error:No Checksum with line number, Last Line: 16",
     [L.LineError("no_checksum", 16, "Error:No Checksum with line number, Last Line: 16")]),
    ("echo:busy: processing", [L.Busy("echo:busy: processing")]),
    ("busy: processing", [L.Busy("busy: processing")]),
    ("wait", [L.Wait()]),
    ("start", [L.Start()]),
    ("Error:Printer halted. kill() called!", [L.Halted("Error:Printer halted. kill() called!")]),
    ("Error:Thermal Runaway, system stopped! Heater_ID: 0", [L.FirmwareError("Error:Thermal Runaway, system stopped! Heater_ID: 0")]),
    ("Cap:AUTOREPORT_TEMP:1", [L.Capability("AUTOREPORT_TEMP", True)]),
    ("Cap:EMERGENCY_PARSER:0", [L.Capability("EMERGENCY_PARSER", False)]),
    ("echo:Unknown command: \"G999\"", [L.Message("echo:Unknown command: \"G999\"")]),
    ("FIRMWARE_NAME:Marlin 2.1.2 (Jan 1 2024) SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin PROTOCOL_VERSION:1.0 "
     "MACHINE_TYPE:Delta EXTRUDER_COUNT:1",
     [L.FirmwareInfo({"FIRMWARE_NAME": "Marlin 2.1.2 (Jan 1 2024)", "SOURCE_CODE_URL": "github.com/MarlinFirmware/Marlin",
                      "PROTOCOL_VERSION": "1.0", "MACHINE_TYPE": "Delta", "EXTRUDER_COUNT": "1"})]),
    ("", []),
    ("o\x97", [L.Message("o\x97")]),
])
def test_every_reply_form(text, expected):
    assert L.parse_reply(text) == expected


# --- helpers ---------------------------------------------------------------------------------

def ready_host(**kw) -> HostProtocol:
    """A synchronised host; its window starts open (no slow start) unless asked, so that tests of the
    byte window, resends and pokes have several lines in flight from the first call."""
    kw.setdefault("slow_start", False)
    host = HostProtocol(LinkSettings(**kw))
    host.connect(0.0)
    assert host.data_to_send(0.0) == SYNC + SYNC
    events = host.receive_data(b"ok\nok\n", 0.0)
    assert Ready() in events and StateChanged(LinkState.SYNCING, LinkState.READY) in events
    assert host.data_to_send(0.0) == L.numbered(1, "M115")
    host.receive_data(b"FIRMWARE_NAME:Marlin\nCap:AUTOREPORT_TEMP:0\nok\n", 0.0)
    return host


def sent_lines(data: bytes) -> list[int]:
    return [int(x.split(b" ", 1)[0][1:]) for x in data.splitlines() if x.startswith(b"N")]


# --- connection ---------------------------------------------------------------------------

def test_handshake_goes_at_once_and_is_repeated_until_an_ok():
    host = HostProtocol(LinkSettings(handshake_interval_s=1.0))
    assert host.connect(0.0) == [StateChanged(LinkState.CLOSED, LinkState.SYNCING)]
    assert host.data_to_send(0.0) == SYNC + SYNC  # no wait for 'start': a native-USB board never says it
    host.poll(0.99)
    assert host.data_to_send(0.99) == b""
    host.poll(1.0)
    assert host.data_to_send(1.0) == SYNC + SYNC
    events = host.receive_data(b"ok\n", 1.01)
    assert Ready() in events and host.state == LinkState.READY
    # The three handshakes still unanswered stay counted: their oks are still to come.
    assert len(host._in_flight) == 3


def test_start_while_syncing_is_a_reboot_and_restarts_the_handshake():
    host = HostProtocol()
    host.connect(0.0)
    host.data_to_send(0.0)  # lost in the bootloader of a board that resets on open
    host.receive_data(b"echo: boot banner\nsta", 0.1)
    assert host.data_to_send(0.1) == b""
    host.receive_data(b"rt\n", 0.2)
    assert host.data_to_send(0.2) == SYNC + SYNC
    assert len(host._in_flight) == 2  # the handshakes sent before the reboot can never be answered
    host.receive_data(b"ok\nok\n", 0.3)
    assert host.state == LinkState.READY and host.data_to_send(0.3) == L.numbered(1, "M115")


def test_handshake_repeats_never_overfill_a_busy_firmware():
    host = HostProtocol(LinkSettings(rx_buffer_bytes=64, handshake_interval_s=1.0))
    host.connect(0.0)
    sent = host.data_to_send(0.0)
    for t in range(1, 10):
        host.poll(float(t))
        sent += host.data_to_send(float(t))
    assert len(sent) == 2 * len(SYNC + SYNC) <= 63


def test_no_answer_to_the_handshake_gives_up():
    host = HostProtocol(LinkSettings(connect_timeout_s=3.0))
    host.connect(0.0)
    host.poll(2.9)
    assert host.state == LinkState.SYNCING
    assert StateChanged(LinkState.SYNCING, LinkState.CLOSED) in host.poll(3.0)
    assert "none of the M110 handshakes" in host.abort_reason


def test_every_state_change_is_an_event_and_follows_the_table():
    host = ready_host()
    seen = [host.state]
    for event in host.start_job(moves(3), 0.0) + host.pause() + host.resume() + host.cancel():
        if isinstance(event, StateChanged):
            assert event.old == seen[-1] and any(k[0] == event.old and v == event.new for k, v in TRANSITIONS.items())
            seen.append(event.new)
    assert seen == [LinkState.READY, LinkState.PRINTING, LinkState.PAUSED, LinkState.PRINTING, LinkState.READY]
    with pytest.raises(RuntimeError, match="not allowed"):
        host.resume()  # not paused: the table has no (ready, resume)


def test_capabilities_choose_autoreport_over_polling():
    host = HostProtocol(LinkSettings(temperature_interval_s=2.0))
    host.connect(0.0)
    host.data_to_send(0.0)
    host.receive_data(b"ok\nok\n", 0.0)
    host.data_to_send(0.0)  # M115
    host.receive_data(b"Cap:AUTOREPORT_TEMP:1\nok\n", 0.1)
    assert host.data_to_send(0.1) == L.numbered(2, "M155 S2")
    events = host.receive_data(b"ok\n T:20.0 /0.0 B:20.0 /0.0 @:0 B@:0\n", 0.2)
    assert TemperatureReport({"T": (20.0, 0.0), "B": (20.0, 0.0)}) in events
    host.poll(10.0)
    assert b"M105" not in host.data_to_send(10.0)


def test_polls_m105_without_autoreport():
    host = ready_host(temperature_interval_s=2.0)
    host.poll(0.5)
    assert host.data_to_send(0.5) == b""
    host.poll(2.0)
    assert host.data_to_send(2.0) == L.numbered(2, "M105")


# --- flow control ---------------------------------------------------------------------------

def test_rx_byte_window_never_overfills_the_firmware_buffer():
    host = ready_host(rx_buffer_bytes=128)
    host.start_job(moves(50), 0.0)
    data = host.data_to_send(0.0)
    # Every line leaves room for one M105 poke (see the stall tests).
    assert 0 < len(data) + len(POKE) <= 127
    assert len(data) + len(L.numbered(len(sent_lines(data)) + 2, moves(50)[len(sent_lines(data))])) + len(POKE) > 127
    assert host.data_to_send(0.0) == b""  # window full
    host.receive_data(b"ok\n", 0.01)
    more = host.data_to_send(0.01)
    assert len(sent_lines(more)) >= 1


TEMP_OK = b"ok T:20.0 /0.0 B:20.0 /0.0 @:0 B@:0\n"


def test_stop_and_wait_sends_one_line_per_ok():
    host = ready_host(flow="stop_and_wait")
    host.start_job(moves(5), 0.0)
    for i in range(5):
        assert len(sent_lines(host.data_to_send(0.0))) == 1
        assert host.data_to_send(0.0) == b""
        host.receive_data(b"ok\n", 0.0)
    assert host.data_to_send(0.0) == L.numbered(7, "M105")
    assert JobFinished(5) in host.receive_data(TEMP_OK, 0.0)


def test_advanced_ok_acks_by_line_number_so_lost_oks_do_not_leak():
    host = ready_host(rx_buffer_bytes=128)
    host.start_job(moves(100), 0.0)
    first = sent_lines(host.data_to_send(0.0))
    # The oks for all but the last line were lost; ADVANCED_OK names the last line read.
    host.receive_data(b"ok N%d P15 B3\n" % first[-1], 0.1)
    second = sent_lines(host.data_to_send(0.1))
    assert second[0] == first[-1] + 1 and len(second) == len(first)


def test_advanced_ok_naming_a_line_never_sent_counts_as_one_ok():
    host = ready_host(rx_buffer_bytes=128)
    host.start_job(moves(100), 0.0)
    first = sent_lines(host.data_to_send(0.0))
    host.receive_data(b"ok N%d P15 B3\n" % first[0], 0.1)
    host.receive_data(b"ok N9%d P15 B3\n" % first[1], 0.1)  # a digit hit by noise
    assert len(first) > 2 and [f.n for f in host._in_flight] == first[2:]  # not every line up to N9...


def test_job_finishes_only_when_the_last_line_is_proven_accepted():
    host = ready_host()
    host.start_job(["G28", "; comment", "", "G1 X1"], 0.0)
    assert sent_lines(host.data_to_send(0.0)) == [2, 3]
    assert host.receive_data(b"ok\n", 1.0) == []
    # A plain ok also follows a rejected line whose resend request may have been lost.
    assert host.receive_data(b"ok\n", 1.0) == []
    assert host.data_to_send(1.0) == L.numbered(4, "M105")
    assert host.receive_data(TEMP_OK, 1.1) == [StateChanged(LinkState.PRINTING, LinkState.READY), JobFinished(2),
                                               TemperatureReport({"T": (20.0, 0.0), "B": (20.0, 0.0)})]


def test_lost_resend_request_at_the_end_of_a_job_is_recovered():
    host = ready_host()
    host.start_job(["G1 X1", "G1 X2"], 0.0)
    assert sent_lines(host.data_to_send(0.0)) == [2, 3]
    # Line 3 was corrupted; the firmware's "Resend: 3" was lost in noise, its ok arrived.
    host.receive_data(b"ok\nok\n", 0.1)
    assert host.data_to_send(0.1) == L.numbered(4, "M105")
    events = host.receive_data(b"Error:Line Number is not Last Line Number+1, Last Line: 2\nResend: 3\nok\n", 0.2)
    assert not any(isinstance(e, JobFinished) for e in events)
    assert host.data_to_send(0.2).startswith(L.numbered(3, "G1 X2"))


# --- resends ---------------------------------------------------------------------------------

def _printing(n_lines=30, **kw):
    host = ready_host(**kw)
    job = moves(n_lines)
    host.start_job(job, 0.0)
    return host, sent_lines(host.data_to_send(0.0))


ECHO_3 = b"Error:Line Number is not Last Line Number+1, Last Line: 2\nResend: 3\nok\n"


def test_resend_within_history_sends_the_same_bytes_again_one_line_at_a_time():
    host, first = _printing()
    assert first[:3] == [2, 3, 4]
    before = {n: L.numbered(n, moves(30)[n - 2]) for n in first}
    host.receive_data(b"ok\nError:checksum mismatch, Last Line: 2\nResend: 3\nok\n", 0.1)
    # Lines 4... are still in flight, doomed: the resend waits for their echoes, so that
    # the firmware's drain at an echo cannot take the resent line's first bytes with it.
    host.receive_data(ECHO_3 * (len(first) - 3), 0.15)
    assert host.data_to_send(0.15) == b""
    host.receive_data(ECHO_3, 0.2)
    assert host.data_to_send(0.2) == before[3]  # the same bytes, and only that line
    host.receive_data(b"ok\n", 0.3)
    assert host.data_to_send(0.3) == before[4]
    assert host.stats.line_errors == len(first) - 1 and host.stats.backoffs == 1


def test_duplicate_resend_requests_for_the_same_line_are_ignored():
    host, first = _printing(rx_buffer_bytes=256)
    host.receive_data(b"ok\nError:checksum mismatch, Last Line: 2\nResend: 3\nok\n", 0.1)
    host.data_to_send(0.1)
    echoes = ECHO_3 * sum(1 for n in first if n > 3)  # one echo per line sent after the rejected one
    host.receive_data(echoes, 0.2)
    assert host.stats.resend_requests_ignored == sum(1 for n in first if n > 3) > 1
    assert sent_lines(host.data_to_send(0.2)) == [3]
    host.receive_data(b"ok\n", 0.3)
    assert sent_lines(host.data_to_send(0.3)) == [4]  # moved on, did not rewind again


def test_resend_for_a_line_not_yet_sent_is_ignored():
    host, first = _printing()
    host.receive_data(b"Resend: %d\nok\n" % (first[-1] + 5), 0.1)
    assert host.stats.resend_requests_ignored == 1
    assert sent_lines(host.data_to_send(0.1))[0] == first[-1] + 1


def test_a_resend_request_hit_by_noise_is_checked_against_its_error_line():
    host, first = _printing()
    # "Resend: 3" with its first digit hit by noise: the error line before it says Last Line: 2.
    host.receive_data(b"Error:checksum mismatch, Last Line: 2\nResend: 8003\nok\n", 0.1)
    assert host.state == LinkState.PRINTING and host.stats.resend_requests_ignored == 0
    host.receive_data(b"ok\n" + ECHO_3 * (len(first) - 2), 0.1)  # line 2's ok; the echoes of the lines behind 3
    assert sent_lines(host.data_to_send(0.1)) == [3]
    # Both hit (neither names a line in the history): noise, ignored.
    ignored = host.stats.resend_requests_ignored  # the echoes
    host.receive_data(b"Error:checksum mismatch, Last Line: 7002\nResend: 9003\nok\n", 0.2)
    assert host.state == LinkState.PRINTING and host.stats.resend_requests_ignored == ignored + 1


def test_resend_outside_history_aborts_rather_than_send_a_wrong_line():
    host = ready_host(rx_buffer_bytes=64, history_size=10)  # history becomes 4 * 64 lines
    host.start_job(moves(2000), 0.0)
    t = 0.0
    while host.stats.lines_sent < 600:
        host.data_to_send(t)
        host.receive_data(b"ok\n", t)
        t += 0.001
    events = host.receive_data(b"Resend: 5\nok\n", t)
    aborted = [e for e in events if isinstance(e, JobAborted)]
    assert aborted and "older than the resend history" in aborted[0].reason
    out = host.data_to_send(t)
    assert out == b"M104 S0\nM140 S0\n"  # heaters off, no numbered line


def test_repeated_rejections_of_one_line_are_capped():
    host, _ = _printing(max_resends_per_line=3)
    for i in range(4):
        events = host.receive_data(b"Resend: 3\nok\n", 0.1 * i)
        host.data_to_send(0.1 * i)
        host._dup_budget = 0  # each request here is a fresh rejection, not an echo
    assert any(isinstance(e, JobAborted) and "rejected 3 times" in e.reason for e in events)


def test_resend_without_trailing_ok_still_counts_the_rejected_line():
    host, first = _printing()
    in_flight = len(host._in_flight)
    host.receive_data(b"Error:checksum mismatch, Last Line: 2\nResend: 3\n", 0.1)
    assert len(host._in_flight) == in_flight  # not yet known whether an ok follows
    host.receive_data(b"Error:Line Number is not Last Line Number+1, Last Line: 2\nResend: 3\n", 0.1)
    # No ok followed the first request, so it was counted then; the echo is counted at once.
    assert len(host._in_flight) == in_flight - 2
    host.receive_data(b"ok\n", 0.2)
    assert len(host._in_flight) == in_flight - 3


# --- timeouts ---------------------------------------------------------------------------------

def test_ok_timeout_pokes_with_m105_and_gives_up_after_n():
    host, _ = _printing(ok_timeout_s=1.0, max_timeouts=3)
    assert host.poll(0.9) == []
    events = host.poll(1.0)
    assert events == [TimedOut(1, 1.0)]
    assert b"M105" in host.data_to_send(1.0)
    assert isinstance(host.poll(2.0)[0], TimedOut)
    host.data_to_send(2.0)
    events = host.poll(3.0)
    assert any(isinstance(e, JobAborted) and "3 timeouts" in e.reason for e in events)
    assert host.data_to_send(3.0) == b"M104 S0\nM140 S0\n"


def test_long_commands_are_exempt_and_busy_keeps_the_link_alive():
    host = ready_host(ok_timeout_s=1.0, long_command_timeout_s=100.0)
    host.start_job(["M109 S200", "G1 X1"], 0.0)
    host.data_to_send(0.0)
    assert host.poll(50.0) == []  # heating: no ok for 50 s is fine
    host.receive_data(b"echo:busy: processing\n", 99.0)
    assert host.poll(150.0) == []  # busy pushed the deadline
    assert isinstance(host.poll(199.0)[0], TimedOut)


def test_busy_resets_the_ok_timer_for_ordinary_lines():
    host, _ = _printing(ok_timeout_s=1.0)
    for t in (0.8, 1.6, 2.4):
        host.receive_data(b"echo:busy: processing\n", t)
        assert host.poll(t + 0.5) == []


def test_autoreported_temperatures_do_not_hide_lost_oks():
    host, _ = _printing(ok_timeout_s=1.0)
    host.receive_data(b"T:20.0 /0.0 B:20.0 /0.0 @:0 B@:0\n", 0.9)
    assert isinstance(host.poll(1.0)[0], TimedOut)


def test_wait_holds_the_window_and_a_poke_tells_which_lines_are_done():
    host, first = _printing(n_lines=3)
    host.receive_data(b"wait\n", 0.5)
    # The lines stay counted in flight (their oks may yet come); only a poke goes out.
    assert [f.n for f in host._in_flight if f.n] == first
    assert host.data_to_send(0.5) == POKE
    events = host.receive_data(TEMP_OK, 0.6)
    assert not host._in_flight  # "ok T:" came after every line before the poke
    assert sent_lines(host.data_to_send(0.6)) == [first[-1] + 1]  # M105 proves the end of the job
    assert JobFinished(3) in host.receive_data(TEMP_OK, 0.7) and JobFinished(3) not in events


def test_late_oks_after_a_stall_free_the_right_lines_and_never_overfill():
    host, first = _printing(n_lines=100, ok_timeout_s=1.0, rx_buffer_bytes=95)
    in_flight = sum(f.size for f in host._in_flight)
    events = host.poll(1.0)  # the firmware stopped reading: silence
    assert events == [TimedOut(1, 1.0)]
    assert host.data_to_send(1.0) == POKE and in_flight + len(POKE) <= 94
    host.poll(2.0)
    # A second poke would fit only if the firmware had read something; silence cannot say so.
    assert in_flight + 2 * len(POKE) > 94 and host.data_to_send(2.0) == b""
    # The stall ends: the oks come late, one per line, then the poke's "ok T:".
    host.receive_data(b"ok\n", 2.5)
    assert [f.n for f in host._in_flight][:2] == first[1:3]
    assert host.data_to_send(2.5) == b""  # still held: the window opens when the poke is answered
    host.receive_data(b"ok\n" * (len(first) - 1) + TEMP_OK, 2.6)
    assert not host._in_flight
    assert sent_lines(host.data_to_send(2.6))[0] == first[-1] + 1


def test_a_poke_answer_resynchronises_a_count_that_lost_oks():
    host, first = _printing(n_lines=100, ok_timeout_s=1.0)
    host.poll(1.0)
    assert host.data_to_send(1.0) == POKE
    # Every line ran but its ok was lost: only the poke answers.
    host.receive_data(TEMP_OK, 1.1)
    assert not host._in_flight and sent_lines(host.data_to_send(1.1))[0] == first[-1] + 1


def test_a_poke_lost_to_noise_is_replaced():
    host, first = _printing(n_lines=100, ok_timeout_s=1.0)
    host.poll(1.0)
    assert host.data_to_send(1.0) == POKE
    host.receive_data(b"ok\n" + b"o\x83\n", 1.2)  # one late ok; the poke's reply is garbage
    host.poll(2.2)
    assert host.data_to_send(2.2) == POKE  # the firmware was talking, so the first poke is gone
    host.receive_data(TEMP_OK, 2.3)
    assert not host._in_flight and sent_lines(host.data_to_send(2.3))[0] == first[-1] + 1


def test_a_poke_is_answered_while_a_resend_waits_for_room():
    # The oks of two lines were lost, then a line was rejected: its resend cannot fit
    # behind the lines still counted. The unnumbered poke is taken all the same.
    host = ready_host(rx_buffer_bytes=100, ok_timeout_s=1.0)
    host.start_job(moves(20), 0.0)
    first = sent_lines(host.data_to_send(0.0))
    assert len(first) == 3
    # A firmware that sends no ok after a resend request (Marlin sends one: see the mock's resend_ok).
    host.receive_data(b"Error:checksum mismatch, Last Line: %d\nResend: %d\n" % (first[-1] - 1, first[-1]), 0.1)
    assert host.data_to_send(0.1) == b""  # no room for the resend
    host.poll(1.1)
    assert host.data_to_send(1.1) == POKE
    host.receive_data(TEMP_OK, 1.2)
    assert sent_lines(host.data_to_send(1.2))[0] == first[-1]  # the resend goes now


# --- live controls -------------------------------------------------------------------------

def test_pause_stops_job_lines_at_a_line_boundary_and_resume_goes_on():
    host, first = _printing(n_lines=20)
    assert host.pause() == [StateChanged(LinkState.PRINTING, LinkState.PAUSED)]
    host.receive_data(b"ok\n" * len(first), 0.1)
    host.send_command("M117 paused")
    assert host.data_to_send(0.1) == L.numbered(first[-1] + 1, "M117 paused")  # host commands still go
    assert host.job_progress() == (len(first), len(first))
    host.receive_data(b"ok\n", 0.2)
    assert host.data_to_send(0.2) == b""  # no job line while paused
    host.resume()
    assert sent_lines(host.data_to_send(0.3))[0] == first[-1] + 2


def test_job_progress_counts_lines_in_flight_and_due_for_resend_as_not_acknowledged():
    host, first = _printing(n_lines=20)
    assert host.job_progress() == (0, len(first))
    host.receive_data(b"ok\n", 0.1)
    assert host.job_progress() == (1, len(first))
    host.receive_data(b"Error:checksum mismatch, Last Line: %d\nResend: %d\nok\n" % (first[0], first[1]), 0.2)
    assert host.job_progress() == (1, len(first))  # the rejected line's ok freed bytes, not the line


def test_job_progress_counts_this_jobs_lines_only():
    """The daemon keeps one link for job after job: the second job's progress is its own
    lines (it counted the first job's too, and the page showed a second job 783 % printed)."""
    host = ready_host()
    now = 0.0
    for job in (["G1 X%d" % i for i in range(12)], ["G1 Y1", "G1 Y2"]):
        host.start_job(job, now)
        finished = False
        while not finished:
            now += 0.01
            out = host.data_to_send(now)
            # A temperature with each ok: the M105 sent after the last line proves it ran.
            finished = any(isinstance(e, JobFinished) for e in host.receive_data(TEMP_OK * len(sent_lines(out)), now))
        assert host.job_progress() == (len(job), len(job))


@pytest.mark.parametrize("parser", [True, False])
def test_m108_and_m410_go_out_of_band_only_with_the_emergency_parser(parser):
    host = HostProtocol(LinkSettings(slow_start=False))
    host.connect(0.0)
    host.data_to_send(0.0)
    host.receive_data(b"ok\nok\n", 0.0)
    host.data_to_send(0.0)
    host.receive_data(b"Cap:EMERGENCY_PARSER:%d\nCap:AUTOREPORT_TEMP:0\nok\n" % parser, 0.0)
    host.start_job(moves(50), 0.0)
    first = sent_lines(host.data_to_send(0.0))  # the window is full
    host.send_command("M108")
    host.send_command("M410")
    if parser:
        assert host.data_to_send(0.1) == b"M108\nM410\n"  # at once, ahead of every line not yet sent
    else:
        assert host.data_to_send(0.1) == b""  # they wait their turn
        host.receive_data(b"ok\n" * len(first), 0.2)
        assert host.data_to_send(0.2).startswith(L.numbered(first[-1] + 1, "M108") + L.numbered(first[-1] + 2, "M410"))


# --- resets, halts, emergency stop ---------------------------------------------------------------

def test_start_mid_job_is_a_firmware_reset():
    host, _ = _printing()
    events = host.receive_data(b"start\n", 0.5)
    aborted = [e for e in events if isinstance(e, JobAborted)]
    assert aborted and "restarted" in aborted[0].reason
    out = host.data_to_send(0.5)
    assert out == b"M104 S0\nM140 S0\n" + SYNC + SYNC
    assert host.state != "printing"
    # Lines in flight meet the rebooted firmware as line errors, whose drain may take those
    # two: once in step again, the heaters are commanded off again, numbered.
    host.receive_data(b"ok\n", 0.6)
    assert host.data_to_send(0.6).startswith(L.numbered(1, "M104 S0") + L.numbered(2, "M140 S0") + L.numbered(3, "M115"))


def test_halt_ends_the_job():
    host, _ = _printing()
    events = host.receive_data(b"Error:Printer halted. kill() called!\n", 0.5)
    assert any(isinstance(e, JobAborted) and "halted" in e.reason for e in events)
    assert host.state == "halted" and host.data_to_send(0.6) == b""


def test_emergency_stop_is_out_of_band_numbered_then_heaters_off():
    host, first = _printing()
    events = host.emergency_stop()
    assert StateChanged(LinkState.READY, LinkState.HALTED) in events
    assert any(isinstance(e, JobAborted) and "emergency stop" in e.reason for e in events)
    n = first[-1] + 1
    assert host.data_to_send(1.0) == b"M112\n" + L.numbered(n, "M112") + b"M104 S0\nM140 S0\n"
    assert host.state == LinkState.HALTED and host.data_to_send(1.1) == b""


# --- the same bytes, split anywhere ----------------------------------------------------------------

# Reply groups; the host is asked for output after each group, as an I/O loop would be.
GROUPS = [b"start\necho:Marlin\n", b"ok\nok\n", b"FIRMWARE_NAME:Marlin\nCap:AUTOREPORT_TEMP:1\nCap:EMERGENCY_PARSER:0\nok\n",
          b"ok\nok\n", b"Error:checksum mismatch, Last Line: 3\nResend: 4\nok\n",
          b"Error:Line Number is not Last Line Number+1, Last Line: 3\nResend: 4\nok\n",
          b"ok T:20.0 /0.0 B:20.0 /0.0 @:0 B@:0\necho:busy: processing\nok N5 P15 B3\n",
          b" T:199.0 /200.0 B:60.0 /60.0 @:0 B@:0ok\nwait\n", b"ok\nrs N9\nok\n", b"ok\nok\nok\nok\n"]
SESSION = b"".join(GROUPS)
BOUNDARIES = {sum(len(g) for g in GROUPS[:i + 1]) for i in range(len(GROUPS))}


def _replay(cuts):
    """Feed SESSION cut at ``cuts`` (plus the group boundaries); return everything observable."""
    host = HostProtocol(LinkSettings(rx_buffer_bytes=64))
    host.connect(0.0)
    events, sent, started = [], [], False
    points = sorted(set(cuts) | BOUNDARIES | {0})
    for a, b in zip(points, points[1:]):
        new = host.receive_data(SESSION[a:b], 1.0)
        events += [e for e in new if not isinstance(e, FirmwareSaid)]
        if not started and any(isinstance(e, Ready) for e in new):
            host.start_job(moves(12), 1.0)
            started = True
        if b in BOUNDARIES:
            sent.append(host.data_to_send(1.0))
    return events, sent, host.stats, host.state, host.temperatures


def test_session_covers_the_interesting_paths():
    events, sent, stats, state, temps = _replay([])
    assert stats.resend_requests == 3 and stats.resend_requests_ignored >= 1 and stats.resent >= 1
    assert temps["T"] == (199.0, 200.0)
    assert any(isinstance(e, Ready) for e in events)


def test_same_bytes_split_at_every_offset_give_the_same_result():
    whole = _replay([])
    for i in range(len(SESSION) + 1):
        assert _replay([i]) == whole, f"split at {i}"


def test_same_bytes_one_at_a_time():
    assert _replay(range(len(SESSION) + 1)) == _replay([])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, len(SESSION)), max_size=12))
def test_same_bytes_split_at_any_set_of_offsets(cuts):
    assert _replay(cuts) == _replay([])


# --- the simulated firmware's line errors, as Marlin's queue.cpp has them -----------------------------

def _mock_replies(fw: MockMarlin) -> list[str]:
    return fw.take_output().decode().splitlines()


BAD_2 = b"N2 G1 X1*98\n"  # its checksum is 99
assert L.numbered(2, "G1 X1") == b"N2 G1 X1*99\n"


@pytest.mark.parametrize("drain", [True, False])
def test_mock_drains_its_rx_buffer_at_a_line_error_as_marlin_does(drain):
    # Marlin's GCodeQueue::gcode_line_error reads the RX buffer empty before it asks for
    # the resend; a firmware that keeps the buffer rejects each line behind on its own.
    behind = L.numbered(3, "G1 X2") + L.numbered(4, "G1 X3") + L.numbered(5, "G1 X4")[:7]
    fw = MockMarlin(MockSettings(baud=0, reset_on_open=False, drain_on_error=drain))
    fw.receive(L.numbered(1, "G1 X0") + BAD_2 + behind, 0.0)
    fw.step(0.0)
    replies = _mock_replies(fw)
    errors = [r for r in replies if r.startswith("Error:")]
    if drain:
        assert errors == ["Error:checksum mismatch, Last Line: 1"]
        assert fw.line_errors == fw.drains == 1 and fw.drained_lines == 2
        fw.receive(L.numbered(5, "G1 X4")[7:], 0.0)  # the rest of the line the drain cut
        fw.step(0.0)
        assert fw.fragments == 1 and fw.line_errors == 2  # it has a '*' and no N: rejected, not run
    else:
        assert len(errors) == 3 and fw.drains == 0 and fw.drained_lines == 0
        assert all("Last Line: 1" in e for e in errors)
    assert [c for c in fw.executed if c.startswith("G1")] == ["G1 X0"]


@pytest.mark.parametrize("resend_ok", [True, False])
def test_mock_follows_a_resend_request_with_ok_unless_told_not_to(resend_ok):
    # Marlin's flush_and_request_resend prints "Resend: <n>" and then "ok" (gcode/queue.cpp);
    # resend_ok=0 stands for a firmware that leaves the ok out.
    fw = MockMarlin(MockSettings(baud=0, reset_on_open=False, resend_ok=resend_ok))
    fw.receive(L.numbered(1, "G1 X0"), 0.0)
    fw.step(0.0)
    assert _mock_replies(fw) == ["ok"]
    fw.receive(BAD_2, 0.0)
    fw.step(0.0)
    assert _mock_replies(fw) == ["Error:checksum mismatch, Last Line: 1", "Resend: 2"] + (["ok"] if resend_ok else [])
    assert fw.resends_without_ok == (0 if resend_ok else 1)
    fw.receive(L.numbered(2, "G1 X1"), 0.0)  # the resent line
    fw.step(0.0)
    assert _mock_replies(fw) == ["ok"] and fw.counters()["retransmitted"] == 1 and fw.counters()["line_errors"] == 1


def test_a_line_asked_for_again_waits_a_growing_hold_off():
    # Noise that makes a newline splits a line in two and two replies come; a resend sent at
    # once at the second is cut by the drain at the first tail's rejection, again and again.
    host = ready_host(resend_holdoff_s=0.01)
    host.start_job(["G1 X1"], 0.0)
    line = L.numbered(2, "G1 X1")
    assert host.data_to_send(0.0) == line
    rejected = b"Error:checksum mismatch, Last Line: 1\nResend: 2\nok\n"
    host.receive_data(rejected, 1.0)
    assert host.data_to_send(1.0) == line  # the first request: at once
    for t, wait in ((1.001, 0.01), (1.02, 0.02)):
        host.receive_data(rejected, t)
        assert host.data_to_send(t) == b"" and host.next_deadline() == pytest.approx(t + wait)
        assert host.data_to_send(t + wait * 0.9) == b""
        assert host.data_to_send(t + wait) == line


def test_lines_the_drain_threw_away_are_found_by_a_poke_not_by_the_ok_timeout():
    host, first = _printing(ok_timeout_s=4.0, resend_settle_s=0.1)
    assert len(first) >= 3
    # Line 3 is rejected; the firmware's drain threw away every line behind it: no echo will come.
    host.receive_data(b"ok\nError:checksum mismatch, Last Line: 2\nResend: 3\nok\n", 0.01)
    host.poll(0.06)
    assert host.data_to_send(0.06) == b""  # an echo may still come
    assert host.next_deadline() == pytest.approx(0.11)  # replies take 10 ms here: the floor, 0.1 s, counts
    host.poll(0.11)
    assert host.data_to_send(0.11) == POKE  # quiet: poke now, not after 4 s
    host.receive_data(TEMP_OK, 0.12)
    assert not host._in_flight and host.data_to_send(0.12) == L.numbered(3, moves(30)[1])
    assert host.stats.timeouts == 0


def test_the_quiet_that_means_never_answered_follows_the_measured_reply_time():
    # A firmware whose oks take 0.5 s (a full planner, slow moves) is not poked at 0.1 s.
    host = ready_host(flow="stop_and_wait", resend_settle_s=0.1, ok_timeout_s=4.0)
    host.start_job(moves(40), 0.0)
    t = 0.0
    for _ in range(30):
        assert len(sent_lines(host.data_to_send(t))) == 1
        t += 0.5
        host.receive_data(b"ok\n", t)
    limit = host._quiet_limit()
    assert 0.5 <= limit < 0.6
    assert len(sent_lines(host.data_to_send(t))) == 1
    host.poll(t + 0.45)
    assert host.data_to_send(t + 0.45) == b""  # as long as a reply takes: no poke
    assert host.next_deadline() == pytest.approx(t + limit)
    host.poll(t + limit)
    assert host.data_to_send(t + limit) == POKE and host.stats.timeouts == 0


def test_drained_lines_in_virtual_time_cost_no_timeout():
    # The firmware takes bytes in 5 ms steps, so lines pile up behind a rejected one and
    # its drain throws them away whole (they are never answered).
    drained = pokes = 0
    for seed in (1, 3):
        job = moves(2000)
        host, fw, events, _ = simulate(job, MockSettings(seed=seed, **NOISY), LinkSettings(), dt=0.005)
        assert any(isinstance(e, JobFinished) for e in events), host.abort_reason
        assert executed_moves(fw) == job and host.stats.timeouts == 0
        drained, pokes = drained + fw.drained_lines, pokes + host.stats.pokes
    assert drained > 0 and pokes > 0


@pytest.mark.parametrize("resend_ok", [True, False])
def test_host_counts_the_rejected_line_once_with_or_without_the_ok_after_a_resend(resend_ok):
    # Both behaviours, fed to the host by hand: the rejected line and the one behind it
    # leave the count of lines in flight exactly once each, and the resend goes after the echo.
    host, first = _printing()
    tail = b"ok\n" if resend_ok else b""
    host.receive_data(b"ok\nError:checksum mismatch, Last Line: 2\nResend: 3\n" + tail, 0.1)
    # With the ok, line 3 is counted at once; without, once the next reply shows no ok came.
    assert len(host._in_flight) == len(first) - (2 if resend_ok else 1)
    for _ in first[2:]:
        host.receive_data(b"Error:Line Number is not Last Line Number+1, Last Line: 2\nResend: 3\n" + tail, 0.2)
    # Without the ok, the first request was counted at the second, which showed none came;
    # from then on, having learnt it, the host counts each request at once.
    assert not host._in_flight
    assert host.data_to_send(0.3) == L.numbered(3, moves(30)[1])
    host.receive_data(b"ok\n", 0.4)
    assert sent_lines(host.data_to_send(0.4)) == [4]


# --- against the simulated firmware, in virtual time ---------------------------------------------------

@pytest.mark.parametrize("faults", [
    {},
    {"corrupt_rx": 1e-3, "corrupt_tx": 1e-3},
    {"drop_ok": 0.01},
    {"resend_ok": False, "corrupt_rx": 2e-3},
    {"advanced_ok": True, "drop_ok": 0.02, "corrupt_rx": 1e-3},
    {"corrupt_rx": 1e-4, "corrupt_tx": 1e-3, "corrupt_max_per_line": 0},  # a merged reply only loses an ok
    {"wait_after": 0.2, "drop_ok": 0.05},
])
def test_every_line_runs_exactly_once_in_order(faults):
    job = moves(1500)
    host, fw, events, _ = simulate(job, MockSettings(speedup=1000, seed=11, **faults))
    assert any(isinstance(e, JobFinished) for e in events), host.abort_reason
    assert executed_moves(fw) == job
    assert fw.overruns == 0
    assert_faults_happened(fw, MockSettings(**faults))


def assert_faults_happened(fw, asked: MockSettings):
    """A fault test that injected nothing would pass for the wrong reason."""
    if asked.corrupt_rx:
        assert fw.corrupted_rx > 0
    if asked.corrupt_tx:
        assert fw.corrupted_tx > 0
    if asked.drop_ok:
        assert fw.dropped_oks > 0
    if not asked.resend_ok:
        assert fw.resends_without_ok > 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), rx=st.floats(0, 3e-3), tx=st.floats(0, 3e-3), drop=st.floats(0, 0.05),
       resend_ok=st.booleans(), advanced=st.booleans(), stall=st.sampled_from([0, 0, 120]),
       wait=st.sampled_from([0.0, 0.0, 0.2]), small=st.booleans())
def test_exactly_once_under_random_faults(seed, rx, tx, drop, resend_ok, advanced, stall, wait, small):
    # Stalls, 'wait', and a firmware that takes a line at a time, on top of noise and lost oks.
    job = moves(300, start=seed)
    buffers = {"bufsize": 1, "rx_buffer": 64} if small else {}
    host, fw, events, _ = simulate(job, MockSettings(speedup=1000, seed=seed, corrupt_rx=rx, corrupt_tx=tx,
                                                     drop_ok=drop, resend_ok=resend_ok, advanced_ok=advanced,
                                                     stall_at=stall, stall_s=0.8, wait_after=wait, **buffers),
                                   LinkSettings(ok_timeout_s=0.3, rx_buffer_bytes=64 if small else 128))
    assert any(isinstance(e, JobFinished) for e in events), host.abort_reason
    assert executed_moves(fw) == job
    assert fw.overruns == 0


@pytest.mark.parametrize("flow", ["auto", "stop_and_wait"])
@pytest.mark.parametrize("resend_ok", [True, False])
def test_resend_requests_with_and_without_their_ok(resend_ok, flow):
    # Marlin sends "Resend: n" and then ok (queue.cpp's flush_and_request_resend); another
    # firmware may leave the ok out. Learning the latter takes at most one timeout;
    # counting the next line's ok as the resend's would cost a timeout at every error.
    job = moves(400)
    host, fw, events, _ = simulate(job, MockSettings(speedup=1000, seed=2, resend_ok=resend_ok, corrupt_rx=2e-3),
                                   LinkSettings(flow=flow, ok_timeout_s=0.3))
    assert any(isinstance(e, JobFinished) for e in events), host.abort_reason
    assert executed_moves(fw) == job and fw.overruns == 0
    assert fw.line_errors > 10 and host.stats.timeouts <= (0 if resend_ok else 2)
    assert fw.resends_without_ok == (0 if resend_ok else fw.line_errors)


NOISY = {"speedup": 1000, "corrupt_rx": 1e-3}  # and drain_on_error, the mock's default, as Marlin does


def _noisy_line_errors(flow: str, seeds: range, **link) -> int:
    """Line errors the firmware reported over 2,000-line jobs at 1e-3 noise per byte, one job per seed."""
    total = 0
    for seed in seeds:
        job = moves(2000, start=seed)
        host, fw, events, _ = simulate(job, MockSettings(seed=seed, **NOISY), LinkSettings(flow=flow, ok_timeout_s=0.5, **link))
        assert any(isinstance(e, JobFinished) for e in events), host.abort_reason
        assert executed_moves(fw) == job and fw.overruns == 0
        assert fw.corrupted_rx > 0 and fw.line_errors >= fw.corrupted_rx // 2  # the noise hit, and was seen
        total += fw.line_errors
    return total


def test_windowed_link_errs_no_more_than_stop_and_wait_on_a_noisy_line():
    # At every line error Marlin drains its RX buffer: a line behind the rejected one is
    # lost, rejected or cut into a fragment, each another error. One line in flight after
    # an error, widened only after runs of clean oks, keeps the count near stop-and-wait's.
    # Six jobs each, summed: the corruptions themselves vary by a few % from job to job.
    seeds = range(6)
    stop_and_wait = _noisy_line_errors("stop_and_wait", seeds)
    windowed = _noisy_line_errors("auto", seeds)
    assert stop_and_wait > 200
    assert windowed <= 1.10 * stop_and_wait, (windowed, stop_and_wait)


def test_a_window_that_widens_at_once_errs_far_more_against_the_drain():
    # The control for the test above: it can fail. Widening after every clean ok, with no
    # slow start, is close to the old window, and the drain costs it about half as many errors again.
    seeds = range(6)
    stop_and_wait = _noisy_line_errors("stop_and_wait", seeds)
    eager = _noisy_line_errors("auto", seeds, widen_after_oks=1, slow_start=False)
    assert eager > 1.25 * stop_and_wait, (eager, stop_and_wait)


def test_slow_start_and_backoff_cost_a_clean_line_under_2_percent():
    # On a clean line no error ever comes, so only the slow start differs from an open
    # window from the first line (the link as it was). Virtual time: deterministic.
    job = moves(5000)
    runs = {}
    for name, link in (("default", {}), ("open", {"slow_start": False}), ("stop_and_wait", {"flow": "stop_and_wait"})):
        host, fw, events, t = simulate(job, MockSettings(speedup=1000), LinkSettings(ok_timeout_s=0.5, **link))
        assert any(isinstance(e, JobFinished) for e in events) and executed_moves(fw) == job
        assert fw.line_errors == 0 and host.stats.backoffs == 0
        runs[name] = t
    assert runs["default"] <= 1.02 * runs["open"], runs
    assert runs["default"] < 0.9 * runs["stop_and_wait"], runs  # the window did open


def test_long_commands_with_busy_in_virtual_time():
    job = ["M109 S200", "G28"] + moves(50) + ["G4 S3"] + moves(50, 50)
    host, fw, events, t = simulate(job, MockSettings(speedup=10, busy_interval=1.0),
                                   LinkSettings(ok_timeout_s=0.5))
    assert any(isinstance(e, JobFinished) for e in events), host.abort_reason
    assert host.stats.timeouts == 0  # heating for 18 s and homing are not timeouts
    assert fw.overruns == 0
    assert [c for c in fw.executed if not c.startswith(("M105", "M115", "M110", "M155"))] == job
