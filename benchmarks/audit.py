"""`arxelctl audit` of a large planned G-code: seconds, lines/s and peak memory, for the file
as planned, for the same file with its `; floor` lines turned into other comments (as
G-code from another program, which audit_file replays once first for its floors), and,
with `--numpy`, as planned with the compiled helpers off (`ARXELD_KERNEL=0`).

The G-code is `plan_scale.py`'s plan of the metacarpal at about `--arxels` arxels (10^5 by
default), or a file given with `--gcode` (and its `--profile`). Each audit runs in a fresh
process on one core, timed by /usr/bin/time (wall clock and maximum resident set size).
Usage: python benchmarks/audit.py [--arxels 1e5 | --gcode FILE --profile P] [--cpu 1] [--numpy]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import plan_scale  # noqa: E402  (the plan and its profile)

ARXELCTL = Path(sys.executable).with_name("arxelctl")


def timed_audit(gcode: Path, profile: str, cpu: int, env: dict) -> tuple[float, float, str]:
    """(seconds, peak MB, the audit's summary line) of one `arxelctl audit`."""
    cmd = ["/usr/bin/time", "-f", "%e %M", str(ARXELCTL), "audit", str(gcode), "--profile", profile]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", str(cpu)] + cmd
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds, kb = res.stderr.strip().splitlines()[-1].split()
    return float(seconds), int(kb) / 1024, res.stdout.strip().splitlines()[-1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--arxels", type=float, default=1e5)
    ap.add_argument("--gcode", type=Path, help="a G-code file to audit instead of planning one")
    ap.add_argument("--profile", default=None, help="its profile (with --gcode)")
    ap.add_argument("--cpu", type=int, default=1, help="the core each run is pinned to")
    ap.add_argument("--numpy", action="store_true", help="also audit with the compiled helpers off")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if args.gcode:
            gcode, profile = args.gcode, args.profile or "generic-marlin-delta"
        else:
            probe = plan_scale.run(10.0, work, gcode=False, cpu=args.cpu)  # arxels per unit of scale³
            scale = (args.arxels / (probe["leaves"] / 1000.0)) ** (1 / 3)
            plan = plan_scale.run(scale, work, gcode=True, cpu=args.cpu)
            gcode, profile = work / f"out-{scale:g}" / "print.gcode", str(work / "big.yaml")
            print(f"planned {plan['leaves']:,} arxels at scale {scale:.2f}")
        floorless = work / "nofloor.gcode"
        floorless.write_bytes(re.sub(rb"(?m)^; floor ", b"; fl ", gcode.read_bytes()))
        lines = gcode.read_bytes().count(b"\n")
        env = dict(os.environ)
        runs = [("as planned", gcode, env), ("without its floor lines", floorless, env)]
        if args.numpy:
            runs.append(("as planned, ARXELD_KERNEL=0", gcode, dict(env, ARXELD_KERNEL="0")))
        for name, path, run_env in runs:
            seconds, mb, summary = timed_audit(path, profile, args.cpu, run_env)
            print(f"{name:<30} {seconds:7.2f} s  {lines / seconds:>9,.0f} lines/s  peak {mb:6.0f} MB   {summary}",
                  flush=True)


if __name__ == "__main__":
    main()
