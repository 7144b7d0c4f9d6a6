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

The check is the audit's (``nozzle.hit_pairs``), in chunks of travels in print order against
an active set of printed samples that drops what no later travel can reach below it, so it
stays linear in the length of the print.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..geometry.nozzle import Nozzle, Samples, hit_pairs, sample_moves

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
    low_rise, low_arrive = exit_[:-1, 2] + clearance, entry[1:, 2] + clearance
    starts = np.column_stack([exit_[:-1, :2], low_rise])
    ends = np.column_stack([entry[1:, :2], low_arrive])
    clear = np.ones(k - 1, bool)  # travel t goes before piece t + 1
    bottom = np.minimum(low_rise, low_arrive)
    future_low = np.minimum.accumulate(bottom[::-1])[::-1]
    act_pts, act_time = np.zeros((0, 3)), np.zeros(0, np.int64)
    for a in range(0, k - 1, CHUNK):
        b = min(a + CHUNK, k - 1)
        # Pieces a to b - 1 join the active set (travel t meets the pieces up to t).
        seg_a, seg_b, seg_piece = segments(a, b)
        new = sample_moves(seg_a, seg_b)
        act_pts = np.concatenate([act_pts, new.points])
        act_time = np.concatenate([act_time, seg_piece[new.move]])
        tips = sample_moves(starts[a:b], ends[a:b], first_move=a)
        lo = tips.points[:, :2].min(axis=0) - nozzle.head_reach
        hi = tips.points[:, :2].max(axis=0) + nozzle.head_reach
        box = np.flatnonzero(np.all((act_pts[:, :2] >= lo) & (act_pts[:, :2] <= hi), axis=1))
        q = act_pts[box]
        printed = Samples(q, act_time[box], q, q)  # hit_pairs reads a printed sample's point and time only
        ti, _ = hit_pairs(nozzle, tips, printed, later_only=True, order=(tips.move + 1, act_time[box]))
        clear[np.unique(tips.move[ti])] = False
        if b < k - 1:
            keep = act_pts[:, 2] > future_low[b] - nozzle.strand - 1e-6  # lower, a strand touches no later tip
            act_pts, act_time = act_pts[keep], act_time[keep]
    rise[1:] = np.where(clear, low_rise, over[1:])
    arrive[1:] = np.where(clear, low_arrive, over[1:])
    return rise, arrive
