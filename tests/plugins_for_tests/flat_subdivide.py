"""A third-party subdivide stage used by the tests: no subdivision, every arxel at density 1."""

import numpy as np

from arxeld.grid import LEAF_FIELDS, Leaves
from arxeld.hookspecs import hookimpl


@hookimpl
def arxel_subdivide(job, grid):
    flat = np.flatnonzero(grid.inside)
    fields = {name: np.full(len(flat), fill, dtype=dt) for name, (dt, fill) in LEAF_FIELDS.items()}
    fields["density"][:] = 1.0
    grid.leaves = Leaves(base=flat, level=np.zeros(len(flat), np.int8), index=flat, fields=fields)
    grid.info["flat_subdivide"] = {"called": True}
    return grid


@hookimpl
def arxel_register_grammars(register):
    register("test-grammar", [np.zeros((2, 3))] * 6)
