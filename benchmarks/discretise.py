"""Inside test on every cell centre: arxeld's scanline test against trimesh.contains (embree).

Runs both on the same grid of the metacarpal (watertight, 8,086 faces) at R = 0.25 mm,
about 0.9 M cells, several times each, interleaved, and prints medians and their ratio.
Also checks that both agree with each other. Needs `pip install -e '.[bench]'` (embreex).

    python benchmarks/discretise.py [--repeats 5] [--resolution 0.25]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import trimesh

from arxeld.geometry.inside import inside_cells

MESH = Path(__file__).resolve().parents[1] / "examples" / "meshes" / "metacarpal3.stl"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--resolution", type=float, default=0.25)
    args = ap.parse_args()

    mesh = trimesh.load(MESH)
    mesh.apply_scale(1000.0)
    mesh.apply_translation(-mesh.bounds[0])
    R = args.resolution
    shape = tuple(int(np.ceil(e / R)) for e in mesh.extents)
    n = int(np.prod(shape))
    centres = (np.stack(np.unravel_index(np.arange(n), shape), -1) + 0.5) * R
    embree = trimesh.ray.has_embree
    print(f"metacarpal3: {len(mesh.faces)} faces, grid {shape} = {n:,} cells, R = {R} mm; "
          f"trimesh {trimesh.__version__}, embree {'yes' if embree else 'NO (install embreex)'}")

    ours_t, peer_t = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ours, _ = inside_cells(mesh.triangles, R, shape, closed=True)
        ours_t.append(time.perf_counter() - t0)
        fresh = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy())  # no cached ray intersector
        t0 = time.perf_counter()
        peer = fresh.contains(centres)
        peer_t.append(time.perf_counter() - t0)
    agree = float((ours.ravel() == peer).mean())
    mo, mp = statistics.median(ours_t), statistics.median(peer_t)
    print(f"arxeld scanline : median {mo * 1e3:8.1f} ms  {n / mo / 1e6:8.2f} M cells/s  (runs: {len(ours_t)})")
    print(f"trimesh.contains: median {mp * 1e3:8.1f} ms  {n / mp / 1e6:8.2f} M cells/s  (runs: {len(peer_t)})")
    print(f"ratio (trimesh time / arxeld time): {mp / mo:.1f}x; cells where they agree: {agree:.5%}")


if __name__ == "__main__":
    main()
