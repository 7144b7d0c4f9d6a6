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
from arxeld.serial_link import SerialLink, open_port

from conftest import run_cli
from simulate import moves

HOST_COMMANDS = ("M105", "M110", "M115", "M155")


def stream(query: str, job, linger: float = 0.0, **link):
    """Stream ``job`` to a fresh mock; keep the port open ``linger`` s so that last words land."""
    port = open_port(f"mock://?{query}", 250000)
    server = port.server
    result = SerialLink(port, LinkSettings(**link)).run_job(job)
    time.sleep(linger)
    port.close()
    return result, server


def job_commands(server):
    return [c for c in server.executed if not c.startswith(HOST_COMMANDS)]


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
    if "corrupt_rx" in faults:  # the faults really happened
        assert server.firmware.corrupted_rx > 0 and result.stats.resend_requests > 0
    if "corrupt_tx" in faults:
        assert server.firmware.corrupted_tx > 0


def test_busy_long_commands_through_a_real_tty():
    job = ["M109 S200", "G28"] + moves(200) + ["G4 S1"] + moves(200, 200)
    result, server = stream("baud=1000000&speedup=50&busy_interval=0.2", job, ok_timeout_s=0.5)
    assert result.finished, result.reason
    assert job_commands(server) == job
    assert result.stats.timeouts == 0


def test_firmware_reset_mid_job_aborts_and_turns_the_heaters_off():
    result, server = stream("baud=1000000&speedup=1000&reset_at=300", moves(1000), linger=0.3)
    assert not result.finished and "restarted" in result.reason
    last_move = max(i for i, c in enumerate(server.executed) if c.startswith("G1"))
    assert server.executed[last_move + 1:last_move + 3] == ["M104 S0", "M140 S0"], server.executed[-6:]
    assert len([c for c in job_commands(server) if c.startswith("G1")]) < 300


def test_disconnect_mid_job_ends_with_a_clear_reason():
    result, server = stream("baud=1000000&speedup=1000&disconnect_at=300", moves(1000))
    assert not result.finished
    assert "serial port lost" in result.reason


def test_stall_is_survived_by_timeouts_and_pokes():
    job = moves(600)
    result, server = stream("baud=1000000&speedup=1000&stall_at=200&stall_s=1.2", job, ok_timeout_s=0.4, max_timeouts=6)
    assert result.finished, result.reason
    assert result.stats.timeouts >= 1
    assert job_commands(server) == job


def test_printer_that_never_answers_is_given_up_on():
    result, _ = stream("baud=1000000&speedup=1000&stall_at=100&stall_s=60", moves(600), ok_timeout_s=0.2, max_timeouts=3)
    assert not result.finished and "3 timeouts" in result.reason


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
    assert server.firmware.halted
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
