"""G-code throughput of the toolpath stage, and the whole plan time of the ulna example.

Throughput: the metacarpal scaled to about 80,000 arxels is planned up to solve once, then
``Pieces.of`` + ``gcode`` (the path and its vectorised text) are timed alone, median of 3, and
reported as MB/s and lines/s; the audit of that G-code is timed apart. Plan time: the
bundled ``examples/ulna/job.yaml``, end to end, median of 3.
Usage: python benchmarks/toolpath.py
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import yaml

from arxeld import pipeline
from arxeld.design.toolpath import Pieces, gcode
from arxeld.errors import CancelToken
from arxeld.gcode.audit import audit
from arxeld.job import load_job
from arxeld.pluginmanager import make_plugin_manager

ROOT = Path(__file__).resolve().parents[1]


def solved_grid(job):
    pm = make_plugin_manager(entry_points=False)
    chosen = pipeline.resolve_stages(pm, {}, job.path)
    grammars = pipeline.collect_grammars(pm, job.profile.nozzle.cone_half_angle_deg)
    grid = chosen["discretise"][1](job=job, progress=None, cancel=CancelToken())
    for stage in ("subdivide", "grammar", "solve", "budget"):
        extra = {"grammars": grammars} if stage == "grammar" else {}
        grid = chosen[stage][1](job=job, grid=grid, progress=None, cancel=CancelToken(), **extra)
    return grid


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        profile = yaml.safe_load((ROOT / "profiles" / "generic-marlin-delta.yaml").read_text())
        profile["machine"] = {"kind": "delta", "build_radius_mm": 100000.0, "build_height_mm": 100000.0}
        (work / "big.yaml").write_text(yaml.safe_dump(profile))
        (work / "job.yaml").write_text(yaml.safe_dump({"mesh": str(ROOT / "examples/meshes/metacarpal3.stl"),
                                                       "units": "m", "scale": 28.0, "resolution": 8,
                                                       "profile": "big.yaml"}))
        job = load_job(work / "job.yaml")
        grid = solved_grid(job)
        times, text = [], ""
        for _ in range(3):
            t0 = time.perf_counter()
            text = gcode(Pieces.of(grid, job.profile), grid, job.profile)
            times.append(time.perf_counter() - t0)
        t = statistics.median(times)
        lines = text.count("\n")
        mb = len(text.encode()) / 1e6
        t0 = time.perf_counter()
        _, findings = audit(text, job.profile)
        t_audit = time.perf_counter() - t0
        print(f"toolpath: {len(grid.leaves):,} arxels -> {lines:,} lines, {mb:.1f} MB in {t:.2f} s (median of 3): "
              f"{mb / t:.1f} MB/s, {lines / t:,.0f} lines/s; audit {t_audit:.1f} s "
              f"({lines / t_audit:,.0f} lines/s), {len(findings)} findings")
        plans = []
        for i in range(3):
            t0 = time.perf_counter()
            pipeline.run(load_job(ROOT / "examples/ulna/job.yaml"), make_plugin_manager(entry_points=False),
                         work / f"ulna-{i}")
            plans.append(time.perf_counter() - t0)
        print(f"ulna example plan, end to end: {statistics.median(plans):.2f} s (median of 3; "
              f"{', '.join(f'{p:.2f}' for p in plans)})")


if __name__ == "__main__":
    main()
