"""``arxelctl``: the command-line client."""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import typer
import yaml
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import gridjson, memory
from .daemon.ctl import register as register_daemon_commands
from .errors import ArxelError, CancelToken, RunFailed
from .job import load_job
from .design.fidelity import final_design
from .pluginmanager import describe, make_plugin_manager
from .profile import builtin_names, load_profile

app = typer.Typer(no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False,
                  help="arxeld client: plan arxel grids, inspect plugins and profiles, stream G-code.")
profiles_app = typer.Typer(no_args_is_help=True, help="List, show and validate printer profiles.")
app.add_typer(profiles_app, name="profiles")
grammar_app = typer.Typer(no_args_is_help=True, help="Inspect the registered shape grammars.")
app.add_typer(grammar_app, name="grammar")
out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)
JSON = typer.Option(False, "--json", help="print JSON for scripts")


@contextmanager
def _on_ctrl_c(handler) -> Iterator[None]:
    """Run the block with ``handler`` on SIGINT (a clean stop instead of KeyboardInterrupt)."""
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@app.command()
def plan(job_file: Path = typer.Argument(..., help="the job.yaml to plan"),
         out_dir: Path = typer.Option(None, "--out", "-o", help="output folder (default: out/ beside the job)"),
         no_entry_points: bool = typer.Option(False, "--no-entry-points", help="load only built-in plugins"),
         as_json: bool = typer.Option(False, "--json", help="print report.json instead of the summary"),
         max_memory: int = typer.Option(None, "--max-memory", min=1,
                                        help="MB the plan may use; past it the plan stops with one line "
                                             f"(default: {memory.DEFAULT_SHARE:.0%} of this machine's memory)")) -> None:
    """Run the pipeline offline (no daemon, no printer): grid.json, report.json, print.gcode."""
    from .pipeline import run

    job = load_job(job_file)
    out_dir = out_dir or job.dir / "out"
    pm = make_plugin_manager(entry_points=not no_entry_points)
    cancel = CancelToken()

    def interrupted(*_) -> None:  # the first Ctrl-C stops at the next check; a second one at once
        if cancel:
            raise KeyboardInterrupt
        cancel.set("interrupted (Ctrl-C)")

    with _on_ctrl_c(interrupted), Progress(TextColumn("{task.description:<12}"), BarColumn(), TaskProgressColumn(),
                                           TimeElapsedColumn(), console=err, transient=True,
                                           disable=not err.is_terminal) as bar:
        task = bar.add_task("plan", total=None)
        with memory.capped(max_memory or memory.default_mb(), None, "--max-memory"):
            report = run(job, pm, out_dir, cancel=cancel, progress=lambda step, done, steps: bar.update(
                task, completed=done, total=steps, description=step))
    for w in report.get("warnings", []):
        err.print(f"[yellow]warning:[/] {w}", highlight=False)
    if as_json:
        return out.print_json(data=report)
    a = report.get("arxels", {})
    skipped = [s for s, v in report["stages"].items() if "skipped" in v]
    out.print(f"planned {a.get('base_inside', 0)} of {a.get('base_cells', 0)} base cells into "
              f"{a.get('leaves', 0)} arxels {a.get('by_level', {})} -> {out_dir}", highlight=False)
    for line in _summary(report):
        out.print(line, highlight=False)
    if skipped:
        out.print(f"skipped (no plugin yet): {', '.join(skipped)}", highlight=False)


def _summary(report: dict) -> list[str]:
    """The plan's figures, one line each: solve, material and budget, estimate and audit."""
    lines = []
    final = final_design(report)
    if final is not None:
        lines.append(f"design: fidelity {final['fidelity']:.1%} ({final['kept_best_fit']} of {final['designed_leaves']} "
                     f"designed arxels print their best fit), density error {final['density_error']:.3f}, opacity "
                     f"error {final['opacity_error']:.3f}")
    if "solve" in report:
        s = report["solve"]
        lines.append(f"solve: {s['backtracks']} backtracks, depth {s['max_depth']}, {s.get('polished', 0)} arxels "
                     f"raised to a better fit after the search")
    if "material" in report:
        m, b = report["material"], report.get("budget", {})
        limit = (f", limit {b['limit_filament_mm'] / 1000:.3f} m" if "limit_filament_mm" in b else "") + \
                (f", limit {b['limit_mass_g']:g} g" if "limit_mass_g" in b else "")
        lines.append(f"material: {m['path_mm'] / 1000:.3f} m of path, {m['filament_mm'] / 1000:.3f} m of filament, "
                     f"{m['mass_g']:.2f} g{limit}, {b.get('swaps', 0)} budget swaps")
    if "estimate" in report:
        e, a = report["estimate"], report["audit"]
        minutes = e["print_s"] / 60
        audit = "audit clean" if not (a["collisions"] or a["floating"] or a["outside"] or a.get("below_floor")) \
            else "AUDIT FAILED"
        lines.append(f"estimate: {int(minutes // 60)} h {minutes % 60:.0f} min, {e['filament_mm'] / 1000:.3f} m of "
                     f"filament, {e['mass_g']:.2f} g; {audit}")
    return lines


@app.command()
def audit(gcode: Path = typer.Argument(..., help="the G-code file to check"),
          profile: str = typer.Option("generic-marlin-delta", "--profile", help="printer profile: nozzle, build volume"),
          as_json: bool = typer.Option(False, "--json", help="print the findings as JSON")) -> None:
    """Replay G-code against the nozzle model: collisions, floating strokes, positions outside
    the build volume or below a floor the file announced, each with its line number. Exit 0
    only when clean. The file is read in blocks: memory stays flat in its length. A bar on a
    terminal shows the bytes done (a file without floors is replayed once first: "floors")."""
    from .gcode.audit import audit_file

    if not gcode.is_file():
        raise ArxelError(gcode, None, "file not found", "check the path of the G-code file")
    prof = load_profile(profile, base_dir=Path.cwd(), key="--profile")
    try:
        with Progress(TextColumn("{task.description:<8}"), BarColumn(), TaskProgressColumn(), TimeElapsedColumn(),
                      console=err, transient=True, disable=not err.is_terminal) as bar:
            task = bar.add_task("audit", total=None)
            replayed, findings = audit_file(gcode, prof, progress=lambda step, done, size: bar.update(
                task, completed=done, total=size, description=step))
    except UnicodeDecodeError as exc:
        raise ArxelError(gcode, f"byte {exc.start}", "not ASCII G-code", "export the G-code as plain ASCII") from None
    if as_json:
        out.print_json(data={"file": str(gcode), "profile": prof.name, "clean": not findings,
                             "findings": [{"kind": f.kind, "line": f.line, "detail": f.detail} for f in findings],
                             "printed_mm": round(replayed.printed_mm, 3), "travel_mm": round(replayed.travel_mm, 3)})
    else:
        for f in findings:
            out.print(f"{gcode}:{f.line}: {f.kind}: {f.detail}", highlight=False)
        count = {k: sum(f.kind == k for f in findings) for k in ("collision", "floating", "outside", "floor")}
        out.print(f"{gcode}: {len(findings)} problem(s) ({count['collision']} collisions, {count['floating']} floating, "
                  f"{count['outside']} outside, {count['floor']} below a floor); {replayed.lines} lines, "
                  f"{replayed.printed_mm:.0f} mm printed, {replayed.travel_mm:.0f} mm travel", highlight=False)
    if findings:
        raise typer.Exit(1)


@grammar_app.command("list")
def grammar_list(as_json: bool = JSON,
                 cone: float = typer.Option(45.0, "--cone", help="cone half-angle the grammars are checked against"),
                 no_entry_points: bool = typer.Option(False, "--no-entry-points", help="load only built-in plugins")) -> None:
    """List registered grammars and, per configuration, its length, density, opacity, entry,
    exit and distinct rotations; then the refused grammars, each with its plugin and reason.

    Exit 0 even when some are refused: the listing worked, and the other grammars plan."""
    from .pipeline import collect_grammars

    grammars = collect_grammars(make_plugin_manager(entry_points=not no_entry_points), cone)
    rows = {name: g.describe() for name, g in sorted(grammars.items())}
    refused = [{"name": r.name, "plugin": r.plugin, "reason": r.reason, "fix": r.fix} for r in grammars.refused]
    if as_json:
        out.print_json(data={"grammars": rows, "refused": refused})
        return
    for name, configs in rows.items():
        table = Table("config", "length/edge", "density", "opacity", "entry", "exit", "rotations", "strokes",
                      title=f"grammar {name} ({grammars[name].plugin})")
        for c in configs:
            table.add_row(str(c["configuration"]), f"{c['length_per_edge']:.3f}", f"{c['density']:.3f}",
                          f"{c['opacity']:.3f}", str(c["entry"]), str(c["exit"]),
                          " ".join(map(str, c["rotations"])), " ".join(c["strokes"]))
        out.print(table)
    for r in refused:
        out.print(f"refused: grammar {r['name'] or '(none)'} of plugin {r['plugin']}: {r['reason']} "
                  f"(fix: {r['fix']})", highlight=False)


@app.command()
def plugins(no_entry_points: bool = typer.Option(False, "--no-entry-points", help="load only built-in plugins"),
            cone: float = typer.Option(45.0, "--cone", help="cone half-angle the grammars are checked against"),
            as_json: bool = JSON) -> None:
    """List loaded plugins, the hooks each implements and the grammars each registers
    (refused ones with the reason)."""
    from .pipeline import collect_grammars

    pm = make_plugin_manager(entry_points=not no_entry_points)
    rows = describe(pm, collect_grammars(pm, cone))
    if as_json:
        return out.print_json(data=rows)
    table = Table("plugin", "source", "hooks", "grammars")
    for row in rows:
        names = [g["name"] for g in row["grammars"]] + [f"{g['name'] or '(none)'} REFUSED: {g['reason']}"
                                                       for g in row["refused_grammars"]]
        table.add_row(row["name"], row["source"], ", ".join(row["hooks"]), "; ".join(names))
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
         baud: int = typer.Option(None, "--baud", "-b", help="baud rate (default: the profile's)"),
         profile: str = typer.Option("generic-marlin-delta", "--profile", help="printer profile: RX buffer, baud"),
         flow: str = typer.Option("auto", "--flow", help="auto | rx_bytes | stop_and_wait"),
         ok_timeout: float = typer.Option(4.0, "--ok-timeout", help="seconds without a reply before poking with M105"),
         as_json: bool = typer.Option(False, "--json", help="print the result as JSON")) -> None:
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
        with _on_ctrl_c(lambda *_: link.cancel("interrupted (Ctrl-C)")):
            result = link.run_job(commands, on_progress=lambda s: bar.update(task, completed=s.job_lines_sent))
    link.port.close()
    s = result.stats
    if as_json:
        out.print_json(data={"lines": result.lines, "seconds": round(result.seconds, 3), "finished": result.finished,
                             "cancelled": link.cancelled, "reason": result.reason, "resent": s.resent,
                             "resend_requests": s.resend_requests, "timeouts": s.timeouts})
    else:
        out.print(f"{result.lines} lines in {result.seconds:.2f} s ({result.lines / max(result.seconds, 1e-9):.0f} lines/s), "
                  f"{s.resent} resent, {s.resend_requests} resend requests, {s.timeouts} timeouts", highlight=False)
    if link.cancelled:
        err.print("cancelled: no further lines were sent and the heaters were commanded off", highlight=False)
        raise typer.Exit(130)
    if not result.finished:
        raise RunFailed(port, None, f"job aborted: {result.reason}", "see the messages above; the heaters were "
                        "commanded off where the port still worked")


# The daemon's client commands (submit, jobs, status, start, cancel, pause, resume, estop, gcode,
# home, jog, preheat, cooldown, bed-clear, history, rm, logs, artifacts) live beside the client.
register_daemon_commands(app, out, err)


@profiles_app.command("list")
def profiles_list(as_json: bool = JSON) -> None:
    """List the built-in printer profiles."""
    rows = [{"name": name, "description": load_profile(name).description} for name in builtin_names()]
    if as_json:
        return out.print_json(data=rows)
    table = Table("name", "description")
    for row in rows:
        table.add_row(row["name"], row["description"])
    out.print(table)


@profiles_app.command("show")
def profiles_show(name: str, as_json: bool = JSON) -> None:
    """Print a profile with every default filled in (YAML, or JSON with --json), and what its
    hot end implies: the tallest material beside the tip, the smallest arxel, and the slab
    pitch and printable configurations of the basic grammar per arxel edge."""
    from .design.grammar import BASIC, validate
    from .design.slabs import implications

    loaded = load_profile(name, base_dir=Path.cwd(), key="NAME")
    profile = loaded.model_dump(mode="json")
    implies = implications(loaded, validate("basic", BASIC, loaded.nozzle.cone_half_angle_deg))
    if as_json:
        return out.print_json(data=profile | {"implies": implies})
    out.print(yaml.safe_dump(profile, sort_keys=False), end="", highlight=False)
    # Comments, so that the output stays a profile that validates.
    lines = yaml.safe_dump({"implies": implies}, sort_keys=False, width=1000, allow_unicode=True).splitlines()
    out.print("\n".join("# " + line for line in lines), highlight=False)


@profiles_app.command("validate")
def profiles_validate(path: Path, as_json: bool = JSON) -> None:
    """Check a profile file; exits 2 with the key and the fix if it is wrong."""
    profile = load_profile(str(path), base_dir=Path.cwd(), key="PATH")
    if as_json:
        return out.print_json(data={"path": str(path), "ok": True, "name": profile.name})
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
