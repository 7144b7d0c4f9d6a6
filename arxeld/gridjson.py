"""``grid.json`` and ``grid.npz``: the grid as the paper's per-arxel dictionaries, and as arrays.

``grid.json`` keeps one dictionary per arxel (index, level, centre, size, its 8 boundary
vertices and every registered leaf field), written a chunk at a time from the arrays with
numpy's string operations. Its JSON Schema is ``arxeld/schemas/grid.schema.json`` plus one
property per registered field (``schema()``). ``grid.npz`` holds the same grid compactly: the
linear-octree arrays and the fields, from which centres and vertices follow.
"""

from __future__ import annotations

import copy
import json
from importlib import resources
from pathlib import Path

import numpy as np

from .atomic import replacing
from .grid import LEAF_FIELDS, UNIT_CORNERS, Grid

SCHEMA_ID = "https://arxeld.dev/schemas/grid-1.json"


def schema() -> dict:
    """The published schema, with the registered leaf fields filled in."""
    base = json.loads((resources.files("arxeld.schemas") / "grid.schema.json").read_text(encoding="utf-8"))
    arxel = base["$defs"]["arxel"]
    for f in LEAF_FIELDS.values():
        arxel["properties"][f.name] = copy.deepcopy(f.schema)
        arxel["required"].append(f.name)
    return base


def _texts(values: np.ndarray, fmt) -> np.ndarray:
    """Each value's JSON text as an object array, formatting every distinct value once: most
    columns take few values (sizes, levels, coordinates on the grid, per-region fields)."""
    uniq, inv = np.unique(values, return_inverse=True)
    return np.array([fmt(v) for v in uniq.tolist()] or [""], dtype=object)[inv.ravel()]


def _number(v: float) -> str:
    """A float as JSON text: rounded to 6 decimals, shortest form up to 10 digits."""
    return "%.10g" % (float(np.round(v, 6)) + 0.0)  # + 0.0 turns -0.0 into 0.0


def _field_text(grid: Grid, f, values: np.ndarray) -> np.ndarray:
    """A leaf field as JSON text per leaf, with an integer field's unset value as null."""
    if f.names is not None:
        names = [json.dumps(n) for n in getattr(grid, f.names)]
        return _texts(values, lambda v: "null" if v == f.fill else names[v])
    if np.issubdtype(f.dtype, np.floating):
        return _texts(values.astype(np.float64), _number)
    return _texts(values.astype(np.int64), lambda v: "null" if v == f.fill else str(v))


def write_grid_json(grid: Grid, path: Path, chunk: int = 100_000, progress=None) -> None:
    """Stream the grid to ``path`` a chunk of arxels at a time, via a temporary file.

    Each chunk is one ``%`` over a repeated row template, fed with an object array of the
    columns' texts; ``progress(done, total)`` is called after each chunk.
    """
    leaves = grid.leaves
    head = {"$schema": SCHEMA_ID, "resolution_mm": grid.resolution_mm,
            "origin_mm": [float(v) for v in grid.origin_mm], "shape": list(grid.shape),
            "regions": grid.regions, "materials": grid.materials}
    vertices = ",".join("[%s,%s,%s]" for _ in range(8))
    row = ('{"index":%s,"level":%s,"centre":[%s,%s,%s],"size":%s,"vertices":[' + vertices + "]"
           + "".join(f',"{f.name}":%s' for f in LEAF_FIELDS.values()) + "}")
    all_ijk, all_sizes = grid.leaf_ijk(), grid.leaf_sizes()
    with replacing(path) as tmp, tmp.open("w", encoding="utf-8") as f:
        f.write(json.dumps(head)[:-1] + ', "arxels": [')
        for s in range(0, len(leaves), chunk):
            sl = slice(s, s + chunk)
            ijk, sizes = all_ijk[sl], all_sizes[sl]
            k = len(sizes)
            lo_hi = _texts(np.stack([ijk * sizes[:, None], (ijk + 1) * sizes[:, None]]), _number).reshape(2, k, 3)
            cols = [_texts(leaves.index[sl], str), _texts(leaves.level[sl], str)]
            cols += list(_texts((ijk + 0.5) * sizes[:, None], _number).reshape(k, 3).T)
            cols.append(_texts(sizes, _number))
            cols += [lo_hi[int(corner[axis]), :, axis] for corner in UNIT_CORNERS for axis in range(3)]
            cols += [_field_text(grid, fd, leaves.fields[fd.name][sl]) for fd in LEAF_FIELDS.values()]
            table = np.stack(cols, axis=1)
            f.write(("," if s else "") + ",".join([row] * k) % tuple(table.ravel().tolist()))
            if progress:
                progress(min(s + chunk, len(leaves)), len(leaves))
        f.write("]}\n")


def write_grid_npz(grid: Grid, path: Path) -> None:
    """The grid as compressed arrays: base, level, index and every registered field, and,
    after a toolpath, every leaf's commanded strokes: the i-th leaf in the solver's order,
    leaf row ``stroke_rows[i]``, owns ``stroke_points[stroke_pptr[i]:stroke_pptr[i + 1]]``
    (grid frame, mm), with ``stroke_kind`` per segment (``arxeld.design.grammar.KINDS``);
    ``field_order`` is the order printed, which turned slabs change (``arxeld.design.turns``)."""
    leaves = grid.leaves
    meta = {"resolution_mm": grid.resolution_mm, "origin_mm": [float(v) for v in grid.origin_mm],
            "shape": list(grid.shape), "regions": grid.regions, "materials": grid.materials}
    st = grid.strokes  # the placed strokes, once a toolpath was made (arxeld.design.wire.LeafStrokes)
    strokes = {} if st is None else {"stroke_rows": st.rows, "stroke_pptr": st.pptr, "stroke_points": st.points,
                                     "stroke_kind": st.kind}
    with replacing(path) as tmp:
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), base=leaves.base, level=leaves.level,
                            index=leaves.index, **{f"field_{k}": v for k, v in leaves.fields.items()}, **strokes)
