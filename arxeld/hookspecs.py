"""The hooks every pipeline stage implements, built-in or third-party.

Each stage takes the grid the previous stage returned and returns it changed (or a new
one). The runner chooses one plugin per stage before it starts (``resolve_stages``), calls
only that one and names it in the report. Every stage hook may also take ``progress``, a
callable ``progress(done, total)`` for long work, and ``cancel``, an
:class:`arxeld.errors.CancelToken` whose ``check()`` raises ``Cancelled`` once the user
stopped the run; call it between chunks of long work. ``progress`` checks it too, so a
stage that reports progress is cancellable without more. A hookimpl that does not list an
argument is not passed it.
"""

from __future__ import annotations

import pluggy

PROJECT = "arxeld"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec(firstresult=True)
def arxel_discretise(job, progress, cancel):
    """Load ``job``'s mesh and build the base grid.

    ``job`` is a :class:`arxeld.job.LoadedJob`. Return a :class:`arxeld.grid.Grid` whose
    ``inside`` marks every base cell whose centre lies inside the mesh.
    """


@hookspec(firstresult=True)
def arxel_subdivide(job, grid, progress, cancel):
    """Split base arxels that lie in interesting areas into 8^level children.

    Return the grid with ``grid.leaves`` set: a linear octree of every inside arxel, each
    leaf carrying its region's density, opacity and material or the job's defaults.
    """


@hookspec(firstresult=True)
def arxel_grammar(job, grid, grammars, progress, cancel):
    """Give each leaf one of the 24 shapes (6 configurations × 4 rotations about Z).

    ``grammars`` maps names to what ``arxel_register_grammars`` collected. Return the grid
    with the ``shape`` and ``rotation`` leaf fields set.
    """


@hookspec(firstresult=True)
def arxel_solve(job, grid, progress, cancel):
    """Order and orient leaves so that the nozzle never hits what is already printed.

    Return the grid with the ``order`` leaf field set, or raise ArxelError when no
    collision-free order exists.
    """


@hookspec(firstresult=True)
def arxel_budget(job, grid, progress, cancel):
    """Fit the total printed length under the job's material budget.

    Return the grid with shapes of less interesting arxels simplified as needed.
    """


@hookspec(firstresult=True)
def arxel_toolpath(job, grid, out_dir, progress, cancel):
    """Write spatial-printing G-code for the ordered grid into ``out_dir``.

    The file is ``out_dir / arxeld.facts.PRINT_GCODE``, which the runner, the report and the
    daemon read. Return the grid; record the G-code's statistics in ``grid.info``.
    """


@hookspec(historic=True)
def arxel_register_grammars(register):
    """Add shape grammars: call ``register(name, configurations)`` once per grammar.

    ``configurations`` is a sequence of 6 polylines, each an (n, 3) array in the unit cube
    (see ``arxeld.design.grammar``). Historic: plugins registered later are called too.
    Each grammar is checked as it registers; a bad one is refused with its name and shape.
    """
