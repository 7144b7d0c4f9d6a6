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


def _numbers(values: np.ndarray) -> np.ndarray:
    """Floats as JSON text: rounded to 6 decimals, shortest form up to 10 digits."""
    return np.char.mod("%.10g", np.round(values, 6) + 0.0)  # + 0.0 turns -0.0 into 0.0


def _field_text(grid: Grid, f, values: np.ndarray) -> np.ndarray:
    """A leaf field as JSON text per leaf, with the unset value as null."""
    unset = values == f.fill
    if f.names is not None:
        names = np.array([json.dumps(n) for n in getattr(grid, f.names)] + ["null"], dtype=object)
        return names[np.where(unset, len(names) - 1, values)].astype(str)
    text = _numbers(values.astype(np.float64)) if np.issubdtype(f.dtype, np.floating) \
        else np.char.mod("%d", values.astype(np.int64))
    return np.where(unset & (not np.issubdtype(f.dtype, np.floating)), "null", text)


def _join(parts: list) -> np.ndarray:
    out = parts[0]
    for p in parts[1:]:
        out = np.char.add(out, p)
    return out


def write_grid_json(grid: Grid, path: Path, chunk: int = 100_000, progress=None) -> None:
    """Stream the grid to ``path`` a chunk of arxels at a time, via a temporary file.

    ``progress(done, total)`` is called after each chunk.
    """
    leaves = grid.leaves
    tmp = path.with_suffix(path.suffix + ".tmp")
    head = {"$schema": SCHEMA_ID, "resolution_mm": grid.resolution_mm,
            "origin_mm": [float(v) for v in grid.origin_mm], "shape": list(grid.shape),
            "regions": grid.regions, "materials": grid.materials}
    all_ijk, all_sizes = grid.leaf_ijk(), grid.leaf_sizes()
    with tmp.open("w", encoding="utf-8") as f:
        f.write(json.dumps(head)[:-1] + ', "arxels": [')
        for s in range(0, len(leaves), chunk):
            sl = slice(s, s + chunk)
            ijk, sizes = all_ijk[sl], all_sizes[sl]
            centre = _numbers((ijk + 0.5) * sizes[:, None])
            corners = _numbers(((ijk[:, None, :] + UNIT_CORNERS[None]) * sizes[:, None, None]).reshape(-1, 24))
            vertices = _join(sum(([("[" if v == 0 else ",["), corners[:, 3 * v], ",", corners[:, 3 * v + 1], ",",
                                   corners[:, 3 * v + 2], "]"] for v in range(8)), []))
            parts = ['{"index":', np.char.mod("%d", leaves.index[sl]), ',"level":', np.char.mod("%d", leaves.level[sl]),
                     ',"centre":[', centre[:, 0], ",", centre[:, 1], ",", centre[:, 2], '],"size":',
                     _numbers(sizes), ',"vertices":[', vertices, "]"]
            for field in LEAF_FIELDS.values():
                parts += [f',"{field.name}":', _field_text(grid, field, leaves.fields[field.name][sl])]
            parts.append("}")
            f.write(("," if s else "") + ",".join(_join(parts).tolist()))
            if progress:
                progress(min(s + chunk, len(leaves)), len(leaves))
        f.write("]}\n")
    tmp.replace(path)


def write_grid_npz(grid: Grid, path: Path) -> None:
    """The grid as compressed arrays: base, level, index and every registered field, and,
    after a toolpath, every leaf's commanded strokes: the leaf at print position i owns
    ``stroke_points[stroke_pptr[i]:stroke_pptr[i + 1]]`` (grid frame, mm), leaf row
    ``stroke_rows[i]``, with ``stroke_kind`` per segment (``arxeld.design.grammar.KINDS``)."""
    leaves = grid.leaves
    meta = {"resolution_mm": grid.resolution_mm, "origin_mm": [float(v) for v in grid.origin_mm],
            "shape": list(grid.shape), "regions": grid.regions, "materials": grid.materials}
    st = grid.strokes  # the placed strokes, once a toolpath was made (arxeld.design.wire.LeafStrokes)
    strokes = {} if st is None else {"stroke_rows": st.rows, "stroke_pptr": st.pptr, "stroke_points": st.points,
                                     "stroke_kind": st.kind}
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), base=leaves.base, level=leaves.level,
                        index=leaves.index, **{f"field_{k}": v for k, v in leaves.fields.items()}, **strokes)
    tmp.replace(path)
