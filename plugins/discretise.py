"""Built-in discretise stage: mesh to base grid with a scanline inside test."""

from __future__ import annotations

import numpy as np
import trimesh

from arxeld.errors import ArxelError
from arxeld.grid import Grid
from arxeld.hookspecs import hookimpl
from arxeld.geometry.inside import inside_cells
from arxeld.geometry.meshio import load_mesh, unit_warnings


def _check_cells(job, shape: tuple[int, int, int], resolution: float) -> None:
    """Refuse a grid over the plan limit before allocating it, with the values that fit."""
    cells = int(np.prod(shape, dtype=np.float64)) if np.prod(shape, dtype=np.float64) < 2 ** 62 else 2 ** 62
    limit = job.limits.max_cells
    if cells <= limit:
        return
    shrink = (limit / cells) ** (1 / 3) * 0.99
    raise ArxelError(job.path, "scale" if job.job.scale != 1 else "resolution",
                     f"the base grid would have {cells:,} cells ({shape[0]} x {shape[1]} x {shape[2]}), over the limit "
                     f"of {limit:,}", f"use scale: {job.job.scale * shrink:.4g} or less, or resolution: "
                     f"{resolution / shrink:.4g} or more")


@hookimpl
def arxel_discretise(job):
    mesh_path = job.resolve(job.job.mesh)
    mesh = load_mesh(mesh_path, job.job.mm_per_unit, job_file=job.path)
    origin = mesh.bounds[0].copy()
    resolution = job.resolution_mm
    shape = tuple(max(1, int(np.ceil(e / resolution))) for e in mesh.extents)
    _check_cells(job, shape, resolution)
    closed = bool(mesh.is_watertight and mesh.is_winding_consistent)
    # Bodies by shared edges, so that stray loose faces count, as a CAD tool shows them.
    bodies = len(trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(mesh.faces)), min_len=1))
    inside, how = inside_cells(mesh.triangles - origin, resolution, shape, closed)
    grid = Grid(resolution_mm=resolution, origin_mm=origin, inside=inside, triangles=mesh.triangles - origin,
                closed=closed)
    grid.info["mesh"] = {
        "path": str(mesh_path),
        "faces": int(len(mesh.faces)),
        "watertight": bool(mesh.is_watertight),
        "winding_consistent": bool(mesh.is_winding_consistent),
        "bodies": bodies,
        "extents_mm": [float(e) for e in mesh.extents],
    }
    grid.info["discretise"] = how
    grid.warnings.extend(unit_warnings(mesh.extents, job.job.units))
    if not closed:
        grid.warnings.append(f"mesh is not watertight ({bodies} bodies): cells where the ray "
                             "directions disagree were decided by the generalised winding number")
    return grid
