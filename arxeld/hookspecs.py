"""The hooks every pipeline stage implements, built-in or third-party.

Each stage takes the grid the previous stage returned and returns it changed (or a new
one). Stage hooks are ``firstresult``: one plugin answers per stage. A job picks a
replacement with ``stages: {<stage>: <plugin>}``; the runner then calls only that plugin.
"""

from __future__ import annotations

import pluggy

PROJECT = "arxeld"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec(firstresult=True)
def arxel_discretise(job):
    """Load ``job``'s mesh and build the base grid.

    ``job`` is a :class:`arxeld.job.LoadedJob`. Return a :class:`arxeld.grid.Grid` whose
    ``inside`` marks every base cell whose centre lies inside the mesh.
    """


@hookspec(firstresult=True)
def arxel_subdivide(job, grid):
    """Split base arxels that lie in interesting areas into 8^level children.

    Return the grid with ``grid.leaves`` set: a linear octree of every inside arxel, each
    leaf carrying its region's density, opacity and material or the job's defaults.
    """


@hookspec(firstresult=True)
def arxel_grammar(job, grid, grammars):
    """Give each leaf one of the 24 shapes (6 configurations × 4 rotations about Z).

    ``grammars`` maps names to what ``arxel_register_grammars`` collected. Return the grid
    with the ``shape`` and ``rotation`` leaf fields set.
    """


@hookspec(firstresult=True)
def arxel_solve(job, grid):
    """Order and orient leaves so that the nozzle never hits what is already printed.

    Return the grid with the ``order`` leaf field set, or raise ArxelError when no
    collision-free order exists.
    """


@hookspec(firstresult=True)
def arxel_budget(job, grid):
    """Fit the total printed length under the job's material budget.

    Return the grid with shapes of less interesting arxels simplified as needed.
    """


@hookspec(firstresult=True)
def arxel_toolpath(job, grid, out_dir):
    """Write spatial-printing G-code for the ordered grid into ``out_dir``.

    Return the grid; record the G-code path and its statistics in ``grid.info``.
    """


@hookspec
def arxel_register_grammars(register):
    """Add shape grammars: call ``register(name, configurations)`` once per grammar.

    ``configurations`` is a sequence of 6 polylines, each an (n, 3) array in the unit cube.
    """
