"""Plan the bundled metacarpal at about 10^4, 10^5 and 10^6 arxels: seconds and peak memory per
stage, and the fitted exponent of plan time against arxels.

Each size runs in a fresh process on one core (OPENBLAS/OMP threads 1). The mesh is scaled up
(R stays at the profile's 8 mm, above the smallest printable arxel) and printed on a profile
with a build volume large enough for it. With G-code (the default) the toolpath stage writes and
audits it; ``--ratio`` plans each size without G-code too and prints the time and peak-memory
ratios (issue 16's goals: at most 2 and 1.5). A stage's peak is the kernel's peak resident
memory (VmHWM) while it runs, started again from the resident memory as each step begins
(``/proc/self/clear_refs``, Linux), so that the stage holding the plan's peak is the one shown
highest; "load" is the interpreter, the imports and the job before the first stage.
With G-code, each size also prints its path: travel, printed length, slabs turned (``turns``)
and the estimated print time.
Usage: python benchmarks/plan_scale.py [--sizes 1e4 1e5 1e6] [--no-gcode | --ratio] [--cpu N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
MESH = ROOT / "examples" / "meshes" / "metacarpal3.stl"
# Arxels per unit of scale³ for this mesh at R = 8 mm, measured once at scale 10 (about 30 k).
CHILD = r"""
import json, sys, time
from pathlib import Path
from arxeld.job import load_job, PlanLimits
from arxeld.pluginmanager import make_plugin_manager
from arxeld import pipeline
job = load_job(sys.argv[1], limits=PlanLimits(max_cells=10**9, max_leaves=10**8))
out = Path(sys.argv[2])
def hwm_mb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmHWM:")) / 1024
def reset():  # the kernel's peak RSS (VmHWM) starts again from the current RSS
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
peak, step = {}, ["load"]
def progress(stage, done=0, steps=0):
    if stage != step[0]:
        peak[step[0]] = round(hwm_mb(), 1)
        reset()
        step[0] = stage
def marked(name, write):  # grid.json reports progress only after its first 100,000 arxels
    def call(*args, **kwargs):
        progress(name)
        return write(*args, **kwargs)
    return call
pipeline.build_report = marked("report", pipeline.build_report)
pipeline.write_grid_json = marked("grid.json", pipeline.write_grid_json)
t0 = time.perf_counter()
report = pipeline.run(job, make_plugin_manager(entry_points=False), out, progress=progress)
total = time.perf_counter() - t0
peak[step[0]] = round(hwm_mb(), 1)
print(json.dumps({"leaves": report["arxels"]["leaves"], "total_s": total,
                  "seconds": {k: v["seconds"] for k, v in report["stages"].items() if "seconds" in v},
                  "peak_rss_mb_by_stage": peak, "peak_rss_mb": max(peak.values()),
                  "fidelity": report["solve"]["fidelity"], "audit": report.get("audit"),
                  "path": report.get("path"), "estimate": report.get("estimate")}))
"""


def run(scale: float, work: Path, gcode: bool = True, cpu: int = 0) -> dict:
    profile = yaml.safe_load((ROOT / "profiles" / "generic-marlin-delta.yaml").read_text())
    profile["machine"] = {"kind": "delta", "build_radius_mm": 100000.0, "build_height_mm": 100000.0}
    (work / "big.yaml").write_text(yaml.safe_dump(profile))
    job = work / f"job-{scale:g}.yaml"
    job.write_text(yaml.safe_dump({"mesh": str(MESH), "units": "m", "scale": scale, "resolution": 8,
                                   "profile": "big.yaml", "output": {"grid_json": True, "obj": False, "gcode": gcode}}))
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = ["taskset", "-c", str(cpu)] if subprocess.run(["which", "taskset"], capture_output=True).returncode == 0 else []
    res = subprocess.run(cmd + [sys.executable, "-c", CHILD, str(job), str(work / f"out-{scale:g}")],
                         capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise SystemExit(res.stderr)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5, 1e6])
    ap.add_argument("--no-gcode", action="store_true", help="stop before writing and auditing G-code")
    ap.add_argument("--ratio", action="store_true", help="plan each size without G-code too, and print the ratios")
    ap.add_argument("--cpu", type=int, default=0, help="the core each plan is pinned to")
    args = ap.parse_args()
    per_scale3 = 30.0  # calibrated below
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        probe = run(10.0, work, gcode=False, cpu=args.cpu)  # only counts arxels
        per_scale3 = probe["leaves"] / 1000.0
        rows = []
        for target in args.sizes:
            scale = (target / per_scale3) ** (1 / 3)
            r = run(scale, work, gcode=not args.no_gcode, cpu=args.cpu)
            rows.append(r)
            print(f"{r['leaves']:>9,} arxels  {r['total_s']:7.1f} s  peak {r['peak_rss_mb']:7.0f} MB  "
                  f"fidelity {r['fidelity']:.3f}" + (f"  audit {r['audit']['collisions']}/{r['audit']['floating']}/"
                                                     f"{r['audit']['outside']}" if r["audit"] else ""), flush=True)
            print("    seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in r["seconds"].items()))
            print("    peak MB during: " + ", ".join(f"{k} {v:.0f}" for k, v in r["peak_rss_mb_by_stage"].items()))
            if path := r["path"]:
                print(f"    path: {path['travel_mm'] / 1000:,.0f} m of travel for {path['printed_mm'] / 1000:,.0f} m "
                      f"printed, {path.get('turned_slabs', 0)} slabs turned; estimate {r['estimate']['print_s']:,.0f} s")
            if args.ratio:
                bare = run(scale, work, gcode=False, cpu=args.cpu)
                print("    without G-code, peak MB during: " + ", ".join(
                    f"{k} {v:.0f}" for k, v in bare["peak_rss_mb_by_stage"].items()))
                print(f"    without G-code {bare['total_s']:.1f} s, peak {bare['peak_rss_mb']:.0f} MB: with it "
                      f"{r['total_s'] / bare['total_s']:.2f}x the time, {r['peak_rss_mb'] / bare['peak_rss_mb']:.2f}x "
                      "the peak", flush=True)
        n = np.array([r["leaves"] for r in rows], float)
        t = np.array([r["total_s"] for r in rows], float)
        if len(rows) >= 2:
            slope = np.polyfit(np.log(n), np.log(t), 1)[0]
            print(f"fitted exponent of plan time against arxels: {slope:.2f}")


if __name__ == "__main__":
    main()
