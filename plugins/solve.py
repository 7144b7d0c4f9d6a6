"""Built-in solve stage: a collision-free print order and shape for every leaf.

See ``arxeld.design.solver`` for the method. Before searching, each leaf's ranking is
reordered, stably, so that shapes which would stop an unrotated post of a same-sized arxel
printed after it (the lattice every leaf falls back to) come last: at small edges dense
shapes crowd their neighbours, and finding that out by search is expensive. The stage
records ``order`` (print position), ``shape`` and ``rotation`` per leaf, and the report's
``solve`` section: fidelity (share of designed leaves that kept their best-fitting
configuration), backtracks and depth.
"""

from __future__ import annotations

import numpy as np

from arxeld.design.fidelity import scores
from arxeld.design.solver import (Fitter, Layout, PairTables, Relations, Unsolvable, neighbour_pairs, polish, solve,
                                  unsolvable_error)
from arxeld.design.wire import Templates
from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle
from arxeld.hookspecs import hookimpl

POST = 0  # shape 0 rotation 0: the unrotated post


def plan_relations(job, grid) -> tuple[Layout, Relations]:
    """The layout and the neighbour relations a grid is solved (and budgeted) with."""
    nozzle = Nozzle.from_profile(job.profile, margin=PLAN_MARGIN_MM)
    templates = Templates.of(grid, job.profile)
    layout = Layout.of(grid, templates.pitches)
    heights = dict(zip(layout.width.tolist(), layout.height.tolist()))
    tables = PairTables.of(templates, nozzle, layout.unit_mm, heights, layout.slab)
    pairs = neighbour_pairs(layout, grid.shape, tables.reach_mm, tables.pad_mm)
    return layout, Relations(layout, pairs, tables)


def _crowding(tables: PairTables, w: int) -> int:
    """Bitmask of shapes that stop a same-sized unrotated post printed after them nearby."""
    mask = 0
    for offset in ((0, -w, 0), (-w, 0, 0), (-w, w, 0), (-w, -w, 0)):  # e relative to the later post
        forbid = tables.table(w, w, offset)[0]
        mask |= sum(1 << s for s, row in enumerate(forbid) if row >> POST & 1)
    return mask


def _reranked(grid, layout: Layout, tables: PairTables) -> tuple[list, list, np.ndarray]:
    """Rankings per (class, width) with crowding shapes moved last; and each leaf's new class."""
    widths = sorted(set(layout.width.tolist()))
    crowd = {w: _crowding(tables, w) for w in widths}
    pair = np.stack([grid.leaf_class, layout.width], axis=1)
    uniq, new_class = np.unique(pair, axis=0, return_inverse=True)
    ranked, fallback = [], []
    for cls, w in uniq.tolist():
        def last(order, m=crowd[w]):
            return sorted(order, key=lambda s: m >> s & 1)
        ranked.append(last(grid.ranked[cls]))
        fallback.append(last(grid.fallback[cls]))
    return ranked, fallback, new_class.ravel()


@hookimpl
def arxel_solve(job, grid, progress, cancel):
    layout, relations = plan_relations(job, grid)
    try:
        ranked, fallback, classes = _reranked(grid, layout, relations.tables)
        try:
            sol = solve(layout, relations, ranked, classes, fallback, progress=progress, cancel=cancel)
        except Unsolvable as exc:
            raise unsolvable_error(job.path, grid, exc) from None
        fitter = Fitter(relations, sol.shape_rotation)
        raised = polish(fitter, grid.ranked, grid.leaf_class, layout.by_position, cancel=cancel)
    finally:
        relations.tables.keep()  # what was built holds whether the search ended or not
    sr = np.array(fitter.sr, dtype=np.int64)
    fields = grid.leaves.fields
    fields["shape"][:] = sr // 4
    fields["rotation"][:] = 90 * (sr % 4)
    fields["order"][:] = sol.order
    grid.solve = (layout, relations)
    grid.info["solve"] = scores(grid, sr) | {
        "backtracks": int(sol.backtracks),
        "max_depth": int(sol.max_depth),
        "polished": raised,
        "relations": len(relations.forbid),
    }
    return grid
