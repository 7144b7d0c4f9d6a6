"""The arxeld daemon end to end: a real SQLite file, HTTP over a real Unix socket, a real
pty to the mock printer, and kill -9."""

import concurrent.futures
import http.client as http_client
import io
import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tarfile
import tempfile
import time

import pytest
import yaml

from arxeld.daemon import client
from arxeld.errors import ArxelError

from conftest import EXAMPLES, ROOT, run_cli

from arxeld.facts import GRID_JSON, GRID_NPZ, PREVIEW_PNG, REPORT_JSON
from arxeld.facts import FINAL_STATES as FINAL


SETTLED = ("ready",) + FINAL  # a plan held with --no-print ends ready
# What planning examples/ulna/job.yaml leaves in out/ at least (its G-code moves out: it is the
# job's; preview.png comes only where matplotlib is installed).
ULNA_OUT = {GRID_JSON, GRID_NPZ, REPORT_JSON}


def quick_job(tmp_path, **output):
    """The ulna example made cheap to plan (R = 16 mm, one region, no preview: 30 arxels with keep: whole, the default),
    for tests about the daemon rather than the plan."""
    job = yaml.safe_load((EXAMPLES / "ulna" / "job.yaml").read_text())
    job["mesh"] = str(EXAMPLES / "meshes" / "ulna.stl")
    job["resolution"], job["regions"] = 16, job["regions"][:1]
    job["output"] = dict(job.get("output") or {}, preview=False, **output)
    path = tmp_path / "ulna" / "job.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(yaml.safe_dump(job))
    return path


def make_tar(members, symlinks=()):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        for name, target in symlinks:
            info = tarfile.TarInfo(name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            tar.addfile(info)
    return buf.getvalue()


def poll(check, what, timeout=20.0):
    """Wait until ``check()`` is true; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, f"timed out waiting until {what}"
        time.sleep(0.05)


class Daemon:
    def __init__(self, tmp_path, printer=None, extra=()):
        self.state, self.run = tmp_path / "state", tmp_path / "run"
        self.sock = self.run / "arxeld.sock"
        self.printer = printer
        self.extra = list(extra)
        self.proc = None

    def args(self):
        args = [sys.executable, "-c", "from arxeld.daemon import main; main()",
                "--state-dir", str(self.state), "--runtime-dir", str(self.run)] + self.extra
        return args + (["--printer", self.printer] if self.printer else [])

    def start(self):
        args = self.args()
        self.proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 20
        while True:  # a socket file left by a killed daemon does not count: it must answer
            assert self.proc.poll() is None, self.proc.stderr.read()
            assert time.monotonic() < deadline, "daemon did not start"
            try:
                self.api("GET", "/status")
                return self
            except ArxelError:
                time.sleep(0.05)

    def kill9(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)

    def api(self, method, path, body=None):
        return client.call(self.sock, method, path, body)

    def submit(self, file, print_it=True):
        return client.submit(self.sock, file, print_it)

    def api_upload(self, members):
        """POST /jobs with a tar of ``members`` ({name: bytes}) built by hand, as a hostile client might."""
        return self.api_raw_upload(make_tar(members))

    def api_raw_upload(self, data):
        return client.call(self.sock, "POST", "/jobs", upload=io.BytesIO(data))

    def wait(self, job_id, states=FINAL, timeout=60):
        deadline = time.monotonic() + timeout
        while True:
            job = self.api("GET", f"/jobs/{job_id}")
            if job["state"] in states:
                return job
            assert time.monotonic() < deadline, job
            time.sleep(0.1)


@pytest.fixture
def mock_printer(tmp_path):
    log = tmp_path / "executed.txt"
    proc = subprocess.Popen([sys.executable, "-m", "arxeld.mock.cli", "--pty", "--log", str(log), "speedup=1000"],
                            stdout=subprocess.PIPE, text=True)
    tty = proc.stdout.readline().strip()
    yield tty, log
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture
def daemon(tmp_path):
    made = []

    def make(printer=None, extra=()):
        d = Daemon(tmp_path, printer, extra).start()
        made.append(d)
        return d

    yield make
    for d in made:
        d.stop()


def test_api_socket_is_group_only(daemon):
    d = daemon()
    assert stat.S_IMODE(os.stat(d.run).st_mode) == 0o750
    assert stat.S_IMODE(os.stat(d.sock).st_mode) == 0o660


def test_gcode_job_prints_on_the_mock_through_a_pty(daemon, mock_printer):
    tty, log = mock_printer
    d = daemon(printer=tty)
    result = run_cli("submit", EXAMPLES / "gcode" / "bringup.gcode", "--wait", "--socket", d.sock)
    assert result.returncode == 0, result.stderr
    sent = [c.split(";")[0].strip() for c in (EXAMPLES / "gcode" / "bringup.gcode").read_text().splitlines()]
    sent = [c for c in sent if c]
    executed = [c for c in log.read_text().splitlines() if not c.startswith(("M105", "M110", "M115", "M155"))]
    assert executed == sent


def test_kill_9_while_printing_leaves_the_job_interrupted(tmp_path, daemon):
    log = tmp_path / "slow.txt"
    mock = subprocess.Popen([sys.executable, "-m", "arxeld.mock.cli", "--pty", "--log", str(log), "speedup=1"],
                            stdout=subprocess.PIPE, text=True)
    try:
        tty = mock.stdout.readline().strip()
        d = daemon(printer=tty)
        gcode = tmp_path / "slow.gcode"
        gcode.write_text("".join(f"G1 X{i % 2 * 20} F1200\n" for i in range(2000)))  # 1 s a line
        job = d.submit(gcode)
        d.wait(job["id"], states=("printing",))
        poll(lambda: any(c.startswith("G1") for c in log.read_text().splitlines()), "a move ran")
        d.kill9()
        again = daemon(printer=tty)
        job = again.wait(job["id"], states=FINAL, timeout=10)
        assert job["state"] == "interrupted" and "not resumed" in job["reason"]
        # A ready job does not start by itself after a restart: the bed may not be clear. A
        # later job that prints shows that the scheduler went past both of them.
        waiting = again.submit(EXAMPLES / "gcode" / "bringup.gcode", print_it=False)
        marker = tmp_path / "marker.gcode"
        marker.write_text("M117 marker\n")
        marked = again.submit(marker)
        # What the killed print left is on the bed, and the kill did not make the daemon forget it.
        assert again.api("GET", "/status")["bed_clear"] is False
        time.sleep(0.5)
        assert again.api("GET", f"/jobs/{marked['id']}")["state"] == "ready"
        assert run_cli("bed-clear", "--socket", again.sock).returncode == 0
        assert again.wait(marked["id"])["state"] == "done"
        assert again.api("GET", f"/jobs/{waiting['id']}")["state"] == "ready"
        assert again.api("GET", f"/jobs/{job['id']}")["state"] == "interrupted"  # and it stays so
        assert len([c for c in log.read_text().splitlines() if c.startswith("G1")]) < 100
        assert again.api("POST", f"/jobs/{waiting['id']}/start", {})["autostart"] == 1
        again.api("POST", "/printer/bed-clear", {})
        assert again.wait(waiting["id"], states=("printing",) + FINAL)["state"] == "printing"
        assert again.api("POST", f"/jobs/{waiting['id']}/cancel", {})["state"] == "cancelled"
        # The daemon still works after the crash.
        second = again.submit(marker, print_it=False)  # (planning after a crash: the kill -9 planning test)
        assert again.wait(second["id"], states=SETTLED)["state"] == "ready"
    finally:
        mock.terminate()
        mock.wait(timeout=10)


def test_cancel_a_print_stops_it_and_turns_the_heaters_off(tmp_path, daemon):
    log = tmp_path / "slow.txt"
    mock = subprocess.Popen([sys.executable, "-m", "arxeld.mock.cli", "--pty", "--log", str(log), "speedup=5"],
                            stdout=subprocess.PIPE, text=True)
    try:
        d = daemon(printer=mock.stdout.readline().strip())
        gcode = tmp_path / "slow.gcode"
        gcode.write_text("".join(f"G1 X{i % 2 * 20} F1200\n" for i in range(500)))
        job = d.submit(gcode)
        d.wait(job["id"], states=("printing",))
        result = run_cli("cancel", job["id"], "--socket", d.sock)
        assert result.returncode == 0 and "cancelled" in result.stdout
        assert d.wait(job["id"])["state"] == "cancelled"
        # Heaters off queues behind the moves already in the firmware (~20 of them, 0.2 s each).
        poll(lambda: "M140 S0" in log.read_text(), "the heaters were commanded off")
        executed = log.read_text().splitlines()
        assert {"M104 S0", "M140 S0"} <= set(executed)
        assert len([c for c in executed if c.startswith("G1")]) < 100
    finally:
        mock.terminate()
        mock.wait(timeout=10)


def test_bad_job_is_refused_with_one_line_before_upload(daemon, tmp_path):
    d = daemon()
    bad = tmp_path / "bad.yaml"
    bad.write_text("mesh: nowhere.stl\n")
    result = run_cli("submit", bad, "--socket", d.sock)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "mesh: mesh file" in result.stderr and "not found" in result.stderr
    assert d.api("GET", "/jobs") == []


def test_daemon_rejects_unsafe_upload_names(daemon):
    d = daemon()
    with pytest.raises(ArxelError, match="not a plain, unique file name"):
        d.api_upload({"submit.json": b'{"name": "x"}', "job.yaml": b"mesh: ../../etc/passwd.stl\n", "../evil.stl": b""})
    assert d.api("GET", "/jobs") == []


def test_no_daemon_is_a_clear_error(tmp_path):
    result = run_cli("jobs", "--socket", tmp_path / "none.sock")
    assert result.returncode == 2 and "no arxeld listening" in result.stderr and "Traceback" not in result.stderr


def test_systemd_notify_ready_status_and_watchdog(tmp_path):
    import socket as pysocket

    addr = tmp_path / "notify.sock"
    listener = pysocket.socket(pysocket.AF_UNIX, pysocket.SOCK_DGRAM)
    listener.bind(str(addr))
    listener.settimeout(15)
    env = dict(os.environ, NOTIFY_SOCKET=str(addr), WATCHDOG_USEC="400000")
    proc = subprocess.Popen([sys.executable, "-c", "from arxeld.daemon import main; main()", "--state-dir",
                             str(tmp_path / "s"), "--runtime-dir", str(tmp_path / "r")], env=env, stderr=subprocess.PIPE)
    try:
        messages = [listener.recv(4096).decode() for _ in range(3)]
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        listener.close()
    assert "READY=1" in messages[0] and "STATUS=listening on" in messages[0]
    assert messages[1:] == ["WATCHDOG=1", "WATCHDOG=1"]


def test_systemd_unit_verifies(tmp_path):
    import shutil

    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    from conftest import ROOT

    arxeld = shutil.which("arxeld") or str(tmp_path / "arxeld")
    unit = (ROOT / "systemd" / "arxeld.service").read_text().replace("/opt/arxeld/bin/arxeld", arxeld)
    (tmp_path / "arxeld.service").write_text(unit)
    if not shutil.which("arxeld"):
        (tmp_path / "arxeld").write_text("#!/bin/sh\n")
        (tmp_path / "arxeld").chmod(0o755)
    result = subprocess.run([analyze, "verify", str(tmp_path / "arxeld.service")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "arxeld.service" not in result.stderr, result.stderr
    assert "Type=notify" in unit and not re.search(r"^PrivateDevices=", unit, re.M)


def test_an_absent_printer_holds_the_job_and_the_daemon_says_why(daemon, tmp_path):
    d = daemon(printer="/dev/ttyNOPE7")
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\n")
    job = d.submit(gcode)
    poll(lambda: "cannot open /dev/ttyNOPE7" in d.api("GET", "/status")["link"]["reason"], "the reason shows")
    st = d.api("GET", "/status")
    assert st["printer"] == "/dev/ttyNOPE7" and st["link"]["state"] == "disconnected"
    assert "trying again" in st["link"]["reason"]
    time.sleep(0.5)
    assert d.api("GET", f"/jobs/{job['id']}")["state"] == "ready"  # a print starts only on a ready link
    with pytest.raises(ArxelError, match="port is not open"):
        d.api("POST", "/printer/estop", {})
    result = run_cli("gcode", "M105", "--socket", d.sock)
    assert result.returncode == 2 and "disconnected" in result.stderr and "Traceback" not in result.stderr


def test_ready_jobs_do_not_start_after_a_restart(daemon, tmp_path, mock_printer):
    tty, log = mock_printer
    d = daemon()  # no printer yet: the job waits, ready and meant to print
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\n")
    job = d.submit(gcode)
    assert d.api("GET", f"/jobs/{job['id']}")["autostart"] == 1
    d.stop()
    again = daemon(printer=tty)
    later = again.submit(gcode)  # meant to print: it prints, after the scheduler passed the first
    assert again.wait(later["id"])["state"] == "done"
    assert again.api("GET", f"/jobs/{job['id']}")["state"] == "ready"
    result = run_cli("start", job["id"], "--socket", again.sock)
    assert result.returncode == 0, result.stderr
    assert run_cli("bed-clear", "--socket", again.sock).returncode == 0
    assert again.wait(job["id"])["state"] == "done"


def test_malformed_uploads_are_400_not_crashes(daemon):
    d = daemon()
    with pytest.raises(ArxelError, match="not a tar archive"):
        d.api_raw_upload(b"%%%not a tar" * 100)
    with pytest.raises(ArxelError, match="either job.yaml"):
        d.api_upload({"submit.json": b'{"name": "x"}'})
    with pytest.raises(ArxelError, match="no submit.json"):
        d.api_upload({"print.gcode": b"G28\n"})
    with pytest.raises(ArxelError, match="no job 42"):
        d.api("POST", "/jobs/42/cancel", {})
    assert d.api("GET", "/status")["printer"] is None  # still serving
    assert d.api("GET", "/jobs") == []  # and no half-made job was left behind
    assert list((d.state / "jobs").iterdir()) == [] and list((d.state / "spool").iterdir()) == []


# --- hostile clients and operators (issue 8) --------------------------------------------------

def raw_request(sock_path, data, timeout=10.0):
    """Send raw bytes on a fresh connection; return (status, headers text, JSON body)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    s.connect(str(sock_path))
    try:
        s.sendall(data)
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    finally:
        s.close()
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), head.decode("ascii"), json.loads(body)


def assert_nothing_left(d):
    assert d.api("GET", "/jobs") == []
    assert list((d.state / "jobs").iterdir()) == [] and list((d.state / "spool").iterdir()) == []


def test_every_malformed_request_gets_a_json_answer(daemon):
    d = daemon()
    cases = [
        (b"POST /jobs/1/cancel HTTP/1.1\r\nContent-Length: 4\r\n\r\n\xff\xfe\xfd\xfc", 400, "not UTF-8"),
        (b"POST /jobs HTTP/1.1\r\nContent-Length: -1\r\n\r\n", 400, "Content-Length"),
        (b"POST /jobs HTTP/1.1\r\nContent-Length: abc\r\n\r\n", 400, "Content-Length"),
        (b"POST /jobs HTTP/1.1\r\nContent-Length: 1e3\r\n\r\n", 400, "Content-Length"),
        ("POST /jobs HTTP/1.1\r\nContent-Length: ١٢\r\n\r\n".encode(), 400, "not ASCII"),
        (b"POST /jobs HTTP/1.1\r\nContent-Length: 99999999999\r\n\r\n", 413, "larger than"),
        (b"POST /jobs HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n", 411, "Content-Length"),
        (b"GET /jobs/99999999999999999999999999 HTTP/1.1\r\n\r\n", 404, "no job"),
        (b"GET /jobs/9223372036854775807 HTTP/1.1\r\n\r\n", 404, "no job"),
        (b"GET /jobs/%D9%A1 HTTP/1.1\r\n\r\n", 404, "no such endpoint"),
        ("GET /jobs/١ HTTP/1.1\r\n\r\n".encode(), 400, "not ASCII"),
        (b"PUT /jobs HTTP/1.1\r\nContent-Length: 2\r\n\r\n{}", 405, "use GET, POST"),
        (b"DELETE /status HTTP/1.1\r\n\r\n", 405, "use GET"),
        (b"BREW /coffee\r\n\r\n", 400, "malformed request line"),
        (b"GET /jobs HTTP/1.1\r\nX-Big: " + b"a" * 20000 + b"\r\n\r\n", 431, "head larger"),
    ]
    for data, status, words in cases:
        code, head, body = raw_request(d.sock, data)
        assert (code, words in body["error"]) == (status, True), (data[:60], code, body)
        assert "Content-Type: application/json" in head
        if code == 405:
            assert "Allow: " in head
    with pytest.raises(ArxelError, match='"print" must be true or false'):
        d.api_upload({"submit.json": b'{"name": "x", "print": "false"}', "print.gcode": b"G28\n"})
    assert_nothing_left(d)


def test_jobs_cannot_reach_outside_their_upload(daemon):
    d = daemon()
    outside = EXAMPLES / "meshes" / "ulna.stl"
    mesh = (EXAMPLES / "meshes" / "ulna.stl").read_bytes()
    refused = [
        ({"job.yaml": f"mesh: {outside}\n".encode()}, (), "mesh: '"),
        ({"job.yaml": b"mesh: ../../../../../../examples/meshes/ulna.stl\n"}, (), "mesh: '../"),
        ({"job.yaml": b"mesh: f0.stl\n"}, [("f0.stl", str(outside))], "not a plain file"),
        ({"job.yaml": b"mesh: f0.stl\nprofile: /etc/passwd\n", "f0.stl": mesh}, (), "profile: '/etc/passwd' is neither"),
        ({"job.yaml": b"mesh: f0.stl\nstages: {discretise: this}\n", "f0.stl": mesh}, (), "stages.discretise: 'this'"),
        ({"job.yaml": b"a: &a [1, 1]\nb: &b [*a, *a]\nmesh: f0.stl\n", "f0.stl": mesh}, (), "aliases"),
        ({"job.yaml": b"mesh: f0.stl\nregions: [\n", "f0.stl": mesh}, (), "YAML syntax error"),
    ]
    for members, links, words in refused:
        with pytest.raises(ArxelError) as info:
            d.api_raw_upload(make_tar({"submit.json": b'{"name": "evil"}'} | members, symlinks=links))
        assert words in str(info.value) and str(d.state) not in str(info.value), str(info.value)
        assert "not found" not in str(info.value)
    assert_nothing_left(d)
    # A planner failure is reported in the upload's own terms too.
    broken = d.api_upload({"submit.json": b'{"name": "broken"}', "job.yaml": b"mesh: f0.stl\n", "f0.stl": b"solid x"})
    failed = d.wait(broken["id"])
    assert failed["state"] == "failed" and "f0.stl" in failed["reason"], failed
    assert str(d.state) not in failed["reason"] and "plan-" not in failed["reason"]


def test_too_long_gcode_line_is_refused_at_submission_with_its_number(daemon, tmp_path):
    d = daemon()
    gcode = tmp_path / "long.gcode"
    gcode.write_text("G28\n; a comment\nM117 " + "x" * 10_000 + "\nG1 X1\n")
    result = run_cli("submit", gcode, "--socket", d.sock)
    assert result.returncode == 2 and "line 3: with its line number and checksum the command is 10020 bytes" in result.stderr, result.stderr
    assert "max_cmd_size" in result.stderr
    assert_nothing_left(d)


def test_upload_is_streamed_to_disk_and_a_refused_one_leaves_nothing(daemon, tmp_path):
    d = daemon()
    filler = tmp_path / "filler.bin"
    with filler.open("wb") as f:
        f.truncate(96 * 1024 * 1024)
    size = filler.stat().st_size

    def upload(job_yaml):
        buf = tempfile.TemporaryFile()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            for name, data in (("submit.json", b'{"name": "big"}'), ("job.yaml", job_yaml)):
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
            tar.add(EXAMPLES / "meshes" / "ulna.stl", arcname="f0.stl")
            tar.add(filler, arcname="f1.bin")
        return client.call(d.sock, "POST", "/jobs", upload=buf)

    before = peak_rss(d.proc.pid)
    with pytest.raises(ArxelError, match="scale"):
        upload(b"mesh: f0.stl\nunits: m\nscale: .inf\n")
    assert_nothing_left(d)
    job = upload(b"mesh: f0.stl\nunits: m\nscale: 0.6667\nprofile: anycubic-kossel\n")
    assert (d.state / "jobs" / str(job["id"]) / "input" / "f1.bin").stat().st_size == size
    assert peak_rss(d.proc.pid) - before < size / 4, "the daemon held the upload in memory"


def peak_rss(pid):
    status = open(f"/proc/{pid}/status").read()
    return int(re.search(r"VmHWM:\s+(\d+) kB", status)[1]) * 1024


def test_second_daemon_is_refused_and_sigterm_stops_the_print_with_heaters_off(tmp_path, daemon):
    log = tmp_path / "slow.txt"
    mock = subprocess.Popen([sys.executable, "-m", "arxeld.mock.cli", "--pty", "--log", str(log), "speedup=5"],
                            stdout=subprocess.PIPE, text=True)
    try:
        d = daemon(printer=mock.stdout.readline().strip())
        gcode = tmp_path / "slow.gcode"
        gcode.write_text("M104 S200\nM140 S60\n" + "".join(f"G1 X{i % 2 * 20} F1200\n" for i in range(500)))
        job = d.submit(gcode)
        d.wait(job["id"], states=("printing",))
        poll(lambda: any(c.startswith("G1") for c in log.read_text().splitlines()), "a move ran")
        second = subprocess.run(Daemon(tmp_path, "/dev/ttyNOPE9").args(), capture_output=True, text=True, timeout=30)
        assert second.returncode == 2 and "another arxeld" in second.stderr and "already running" in second.stderr
        assert d.sock.exists() and d.api("GET", f"/jobs/{job['id']}")["state"] == "printing"
        d.proc.send_signal(signal.SIGTERM)
        assert d.proc.wait(timeout=20) == 0
        poll(lambda: {"M104 S0", "M140 S0"} <= set(log.read_text().splitlines()), "the heaters were commanded off")
        assert len([c for c in log.read_text().splitlines() if c.startswith("G1")]) < 100
        again = daemon()
        job = again.api("GET", f"/jobs/{job['id']}")
        assert job["state"] == "interrupted" and "daemon was stopped" in job["reason"]
    finally:
        mock.terminate()
        mock.wait(timeout=10)


def _planner_of(pid):
    """The pid of the daemon's planner worker (a multiprocessing spawn child), or None."""
    for task in os.listdir(f"/proc/{pid}/task"):
        for child in open(f"/proc/{pid}/task/{task}/children").read().split():
            if b"spawn_main" in open(f"/proc/{child}/cmdline", "rb").read():
                return int(child)
    return None


def _proc_state(pid):
    """The state letter of a process (R, S, T, Z, ...), or None when it no longer exists."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return None


def _gone(pid):
    return _proc_state(pid) in (None, "Z", "X")


def test_kill_9_while_planning_takes_the_planner_along_and_the_plan_completes_later(tmp_path, daemon):
    d = daemon()
    job = d.submit(quick_job(tmp_path), print_it=False)  # killed within ms of the planner's start: it needs > 1 s
    d.wait(job["id"], states=("planning",))
    poll(lambda: _planner_of(d.proc.pid) is not None, "the planner started")
    planner = _planner_of(d.proc.pid)
    d.kill9()
    poll(lambda: _gone(planner), "the planner died with the daemon", timeout=10)
    again = daemon()
    done = again.wait(job["id"], states=SETTLED, timeout=90)
    assert done["state"] == "ready", done
    assert ULNA_OUT <= set(done["artifacts"]) and done["report"]["arxels"]["leaves"] == 30
    assert sorted(p.name for p in (again.state / "jobs" / str(job["id"])).iterdir()) == \
        ["input", "log.txt", "out", "print.gcode"]
    # The kill came mid-plan: planned twice, ready once, after the second start.
    states = [line.split(" ", 2)[2].split(":")[0] for line in again.api("GET", f"/jobs/{job['id']}/log")["log"]
              .splitlines()]
    assert states.count("planning") == 2 and states.count("ready") == 1 and states[-1] == "ready", states


def test_idle_connection_flood_does_not_lock_out_clients(daemon):
    d = daemon(extra=["--max-connections", "64"])
    held = []
    try:
        for _ in range(1000):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(d.sock))
            held.append(s)
        result = run_cli("jobs", "--socket", d.sock, timeout=30)
        assert result.returncode == 0 and "id" in result.stdout, result.stderr
        # The cap held: the daemon keeps no more than its 64 connections (plus its own files).
        assert len(os.listdir(f"/proc/{d.proc.pid}/fd")) < 64 + 40
    finally:
        for s in held:
            s.close()


def test_slow_requests_time_out_with_408(daemon):
    d = daemon(extra=["--request-timeout", "0.5"])
    for partial in (b"GET /jobs HTTP/1.1\r\n", b"POST /jobs/1/cancel HTTP/1.1\r\nContent-Length: 100\r\n\r\n{"):
        t0 = time.monotonic()
        code, _, body = raw_request(d.sock, partial)
        assert code == 408 and "in time" in body["error"] and time.monotonic() - t0 < 5


def test_200_submissions_from_8_concurrent_clients_are_all_accounted_for(daemon, tmp_path):
    d = daemon()

    def client_thread(t):
        ids = []
        for i in range(25):
            gcode = tmp_path / f"t{t}-{i}.gcode"
            gcode.write_text(f"M117 t{t} n{i}\n")
            ids.append((d.submit(gcode, print_it=False)["id"], gcode.read_text()))
        return ids

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        submitted = [x for ids in pool.map(client_thread, range(8)) for x in ids]
    assert len({job_id for job_id, _ in submitted}) == 200
    assert len(d.api("GET", "/jobs")) == 200
    for job_id, text in submitted:
        assert (d.state / "jobs" / str(job_id) / "print.gcode").read_text() == text


def test_rm_removes_a_finished_job_and_its_files(daemon, tmp_path):
    d = daemon()
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\n")
    job = d.submit(gcode, print_it=False)
    folder = d.state / "jobs" / str(job["id"])
    assert folder.is_dir()
    with pytest.raises(ArxelError, match="cancel it first"):
        d.api("DELETE", f"/jobs/{job['id']}")
    d.api("POST", f"/jobs/{job['id']}/cancel", {})
    result = run_cli("rm", job["id"], "--socket", d.sock)
    assert result.returncode == 0, result.stderr
    assert not folder.exists() and d.api("GET", "/jobs") == []
    with pytest.raises(ArxelError, match="no job"):
        d.api("GET", f"/jobs/{job['id']}")


def test_state_is_private_and_an_existing_runtime_dir_keeps_its_mode(tmp_path, daemon):
    (tmp_path / "run").mkdir(mode=0o755)
    os.chmod(tmp_path / "run", 0o755)
    d = daemon()
    assert stat.S_IMODE(os.stat(d.state).st_mode) == 0o750
    assert stat.S_IMODE(os.stat(d.state / "arxeld.sqlite3").st_mode) == 0o640
    assert stat.S_IMODE(os.stat(d.run).st_mode) == 0o755
    assert stat.S_IMODE(os.stat(d.sock).st_mode) == 0o660


def test_without_a_runtime_dir_the_socket_goes_under_the_state_dir(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_RUNTIME_DIR", "RUNTIME_DIRECTORY")}
    env["XDG_STATE_HOME"] = str(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", "from arxeld.daemon import main; main()"], env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        sock = tmp_path / "arxeld" / "run" / "arxeld.sock"
        poll(lambda: sock.exists() or proc.poll() is not None, "the socket appeared")
        result = subprocess.run([sys.executable, "-m", "arxeld.cli", "jobs"], env=env, capture_output=True, text=True)
        assert result.returncode == 0, result.stderr  # the client finds it the same way
        assert stat.S_IMODE(os.stat(sock.parent).st_mode) == 0o750
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_systemd_unit_scores_2_5_or_less_and_still_reaches_usb_serial():
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    from conftest import ROOT

    unit = ROOT / "systemd" / "arxeld.service"
    result = subprocess.run([analyze, "security", "--offline=true", str(unit)], capture_output=True, text=True)
    if "--offline" in result.stderr and "unrecognized" in result.stderr:
        pytest.skip("this systemd-analyze has no offline security check")
    score = float(re.search(r"Overall exposure level for arxeld.service: ([0-9.]+)", result.stdout)[1])
    assert score <= 2.5, result.stdout
    text = unit.read_text()
    assert "DeviceAllow=char-ttyACM rw" in text and "DeviceAllow=char-ttyUSB rw" in text
    assert re.search(r"^LimitNOFILE=\d+", text, re.M)


def test_client_waits_for_a_full_backlog_instead_of_failing(daemon):
    d = daemon()
    d.proc.send_signal(signal.SIGSTOP)  # a busy daemon: nothing is accepted while it is stopped
    queued = []
    try:
        poll(lambda: _proc_state(d.proc.pid) == "T", "the daemon stopped")
        while True:  # fill the listen queue until the kernel says EAGAIN
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setblocking(False)
            try:
                s.connect(str(d.sock))
            except BlockingIOError:
                s.close()
                break
            queued.append(s)
            assert len(queued) < 10_000
        t0 = time.monotonic()
        with pytest.raises(ArxelError, match="connection queue stayed full"):
            client.call(d.sock, "GET", "/jobs", timeout=1.0)  # retried for its whole timeout, then one line
        assert time.monotonic() - t0 >= 0.9
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            answer = pool.submit(client.call, d.sock, "GET", "/jobs")
            d.proc.send_signal(signal.SIGCONT)
            assert answer.result(timeout=20) == []
        assert len(queued) >= 200  # the daemon's backlog, not the kernel's default of a few
    finally:
        d.proc.send_signal(signal.SIGCONT)
        for s in queued:
            s.close()


# --- driving a print (issue 9) -------------------------------------------------------------

def start_mock(tmp_path, settings, name="mock.txt"):
    log = tmp_path / name
    proc = subprocess.Popen([sys.executable, "-m", "arxeld.mock.cli", "--pty", "--log", str(log), settings],
                            stdout=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline().strip(), log


def moves(n):
    return "".join(f"G1 X{i % 2 * 20} F1200\n" for i in range(n))  # 1 s each at speedup 1


def test_status_pause_park_resume_and_every_line_once(tmp_path, daemon):
    N = 300  # 15 s at speedup 20: the pause must land mid-print even on a loaded CI machine
    profile = tmp_path / "parking.yaml"
    base = yaml.safe_load((ROOT / "profiles" / "generic-marlin-delta.yaml").read_text())
    base["gcode"] = dict(base.get("gcode") or {}, pause="G91\nG1 Z10 F6000\nG90", resume="G91\nG1 Z-10 F6000\nG90")
    profile.write_text(yaml.safe_dump(base))
    mock, tty, log = start_mock(tmp_path, "speedup=20")
    try:
        d = daemon(printer=tty, extra=["--profile", str(profile)])
        gcode = tmp_path / "job.gcode"
        gcode.write_text("M104 S205\nM140 S55\n" + moves(N))
        job = d.submit(gcode)
        d.wait(job["id"], states=("printing",))
        poll(lambda: d.api("GET", "/status")["link"].get("temperatures", {}).get("hotend", {}).get("target") == 205,
             "the hotend target shows in the status")
        st = d.api("GET", "/status")
        assert st["link"]["state"] == "printing" and "Marlin" in st["link"]["firmware"]["name"]
        assert st["link"]["temperatures"]["bed"]["target"] == 55 and st["progress"]["lines_total"] == N + 2
        text = run_cli("status", "--socket", d.sock).stdout
        assert "hotend:" in text and "/ 205.0 °C" in text and f"printing job {job['id']}" in text
        assert run_cli("pause", job["id"], "--socket", d.sock).returncode == 0
        poll(lambda: "G1 Z10 F6000" in log.read_text().splitlines(), "the printer parked")
        p = d.api("GET", f"/jobs/{job['id']}")["progress"]
        assert p["paused"] and p["lines_acknowledged"] < N + 2
        def job_moves():
            return [c for c in log.read_text().splitlines() if c.endswith("F1200")]

        held = len(job_moves())
        time.sleep(0.5)  # ten moves' worth: a paused printer runs none (the claim under test is that nothing happens)
        assert len(job_moves()) == held
        assert run_cli("resume", job["id"], "--socket", d.sock).returncode == 0
        assert d.wait(job["id"])["state"] == "done"
        executed = log.read_text().splitlines()
        assert job_moves() == moves(N).splitlines()  # every line exactly once, in order
        park, back = executed.index("G1 Z10 F6000"), executed.index("G1 Z-10 F6000")
        assert park < back and len([c for c in executed[park:back] if c.endswith("F1200")]) == 0
    finally:
        mock.terminate()
        mock.wait(timeout=10)


def test_estop_sends_m112_and_fails_the_job(tmp_path, daemon):
    mock, tty, log = start_mock(tmp_path, "speedup=5&emergency_parser=1")
    try:
        d = daemon(printer=tty)
        gcode = tmp_path / "job.gcode"
        gcode.write_text(moves(500))
        job = d.submit(gcode)
        d.wait(job["id"], states=("printing",))
        result = run_cli("estop", "--socket", d.sock)
        assert result.returncode == 0 and "M112" in result.stdout, result.stderr
        ended = d.wait(job["id"])
        assert ended["state"] == "failed" and "emergency stop" in ended["reason"]
        # With its emergency parser the mock halts as the M112 bytes arrive, records the kill,
        # and runs no more moves. A running mock logs a move every 0.2 s: once none came for two
        # moves, four more moves' worth shows the halt. (The link reconnects meanwhile, and the
        # mock, reset by the open, logs the handshake: only moves count here.)
        def quiet_for(seconds):
            before = len([c for c in log.read_text().splitlines() if c.startswith("G1")])
            time.sleep(seconds)
            return len([c for c in log.read_text().splitlines() if c.startswith("G1")]) == before

        poll(lambda: quiet_for(0.4), "the mock stopped running moves")
        assert quiet_for(0.8) and len(log.read_text().splitlines()) < 100
        assert "M112" in log.read_text().split()  # the mock recorded the kill it acted on
        assert "emergency stop" in run_cli("logs", job["id"], "--socket", d.sock).stdout
        # The board resets when the port opens again: the link comes back by itself.
        poll(lambda: d.api("GET", "/status")["link"]["state"] == "ready", "the link is ready again")
    finally:
        mock.terminate()
        mock.wait(timeout=10)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(port, method, path, headers=None, body=None):
    conn = http_client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        resp = conn.getresponse()
        return resp.status, json.loads(resp.read())
    finally:
        conn.close()


def test_tcp_listener_needs_the_token(tmp_path, daemon):
    token = "t0ken-" + "x" * 26
    token_file = tmp_path / "token"
    token_file.write_text(token + "\n")
    token_file.chmod(0o644)
    port = free_port()
    refused = subprocess.run(Daemon(tmp_path, extra=["--listen", f"127.0.0.1:{port}", "--token-file",
                                                     str(token_file)]).args(), capture_output=True, text=True)
    assert refused.returncode == 2 and "others can read" in refused.stderr and "chmod 0600" in refused.stderr
    token_file.chmod(0o600)
    d = daemon(extra=["--listen", f"127.0.0.1:{port}", "--token-file", str(token_file)])
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\n")
    d.submit(gcode, print_it=False)
    upload = client.bundle(gcode, print_it=False).read()
    for headers in ({}, {"X-Api-Key": "wrong"}, {"Authorization": "Bearer " + token[:-1]}, {"Authorization": token}):
        assert http(port, "GET", "/jobs", headers)[0] == 401
        status, body = http(port, "POST", "/jobs", headers | {"Content-Type": "application/x-tar"}, upload)
        assert status == 401 and "token" in body["error"]
        assert http(port, "POST", "/jobs/1/cancel", headers, b"{}")[0] == 401
    assert http(port, "GET", "/jobs", {"X-Api-Key": token})[1][0]["state"] == "ready"  # not cancelled
    assert len(http(port, "GET", "/jobs", {"Authorization": f"Bearer {token}"})[1]) == 1  # nothing added
    result = run_cli("submit", gcode, "--no-print", "--url", f"http://127.0.0.1:{port}", "--token", token, "--json")
    assert result.returncode == 0 and json.loads(result.stdout)["id"] == 2, result.stderr
    result = run_cli("jobs", "--url", f"http://127.0.0.1:{port}", "--token", "nope")
    assert result.returncode == 2 and "--token" in result.stderr and "Traceback" not in result.stderr
    assert len(d.api("GET", "/jobs")) == 2  # the Unix socket needs no token
    url = f"http://127.0.0.1:{port}"
    glob = run_cli("--url", url, "--token", token, "jobs", "--json")  # global options, as the README shows
    assert glob.returncode == 0 and [j["id"] for j in json.loads(glob.stdout)] == [1, 2], glob.stderr
    from_env = run_cli("jobs", "--json", env={"ARXELD_URL": url, "ARXELD_TOKEN": token})
    assert from_env.returncode == 0 and len(json.loads(from_env.stdout)) == 2, from_env.stderr
    wrong = run_cli("--url", url, "--token", "nope", "jobs")
    assert wrong.returncode == 2 and "--token" in wrong.stderr
    # a socket typed on the line wins over a URL (with a wrong token) left in the environment
    typed = run_cli("--socket", d.sock, "jobs", "--json", env={"ARXELD_URL": url, "ARXELD_TOKEN": "nope"})
    assert typed.returncode == 0 and len(json.loads(typed.stdout)) == 2, typed.stderr


@pytest.mark.slow  # once in a few runs the follow after the estop hangs (see README, Not done yet)
def test_follow_exit_codes_for_done_failed_and_ctrl_c(tmp_path, daemon):
    mock, tty, log = start_mock(tmp_path, "speedup=5")
    try:
        d = daemon(printer=tty)
        quick, slow = tmp_path / "quick.gcode", tmp_path / "slow.gcode"
        quick.write_text("M117 hello\n")
        slow.write_text(moves(500))
        assert run_cli("submit", quick, "--follow", "--socket", d.sock).returncode == 0
        assert run_cli("bed-clear", "--socket", d.sock).returncode == 0
        follow = subprocess.Popen([sys.executable, "-m", "arxeld.cli", "submit", str(slow), "--follow",
                                   "--socket", str(d.sock)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        poll(lambda: any(j["state"] == "printing" for j in d.api("GET", "/jobs")), "the followed job prints")
        follow.send_signal(signal.SIGINT)
        assert follow.wait(timeout=20) == 130
        assert d.api("GET", "/jobs")[-1]["state"] == "cancelled"
        # A job that fails (here by an emergency stop from another client) ends the follow with 1.
        d.api("POST", "/printer/bed-clear", {})
        follow = subprocess.Popen([sys.executable, "-m", "arxeld.cli", "submit", str(slow), "--follow",
                                   "--socket", str(d.sock)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        poll(lambda: d.api("GET", "/jobs")[-1]["state"] == "printing", "the followed job prints")
        d.api("POST", "/printer/estop", {})
        out, err = follow.communicate(timeout=20)
        assert follow.returncode == 1 and "failed: emergency stop" in out, err
    finally:
        mock.terminate()
        mock.wait(timeout=10)


def test_artifacts_download_byte_identical_and_logs(daemon, tmp_path):
    d = daemon()
    job = d.submit(quick_job(tmp_path), print_it=False)
    assert d.wait(job["id"], states=SETTLED)["state"] == "ready"
    result = run_cli("artifacts", job["id"], "--out", tmp_path / "dl", "--socket", d.sock, "--json")
    assert result.returncode == 0, result.stderr
    files = json.loads(result.stdout)
    on_disk = {p.name for sub in ("input", "out") for p in (d.state / "jobs" / str(job["id"]) / sub).iterdir()}
    assert set(files) == on_disk | {"print.gcode"} and ULNA_OUT | {"f0-ulna.stl", "job.yaml"} <= set(files)
    assert PREVIEW_PNG not in files  # quick_job turned it off
    folder = d.state / "jobs" / str(job["id"])
    for name in files:
        mine = (tmp_path / "dl" / name).read_bytes()
        kept = next(p for p in (folder / "out" / name, folder / "input" / name, folder / name) if p.exists())
        assert mine == kept.read_bytes() and len(mine) == files[name]
    assert (tmp_path / "dl" / "f0-ulna.stl").read_bytes() == (EXAMPLES / "meshes" / "ulna.stl").read_bytes()
    with pytest.raises(ArxelError, match="has no file"):
        d.api("GET", f"/jobs/{job['id']}/artifacts/arxeld.sqlite3")
    log = run_cli("logs", job["id"], "--socket", d.sock).stdout
    assert "submitted" in log and "planning" in log and "ready" in log.splitlines()[-1]
    listed = json.loads(run_cli("jobs", "--json", "--socket", d.sock).stdout)
    assert [j["state"] for j in listed] == ["ready"]


def test_config_file_is_validated_and_flags_override_it(tmp_path, daemon):
    bad = tmp_path / "bad.yaml"
    bad.write_text("printer: /dev/ttyNOPE3\nmax_cels: 10\n")
    result = subprocess.run(Daemon(tmp_path, extra=["--config", str(bad)]).args(), capture_output=True, text=True)
    assert result.returncode == 2 and "max_cels: unknown key (fix: did you mean 'max_cells'?)" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()
    good = tmp_path / "arxeld.yaml"
    good.write_text("printer: /dev/ttyNOPE3\nprofile: anycubic-kossel\nmax_connections: 8\n")
    d = daemon(extra=["--config", str(good), "--profile", "generic-marlin-delta"])
    st = d.api("GET", "/status")
    assert st["printer"] == "/dev/ttyNOPE3" and st["profile"] == "generic-marlin-delta"


def test_openapi_describes_every_served_route_and_its_examples_validate(daemon, tmp_path):
    import jsonschema
    from unittest import mock

    from arxeld.daemon.routes import routes

    d = daemon()
    doc = d.api("GET", "/openapi.json")
    served = {(r.method.lower(), r.template) for r in routes(mock.Mock())}  # the table, not a daemon
    described = {(m, path) for path, ops in doc["paths"].items() for m in ops}
    assert served == described
    schemas = doc["components"]["schemas"]

    def check(instance, schema):
        jsonschema.validate(instance, schemas[schema["$ref"].rsplit("/", 1)[1]])

    examples = 0
    for path, ops in doc["paths"].items():
        for op in ops.values():
            for answer in op["responses"].values():
                content = answer["content"].get("application/json", {})
                if "example" in content:
                    check(content["example"], content["schema"])
                    examples += 1
    assert examples >= 10
    # The live answers keep the promise too.
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\n")
    job = d.submit(gcode, print_it=False)
    check(job, {"$ref": "#/components/schemas/Job"})
    check(d.api("GET", "/jobs"), {"$ref": "#/components/schemas/JobList"})
    check(d.api("GET", "/status"), {"$ref": "#/components/schemas/Status"})
    check(d.api("GET", f"/jobs/{job['id']}/artifacts"), {"$ref": "#/components/schemas/Artifacts"})
    check(d.api("POST", f"/jobs/{job['id']}/cancel", {}), {"$ref": "#/components/schemas/Job"})
    check(d.api("DELETE", f"/jobs/{job['id']}"), {"$ref": "#/components/schemas/Deleted"})
    code, _, body = raw_request(d.sock, b"GET /nope HTTP/1.1\r\n\r\n")
    check(body, {"$ref": "#/components/schemas/Error"})


def test_shipped_config_example_is_valid():
    from arxeld.daemon.config import load_config

    config = load_config(ROOT / "systemd" / "arxeld.yaml.example")
    assert config.printer == "/dev/ttyACM0" and config.max_connections == 256 and config.listen is None


def test_plan_local_without_gcode_refuses_before_uploading(daemon, tmp_path):
    d = daemon()
    result = run_cli("submit", quick_job(tmp_path, gcode=False), "--plan-local", "--socket", d.sock)
    assert result.returncode == 2 and "produced no G-code" in result.stderr and "Traceback" not in result.stderr
    assert d.api("GET", "/jobs") == []


HOST_COMMANDS = ("M105", "M110", "M115", "M155")  # the link's own lines, not the job's


def test_submit_plans_the_ulna_in_the_daemon_and_prints_every_line_once(daemon, mock_printer, tmp_path):
    tty, log = mock_printer
    d = daemon(printer=tty)
    result = run_cli("submit", quick_job(tmp_path), "--socket", d.sock)  # the ulna example, made quick to plan
    assert result.returncode == 0, result.stderr
    done = d.wait(1, timeout=120)
    assert done["state"] == "done", done
    assert ULNA_OUT <= set(done["artifacts"]) and "print.gcode" not in done["artifacts"]
    assert done["report"]["audit"]["collisions"] == 0 and done["report"]["arxels"]["by_level"]["1"] > 0
    # The daemon works on uploaded copies under its own state directory.
    assert sorted(p.name for p in (d.state / "jobs" / "1" / "input").iterdir()) == ["f0-ulna.stl", "job.yaml"]
    assert str(EXAMPLES) not in (d.state / "jobs" / "1" / "input" / "job.yaml").read_text()
    assert (d.state / "arxeld.sqlite3").is_file()
    # The plan's G-code became the job's, and the mock ran each of its commands once, in order.
    planned = (d.state / "jobs" / "1" / "print.gcode").read_text()
    executed = [c for c in log.read_text().splitlines() if not c.startswith(HOST_COMMANDS)]
    assert executed == [c for c in (line.split(";")[0].strip() for line in planned.splitlines()) if c]
    # Planned here, printed there: the G-code goes up with the report of the same plan.
    result = run_cli("submit", quick_job(tmp_path), "--plan-local", "--no-print", "--json", "--socket", d.sock,
                     timeout=180)
    assert result.returncode == 0, result.stderr
    local = d.api("GET", f"/jobs/{json.loads(result.stdout)['id']}")
    assert local["kind"] == "gcode" and local["state"] == "ready" and local["name"] == "ulna/job.yaml"
    uploaded = (d.state / "jobs" / str(local["id"]) / "print.gcode").read_text()
    assert len([line for line in uploaded.splitlines() if line]) == local["report"]["path"]["gcode_lines"] > 0
    assert local["report"]["estimate"]["print_s"] > 0


def test_restart_after_a_crash_turns_the_heaters_off_on_a_board_that_does_not_reset(tmp_path, daemon):
    mock, tty, log = start_mock(tmp_path, "speedup=5&reset_on_open=0")
    try:
        d = daemon(printer=tty)
        gcode = tmp_path / "hot.gcode"
        gcode.write_text("M104 S205\nM140 S60\n" + moves(500))
        job = d.submit(gcode)
        poll(lambda: any(c.startswith("G1") for c in log.read_text().splitlines()), "a move ran")
        d.kill9()  # no SIGTERM handler ran: the heaters are still on
        assert "M104 S0" not in log.read_text().splitlines()
        again = daemon(printer=tty)
        poll(lambda: {"M104 S0", "M140 S0"} <= set(log.read_text().splitlines()), "the heaters were commanded off")
        assert again.api("GET", f"/jobs/{job['id']}")["state"] == "interrupted"
        assert "heaters were commanded off" in again.api("GET", f"/jobs/{job['id']}/log")["log"]
    finally:
        mock.terminate()
        mock.wait(timeout=10)


def test_plan_limits_set_on_the_daemon_reach_the_planner(daemon, tmp_path):
    d = daemon(extra=["--max-leaves", "10"])  # quick_job makes 16 arxels
    job = d.submit(quick_job(tmp_path), print_it=False)
    failed = d.wait(job["id"])
    assert failed["state"] == "failed" and "regions: " in failed["reason"], failed
    assert "over the limit of 10" in failed["reason"] and str(d.state) not in failed["reason"]


def test_a_plan_past_the_daemons_memory_cap_fails_alone_and_the_printer_still_prints(daemon, mock_printer, tmp_path):
    """The planner child runs under ``max_memory_mb``: past it, the job fails with one line
    naming the setting, and the daemon and its serial loop go on (a G-code job prints)."""
    tty, log = mock_printer
    d = daemon(printer=tty, extra=["--max-memory", "5"])
    job = d.submit(quick_job(tmp_path), print_it=False)
    failed = d.wait(job["id"])
    assert failed["state"] == "failed" and "more memory than the 5 MB" in failed["reason"], failed
    assert "max_memory_mb" in failed["reason"] and "\n" not in failed["reason"]
    result = run_cli("submit", EXAMPLES / "gcode" / "bringup.gcode", "--wait", "--socket", d.sock)
    assert result.returncode == 0, result.stderr
    assert "G28" in log.read_text()


def test_a_planner_that_crashes_leaves_its_reason_and_its_output_in_the_jobs_log(daemon, tmp_path):
    """A planner that dies without its own one-line error (a crash in C, the OOM killer, a
    library that exits) fails its job with how it stopped and its last words, and all it
    printed goes into the job's log; the daemon plans the next job."""
    d = daemon()
    job = d.submit(quick_job(tmp_path), print_it=False)
    d.wait(job["id"], states=("planning",))
    poll(lambda: any((d.state / "jobs" / str(job["id"])).glob("plan-*/.stderr.txt")), "the planner kept its stderr")
    planner = _planner_of(d.proc.pid)
    os.kill(planner, signal.SIGSEGV)
    failed = d.wait(job["id"])
    assert failed["state"] == "failed", failed
    assert failed["reason"].startswith("the planner was killed by SIGSEGV: Fatal Python error: Segmentation fault")
    assert "\n" not in failed["reason"] and "job's log" in failed["reason"]
    log = d.api("GET", f"/jobs/{job['id']}/log")["log"]
    assert "planner: Fatal Python error: Segmentation fault" in log and "planner:   File " in log, log
    assert not list((d.state / "jobs" / str(job["id"])).glob("plan-*")), "the attempt folder is removed"
    again = d.submit(quick_job(tmp_path), print_it=False)
    assert d.wait(again["id"], states=SETTLED)["state"] == "ready"
