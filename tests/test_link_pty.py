"""The serial link through real pseudo-terminals against the simulated Marlin.

``mock://`` starts the firmware on a fresh pty in a thread; the standalone ``arxeld-mock``
runs it in its own process. Every byte crosses a real tty in both.
"""

import subprocess
import sys
import threading
import time

import pytest

from arxeld.errors import ArxelError
from arxeld.gcode.protocol import LinkSettings
from arxeld.mock.firmware import MockSettings
from arxeld.mock.server import MockServer
from arxeld.serial_link import SerialLink, open_port

from conftest import run_cli
from simulate import moves

HOST_COMMANDS = ("M105", "M110", "M115", "M155")


def stream(query: str, job, until=None, **link):
    """Stream ``job`` to a fresh mock; keep the port open until ``until(server)`` holds, so that last words land."""
    port = open_port(f"mock://?{query}", 250000)
    server = port.server
    result = SerialLink(port, LinkSettings(**link)).run_job(job)
    if until is not None:
        poll_until(lambda: until(server))
    port.close()
    return result, server


def poll_until(condition, timeout: float = 10.0, every: float = 0.01):
    """Wait for something observable instead of sleeping a guessed time; fail if it never comes."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(every)


def job_commands(server):
    return [c for c in server.executed if not c.startswith(HOST_COMMANDS)]


def moves_of(server):
    return [c for c in server.executed if c.startswith("G1")]


def test_clean_stream_runs_every_line_once_in_order():
    job = moves(1500)
    result, server = stream("baud=250000&speedup=1000", job)
    assert result.finished, result.reason
    assert job_commands(server) == job
    assert result.stats.resent == 0 and result.stats.timeouts == 0
    assert server.firmware.overruns == 0  # the window never overfilled the 128-byte RX buffer


@pytest.mark.parametrize("faults", [
    "corrupt_rx=1e-3&corrupt_tx=1e-3",
    "drop_ok=0.01",
    "resend_ok=0&corrupt_rx=2e-3",
    "advanced_ok=1&drop_ok=0.01&corrupt_rx=1e-3",
])
def test_faults_through_a_real_tty(faults):
    job = moves(1500)
    result, server = stream(f"baud=1000000&speedup=1000&seed=5&{faults}", job, ok_timeout_s=0.3)
    assert result.finished, result.reason
    assert job_commands(server) == job
    fw = server.firmware
    assert fw.overruns == 0  # faults or not, the window never overfilled the RX buffer
    # The faults really happened.
    if "corrupt_rx" in faults:
        assert fw.corrupted_rx > 0 and result.stats.resend_requests > 0
    if "corrupt_tx" in faults:
        assert fw.corrupted_tx > 0
    if "drop_ok" in faults:
        assert fw.dropped_oks > 0
    if "resend_ok=0" in faults:
        assert fw.resends_without_ok > 0


def test_busy_long_commands_through_a_real_tty():
    job = ["M109 S200", "G28"] + moves(200) + ["G4 S1"] + moves(200, 200)
    result, server = stream("baud=1000000&speedup=50&busy_interval=0.2", job, ok_timeout_s=0.5)
    assert result.finished, result.reason
    assert job_commands(server) == job
    assert result.stats.timeouts == 0
    assert server.firmware.overruns == 0


def _after_resync(executed: list[str]) -> list[str]:
    """What the firmware ran after the host's last handshake (M110 N0)."""
    return executed[max((i for i, c in enumerate(executed) if c == "M110 N0"), default=len(executed)) + 1:]


def test_firmware_reset_mid_job_aborts_and_turns_the_heaters_off():
    """At the reboot the host sends heaters off at once, and again, numbered, once the link
    is in step: lines still in flight meet the fresh firmware as line errors, and the mock's
    drain (Marlin's) at each took the first pair now and then (3 runs in 30)."""
    result, server = stream("baud=1000000&speedup=1000&reset_at=300", moves(1000),
                            until=lambda server: "M140 S0" in _after_resync(server.executed))
    assert not result.finished and "restarted" in result.reason
    assert server.firmware.resets == 2  # on open, and the injected one
    last_move = max(i for i, c in enumerate(server.executed) if c.startswith("G1"))
    after = server.executed[last_move + 1:]
    assert _after_resync(after)[:2] == ["M104 S0", "M140 S0"], after
    assert set(after[:2]) <= {"M104 S0", "M140 S0", "M110 N0"}, after  # the first pair, unless drained
    assert len([c for c in job_commands(server) if c.startswith("G1")]) < 300


def test_disconnect_mid_job_ends_with_a_clear_reason():
    result, server = stream("baud=1000000&speedup=1000&disconnect_at=300", moves(1000))
    assert not result.finished
    assert "serial port lost" in result.reason


def test_stall_holds_the_window_with_zero_overruns():
    job = moves(600)
    result, server = stream("baud=250000&speedup=1000&stall_at=200&stall_s=1.2", job, ok_timeout_s=0.4, max_timeouts=6)
    assert result.finished, result.reason
    assert server.firmware.stalls == 1 and result.stats.timeouts >= 2 and result.stats.pokes >= 1
    # The lines in flight stayed counted through the silence: nothing was pushed into the
    # full buffer, and the late oks freed the lines they belonged to.
    assert server.firmware.overruns == 0
    assert job_commands(server) == job  # every line exactly once, in order


def test_lost_oks_and_a_stall_together():
    job = moves(600)
    result, server = stream("baud=250000&speedup=1000&seed=3&drop_ok=0.02&stall_at=300&stall_s=1.0", job,
                            ok_timeout_s=0.3, max_timeouts=6)
    assert result.finished, result.reason
    fw = server.firmware
    assert fw.stalls == 1 and fw.dropped_oks > 0 and result.stats.pokes >= 1
    assert fw.overruns == 0
    assert job_commands(server) == job


def test_printer_that_never_answers_is_given_up_on():
    result, server = stream("baud=1000000&speedup=1000&stall_at=100&stall_s=60", moves(600), ok_timeout_s=0.2,
                            max_timeouts=3)
    assert not result.finished and "3 timeouts" in result.reason
    assert server.firmware.stalls == 1 and server.firmware.overruns == 0


def test_emergency_stop_from_another_thread_halts_the_firmware():
    port = open_port("mock://?baud=250000&speedup=1&emergency_parser=1", 250000)
    server = port.server
    link = SerialLink(port, LinkSettings())
    job = [f"G1 X{i % 2 * 50} F600" for i in range(400)]  # slow moves: the planner is full
    timer = threading.Timer(1.0, link.emergency_stop)
    timer.start()
    result = link.run_job(job)
    timer.join()
    port.close()
    assert not result.finished and "emergency stop" in result.reason
    assert server.firmware.halted and "M112" in server.firmware.emergency  # the parser acted as the bytes came
    assert server.executed[-1] == "M112"  # and the log says so
    assert len([c for c in server.executed if c.startswith("G1")]) < 100


def test_bad_port_is_one_clear_error():
    with pytest.raises(ArxelError, match=r"--port: cannot open /dev/does-not-exist"):
        open_port("/dev/does-not-exist", 250000)
    with pytest.raises(ArxelError, match="unknown mock setting 'bogus'"):
        open_port("mock://?bogus=1", 250000)


def test_send_cli_against_the_standalone_mock(tmp_path):
    gcode = tmp_path / "job.gcode"
    body = "".join(f"G1 X{i % 40} Y{i % 25} F3000 ; move {i}\n" for i in range(800))
    gcode.write_text("; arxeld test job\nG28\n" + body)
    log = tmp_path / "executed.txt"
    mock = subprocess.Popen([sys.executable, "-m", "arxeld.mock.cli", "--pty", "--log", str(log),
                             "baud=250000&speedup=1000"], stdout=subprocess.PIPE, text=True)
    try:
        tty = mock.stdout.readline().strip()
        assert tty.startswith("/dev/pts/")
        result = run_cli("send", gcode, "--port", tty)
        assert result.returncode == 0, result.stderr
        assert "801 lines in" in result.stdout and "0 timeouts" in result.stdout
    finally:
        mock.terminate()
        mock.wait(timeout=5)
    executed = [c for c in log.read_text().splitlines() if not c.startswith(HOST_COMMANDS)]
    assert executed == ["G28"] + [f"G1 X{i % 40} Y{i % 25} F3000" for i in range(800)]


def test_send_cli_bad_inputs_exit_2(tmp_path):
    missing = run_cli("send", tmp_path / "nope.gcode", "--port", "mock://")
    assert missing.returncode == 2 and "file not found" in missing.stderr and "Traceback" not in missing.stderr
    g = tmp_path / "a.gcode"
    g.write_text("G28\n")
    bad_port = run_cli("send", g, "--port", "/dev/ttyNOPE9")
    assert bad_port.returncode == 2 and "--port: cannot open" in bad_port.stderr
    bad_flow = run_cli("send", g, "--port", "mock://", "--flow", "turbo")
    assert bad_flow.returncode == 2 and "--flow" in bad_flow.stderr


# --- the slow suite: at least 50,000 lines in all, through a real tty at 250000 baud ---------

@pytest.mark.slow
@pytest.mark.parametrize("faults", [
    "corrupt_rx=1e-3&corrupt_tx=1e-3",
    "drop_ok=0.01",
    "resend_ok=0&corrupt_rx=1e-3&corrupt_tx=1e-3",
    "busy_interval=0.05",
])
def test_soak_12500_lines_exactly_once(faults):
    job = moves(12500)
    if "busy" in faults:
        job = [c for i, c in enumerate(job) for c in ([c, "G4 P100"] if i % 500 == 499 else [c])]
    result, server = stream(f"baud=250000&speedup=1000&seed=7&{faults}", job, ok_timeout_s=0.5)
    assert result.finished, result.reason
    assert job_commands(server) == job
    assert server.firmware.overruns == 0


def test_bundled_bringup_example_streams(tmp_path):
    from conftest import EXAMPLES

    result = run_cli("send", EXAMPLES / "gcode" / "bringup.gcode", "--port", "mock://?speedup=1000&baud=1000000")
    assert result.returncode == 0, result.stderr
    assert "1656 lines in" in result.stdout


def test_send_cli_aborted_job_is_one_line_and_exit_1(tmp_path):
    g = tmp_path / "a.gcode"
    g.write_text("".join(f"G1 X{i % 9} F3000\n" for i in range(400)))
    result = run_cli("send", g, "--port", "mock://?speedup=1000&baud=1000000&reset_at=100")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert "job aborted: the firmware restarted mid-job" in result.stderr.splitlines()[-1]


# --- connecting ------------------------------------------------------------------------------

def _run_on(server: MockServer, job, **link):
    port = open_port(server.path, 250000)
    try:
        return SerialLink(port, LinkSettings(**link)).run_job(job)
    finally:
        port.close()


def test_board_that_does_not_reset_on_open_connects_at_once():
    # Native USB: nothing is printed on open, and the firmware keeps the line number of
    # the session before (here a first job), so only the handshake can resynchronise it.
    server = MockServer(MockSettings(baud=1000000, speedup=1000, reset_on_open=False)).start()
    try:
        first = _run_on(server, moves(100))
        assert first.finished, first.reason
        assert server.firmware.last_n > 100
        second = _run_on(server, moves(200, 100))
        assert second.finished, second.reason
        assert second.connect_seconds < 0.5 and first.connect_seconds < 0.5
        assert server.firmware.resets == 0 and server.firmware.overruns == 0
        assert moves_of(server) == moves(300)
    finally:
        server.stop()


def test_board_that_resets_on_open_is_synchronised_after_its_start():
    # A bootloader delay: the handshakes sent meanwhile are lost; 'start' brings a new one.
    result, server = stream("baud=1000000&speedup=1000&boot_s=1.2", moves(200), handshake_interval_s=1.0)
    assert result.finished, result.reason
    assert server.firmware.resets == 1
    assert 1.1 < result.connect_seconds < 1.7  # the bootloader's 1.2 s from the open, give or take the loop's start
    assert job_commands(server) == moves(200)


def test_firmware_that_takes_a_line_at_a_time():
    # One command slot and an RX buffer of about two lines: the window still never overfills it.
    job = moves(300)
    result, server = stream("baud=250000&speedup=1000&bufsize=1&rx_buffer=64&reset_on_open=0", job,
                            rx_buffer_bytes=64)
    assert result.finished, result.reason
    assert result.connect_seconds < 0.5
    assert server.firmware.overruns == 0
    assert job_commands(server) == job


# --- live controls: pause, resume, status, out-of-band commands -----------------------------------

def _slow_job(n: int) -> list[str]:
    return [f"G1 X{i % 2 * 20} Y{i % 3} F12000" for i in range(n)]


def test_pause_stops_the_firmware_and_resume_completes_every_line_once():
    job = _slow_job(300)
    port = open_port("mock://?baud=250000&speedup=20&emergency_parser=1", 250000)
    server = port.server
    link = SerialLink(port, LinkSettings())
    results = []
    runner = threading.Thread(target=lambda: results.append(link.run_job(iter(job), total=len(job))))
    runner.start()
    try:
        poll_until(lambda: len(moves_of(server)) >= 30)
        link.pause()
        status = link.status()
        assert status["state"] == "paused" and status["paused"] is True
        # The lines in flight drain, then the firmware's log stops growing.
        poll_until(lambda: link.status()["job"]["acknowledged"] == link.status()["job"]["sent"])
        poll_until(lambda: len(moves_of(server)) == link.status()["job"]["sent"])
        held = len(moves_of(server))
        time.sleep(0.5)  # the gap between the two looks at the log
        assert len(moves_of(server)) == held < len(job)
        status = link.status()
        assert status["job"] == {"acknowledged": held, "sent": held, "total": len(job)}
        assert status["firmware"]["name"] == "Marlin 2.1.2 (arxeld mock)"
        assert status["firmware"]["capabilities"]["EMERGENCY_PARSER"] is True
        assert status["firmware"]["capabilities"]["AUTOREPORT_TEMP"] is True
        assert set(status["temperatures"]) == {"hotend", "bed"}
        assert status["temperatures"]["hotend"]["target"] == 0.0
        link.resume()
        runner.join(timeout=60)
        assert results and results[0].finished, results and results[0].reason
        assert moves_of(server) == job  # every line exactly once, in order, across the pause
        assert link.status()["state"] == "ready" and link.status()["job"]["acknowledged"] == len(job)
    finally:
        link.cancel()
        runner.join(timeout=10)
        port.close()


def test_temperatures_and_targets_by_m105_polling():
    port = open_port("mock://?baud=1000000&speedup=50&autoreport=0", 250000)
    server = port.server
    link = SerialLink(port, LinkSettings(temperature_interval_s=0.2))
    result = link.run_job(["M104 S180", "M140 S50"] + _slow_job(200))
    port.close()
    assert result.finished, result.reason
    assert server.executed.count("M105") >= 2  # polled, not autoreported
    temps = link.status()["temperatures"]
    assert temps["hotend"]["target"] == 180.0 and temps["bed"]["target"] == 50.0
    assert temps["hotend"]["actual"] > 21.0


@pytest.mark.parametrize("parser", [True, False])
def test_m108_breaks_a_heating_wait(parser):
    port = open_port(f"mock://?baud=250000&speedup=1&busy_interval=0.5&emergency_parser={int(parser)}", 250000)
    server = port.server
    link = SerialLink(port, LinkSettings())
    results = []
    runner = threading.Thread(target=lambda: results.append(link.run_job(["M109 S200", "G1 X5 F6000"])))
    runner.start()
    try:
        poll_until(lambda: "M109 S200" in server.executed)  # heating for 90 s
        link.send_command("M108")
        runner.join(timeout=10)
        assert results and results[0].finished, results and results[0].reason
        assert "M108" in server.firmware.emergency and "G1 X5 F6000" in server.executed
    finally:
        link.cancel()
        runner.join(timeout=10)
        port.close()
