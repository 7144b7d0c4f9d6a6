"""The arxeld daemon end to end: a real SQLite file, HTTP over a real Unix socket, a real
pty to the mock printer, and kill -9."""

import io
import os
import re
import signal
import stat
import subprocess
import sys
import tarfile
import time

import pytest

from arxeld.daemon import client
from arxeld.errors import ArxelError

from conftest import EXAMPLES, run_cli

from arxeld.facts import FINAL_STATES as FINAL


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
    def __init__(self, tmp_path, printer=None):
        self.state, self.run = tmp_path / "state", tmp_path / "run"
        self.sock = self.run / "arxeld.sock"
        self.printer = printer
        self.proc = None

    def start(self):
        args = [sys.executable, "-c", "from arxeld.daemon import main; main()",
                "--state-dir", str(self.state), "--runtime-dir", str(self.run)]
        if self.printer:
            args += ["--printer", self.printer]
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

    def make(printer=None):
        d = Daemon(tmp_path, printer).start()
        made.append(d)
        return d

    yield make
    for d in made:
        d.stop()


def test_submit_plans_the_ulna_in_the_daemon(daemon, tmp_path):
    d = daemon()
    result = run_cli("submit", EXAMPLES / "ulna" / "job.yaml", "--wait", "--socket", d.sock)
    assert result.returncode == 0, result.stderr
    job = d.api("GET", "/jobs/1")
    assert job["state"] == "done" and "nothing to print" in job["reason"]
    assert job["artifacts"] == ["grid.json", "report.json"]
    assert job["report"]["arxels"]["by_level"] == {"0": 8, "1": 104, "2": 256}
    # The daemon works on uploaded copies under its own state directory.
    inputs = sorted(p.name for p in (d.state / "jobs" / "1" / "input").iterdir())
    assert inputs == ["f0-ulna.stl", "job.yaml"]
    assert "../meshes" not in (d.state / "jobs" / "1" / "input" / "job.yaml").read_text()
    assert (d.state / "arxeld.sqlite3").is_file()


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
        assert again.wait(again.submit(marker)["id"])["state"] == "done"
        assert again.api("GET", f"/jobs/{waiting['id']}")["state"] == "ready"
        assert again.api("GET", f"/jobs/{job['id']}")["state"] == "interrupted"  # and it stays so
        assert len([c for c in log.read_text().splitlines() if c.startswith("G1")]) < 100
        assert again.api("POST", f"/jobs/{waiting['id']}/start", {})["autostart"] == 1
        assert again.wait(waiting["id"], states=("printing",) + FINAL)["state"] == "printing"
        assert again.api("POST", f"/jobs/{waiting['id']}/cancel", {})["state"] == "cancelled"
        # The daemon still works after the crash.
        second = again.submit(EXAMPLES / "ulna" / "job.yaml")
        assert again.wait(second["id"])["state"] == "done"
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


def test_unreachable_printer_fails_the_job_not_the_daemon(daemon, tmp_path):
    d = daemon(printer="/dev/ttyNOPE7")
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\n")
    job = d.submit(gcode)
    job = d.wait(job["id"])
    assert job["state"] == "failed" and "cannot open /dev/ttyNOPE7" in job["reason"]
    assert d.api("GET", "/status")["printer"] == "/dev/ttyNOPE7"


def test_ready_jobs_do_not_start_after_a_restart(daemon, tmp_path):
    d = daemon()  # no printer yet: the job waits, ready and meant to print
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\n")
    job = d.submit(gcode)
    assert d.api("GET", f"/jobs/{job['id']}")["autostart"] == 1
    d.stop()
    again = daemon(printer="/dev/ttyNOPE8")
    later = again.submit(gcode)  # meant to print: it fails on this printer, after the scheduler passed the first
    assert again.wait(later["id"])["state"] == "failed"
    assert again.api("GET", f"/jobs/{job['id']}")["state"] == "ready"
    result = run_cli("start", job["id"], "--socket", again.sock)
    assert result.returncode == 0, result.stderr
    assert again.wait(job["id"])["state"] == "failed"  # it tried: this printer does not exist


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
