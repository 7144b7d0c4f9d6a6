"""The daemon as a printer daemon, against the mock on a real pty: the link kept open with its
states, temperatures while idle, manual control, estop at any time, the bed between jobs,
a port that comes and goes, and the event stream.

The printer is named by a symlink, as /dev/serial/by-id/... names a USB printer, so that a
test can pull the "cable" (stop the mock: its pty closes) and plug in another board (a new
mock, the symlink pointed at its pty).
"""

import os
import socket
import subprocess
import sys
import time

import pytest

from arxeld.daemon import client
from arxeld.errors import ArxelError

from conftest import run_cli
from test_daemon import daemon, moves, poll, start_mock  # noqa: F401 (daemon: the fixture, shared)


class Board:
    """A mock printer behind a stable path: ``plug()`` starts one, ``unplug()`` stops it."""

    def __init__(self, tmp_path, settings="speedup=50"):
        self.tmp_path = tmp_path
        self.settings = settings
        self.path = tmp_path / "by-id-printer"
        self.proc = None
        self.log = None
        self.boards = 0

    def plug(self):
        self.boards += 1
        self.proc, tty, self.log = start_mock(self.tmp_path, self.settings, name=f"board{self.boards}.txt")
        tmp = self.tmp_path / "link.tmp"
        tmp.unlink(missing_ok=True)
        os.symlink(tty, tmp)
        os.replace(tmp, self.path)  # as udev does: the name points at the new device at once
        return self

    def unplug(self):
        self.proc.terminate()
        self.proc.wait(timeout=10)
        self.path.unlink(missing_ok=True)

    def executed(self):
        return self.log.read_text().splitlines() if self.log.exists() else []


@pytest.fixture
def board(tmp_path):
    b = Board(tmp_path)
    yield b
    if b.proc and b.proc.poll() is None:
        b.proc.terminate()
        b.proc.wait(timeout=10)


def link(d):
    return d.api("GET", "/status")["link"]


def ready(d):
    return link(d)["state"] == "ready"


def test_idle_printer_is_ready_with_temperatures_and_preheat_heats_it(board, daemon):
    d = daemon(board.plug().path)
    poll(lambda: ready(d) and "bed" in link(d).get("temperatures", {}), "the link is ready with temperatures")
    text = run_cli("status", "--socket", d.sock).stdout
    assert "ready" in text and "hotend: 21.0 / 0.0 °C" in text and "bed: 21.0 / 0.0 °C" in text
    result = run_cli("preheat", "PLA", "--socket", d.sock)  # the profile's PLA: 180 / 70 °C
    assert result.returncode == 0 and "> M104 S180" in result.stdout and "> M140 S70" in result.stdout
    poll(lambda: link(d)["temperatures"]["hotend"]["actual"] > 100, "the hotend heats while idle")
    # The history keeps a sample a second, so its last one may lag the live reading by a second.
    poll(lambda: d.api("GET", "/printer/temperatures")["samples"][-1]["hotend"]["actual"] > 100,
         "the history shows it heating")
    samples = d.api("GET", "/printer/temperatures")["samples"]
    hotend = [s["hotend"]["actual"] for s in samples]
    assert hotend[0] < 30 and hotend[-1] > 100 and samples[-1]["hotend"]["target"] == 180
    assert all(b["time"] - a["time"] >= 0.9 for a, b in zip(samples, samples[1:]))  # at most one a second
    text = run_cli("status", "--socket", d.sock).stdout
    assert "/ 180.0 °C" in text and "/ 70.0 °C" in text
    assert {"M104 S180", "M140 S70"} <= set(board.executed())
    d.api("POST", "/printer/cooldown", {})
    poll(lambda: link(d)["temperatures"]["hotend"]["target"] == 0, "the cooldown reached the firmware")
    with pytest.raises(ArxelError, match="no preset 'NYLON'.*PLA, ABS"):
        d.api("POST", "/printer/preheat/NYLON", {})


def test_without_autoreport_temperatures_are_polled_while_idle(board, daemon):
    board.settings = "speedup=50&autoreport=0"
    d = daemon(board.plug().path)
    poll(lambda: ready(d), "the link is ready")
    d.api("POST", "/printer/preheat/ABS", {})
    poll(lambda: link(d).get("temperatures", {}).get("bed", {}).get("actual", 0) > 60, "the bed heats, polled",
         timeout=20)
    executed = board.executed()
    assert "M105" in executed and not any(c.startswith("M155") for c in executed)
    assert link(d)["firmware"]["capabilities"]["AUTOREPORT_TEMP"] is False


def test_estop_while_idle_reaches_the_firmware_and_the_link_comes_back(board, daemon):
    d = daemon(board.plug().path)
    poll(lambda: ready(d), "the link is ready")
    sent = []

    def estop_once(found):
        if not sent:
            sent.append(run_cli("estop", "--socket", d.sock))
        states = [v for k, v in found if k == "printer"]
        return any(v["state"] == "error" for v in states) and states[-1]["state"] == "ready"

    # The link reports the halt, then reopens the port: this board resets on open, as most do.
    found = read_events(d.sock, estop_once)
    assert sent[0].returncode == 0, sent[0].stderr
    error = next(v for k, v in found if k == "printer" and v["state"] == "error")
    assert "emergency stop (M112)" in error["reason"]
    assert "M112" in board.executed() and board.proc.poll() is None  # the board halted, it did not go away
    assert board.executed().count("M110 N0") >= 3  # a second handshake, after the halt


def test_console_returns_the_firmware_reply_and_refuses_motion_while_printing(board, daemon, tmp_path):
    board.settings = "speedup=2"
    d = daemon(board.plug().path)
    poll(lambda: ready(d), "the link is ready")
    answer = run_cli("gcode", "M115", "G28", "--socket", d.sock)
    assert answer.returncode == 0, answer.stderr
    assert "> M115\n  FIRMWARE_NAME:Marlin" in answer.stdout and "Cap:AUTOREPORT_TEMP:1" in answer.stdout
    assert "> G28\n  ok" in answer.stdout
    jog = run_cli("jog", "X10", "Z-2", "--socket", d.sock)
    assert jog.returncode == 0 and "> G1 X10.000 Z-2.000 F6000" in jog.stdout, jog.stderr
    executed = board.executed()
    assert executed[executed.index("G1 X10.000 Z-2.000 F6000") - 1:][:3] == ["G91", "G1 X10.000 Z-2.000 F6000", "G90"]
    reply = d.api("POST", "/printer/gcode", {"commands": ["M105"]})["commands"][0]
    assert reply["done"] and reply["replies"][-1].startswith("ok T:")
    gcode = tmp_path / "job.gcode"
    gcode.write_text(moves(200))
    job = d.submit(gcode)
    d.wait(job["id"], states=("printing",))
    refused = run_cli("gcode", "G1 X10", "--socket", d.sock)
    assert refused.returncode == 2 and "refused until the job ends" in refused.stderr
    for path, body in (("/printer/home", {}), ("/printer/jog", {"Z": 5}), ("/printer/preheat/PLA", {}),
                       ("/printer/cooldown", {})):
        with pytest.raises(ArxelError, match="refused until the job ends"):
            d.api("POST", path, body)
    query = d.api("POST", "/printer/gcode", {"commands": ["M105"]})["commands"][0]  # queries go while printing
    assert query["done"] and query["replies"][-1].startswith("ok T:")
    assert "G1 X10" not in board.executed() and "G28" in board.executed()
    # A bed-clear right after a cancel is not undone by the end of the print it cancelled.
    d.api("POST", f"/jobs/{job['id']}/cancel", {})
    assert d.api("POST", "/printer/bed-clear", {})["bed_clear"] is True
    time.sleep(0.3)
    assert d.api("GET", "/status")["bed_clear"] is True and d.api("GET", "/status")["printing"] is None


HOSTILE_CONSOLE = [
    ({"commands": "G28"}, "must be a list"),
    ({"commands": []}, "must be a list"),
    ({"commands": ["G28"] * 33}, "must be a list"),
    ({"commands": ["G28\nG1 X1"]}, "printable ASCII"),
    ({"commands": ["M104 S\u00e9"]}, "printable ASCII"),
    ({"commands": [7]}, "printable ASCII"),
    ({"commands": ["N5 G28*99"]}, "line number or checksum"),
    ({"commands": ["M110 N0"]}, "M110"),
    ({"commands": ["; only a comment"]}, "empty"),
    ({"commands": ["M117 " + "x" * 200]}, "max_cmd_size"),
    ({"commands": ["G28"], "timeout_s": 0}, "timeout_s"),
    ({"commands": ["G28"], "timeout_s": True}, "timeout_s"),
    ({"commands": ["G28"], "port": "/dev/tty0"}, "unknown field"),
]


def test_hostile_console_requests_are_one_clear_refusal_and_reach_nothing(board, daemon):
    d = daemon(board.plug().path)
    poll(lambda: ready(d), "the link is ready")
    for body, message in HOSTILE_CONSOLE:
        with pytest.raises(ArxelError, match=message):
            d.api("POST", "/printer/gcode", body)
    for path, body, message in (("/printer/jog", {"X": 1e9}, "within"), ("/printer/jog", {"W": 1}, "one or more"),
                                ("/printer/jog", {}, "one or more"), ("/printer/jog", {"Z": "1"}, "distance"),
                                ("/printer/jog", {"Z": 1, "feed_mm_s": -1}, "feed_mm_s")):
        with pytest.raises(ArxelError, match=message):
            d.api("POST", path, body)
    for query in ("limit=0", "limit=99999999999", "x=1", "limit=1e3"):
        with pytest.raises(ArxelError, match="limit|query"):
            d.api("GET", f"/history?{query}")
    with pytest.raises(ArxelError, match="no query"):
        d.api("GET", "/events?x=1")
    bad = run_cli("jog", "Zup", "--socket", d.sock)
    assert bad.returncode == 2 and "not an axis and a distance" in bad.stderr and "Traceback" not in bad.stderr
    executed = board.executed()
    assert not any(c.startswith(("G28", "G1", "M117")) for c in executed), executed


def test_next_job_waits_for_bed_clear_and_history_lists_both(board, daemon, tmp_path):
    d = daemon(board.plug().path)
    first, second = tmp_path / "first.gcode", tmp_path / "second.gcode"
    first.write_text("M117 first\n")
    second.write_text("M117 second\n")
    a = d.submit(first)
    assert d.wait(a["id"])["state"] == "done"
    b = d.submit(second)
    poll(lambda: d.api("GET", "/status")["next_job"] == b["id"], "the second job is next")
    time.sleep(1.0)  # ten scheduler turns: it does not start
    assert d.api("GET", f"/jobs/{b['id']}")["state"] == "ready" and "M117 second" not in board.executed()
    assert "waits until the bed is cleared" in run_cli("status", "--socket", d.sock).stdout
    cleared = run_cli("bed-clear", "--socket", d.sock)
    assert cleared.returncode == 0 and f"job {b['id']} prints next" in cleared.stdout
    assert d.wait(b["id"])["state"] == "done" and "M117 second" in board.executed()
    listed = d.api("GET", "/history")
    assert [j["id"] for j in listed] == [b["id"], a["id"]] and all(j["state"] == "done" for j in listed)
    assert all(j["finished"] >= j["started"] > 0 and j["lines_total"] == 1 for j in listed)
    assert "first.gcode" in run_cli("history", "--socket", d.sock).stdout


def test_auto_next_prints_the_next_job_without_waiting(board, daemon, tmp_path):
    d = daemon(board.plug().path, extra=["--auto-next"])
    gcode = tmp_path / "a.gcode"
    gcode.write_text("M117 a\n")
    assert d.wait(d.submit(gcode)["id"])["state"] == "done"
    assert d.wait(d.submit(gcode)["id"], timeout=10)["state"] == "done"


def test_unplugged_mid_print_the_job_is_interrupted_and_heaters_go_off_once_back(board, daemon, tmp_path):
    board.settings = "speedup=2"
    d = daemon(board.plug().path)
    gcode = tmp_path / "hot.gcode"
    gcode.write_text("M104 S200\nM140 S60\n" + moves(200))
    job = d.submit(gcode)
    poll(lambda: any(c.startswith("G1") for c in board.executed()), "a move ran")
    first_board = board.executed()
    board.unplug()
    ended = d.wait(job["id"], timeout=10)
    assert ended["state"] == "interrupted" and "lost mid-print" in ended["reason"]
    assert "M104 S0" not in first_board
    board.plug()
    poll(lambda: {"M104 S0", "M140 S0"} <= set(board.executed()), "the heaters were commanded off once back")
    poll(lambda: ready(d), "the link is ready")
    assert "the link is back: the heaters were commanded off" in d.api("GET", f"/jobs/{job['id']}/log")["log"]
    assert d.api("GET", "/status")["bed_clear"] is False


def _appears_later(board, daemon, delay):
    """Start the daemon on an absent port, plug a board ``delay`` s later; seconds until ready."""
    d = daemon(board.path)  # nothing there yet
    poll(lambda: link(d)["state"] == "disconnected", "the absent port is reported")
    assert "trying again" in link(d)["reason"]
    time.sleep(delay)
    board.plug()
    t0 = time.monotonic()
    poll(lambda: ready(d), "the port that appeared is ready", timeout=15)
    return d, time.monotonic() - t0


def test_a_port_that_appears_later_is_opened_and_an_unplugged_one_comes_back(board, daemon):
    d, took = _appears_later(board, daemon, 2.0)
    assert took < 8.0  # the backoff tops out at 5 s
    board.unplug()
    poll(lambda: link(d)["state"] == "disconnected", "the loss is seen")
    with pytest.raises(ArxelError, match="not open"):
        d.api("POST", "/printer/estop", {})
    board.plug()
    poll(lambda: ready(d), "the link is back on the new board", timeout=15)
    assert board.boards == 2 and "M115" in board.executed()


@pytest.mark.slow
def test_a_port_that_appears_10_s_after_the_daemon_started_is_opened(board, daemon):
    assert _appears_later(board, daemon, 10.0)[1] < 8.0


def read_events(sock_path, until, timeout=15.0):
    """Read SSE events from the daemon until ``until(events)`` holds; return them."""
    found = []
    deadline = time.monotonic() + timeout
    for kind, data in client.events(sock_path, timeout=timeout):
        found.append((kind, data))
        if until(found):
            return found
        assert time.monotonic() < deadline, found[-5:]
    raise AssertionError("the stream ended")


def test_event_stream_carries_states_progress_temperatures_and_console(board, daemon, tmp_path):
    board.settings = "speedup=20"
    d = daemon(board.plug().path)
    poll(lambda: ready(d), "the link is ready")
    gcode = tmp_path / "job.gcode"
    gcode.write_text(moves(100))
    seen = []

    def submit_once(found):
        if not seen:
            seen.append(d.submit(gcode))
        return any(k == "job" and v["state"] == "done" for k, v in found)

    found = read_events(d.sock, submit_once)
    kinds = {k for k, _ in found}
    assert found[0][0] == "printer" and found[1][0] == "status"
    assert {"temperatures", "progress", "job"} <= kinds
    assert [v["state"] for k, v in found if k == "printer"][-2:] == ["printing", "ready"]
    assert all(time.time() - v["at"] < 60 for _, v in found)
    sent = []

    def ask_once(found):
        if not sent:
            sent.append(d.api("POST", "/printer/gcode", {"commands": ["M999 hello"]}))
        return any(k == "console" and "M999 hello" in v["line"] for k, v in found)

    found = read_events(d.sock, ask_once)  # the mock does not know M999: it says so, on the console
    assert all(not v["line"].startswith(("ok", "T:")) for k, v in found if k == "console")


def test_follow_is_fed_by_the_event_stream(board, daemon, tmp_path):
    board.settings = "speedup=10"
    d = daemon(board.plug().path)
    gcode = tmp_path / "job.gcode"
    gcode.write_text(moves(30))
    follow = subprocess.Popen([sys.executable, "-m", "arxeld.cli", "submit", str(gcode), "--follow", "--socket",
                               str(d.sock)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    poll(lambda: d.api("GET", "/status")["event_clients"] == 1, "--follow is on the event stream")
    out, err = follow.communicate(timeout=60)
    assert follow.returncode == 0 and "job 1 done" in out, err
    poll(lambda: d.api("GET", "/status")["event_clients"] == 0, "--follow left the stream")


def test_event_clients_are_bounded_and_a_slow_one_is_dropped(board, daemon, tmp_path):
    d = daemon(board.plug().path, extra=["--config", str(_config(tmp_path, max_event_clients=2))])
    poll(lambda: ready(d), "the link is ready")
    socks = []
    for _ in range(2):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(str(d.sock))
        s.sendall(b"GET /events HTTP/1.1\r\n\r\n")
        socks.append(s)
    poll(lambda: _head(socks[0]).startswith(b"HTTP/1.1 200"), "the first client is attached")
    poll(lambda: d.api("GET", "/status")["event_clients"] == 2, "both clients are attached")
    with pytest.raises(ArxelError, match="has its 2 clients"):
        next(client.events(d.sock, timeout=5))
    # Neither client reads: console lines (the mock's "Unknown command") fill their buffers
    # until the bus drops them, while the API (and the serial loop behind it) goes on answering.
    t0 = time.monotonic()
    while d.api("GET", "/status")["event_clients"] and time.monotonic() - t0 < 30:
        d.api("POST", "/printer/gcode", {"commands": ["M999 " + "x" * 70] * 32})
    assert d.api("GET", "/status")["event_clients"] == 0, "the slow clients were not dropped"
    assert all(_closed(s) for s in socks)  # the daemon closed them (what they had is read here)
    assert ready(d) and next(client.events(d.sock, timeout=5))[0] == "printer"  # room again
    for s in socks:
        s.close()


def _config(tmp_path, **settings):
    path = tmp_path / "arxeld.yaml"
    path.write_text("".join(f"{k}: {v}\n" for k, v in settings.items()))
    return path


def _head(sock):
    sock.settimeout(5)
    return sock.recv(15, socket.MSG_PEEK)


def _closed(sock):
    """Whether the daemon closed ``sock``: reading what it sent ends in EOF."""
    sock.settimeout(5)
    try:
        while sock.recv(1 << 20):
            pass
        return True
    except TimeoutError:  # still open: the daemon kept it
        return False
    except ConnectionResetError:
        return True


def test_events_need_the_token_over_tcp(board, daemon, tmp_path):
    from test_daemon import free_port, http

    token = "t0ken-" + "y" * 26
    (tmp_path / "token").write_text(token)
    (tmp_path / "token").chmod(0o600)
    port = free_port()
    daemon(board.plug().path, extra=["--listen", f"127.0.0.1:{port}", "--token-file", str(tmp_path / "token")])
    status, body = http(port, "GET", "/events")
    assert status == 401 and "token" in body["error"]
    stream = client.events(client.Target(url=f"http://127.0.0.1:{port}", token=token))
    assert next(stream)[0] == "printer"
    stream.close()
