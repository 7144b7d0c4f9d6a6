"""``arxelctl``: the command-line client."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import typer
import yaml
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import gridjson
from .daemon.ctl import register as register_daemon_commands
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


# The daemon's client commands (submit, jobs, status, start, cancel, pause, resume, estop, rm,
# logs, artifacts) live beside the client.
register_daemon_commands(app, out, err)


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
