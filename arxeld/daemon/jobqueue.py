"""The job queue: which job plans and which prints next, and the controls a client has on jobs.

The scheduler is ticked by the daemon's main loop. It only moves jobs between states and
hands them to the planner or the printer; it never waits on either. A job prints only on a
ready link, and after a print the next one waits until someone confirms the bed is clear
(``arxelctl bed-clear``), unless the daemon runs with ``auto_next``: the part of the last
job may still be on the bed. That fact is in SQLite, so a restart does not forget it.
"""

from __future__ import annotations

from .api import HttpError
from .events import EventBus
from .jobs import Jobs
from .planner import Planner
from .printer import Printer


class JobQueue:
    def __init__(self, jobs: Jobs, planner: Planner, printer: Printer, events: EventBus, auto_next: bool):
        self.jobs = jobs
        self.planner = planner
        self.printer = printer
        self.events = events
        self.auto_next = auto_next
        self._plan_seen: dict | None = None  # the plan progress last published
        printer.on_print_end.append(self._print_ended)

    def tick(self, accept_new: bool) -> None:
        """Collect what finished; start planning and printing what may start (``accept_new``)."""
        self.planner.poll(accept_new)
        planning = self.planner.job_id
        plan = self.planner.progress(planning) if planning is not None else None
        if plan is not None and plan != self._plan_seen:
            self._plan_seen = plan
            self.events.publish("plan", dict(plan, job=planning))
        if accept_new and self.printer.can_print() and (self.auto_next or self.bed_clear):
            job = self.jobs.store.next_in("ready", autostart_only=True)
            if job is not None and self.jobs.set(job["id"], "printing", only_from=("ready",)):
                if not self.printer.print_job(job):  # the link went away since can_print
                    self.jobs.set(job["id"], "ready", None, only_from=("printing",))

    @property
    def bed_clear(self) -> bool:
        return self.jobs.store.meta("bed_clear", "1") == "1"

    def _print_ended(self, job_id: int, progress: dict | None) -> None:
        """A print left the link (done, failed, cancelled, interrupted): the bed holds what it printed."""
        if progress is not None:
            self.jobs.store.set_lines(job_id, progress["lines_acknowledged"], None)  # the total: print_job's
        self.jobs.store.set_meta("bed_clear", "0")
        self.events.publish("bed", {"clear": False, "after_job": job_id})

    def confirm_bed_clear(self) -> dict:
        """Someone took the part off: the next ready job may print (once a job that has
        just ended has left the printer: its end marks the bed not clear)."""
        if (job_id := self.printer.job_still_on()) is not None:
            raise HttpError(409, f"job {job_id} is printing; the bed is not clear")
        self.jobs.store.set_meta("bed_clear", "1")
        self.events.publish("bed", {"clear": True})
        return {"bed_clear": True, "next": self.waiting()}

    def waiting(self) -> int | None:
        """The job that prints next once the printer is ready (and the bed clear)."""
        job = self.jobs.store.next_in("ready", autostart_only=True)
        return job["id"] if job else None

    def start(self, job_id: int) -> dict:
        """Print a ready job as soon as the printer is free."""
        job = self.jobs.get(job_id)
        if job["state"] not in ("queued", "planning", "ready"):
            raise HttpError(409, f"job {job_id} is {job['state']}; only a queued, planning or ready job can be started")
        if not self.printer.url:
            raise HttpError(409, "this daemon has no printer (start arxeld with --printer)")
        self.jobs.store.set_autostart(job_id, True)
        return self.jobs.store.get(job_id)

    def cancel(self, job_id: int) -> dict:
        self.jobs.get(job_id)
        self.printer.cancel(job_id, "cancelled through the API")
        self.planner.cancel(job_id)
        self.jobs.set(job_id, "cancelled", "cancelled through the API",
                      only_from=("queued", "planning", "ready", "printing"))
        return self.jobs.store.get(job_id)

    def delete(self, job_id: int) -> dict:
        return self.jobs.delete(job_id, busy=lambda i: i in (self.planner.job_id, self.printer.job_id))

    def describe(self, job: dict) -> dict:
        """A job with its artifacts, report and live progress (printing or planning)."""
        d = self.jobs.job_dir(job["id"])
        out = dict(job, artifacts=sorted(p.name for p in (d / "out").iterdir()) if (d / "out").is_dir() else [])
        report = self.jobs.report(job["id"])
        if report is not None:
            out["report"] = report
        progress = self.printer.progress()
        if progress and progress["job"] == job["id"]:
            out["progress"] = progress
        plan = self.planner.progress(job["id"])
        if plan is not None:
            out["plan_progress"] = plan
        return out

    def list(self) -> list[dict]:
        jobs = self.jobs.store.list()
        progress = self.printer.progress()
        for job in jobs:
            if progress and progress["job"] == job["id"]:
                job["progress"] = progress
        return jobs
