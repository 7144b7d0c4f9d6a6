"""``arxelctl``: the command-line client."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import typer
import yaml
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import gridjson
from .errors import ArxelError, RunFailed
from .job import load_job
from .pluginmanager import describe, make_plugin_manager
from .profile import builtin_names, load_profile

app = typer.Typer(no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False,
                  help="arxeld client: plan arxel grids, inspect plugins and profiles, stream G-code.")
profiles_app = typer.Typer(no_args_is_help=True, help="List, show and validate printer profiles.")
app.add_typer(profiles_app, name="profiles")
out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)


@app.command()
def plan(job_file: Path = typer.Argument(..., help="the job.yaml to plan"),
         out_dir: Path = typer.Option(None, "--out", "-o", help="output folder [default: out/ beside the job]"),
         no_entry_points: bool = typer.Option(False, "--no-entry-points", help="load only built-in plugins")) -> None:
    """Run the pipeline offline (no daemon, no printer) and write grid.json and report.json."""
    from .pipeline import run

    job = load_job(job_file)
    out_dir = out_dir or job.dir / "out"
    pm = make_plugin_manager(entry_points=not no_entry_points)
    with Progress(TextColumn("{task.description:<12}"), BarColumn(), TaskProgressColumn(),
                  TimeElapsedColumn(), console=err, transient=True, disable=not err.is_terminal) as bar:
        task = bar.add_task("plan", total=None)
        report = run(job, pm, out_dir,
                     progress=lambda step, done, steps: bar.update(task, completed=done, total=steps, description=step))
    for w in report.get("warnings", []):
        err.print(f"[yellow]warning:[/] {w}", highlight=False)
    a = report.get("arxels", {})
    skipped = [s for s, v in report["stages"].items() if "skipped" in v]
    out.print(f"planned {a.get('base_inside', 0)} of {a.get('base_cells', 0)} base cells into "
              f"{a.get('leaves', 0)} arxels {a.get('by_level', {})} -> {out_dir}", highlight=False)
    if skipped:
        out.print(f"skipped (no plugin yet): {', '.join(skipped)}", highlight=False)


@app.command()
def plugins(no_entry_points: bool = typer.Option(False, "--no-entry-points", help="load only built-in plugins")) -> None:
    """List loaded plugins and the hooks each implements."""
    table = Table("plugin", "source", "hooks")
    for row in describe(make_plugin_manager(entry_points=not no_entry_points)):
        table.add_row(row["name"], row["source"], ", ".join(row["hooks"]))
    out.print(table)


@app.command()
def schema(name: str = typer.Argument("grid", help="which schema: grid")) -> None:
    """Print a published JSON Schema."""
    if name != "grid":
        raise ArxelError(None, "schema", f"no schema named '{name}'", "use: arxelctl schema grid")
    out.print_json(data=gridjson.schema())


@app.command()
def send(gcode: Path = typer.Argument(..., help="the G-code file to stream"),
         port: str = typer.Option(..., "--port", "-p", help="serial device or pyserial URL (/dev/ttyACM0, socket://, mock://)"),
         baud: int = typer.Option(None, "--baud", "-b", help="baud rate [default: the profile's]"),
         profile: str = typer.Option("generic-marlin-delta", "--profile", help="printer profile: RX buffer, baud"),
         flow: str = typer.Option("auto", "--flow", help="auto | rx_bytes | stop_and_wait"),
         ok_timeout: float = typer.Option(4.0, "--ok-timeout", help="seconds without a reply before poking with M105")) -> None:
    """Stream a G-code file straight to a port, without the daemon (bring-up and debugging)."""
    from .gcode.lines import commands as gcode_commands
    from .gcode.protocol import LinkSettings
    from .serial_link import SerialLink, open_port

    if not gcode.is_file():
        raise ArxelError(gcode, None, "file not found", "check the path of the G-code file")
    prof = load_profile(profile, base_dir=Path.cwd(), key="--profile")
    try:
        commands = gcode_commands(gcode.read_text(encoding="ascii"))
    except UnicodeDecodeError as exc:
        raise ArxelError(gcode, f"byte {exc.start}", "not ASCII G-code", "export the G-code as plain ASCII") from None
    try:
        settings = LinkSettings(rx_buffer_bytes=prof.firmware.rx_buffer_bytes, flow=flow, ok_timeout_s=ok_timeout)
    except ValueError as exc:  # LinkSettings knows the flow modes
        raise ArxelError(None, "--flow", str(exc), "use auto, rx_bytes or stop_and_wait") from None
    link = SerialLink(open_port(port, baud or prof.firmware.baud), settings,
                      log=lambda text: err.print(f"[dim]{text}[/]", highlight=False))
    with Progress(TextColumn("streaming"), BarColumn(), TextColumn("{task.completed}/{task.total} lines"),
                  TimeElapsedColumn(), console=err, transient=True, disable=not err.is_terminal) as bar:
        task = bar.add_task("send", total=len(commands))
        previous = signal.signal(signal.SIGINT, lambda *_: link.cancel("interrupted (Ctrl-C)"))
        try:
            result = link.run_job(commands, on_progress=lambda s: bar.update(task, completed=s.job_lines_sent))
        finally:
            signal.signal(signal.SIGINT, previous)
    link.port.close()
    s = result.stats
    out.print(f"{result.lines} lines in {result.seconds:.2f} s ({result.lines / max(result.seconds, 1e-9):.0f} lines/s), "
              f"{s.resent} resent, {s.resend_requests} resend requests, {s.timeouts} timeouts", highlight=False)
    if link.cancelled:
        err.print("cancelled: no further lines were sent and the heaters were commanded off", highlight=False)
        raise typer.Exit(130)
    if not result.finished:
        raise RunFailed(port, None, f"job aborted: {result.reason}", "see the messages above; the heaters were "
                        "commanded off where the port still worked")


def _socket_option() -> Path:
    return typer.Option(None, "--socket", help="the daemon's API socket [default: $ARXELD_SOCKET or the runtime dir]")


@app.command()
def submit(file: Path = typer.Argument(..., help="a job.yaml (uploaded with every file it names) or a .gcode file"),
           print_it: bool = typer.Option(True, "--print/--no-print", help="print it once it is ready and the printer is free"),
           wait: bool = typer.Option(False, "--wait", help="wait until the job ends and print its state"),
           socket: Path = _socket_option()) -> None:
    """Send a job to the arxeld daemon."""
    from .daemon import client, paths
    from .facts import FINAL_STATES as FINAL

    sock = socket or paths.socket_path()
    job = client.submit(sock, file, print_it)
    out.print(f"job {job['id']} {job['state']}: {job['name']}", highlight=False)
    while wait and job["state"] not in FINAL:
        time.sleep(0.5)
        job = client.call(sock, "GET", f"/jobs/{job['id']}")
    if wait:
        out.print(f"job {job['id']} {job['state']}" + (f": {job['reason']}" if job.get("reason") else ""), highlight=False)
        if job["state"] != "done":
            raise typer.Exit(1)


@app.command()
def jobs(socket: Path = _socket_option()) -> None:
    """List the daemon's jobs."""
    from .daemon import client, paths

    table = Table("id", "state", "name", "progress", "reason")
    for job in client.call(socket or paths.socket_path(), "GET", "/jobs"):
        table.add_row(str(job["id"]), job["state"], job["name"], _progress_text(job.get("progress")),
                      job.get("reason") or "")
    out.print(table)


def _progress_text(progress: dict | None) -> str:
    """``1200/5000 lines, ETA 3m20s`` (lines the firmware acknowledged) for a running print, else nothing."""
    if not progress:
        return ""
    text = f"{progress['lines_acknowledged']}/{progress['lines_total']} lines"
    if progress.get("paused"):
        text += ", paused"
    eta = progress.get("eta_s")
    return text + (f", ETA {int(eta // 60)}m{int(eta % 60):02d}s" if eta is not None else "")


@app.command()
def rm(job_id: int, socket: Path = _socket_option()) -> None:
    """Remove a finished job and its files from the daemon."""
    from .daemon import client, paths

    client.call(socket or paths.socket_path(), "DELETE", f"/jobs/{job_id}")
    out.print(f"job {job_id} removed", highlight=False)


@app.command()
def start(job_id: int, socket: Path = _socket_option()) -> None:
    """Print a job that was submitted with --no-print or survived a restart."""
    from .daemon import client, paths

    job = client.call(socket or paths.socket_path(), "POST", f"/jobs/{job_id}/start", {})
    out.print(f"job {job['id']} {job['state']}: prints when the printer is free", highlight=False)


@app.command()
def cancel(job_id: int, socket: Path = _socket_option()) -> None:
    """Cancel a job: a running print stops and its heaters are turned off."""
    from .daemon import client, paths

    job = client.call(socket or paths.socket_path(), "POST", f"/jobs/{job_id}/cancel", {})
    out.print(f"job {job['id']} {job['state']}", highlight=False)


@profiles_app.command("list")
def profiles_list() -> None:
    """List the built-in printer profiles."""
    table = Table("name", "description")
    for name in builtin_names():
        table.add_row(name, load_profile(name).description)
    out.print(table)


@profiles_app.command("show")
def profiles_show(name: str) -> None:
    """Print a profile with every default filled in."""
    profile = load_profile(name, base_dir=Path.cwd(), key="NAME")
    out.print(yaml.safe_dump(profile.model_dump(), sort_keys=False), end="", highlight=False)


@profiles_app.command("validate")
def profiles_validate(path: Path) -> None:
    """Check a profile file; exits 2 with the key and the fix if it is wrong."""
    profile = load_profile(str(path), base_dir=Path.cwd(), key="PATH")
    out.print(f"{path}: ok ({profile.name})", highlight=False)


def main() -> None:
    try:
        app()
    except ArxelError as exc:
        for line in str(exc).splitlines():
            err.print(f"[red]error:[/] {line}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
