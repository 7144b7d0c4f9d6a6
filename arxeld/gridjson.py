"""``grid.json``: the paper's per-arxel dictionaries, written from the arrays.

The layout is published as a JSON Schema in ``arxeld/schemas/grid.schema.json``.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from .grid import UNIT_CORNERS, Grid

SCHEMA_ID = "https://arxeld.dev/schemas/grid-1.json"


def schema() -> dict:
    return json.loads((resources.files("arxeld.schemas") / "grid.schema.json").read_text(encoding="utf-8"))


def _opt(values: np.ndarray, unset: int) -> list:
    return [None if v == unset else int(v) for v in values.tolist()]


def write_grid_json(grid: Grid, path: Path, chunk: int = 50_000) -> None:
    """Stream the grid to ``path``, a chunk of arxels at a time, via a temporary file."""
    leaves = grid.leaves
    tmp = path.with_suffix(".json.tmp")
    head = {
        "$schema": SCHEMA_ID,
        "resolution_mm": grid.resolution_mm,
        "origin_mm": [float(v) for v in grid.origin_mm],
        "shape": list(grid.shape),
        "regions": grid.regions,
        "materials": grid.materials,
    }
    with tmp.open("w", encoding="utf-8") as f:
        f.write(json.dumps(head)[:-1] + ', "arxels": [')
        first = True
        all_ijk, all_sizes = grid.leaf_ijk(), grid.leaf_sizes()
        for s in range(0, len(leaves), chunk):
            sl = slice(s, s + chunk)
            ijk, sizes = all_ijk[sl], all_sizes[sl]
            centres = (ijk + 0.5) * sizes[:, None]
            corners = (ijk[:, None, :] + UNIT_CORNERS[None]) * sizes[:, None, None]
            fields = {k: v[sl] for k, v in leaves.fields.items()}
            region = _opt(fields["region"], -1)
            material = fields["material"].tolist()
            rows = zip(leaves.index[sl].tolist(), leaves.level[sl].tolist(), centres.round(6).tolist(),
                       sizes.tolist(), corners.round(6).tolist(), region,
                       fields["density"].astype(float).round(6).tolist(), fields["opacity"].astype(float).round(6).tolist(), material,
                       _opt(fields["shape"], -1), _opt(fields["rotation"], -1), _opt(fields["order"], -1))
            for idx, lv, c, size, verts, reg, dens, opa, mat, shp, rot, order in rows:
                arxel = {
                    "index": idx, "level": lv, "centre": c, "size": size, "vertices": verts,
                    "region": grid.regions[reg] if reg is not None else None,
                    "density": dens, "opacity": opa, "material": grid.materials[mat] if mat >= 0 else None,
                    "shape": shp, "rotation": rot, "order": order,
                }
                f.write(("" if first else ",") + json.dumps(arxel, separators=(",", ":")))
                first = False
        f.write("]}\n")
    tmp.replace(path)
