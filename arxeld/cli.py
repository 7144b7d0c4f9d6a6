"""``arxelctl``: the command-line client."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer
import yaml
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import gridjson
from .errors import ArxelError
from .job import load_job
from .pluginmanager import describe, make_plugin_manager
from .profile import builtin_names, builtin_path, load_profile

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
    with Progress(TextColumn("{task.description:<12}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=err, transient=True, disable=not err.is_terminal) as bar:
        task = bar.add_task("plan", total=6)
        report = run(job, pm, out_dir, progress=lambda stage, i, n: bar.update(task, completed=i, description=stage))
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
