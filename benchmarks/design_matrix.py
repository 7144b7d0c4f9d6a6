"""The design matrix: which designs plan, how well, and how they print.

The bundled meshes (the ulna at about 130 mm, the metacarpal at about 50 mm) and shapes made
here that stress the pipeline (a 3 mm rod, a ring of 5 mm section, a sphere shell with 2 mm
walls), at R = 8, 6 and 4 mm, with no region, a level-1 and a level-2 sphere at the mesh's
centre (density 0.8; see ``_sphere`` for its size), on the stock profile (anycubic-kossel, the examples') and the ``needle`` profile
when one is installed (rows skipped with a note otherwise). One case per row: planned or
refused (at which stage, and the first line of why), fidelity, density and opacity error,
configurations used, the design's pieces against the mesh's, audit findings, estimated
print time, travel per printed mm and plan seconds.

Travel per printed mm is read off each case's G-code (``travel_per_printed_mm``): over the
whole file (homing and the start and end blocks included, as the report's
``path.travel_mm``), and over the print itself, from the first printed move to the last,
which is what the print order decides (the homing travels are the same for every order,
and dominate a small part's).

Each case runs the pipeline in this process (as ``arxelctl plan`` does) with a timeout:
a timer sets the run's cancel token, which the stages check between chunks. Fields that
another stage may or may not report (``solve.density_error``, ``solve.opacity_error``) are
read with ``.get`` and shown as ``-`` when absent.

Usage: python benchmarks/design_matrix.py [--quick] [--timeout 120] [--json out.json]
       [--markdown out.md] [--keep centre|surface|share|whole]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
import yaml
from scipy.spatial import cKDTree

from arxeld import facts
from arxeld.errors import ArxelError, CancelToken
from arxeld.gcode.replay import Parser
from arxeld.job import PlanLimits, load_job
from arxeld.pipeline import run
from arxeld.pluginmanager import make_plugin_manager
from arxeld.profile import builtin_names

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT / "examples" / "meshes"
STOCK, NEEDLE = "anycubic-kossel", "needle"
BEFORE_SOLVE = ("load", "discretise", "subdivide", "grammar")


@dataclass
class Mesh:
    """A mesh file with the units and scale that give it its intended size."""

    name: str
    path: Path
    units: str
    scale: float
    centre: list[float]  # in the file's frame and units: where the region spheres go
    radius: float  # of the region spheres, in the file's units


def _sphere(mesh: trimesh.Trimesh) -> tuple[list[float], float]:
    """The region sphere: at the bounding-box centre, a quarter of the largest extent across,
    or a quarter further than the nearest vertex where the centre is empty (the ring), so
    that it always holds some of the part."""
    centre = mesh.bounds.mean(axis=0)
    nearest = float(np.linalg.norm(mesh.vertices - centre, axis=1).min())
    return [float(v) for v in centre], max(float(np.max(mesh.extents)) / 4, 1.25 * nearest)


def _bundled(name: str, file: str, size_mm: float) -> Mesh:
    mesh = trimesh.load(MESHES / file, force="mesh")
    scale = size_mm / 1000.0 / float(np.max(mesh.extents))
    return Mesh(name, MESHES / file, "m", round(scale, 4), *_sphere(mesh))


def _made(name: str, mesh: trimesh.Trimesh, folder: Path) -> Mesh:
    path = folder / f"{name}.stl"
    mesh.export(path)
    return Mesh(name, path, "mm", 1.0, *_sphere(mesh))


def meshes(folder: Path) -> list[Mesh]:
    """The bundled meshes, and the stress shapes written into ``folder``."""
    rod = trimesh.creation.cylinder(radius=1.5, height=60.0, sections=24)
    ring = trimesh.creation.torus(major_radius=30.0, minor_radius=2.5)
    outer = trimesh.creation.icosphere(subdivisions=4, radius=25.0)
    inner = trimesh.creation.icosphere(subdivisions=4, radius=23.0)
    inner.invert()  # the cavity: a closed inner surface facing inwards
    shell = trimesh.util.concatenate([outer, inner])
    return [_bundled("ulna", "ulna.stl", 130.0), _bundled("metacarpal", "metacarpal3.stl", 50.0),
            _made("rod-3mm", rod, folder), _made("ring", ring, folder), _made("shell-2mm", shell, folder)]


def job_text(mesh: Mesh, resolution: float, level: int, profile: str, keep: str | None) -> dict:
    job = {"mesh": str(mesh.path), "units": mesh.units, "scale": mesh.scale, "resolution": resolution,
           "profile": profile, "output": {"grid_json": False, "obj": False, "preview": False}}
    if keep:
        job["keep"] = keep
    if level:
        job["regions"] = [{"name": f"level-{level}", "sphere": {"center": mesh.centre, "radius": mesh.radius},
                           "level": level, "density": 0.8}]
    return job


def plan(job_file: Path, out: Path, timeout: float) -> dict:
    """One case: the report and wall time, or where and why it stopped."""
    stages: list[str] = []
    cancel = CancelToken()
    timer = threading.Timer(timeout, cancel.set, args=(f"timed out after {timeout:g} s",))
    t0 = time.perf_counter()
    try:
        job = load_job(job_file, limits=PlanLimits())
    except ArxelError as exc:
        return {"status": "refused", "stage": "load", "why": f"{exc.key}: {exc.problem}",
                "seconds": time.perf_counter() - t0}
    timer.start()
    try:
        report = run(job, make_plugin_manager(entry_points=False), out, cancel=cancel,
                     progress=lambda stage, done, total: stages.append(stage))
    except ArxelError as exc:
        stage = stages[-1] if stages else "discretise"
        timed_out = bool(cancel)
        return {"status": "timeout" if timed_out else ("refused" if stage in BEFORE_SOLVE else "failed"),
                "stage": stage, "why": f"{exc.key}: {exc.problem}" if not timed_out else cancel.reason,
                "seconds": time.perf_counter() - t0}
    finally:
        timer.cancel()
    gcode = out / facts.PRINT_GCODE
    pitch = min((report.get("slabs") or {}).get("pitch_mm", {}).values(), default=None)
    slab_by_slab = not (report.get("path") or {}).get("columns")
    figures = travel_per_printed_mm(gcode, job.profile, pitch if slab_by_slab else None) if gcode.exists() else {}
    return {"status": "planned", "report": report, "seconds": time.perf_counter() - t0, "travel": figures}


def travel_per_printed_mm(gcode: Path, profile, pitch_mm: float | None = None) -> dict:
    """Travel per printed mm over the whole file and over the print (first to last printed
    move), and, given the slab pitch, ``bound``: the least travel per printed mm over the
    print of any order that prints the same pieces slab by slab (see ``slab_bound``)."""
    data = gcode.read_bytes()
    rp = Parser.for_profile(profile).parse(data)
    length = np.linalg.norm(np.diff(rp.points, axis=0), axis=1)
    ext = rp.extruding
    printed = float(length[ext].sum())
    if printed == 0:
        return {}
    on = np.flatnonzero(ext)
    span = slice(on[0], on[-1] + 1)
    figures = {"whole": round(float(length[~ext].sum()) / printed, 3),
               "print": round(float(length[span][~ext[span]].sum()) / printed, 3)}
    if pitch_mm:
        piece_lines = np.array([i + 1 for i, line in enumerate(data.split(b"\n")) if line.startswith(b"; arxel ")],
                               np.int64)
        figures["bound"] = round(slab_bound(rp, pitch_mm, profile.nozzle.clearance_mm, piece_lines) / printed, 3)
    return figures


def slab_bound(rp, pitch_mm: float, clearance_mm: float, piece_lines: np.ndarray) -> float:
    """The least travel (mm) between the pieces of a replayed print that any order printing
    them slab by slab needs, each travel lifting ``clearance_mm`` off its exit and coming down
    that much onto its entry, but for none where a piece starts at the exit before it and
    the strand goes on (``arxeld.design.joins``).

    A piece is a run of printing moves, cut where a ``; arxel`` comment opens another
    (``piece_lines``: the lines of every such comment; a run holds several pieces where
    they go on from each other); its slab is the one that holds its top (pieces never
    cross a slab boundary). Slab by slab, every piece of a slab but one is entered from the
    exit of another piece of the same slab, at a cost at least the distance from the
    nearest such exit and the two lifts, unless that distance is nil; the one left out is
    the slab's dearest. A lower bound for
    every such order (the order the solver's relation tables take, and the turned slabs of
    ``arxeld.design.turns``), not for one that prints a leaf's pieces as one strand: the
    needle profile's columns are not slab by slab, so the bound is given only where no leaf
    printed as a column."""
    ext = rp.extruding.astype(np.int8)
    opens = np.isin(rp.line, piece_lines + 1) & rp.extruding  # the first stroke of a piece, after its comment
    starts = np.flatnonzero((np.diff(np.concatenate([[0], ext])) == 1) | opens)
    run_ends = np.flatnonzero(np.diff(np.concatenate([ext, [0]])) == -1)  # each run's last printed move
    ends = np.minimum(run_ends[np.searchsorted(run_ends, starts)], np.append(starts[1:], len(ext)) - 1)
    if len(starts) < 2:
        return 0.0
    entry, exit_ = rp.points[starts], rp.points[ends + 1]
    top = np.maximum.reduceat(np.where(rp.extruding, rp.points[1:, 2], -np.inf), starts)  # each piece's highest
    slab = np.ceil(top / pitch_mm - 1e-3).astype(np.int64) - 1
    total = 0.0
    for s in np.unique(slab):
        mine = np.flatnonzero(slab == s)
        if len(mine) < 2:
            continue
        d, j = cKDTree(exit_[mine]).query(entry[mine], k=2)
        nearest = np.where(j[:, 0] == np.arange(len(mine)), d[:, 1], d[:, 0])  # another piece's exit
        cost = np.where(nearest < 1e-3, 0.0, nearest + 2 * clearance_mm)  # 1e-3: the text's decimals
        total += float(cost.sum() - cost.max())
    return total


def row(mesh: Mesh, resolution: float, level: int, profile: str, result: dict) -> dict:
    """The table's fields of one case, read defensively from its report."""
    r = result.get("report") or {}
    solve, audit, est, path = r.get("solve") or {}, r.get("audit") or {}, r.get("estimate") or {}, r.get("path") or {}
    parts = r.get("parts") or {}
    hist = (r.get("shapes") or {}).get("histogram") or {}
    printed, travel = path.get("printed_mm"), path.get("travel_mm")
    return {
        "mesh": mesh.name, "R_mm": resolution, "level": level, "profile": profile,
        "status": result["status"], "stage": result.get("stage"), "why": result.get("why"),
        "leaves": (r.get("arxels") or {}).get("leaves"),
        "by_level": (r.get("arxels") or {}).get("by_level"),
        "fidelity": solve.get("fidelity"), "density_error": solve.get("density_error"),
        "opacity_error": solve.get("opacity_error"),
        "configurations_used": sorted(int(k) for k, v in hist.items() if v) if hist else None,
        "parts": parts.get("design"), "mesh_parts": parts.get("mesh"),
        "audit_findings": sum(int(audit.get(k, 0)) for k in ("collisions", "floating", "outside")) if audit else None,
        "print_s": est.get("print_s"),
        "travel_per_printed_mm": round(travel / printed, 3) if printed else None,
        "print_travel_per_printed_mm": (result.get("travel") or {}).get("print"),
        "print_travel_bound": (result.get("travel") or {}).get("bound"),
        "plan_s": round(result["seconds"], 2),
        "warnings": len(r.get("warnings") or []),
    }


def _cell(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    if isinstance(v, list):
        return ",".join(map(str, v)) or "none"
    return str(v)


def markdown(rows: list[dict], notes: list[str]) -> str:
    head = ["mesh", "R", "lvl", "profile", "result", "fidelity", "dens. err", "opac. err", "configs", "parts/mesh",
            "audit", "print min", "travel/mm", "in print", "bound", "plan s"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for x in rows:
        if x["status"] == "planned":
            levels = " ".join(f"L{k}:{v}" for k, v in sorted((x["by_level"] or {}).items()))
            result = f"planned, {x['leaves']} arxels ({levels})"
        else:
            why = (x["why"] or "").replace("|", "/")
            result = f"{x['status']} at {x['stage']}: {why[:90]}"
        parts = f"{_cell(x['parts'])}/{_cell(x['mesh_parts'])}"
        minutes = x["print_s"] / 60 if x["print_s"] is not None else None
        out.append("| " + " | ".join([x["mesh"], f"{x['R_mm']:g}", str(x["level"]), x["profile"], result,
                                      _cell(x["fidelity"]), _cell(x["density_error"]), _cell(x["opacity_error"]),
                                      _cell(x["configurations_used"]), parts, _cell(x["audit_findings"]),
                                      _cell(minutes), _cell(x["travel_per_printed_mm"]),
                                      _cell(x["print_travel_per_printed_mm"]), _cell(x["print_travel_bound"]),
                                      _cell(x["plan_s"])]) + " |")
    return "\n".join(out + [""] + [f"- {n}" for n in notes]) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a subset: R = 8, levels 0 and 1, three meshes, stock")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per case")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    ap.add_argument("--markdown", type=Path, help="write the table here too")
    ap.add_argument("--keep", choices=["whole", "centre", "surface", "share"], help="override the job default")
    args = ap.parse_args(argv)
    notes = []
    profiles = [STOCK]
    if NEEDLE in builtin_names():
        profiles.append(NEEDLE)
    else:
        notes.append(f"no '{NEEDLE}' profile is installed: its rows are skipped")
    if args.keep:
        notes.append(f"every job has keep: {args.keep}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cases = meshes(work)
        if args.quick:
            cases = [m for m in cases if m.name in ("metacarpal", "rod-3mm", "ring")]
        for mesh in cases:
            for resolution in ([8.0] if args.quick else [8.0, 6.0, 4.0]):
                for level in ([0, 1] if args.quick else [0, 1, 2]):
                    for profile in (profiles[:1] if args.quick else profiles):
                        name = f"{mesh.name}-R{resolution:g}-L{level}-{profile}"
                        job_file = work / f"{name}.yaml"
                        job_file.write_text(yaml.safe_dump(job_text(mesh, resolution, level, profile, args.keep)))
                        result = plan(job_file, work / name, args.timeout)
                        rows.append(row(mesh, resolution, level, profile, result))
                        print(f"{name}: {rows[-1]['status']} in {rows[-1]['plan_s']} s", file=sys.stderr, flush=True)
    table = markdown(rows, notes)
    print(table, end="")
    if args.markdown:
        args.markdown.write_text(table)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "notes": notes}, indent=2) + "\n")


if __name__ == "__main__":
    main()
