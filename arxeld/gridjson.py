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


# One arxel as JSON; filled by %-formatting from the arrays, which is several times faster
# than json.dumps of a dict per arxel. Floats use repr, which JSON reads exactly.
_ARXEL = ('{"index":%d,"level":%d,"centre":[%r,%r,%r],"size":%r,"vertices":[' + ",".join(["[%r,%r,%r]"] * 8)
          + '],"region":%s,"density":%r,"opacity":%r,"material":%s,"shape":%s,"rotation":%s,"order":%s}')


def _json_or_null(values: np.ndarray, table: list[str] | None = None) -> list[str]:
    """Integers (or names from ``table``) as JSON text, with -1 as null."""
    if table is not None:
        names = np.array([json.dumps(t) for t in table] + ["null"], dtype=object)
        return names[np.where(values < 0, len(table), values)].tolist()
    return np.where(values < 0, "null", values.astype(str)).tolist()


def write_grid_json(grid: Grid, path: Path, chunk: int = 50_000, progress=None) -> None:
    """Stream the grid to ``path`` a chunk of arxels at a time, via a temporary file.

    ``progress(done, total)`` is called after each chunk.
    """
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
    all_ijk, all_sizes = grid.leaf_ijk(), grid.leaf_sizes()
    with tmp.open("w", encoding="utf-8") as f:
        f.write(json.dumps(head)[:-1] + ', "arxels": [')
        for s in range(0, len(leaves), chunk):
            sl = slice(s, s + chunk)
            ijk, sizes = all_ijk[sl], all_sizes[sl]
            centres = (ijk + 0.5) * sizes[:, None]
            corners = (ijk[:, None, :] + UNIT_CORNERS[None]) * sizes[:, None, None]
            numbers = np.concatenate([centres, sizes[:, None], corners.reshape(len(sizes), 24)], axis=1).round(6)
            fields = {k: v[sl] for k, v in leaves.fields.items()}
            columns = zip(leaves.index[sl].tolist(), leaves.level[sl].tolist(), numbers.tolist(),
                          _json_or_null(fields["region"], grid.regions),
                          fields["density"].astype(float).round(6).tolist(),
                          fields["opacity"].astype(float).round(6).tolist(),
                          _json_or_null(fields["material"], grid.materials), _json_or_null(fields["shape"]),
                          _json_or_null(fields["rotation"]), _json_or_null(fields["order"]))
            text = ",".join(_ARXEL % (i, lv, *num, reg, dens, opa, mat, shp, rot, order)
                            for i, lv, num, reg, dens, opa, mat, shp, rot, order in columns)
            f.write(("," if s else "") + text)
            if progress:
                progress(min(s + chunk, len(leaves)), len(leaves))
        f.write("]}\n")
    tmp.replace(path)
