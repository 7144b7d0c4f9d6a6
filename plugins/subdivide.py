"""Built-in subdivide stage: interesting areas become finer arxels, as a linear octree."""

from __future__ import annotations

import math

import numpy as np

from arxeld.grid import LEAF_FIELDS, Leaves
from arxeld.hookspecs import hookimpl
from arxeld.regions import region_mask


def _child_offsets(level: int) -> np.ndarray:
    """(8^level, 3) child offsets in print order: Y fastest, then X, then Z."""
    s = 1 << level
    dk, di, dj = np.meshgrid(np.arange(s), np.arange(s), np.arange(s), indexing="ij")
    return np.stack([di.ravel(), dj.ravel(), dk.ravel()], axis=-1)


@hookimpl
def arxel_subdivide(job, grid):
    regions = job.job.regions
    flat = np.flatnonzero(grid.inside)
    centres = grid.base_centres(flat)
    level = np.zeros(len(flat), dtype=np.int64)
    owner = np.full(len(flat), -1, dtype=np.int64)
    for i, region in enumerate(regions):  # a loop over regions; each test is vectorised
        hit = region_mask(region, i, job, grid, flat, centres)
        take = hit & ((owner == -1) | (region.level > level))
        level[take] = region.level
        owner[take] = i

    min_edge = job.profile.nozzle.min_arxel_edge_mm
    cap = max(0, int(math.floor(math.log2(grid.resolution_mm / min_edge) + 1e-9)))
    capped = level > cap
    names = [r.name or f"region-{i}" for i, r in enumerate(regions)]
    for i in np.unique(owner[capped]):
        r = regions[i]
        grid.warnings.append(
            f"region '{names[i]}' asks for level {r.level} (child edge "
            f"{grid.resolution_mm / 2 ** r.level:.3g} mm) but profile '{job.profile.name}' prints arxels of at "
            f"least {min_edge:.3g} mm: capped at level {cap}")
    level = np.minimum(level, cap)

    defaults = job.job.defaults
    default_material = defaults.material or job.profile.filament.material
    materials = [default_material] + sorted({r.material for r in regions if r.material} - {default_material})
    # One row per region and a last one for arxels outside every region.
    per_region = {
        attr: np.array([getattr(r, attr) if getattr(r, attr) is not None else getattr(defaults, attr) for r in regions]
                       + [getattr(defaults, attr)])
        for attr in ("density", "opacity")
    }
    per_region["material"] = np.array([materials.index(r.material or default_material) for r in regions] + [0])

    nx, ny, nz = grid.shape
    base_ijk = np.stack(np.unravel_index(flat, grid.shape), axis=-1)
    parts = []
    for lv in np.unique(level):  # at most MAX_LEVEL + 1 iterations
        sel = np.flatnonzero(level == lv)
        offsets = _child_offsets(int(lv))
        s = 1 << int(lv)
        ijk = (base_ijk[sel, None, :] * s + offsets[None]).reshape(-1, 3)
        n_child = len(offsets)
        parent = np.repeat(sel, n_child)
        child = np.tile(np.arange(n_child), len(sel))
        index = np.ravel_multi_index(ijk.T, (nx * s, ny * s, nz * s))
        parts.append((parent, child, np.full(len(parent), lv), index))
    parent, child, lvl, index = (np.concatenate(x) for x in zip(*parts)) if parts else (np.zeros(0, np.int64),) * 4

    # Print order of base cells: columns (Y) fastest, then rows (X), then floors (Z).
    bi, bj, bk = base_ijk[parent].T if len(parent) else (np.zeros(0, np.int64),) * 3
    order = np.lexsort((child, bj, bi, bk))
    parent, lvl, index = parent[order], lvl[order], index[order]
    region_of = owner[parent]
    lookup = np.where(region_of >= 0, region_of, len(regions))

    fields = {name: np.full(len(parent), fill, dtype=dt) for name, (dt, fill) in LEAF_FIELDS.items()}
    fields["region"][:] = region_of
    for name, table in per_region.items():
        fields[name][:] = table[lookup]
    grid.leaves = Leaves(base=flat[parent].astype(np.int64), level=lvl.astype(np.int8),
                         index=index.astype(np.int64), fields=fields)
    grid.regions = names
    grid.materials = materials
    grid.info["subdivide"] = {
        "level_cap": cap,
        "min_arxel_edge_mm": min_edge,
        "capped_base_arxels": int(capped.sum()),
        "base_arxels_by_region": {n: int((owner == i).sum()) for i, n in enumerate(names)},
    }
    return grid
