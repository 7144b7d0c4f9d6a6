"""How high the travel between two pieces goes: only as high as the nozzle model needs.

Every piece starts after a travel from the end of the piece before. Going over everything
printed so far (rise to ``clearance_mm`` above the tallest point, move over, come straight
down) always works, since the solver proved the descent onto each entry from above, but it
climbs and descends a whole slab (the whole arxel on a needle nozzle) for every piece. The
travel here lifts ``clearance_mm`` off the exit, goes straight to ``clearance_mm`` above the
next entry and comes down onto it, wherever that straight move clears everything printed
before it under the nozzle model (the planner's margin included, as the solver checks
strokes); elsewhere it goes over everything as before. A travel prints nothing, so each is
chosen alone: what a travel clears depends only on what was printed before it.

The check is the audit's (``nozzle.move_hits``), in chunks of travels in print order against
an active set of printed samples that drops what no later travel can reach below it, so it
stays linear in the length of the print.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..geometry.active import ActiveSet
from ..geometry.nozzle import Nozzle, Samples, move_hits, sample_moves

CHUNK = 512  # travels checked at once
Segments = Callable[[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]]


def heights(exit_: np.ndarray, entry: np.ndarray, over: np.ndarray, segments: Segments, clearance: float,
            nozzle: Nozzle) -> tuple[np.ndarray, np.ndarray]:
    """Per piece, the heights (rise, arrive) of its travel: the travel before piece ``p``
    rises from ``exit_[p - 1]`` to ``rise[p]``, moves to ``arrive[p]`` above ``entry[p]`` and
    comes down onto it. ``over[p]`` is the height that clears everything printed before it;
    ``segments(p0, p1)`` gives the printed segments of pieces p0 .. p1 - 1 (starts, ends and
    the piece of each, in print order), asked for a chunk at a time, so that the whole
    path's segments are never held at once. Piece 0 has no travel before it (both heights
    are ``over[0]``)."""
    rise, arrive = over.copy(), over.copy()
    k = len(entry)
    if k < 2:
        return rise, arrive
    clear = np.ones(k - 1, bool)  # travel t goes before piece t + 1
    # The lowest either end of each travel and of every travel after it; the rest a chunk at a time.
    future_low = np.minimum(exit_[:-1, 2] + clearance, entry[1:, 2] + clearance)
    future_low = np.minimum.accumulate(future_low[::-1])[::-1]
    active = ActiveSet(2 * nozzle.head_reach, tags=1)
    for a in range(0, k - 1, CHUNK):
        b = min(a + CHUNK, k - 1)
        # Pieces a to b - 1 join the active set (travel t meets the pieces up to t).
        seg_a, seg_b, seg_piece = segments(a, b)
        new = sample_moves(seg_a, seg_b)
        active.add(new.points, seg_piece[new.move][:, None])
        floor = future_low[a] - nozzle.strand - 1e-6  # lower, a strand touches no tip from travel a on
        lifted = np.column_stack([exit_[a:b, :2], exit_[a:b, 2] + clearance])
        over = np.column_stack([entry[a + 1:b + 1, :2], entry[a + 1:b + 1, 2] + clearance])
        lo = np.minimum(lifted[:, :2].min(axis=0), over[:, :2].min(axis=0)) - nozzle.head_reach
        hi = np.maximum(lifted[:, :2].max(axis=0), over[:, :2].max(axis=0)) + nozzle.head_reach
        q, tags = active.within(lo, hi, floor)
        printed = Samples(q, tags[:, 0], q, q)  # move_hits reads a printed sample's point and time only
        hit, _, _ = move_hits(nozzle, lifted, over, np.arange(a, b) + 1, printed, tags[:, 0])
        clear[a + np.unique(hit)] = False
    rise[1:][clear] = exit_[:-1, 2][clear] + clearance
    arrive[1:][clear] = entry[1:, 2][clear] + clearance
    return rise, arrive
