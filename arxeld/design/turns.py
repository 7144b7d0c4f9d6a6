"""Turns: each slab may print its pieces in another tour, or backwards, to travel less.

Every slab of a floor prints its pieces in one tour (``solver.tour_rank``), because the
relation tables take one order of two leaves for all the slabs they share; the solver picks
the tour whose closed length is shortest. On a floor where no tour is closed (a strip, a
floor of a few rows, parts with gaps) the head then goes back from the end of every slab to
the tour's start, and a tour that steps well through one part of the floor may jump across
another: on the ulna at R = 8 under the stock head, returns of 33 mm per slab and a 64 mm
jump inside each, half of the print's travel. Once the shapes are chosen, a slab may print
its pieces in any of the tours ``solver.tour_ranks`` makes, forwards or backwards.

Only the order of pieces within one slab changes: all of the slabs below still print before
it and all above after it, so a piece meets exactly what it met before from other slabs. A
slab takes another order only where, in that order, under the nozzle model with the
planner's margin and the strand (as the solver checks strokes):

* no nozzle position of a piece meets a piece of the slab printed before it: neither along
  its strokes, cut as the audit cuts them, nor on the descent onto its entry, nor on the
  rise off its exit (``nozzle.strand_moves``, as ``columns`` checks them too); and
* every piece's entry that is not on the bed lies within ρ of material printed before it
  (in the few slabs below that may reach it, or earlier in the slab), as the audit's
  support rule has it (a leaf's upper piece starts where its piece below ended).

The orders are chosen for the whole path at once: per slab, the order such that the path
travels least, over each slab's own steps and the step from where the slab before ended
(straight lines from each exit to the next entry, each with the lift off the exit and
down onto the entry, but for a step of no length, where the strand may go on:
``joins``), the solver's order counted ``GAIN_MM`` less in every slab. So a slab may
start with the leaf the slab below ended on, whose piece goes on upward with no travel,
and may end where the slab above is best started. Only chosen orders are checked; one
that fails is struck off for its slab and the walk is made again. Then each slab of at
most ``POLISH_MAX`` pieces is polished: pieces move one at a time to where each saves most
(``_relocate``), its last piece kept last so the slab after it still starts where the walk
had it, and the polished order is taken where it saves more than ``GAIN_MM`` and prints.
Each check is the audit's search (``nozzle.move_hits``, ``nozzle.supported_starts``) over
the slab's pieces alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry.nozzle import (EPS_Z, Nozzle, Samples, move_hits, sample_moves, strand_ends, strand_moves,
                               supported_starts)
from .travel import Segments

GAIN_MM = 1.0  # a slab leaves the solver's order only where that saves more travel than this
POLISH_MAX = 256  # slabs of at most this many pieces are polished by moving pieces (``_relocate``)
JOIN_MM = 1e-6  # a piece that starts this near where the one before ended goes on from it
PIECES_PER_BATCH = 16_384  # pieces whose segments are read at once for their ends


def order(slab: np.ndarray, key: Callable[[int], np.ndarray], tours: int, segments: Segments, nozzle: Nozzle,
          pitch_mm: float, clearance_mm: float) -> tuple[np.ndarray, int]:
    """The print order of the pieces, each slab in the order chosen for it, and how many
    slabs left the solver's order.

    ``slab``: per piece in print order (sorted by it), the slab that holds the piece.
    ``key(t)`` for t below ``tours``: each piece's rank in another tour (made when asked,
    as a whole-path array each). ``segments(p0, p1)`` gives the printed segments of pieces
    p0 .. p1 - 1 in order (starts, ends, piece of each); ``pitch_mm``: the slabs' height,
    which says how many slabs below may hold what supports an entry; ``clearance_mm``: how
    far each travel lifts off its exit and comes down onto its entry."""
    k = len(slab)
    if k < 2:
        return np.arange(k), 0
    bounds = np.flatnonzero(np.concatenate([[True], slab[1:] != slab[:-1], [True]]))
    lo, hi = bounds[:-1], bounds[1:]
    ends = Ends.of(segments, k, clearance_mm)
    entry = ends.entry
    slab_of = np.repeat(np.arange(len(lo)), hi - lo)
    others = [lambda t=t: key(t) for t in range(tours)] + [lambda: _round(entry, slab_of, lo)]

    def option(o: int) -> np.ndarray:
        """Option ``o`` as a permutation of every slab's pieces: the solver's order (o < 2)
        or another tour (o // 2 - 1), forwards (o even) or backwards."""
        perm = np.arange(k) if o < 2 else np.lexsort((others[o // 2 - 1](), slab))
        return _backwards(perm, lo, hi, slab_of) if o % 2 else perm

    n_opt = 2 * (len(others) + 1)
    inner = np.empty((n_opt, len(lo)))
    first, last = np.empty((n_opt, len(lo)), np.int64), np.empty((n_opt, len(lo)), np.int64)
    for o in range(n_opt):  # one permutation held at a time
        perm = option(o)
        inner[o], first[o], last[o] = _inner(perm, lo, ends), perm[lo], perm[hi - 1]
    below = math.ceil(nozzle.joint_radius / pitch_mm) + 1  # slabs whose material may support an entry
    struck = np.zeros((n_opt, len(lo)), bool)  # orders found not to print
    checked = np.zeros_like(struck)
    while True:
        chosen = _walk(inner, first, last, ends, struck)
        todo = np.flatnonzero((chosen > 0) & ~checked[chosen, np.arange(len(lo))])
        if len(todo) == 0:
            break
        for o in np.unique(chosen[todo]):
            perm = option(int(o))
            for s in todo[chosen[todo] == o]:
                a, b = lo[s], hi[s]
                when = np.empty(b - a)
                when[perm[a:b] - a] = np.arange(b - a)
                checked[o, s] = True
                struck[o, s] = not _prints(a, b, when, slab, segments, nozzle, below)
    by = np.arange(k)
    for o in np.unique(chosen[chosen > 0]):
        perm = option(int(o))
        mine = np.repeat(chosen == o, hi - lo)
        by[mine] = perm[mine]
    turned = chosen > 0
    for s in np.flatnonzero((hi - lo >= 3) & (hi - lo <= POLISH_MAX)):
        a, b = lo[s], hi[s]
        better = _relocate(by[a:b], by[a - 1] if s else None, ends)
        if better is not None:
            when = np.empty(b - a)
            when[better - a] = np.arange(b - a)
            if _prints(a, b, when, slab, segments, nozzle, below):
                by[a:b], turned[s] = better, True
    return by, int(turned.sum())


@dataclass
class Ends:
    """Each piece's entry and exit: what the travel from one piece to another costs."""

    entry: np.ndarray  # (k, 3) its first segment's start
    exit_: np.ndarray  # (k, 3) its last segment's end
    clearance_mm: float  # how far a travel lifts off its exit and comes down onto its entry

    @classmethod
    def of(cls, segments: Segments, k: int, clearance_mm: float) -> "Ends":
        """The ends of pieces 0 .. k - 1, read from ``segments`` a batch at a time."""
        e = cls(np.empty((k, 3)), np.empty((k, 3)), clearance_mm)
        for p0 in range(0, k, PIECES_PER_BATCH):
            a, b, piece = segments(p0, min(p0 + PIECES_PER_BATCH, k))
            first, last = strand_ends(piece)
            e.entry[piece[first]], e.exit_[piece[last]] = a[first], b[last]
        return e

    def meet(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Whether piece ``j`` starts where piece ``i`` ended (per pair, ``JOIN_MM``): there
        it may go on with no travel (``joins``)."""
        return np.linalg.norm(self.entry[j] - self.exit_[i], axis=1) < JOIN_MM

    def travel(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """The travel from the exit of each piece ``i`` to the entry of ``j``: the straight
        step, and the lift off and down again, or nothing where the two meet (most go on:
        ``joins``)."""
        d = np.linalg.norm(self.entry[j] - self.exit_[i], axis=1)
        return np.where(self.meet(i, j), 0.0, d + 2 * self.clearance_mm)


def _round(entry: np.ndarray, slab_of: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """Each piece's angle round the centre of its slab's entries: a tour that the solver's,
    made for grids and blobs, lacks for a ring or a shell's wall (one step an arxel, where
    the space-filling curve through the ring's box jumps across it)."""
    count = np.diff(np.append(lo, len(entry)))
    centre = np.column_stack([np.bincount(slab_of, entry[:, a]) / count for a in (0, 1)])[slab_of]
    return np.arctan2(entry[:, 1] - centre[:, 1], entry[:, 0] - centre[:, 0])


def _backwards(perm: np.ndarray, lo: np.ndarray, hi: np.ndarray, slab_of: np.ndarray) -> np.ndarray:
    """``perm`` with every slab's run reversed (``slab_of``: each place's slab)."""
    return perm[lo[slab_of] + hi[slab_of] - 1 - np.arange(len(perm))]


def _inner(perm: np.ndarray, lo: np.ndarray, ends: Ends) -> np.ndarray:
    """Per slab, the travels from each exit to the next entry in the order ``perm``."""
    step = np.zeros(len(perm))
    step[1:] = ends.travel(perm[:-1], perm[1:])
    step[lo] = 0.0  # no step inside a slab leads to its first piece
    return np.add.reduceat(step, lo)


def _walk(inner, first, last, ends: Ends, struck) -> np.ndarray:
    """Per slab, the option it prints in: the options that travel least over the whole path
    among those not struck off, each slab's own steps and the step from where the slab
    before ended (a shortest path through the slabs' options, slab by slab in print order:
    each slab's end is chosen for the slabs after it too), the solver's (0) counted
    ``GAIN_MM`` less in every slab."""
    n_opt, n = inner.shape
    own = np.where(struck, np.inf, inner)
    own[0] -= GAIN_MM
    total = own[:, 0].copy()  # the least travel up to each option of the slab
    came = np.zeros((n_opt, n), np.int64)  # the option of the slab before that it came from
    for s in range(1, n):
        step = ends.travel(np.repeat(last[:, s - 1], n_opt), np.tile(first[:, s], n_opt)).reshape(n_opt, n_opt)
        # [option before, option here]
        through = total[:, None] + step
        came[:, s] = np.argmin(through, axis=0)
        total = through[came[:, s], np.arange(n_opt)] + own[:, s]
    chosen = np.empty(n, np.int64)
    chosen[-1] = int(np.argmin(total))
    for s in range(n - 1, 0, -1):
        chosen[s - 1] = came[chosen[s], s]
    return chosen


def _relocate(order_: np.ndarray, start: int | None, ends: Ends) -> np.ndarray | None:
    """``order_`` (one slab's pieces in print order) with pieces moved one at a time to
    where each saves most travel (``Ends.travel`` from ``start``, the piece the slab
    before ended on, and between the pieces), the last piece kept last so that the slab
    after it starts where it did; None where that saves no more than ``GAIN_MM``. Each move
    is the best of all (piece, place) pairs, found at once from the slab's matrix of
    travels."""
    n = len(order_)
    cost = ends.travel(order_.repeat(n), np.tile(order_, n)).reshape(n, n)
    head = np.zeros(n) if start is None else ends.travel(np.full(n, start), order_)
    # Row 0 of ``step`` is the way in (the start to a piece), row u + 1 the way out of piece u.
    step = np.vstack([head, cost])
    o = np.arange(n)  # places in ``order_``
    saved = 0.0
    for _ in range(4 * n):
        before = np.concatenate([[-1], o[:-1]]) + 1  # row of the way into each place
        into = step[before, o]
        # Taking the piece at place i out (never the last) joins its neighbours directly.
        gain = into[:-1] + cost[o[:-1], o[1:]] - step[before[:-1], o[1:]]
        # Putting piece x between places k - 1 and k (into the way into place k).
        x = o[:-1]
        put = step[before][:, x].T + cost[x][:, o] - into[None, :]  # (piece place i, place k)
        i = np.arange(n - 1)
        put[i, i] = put[i, i + 1] = np.inf  # its own place, or just after itself
        delta = put - gain[:, None]
        i_best, k_best = np.unravel_index(np.argmin(delta), delta.shape)
        if delta[i_best, k_best] > -1e-9:
            break
        saved -= delta[i_best, k_best]
        piece = o[i_best]
        rest = np.delete(o, i_best)
        o = np.insert(rest, k_best - (k_best > i_best), piece)
    return order_[o] if saved > GAIN_MM else None


def _prints(a: int, b: int, when: np.ndarray, slab, segments, nozzle, below: int) -> bool:
    """Whether the pieces a .. b - 1 (one slab) may print at the times ``when`` (per piece,
    from 0): the module's two rules."""
    sa, sb, piece = segments(a, b)
    starts, ends, m_piece, strokes = strand_moves(sa, sb, piece)  # strokes, descents, rises
    printed = sample_moves(starts[:strokes], ends[:strokes])
    p_piece = m_piece[printed.move]
    onto = strand_ends(piece)[0]  # each piece's first segment: its entry
    p_time = when[p_piece - a]  # a piece's moves meet only what is older: never its own points
    # (move_hits reads a printed sample's point and time only)
    hit, _, _ = move_hits(nozzle, starts, ends, when[m_piece - a],
                          Samples(printed.points, p_piece, printed.points, printed.points), p_time)
    if len(hit):
        return False
    # Support of entries off the bed: by what the slabs below printed (a leaf's piece below
    # ends where its next one starts), or what the slab printed before them.
    entries = np.flatnonzero(sa[onto, 2] > EPS_Z)
    if len(entries) == 0:
        return True
    s0 = int(np.searchsorted(slab, slab[a] - below))  # the first piece of the lowest slab that may support
    ua, ub, _ = segments(s0, a)
    under = sample_moves(ua, ub).points
    points = np.concatenate([under, printed.points])
    times = np.concatenate([np.full(len(under), -1.0), p_time])
    return bool(supported_starts(sa[onto][entries], when[entries], points, times, nozzle.joint_radius - 1e-9).all())
