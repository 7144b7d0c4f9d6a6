"""The planner: one job at a time, in a worker process at lower priority.

Planning is CPU-heavy and may take minutes; in its own process it can never stall the serial
loop or the API, and a daemon killed with -9 takes its planner along (PR_SET_PDEATHSIG).
A plan is written into a fresh attempt folder that replaces the job's ``out/`` only once
it is complete, so a cut-short plan leaves nothing half-written.
"""

from __future__ import annotations

import collections
import ctypes
import faulthandler
import json
import multiprocessing
import os
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

from ..atomic import replacing
from ..errors import ArxelError
from ..facts import ERROR_TXT, PRINT_GCODE
from ..job import PlanLimits, load_job
from . import gcodefile
from .intake import JOB_YAML, public
from .jobs import Jobs

PLAN_PROGRESS = ".progress.json"  # the planner's stage, in its attempt folder while it runs
PLANNER_OUTPUT = ".stderr.txt"  # the planner's standard error (its fd 2), in its attempt folder
OUTPUT_LINES = 200  # of the planner's standard error, at most, copied into the job's log


def _die_with_parent(parent_pid: int) -> None:
    """Make the planner die with the daemon, even after ``kill -9``.

    An orphaned planner would keep writing into a job's folder while the restarted daemon
    plans the same job again. PR_SET_PDEATHSIG covers Linux; the thread covers the rest,
    and the first check covers a daemon that died before prctl took effect.
    """
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=watch, daemon=True).start()


def _plan_worker(job_file: str, out_dir: str, parent_pid: int, max_cells: int, max_leaves: int,
                 max_cmd_size: int, max_memory_mb: int) -> None:
    """Child process: plan at low priority into a fresh folder; a one-line error goes to error.txt.

    The plan's G-code is checked against the printer's ``max_cmd_size`` here too, so that a
    long check never holds up the daemon's main loop (and its watchdog). The plan's memory
    is capped at ``max_memory_mb`` (``arxeld.memory``) once the plugins are loaded.
    """
    _die_with_parent(parent_pid)
    os.nice(10)
    _keep_stderr(Path(out_dir) / PLANNER_OUTPUT)
    from ..memory import capped
    from ..pipeline import run
    from ..pluginmanager import make_plugin_manager

    upload, out = Path(job_file).parent, Path(out_dir)
    last = [0.0]

    def progress(stage: str, done: float, steps: int) -> None:
        """For ``arxelctl submit --follow``: the stage, at most 5 times a second, replaced atomically."""
        if time.monotonic() - last[0] >= 0.2:
            last[0] = time.monotonic()
            with replacing(out / PLAN_PROGRESS) as tmp:
                tmp.write_text(json.dumps({"stage": stage, "done": done, "steps": steps}))

    try:
        job = load_job(job_file, limits=PlanLimits(max_cells, max_leaves), confine_to=upload)
        pm = make_plugin_manager()
        with capped(max_memory_mb, None, "max_memory_mb (arxeld --max-memory)"):
            run(job, pm, out, progress=progress, allow_import=False)
        (out / PLAN_PROGRESS).unlink(missing_ok=True)
        if (out / PRINT_GCODE).is_file():
            gcodefile.check(out / PRINT_GCODE, max_cmd_size, PRINT_GCODE)
    except ArxelError as exc:
        (out / ERROR_TXT).write_text(public(str(exc), upload, out) + "\n")
        raise SystemExit(2) from None


def _keep_stderr(path: Path) -> None:
    """Send the process's fd 2 to ``path``, so that what a crash prints is kept for the job's log.

    fd 2 rather than ``sys.stderr``: a traceback, and also what a C library prints before it
    exits (a BLAS that cannot get its buffers) or a fatal signal's faulthandler dump.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    os.dup2(fd, 2)
    os.close(fd)
    faulthandler.enable()


def _exit_reason(exitcode: int, output: list[str], max_memory_mb: int) -> str:
    """One line for a planner that stopped without its own (error.txt): how, and its last words.

    The last words are a traceback's last line (the exception), faulthandler's "Fatal
    Python error" on a fatal signal, or whatever a library printed last before it exited.
    Such a stop is often the memory cap biting where no MemoryError can be raised (in a C
    library, or in numpy without the GIL), so the line names the cap as well.
    """
    how = (f"was killed by {signal.Signals(-exitcode).name}" if exitcode < 0 and -exitcode in signal.valid_signals()
           else f"exited with code {exitcode}")
    said = [line.strip() for line in output if line.strip() and not line[:1].isspace()]
    fatal = [line for line in said if line.startswith("Fatal Python error")]  # faulthandler's first line
    last = (fatal or said or [None])[-1]
    return (f"the planner {how}" + (f": {last[:300]}" if last else "") + " (its output is in the job's log; "
            f"if the plan ran out of its {max_memory_mb} MB, raise max_memory_mb (arxeld --max-memory))")


class Planner:
    """Plans the oldest queued plan job whenever none is planning; :meth:`poll` does the work."""

    def __init__(self, jobs: Jobs, limits: PlanLimits, max_cmd_size: int, max_memory_mb: int):
        self.jobs = jobs
        self.limits = limits
        self.max_cmd_size = max_cmd_size
        self.max_memory_mb = max_memory_mb
        self._lock = threading.Lock()
        self._planning: tuple[int, multiprocessing.Process, Path] | None = None

    @property
    def job_id(self) -> int | None:
        """The job being planned, or None."""
        with self._lock:
            return self._planning[0] if self._planning else None

    def poll(self, accept_new: bool) -> None:
        """Collect a finished plan; start the next queued one if ``accept_new``."""
        with self._lock:
            if self._planning is not None:
                job_id, proc, attempt = self._planning
                if proc.exitcode is not None:
                    self._planning = None
                    self._planned(job_id, proc.exitcode, attempt)
            if self._planning is None and accept_new:
                job = self.jobs.store.next_in("queued", kind="plan")
                if job is not None and self.jobs.set(job["id"], "planning", only_from=("queued",)):
                    try:
                        self._start(job["id"])
                    except OSError as exc:  # its folder is gone or the disk is full: this job fails, not the daemon
                        self.jobs.set(job["id"], "failed", f"could not start the planner: {exc.strerror}",
                                      only_from=("planning",))

    def _start(self, job_id: int) -> None:
        """Plan into a fresh folder; it replaces ``out/`` only once the plan is complete."""
        d = self.jobs.job_dir(job_id)
        for stale in d.glob("plan-*"):  # attempts of a daemon that died (their planners died with it)
            shutil.rmtree(stale, ignore_errors=True)
        attempt = Path(tempfile.mkdtemp(dir=d, prefix="plan-"))
        proc = multiprocessing.get_context("spawn").Process(
            target=_plan_worker, daemon=True,
            args=(str(d / "input" / JOB_YAML), str(attempt), os.getpid(), self.limits.max_cells, self.limits.max_leaves,
                  self.max_cmd_size, self.max_memory_mb))
        proc.start()
        self._planning = (job_id, proc, attempt)

    def _planned(self, job_id: int, exitcode: int, attempt: Path) -> None:
        d = self.jobs.job_dir(job_id)
        try:
            output = self._log_output(job_id, attempt)
            if exitcode != 0:
                err = attempt / ERROR_TXT
                reason = (err.read_text().strip() if err.is_file()
                          else _exit_reason(exitcode, output, self.max_memory_mb))
                self.jobs.set(job_id, "failed", reason, only_from=("planning",))
                return
            out, old = d / "out", d / "out.old"
            if out.exists():
                out.rename(old)
            attempt.rename(out)
            shutil.rmtree(old, ignore_errors=True)
            if (out / PRINT_GCODE).is_file():
                (out / PRINT_GCODE).replace(self.jobs.gcode_path(job_id))
                self.jobs.set(job_id, "ready", only_from=("planning",))
            else:
                self.jobs.set(job_id, "done", "planned; no toolpath plugin produced G-code, so there is "
                              "nothing to print", only_from=("planning",))
        except OSError as exc:  # a full disk, say: the job fails, the daemon goes on
            self.jobs.set(job_id, "failed", f"could not keep the plan: {exc.strerror}", only_from=("planning",))
        finally:
            shutil.rmtree(attempt, ignore_errors=True)

    def _log_output(self, job_id: int, attempt: Path) -> list[str]:
        """Move the planner's standard error into the job's log (its last OUTPUT_LINES lines) and return them."""
        path = attempt / PLANNER_OUTPUT
        try:
            with path.open(encoding="utf-8", errors="replace") as f:
                lines = [public(line.rstrip("\n"), attempt, self.jobs.job_dir(job_id))
                         for line in collections.deque(f, maxlen=OUTPUT_LINES)]
            path.unlink()
        except OSError:
            return []
        for line in lines:
            self.jobs.log_line(job_id, "planner: " + line)
        return lines

    def cancel(self, job_id: int) -> None:
        """Stop planning ``job_id`` (its state is the caller's)."""
        with self._lock:
            if self._planning and self._planning[0] == job_id:
                self._planning[1].terminate()

    def progress(self, job_id: int) -> dict | None:
        """The running plan's stage (``.progress.json``), or None."""
        with self._lock:
            planning = self._planning
        if planning is None or planning[0] != job_id:
            return None
        try:
            return json.loads((planning[2] / PLAN_PROGRESS).read_text())
        except (OSError, ValueError):
            return None  # not written yet

    def shutdown(self) -> None:
        """Stop the planner; its job is queued again, to be planned at the next start."""
        with self._lock:
            planning, self._planning = self._planning, None
        if planning is not None:
            job_id, proc, attempt = planning
            proc.terminate()
            proc.join(timeout=5)
            self.jobs.set(job_id, "queued", only_from=("planning",))
            shutil.rmtree(attempt, ignore_errors=True)
