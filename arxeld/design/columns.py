"""Columns: a leaf's pieces printed one after another, as one strand, where nothing comes near.

A floor prints slab by slab (``solver.Layout.pieces``): every leaf cut into pieces starts
each of them after a travel (but where it starts at the exit just before it, ``joins``),
which is most of a post floor's travel (a 4 mm post in slabs of 2 mm: two travels of an
arxel edge each for 4 mm printed). A leaf may instead print its
pieces straight after its first one, as one continuous strand: a *column*. Its upper
pieces then print earlier, before the pieces printed between them in slab order, which
then print beside the column's full height. Every other pair of pieces keeps the order the
solver proved, and support only grows (every piece has at least what was printed before it
in slab order; a column's upper pieces go on from its own strand). So a leaf is a column
where, under the nozzle model with the planner's margin and the strand (as the solver
checks strokes):

* no nozzle position of a piece printed between its first piece and an upper piece in slab
  order strikes that upper piece: neither along the piece's strokes (cut as the audit cuts
  them) nor on the descent onto its entry nor on the rise off its exit (each searched as a
  move that stays there, exempting only the ball of ρ round it: a stroke also exempts what
  lies within ρ of its other end, so the strokes alone would not do, and the rise's top
  moves with its height). ``travel.heights`` chooses every travel's height on the final
  order;
* its strand, read as the audit reads G-code, stays clear: where its pieces join, the last
  stroke of one and the first of the next are one straight stroke when they run on in one
  direction (a post's rise), and the slab boundary inside it no longer exempts what lies
  within ρ of it (a knot taller than ρ, just below, then strikes). Those joined strokes are
  checked against the column's own strands before them and everything else that may be
  printed before the column (all that comes earlier in slab order, and every upper piece of
  a leaf that starts earlier).

Which pieces lie between is fixed by slab order alone, so each leaf is decided alone (no
greedy order, no iteration), against a superset of the pieces whose order changes. Each
check is the audit's search (``nozzle.move_hits``), a floor at a time (floors print one
after another either way).
"""

from __future__ import annotations

import numpy as np

from ..geometry.nozzle import Nozzle, Samples, move_hits, sample_moves, strand_moves, strand_strokes
from .travel import Segments


def order(leaf: np.ndarray, local: np.ndarray, floor: np.ndarray, segments: Segments,
          nozzle: Nozzle) -> tuple[np.ndarray, np.ndarray]:
    """The print order of the pieces with every leaf that may be a column printed as one
    (its pieces at its first piece's place), and whether each piece, in that order, goes on
    from the one before (its column's).

    ``leaf``, ``local`` and ``floor`` are per piece in slab order: the piece's leaf (numbered
    from 0), which of its pieces it is (from its bottom), the base floor that holds it.
    ``segments(p0, p1)`` gives the printed segments of pieces p0 .. p1 - 1 in order (starts,
    ends, piece of each); a leaf's pieces are contiguous along its strokes (each starts
    where the one before it ends), as the slab cuts make them."""
    k = len(leaf)
    n = int(leaf.max()) + 1 if k else 0
    first = np.full(n, k, dtype=np.int64)  # each leaf's first piece in slab order
    np.minimum.at(first, leaf, np.arange(k))
    multi = np.bincount(leaf, minlength=n) > 1
    column = multi & ~_struck(leaf, local, floor, segments, nozzle, first, multi)
    by = np.lexsort((local, np.where(column[leaf], first[leaf], np.arange(k))))
    joined = np.zeros(k, bool)
    joined[1:] = (leaf[by][1:] == leaf[by][:-1]) & column[leaf[by][1:]]
    return by, joined


def _struck(leaf, local, floor, segments, nozzle, first, multi) -> np.ndarray:
    """Per leaf, whether something rules out its column (``order``'s two checks); ``multi``:
    the leaves of more than one piece."""
    struck = np.zeros(len(first), bool)
    bounds = np.flatnonzero(np.concatenate([[True], floor[1:] != floor[:-1], [True]]))
    for f0, f1 in zip(bounds[:-1], bounds[1:]):
        if not (local[f0:f1] > 0).any():
            continue
        a, b, piece = segments(int(f0), int(f1))
        _between(a, b, piece, leaf, local, first, nozzle, struck)
        _joins(a, b, piece, leaf, local, first, nozzle, multi, struck)
    return struck


def _between(a, b, piece, leaf, local, first, nozzle, struck) -> None:
    """Mark the leaves whose upper pieces a piece of another leaf printed between would
    strike: every piece's strokes, the descent onto its entry and the rise off its exit
    against the upper pieces, each of the time of its leaf's first piece (so a piece meets
    what lies after that first piece), then kept where the piece comes before the upper
    piece in slab order (``nozzle.strand_moves``)."""
    upper = local[piece] > 0
    smp = sample_moves(a[upper], b[upper])
    u = piece[upper][smp.move]  # the upper piece of each printed sample
    printed = Samples(smp.points, u, smp.points, smp.points)  # move_hits reads a point and its time only
    starts, ends, y_all, _ = strand_moves(a, b, piece)  # strokes, descents, rises
    hit, _, q = move_hits(nozzle, starts, ends, y_all.astype(np.float64), printed, first[leaf[u]] + 0.5,
                          groups=(leaf[y_all], leaf[u]))
    y, x = y_all[hit], u[q]
    struck[leaf[x[y < x]]] = True


def _joins(a, b, piece, leaf, local, first, nozzle, multi, struck) -> None:
    """Mark the leaves whose strand, joined and read as the audit reads it, strikes."""
    cand = np.flatnonzero(multi[leaf[piece]] & ~struck[leaf[piece]])
    if len(cand) == 0:
        return
    seg = cand[np.argsort(leaf[piece[cand]], kind="stable")]  # each leaf's segments, its pieces in order
    sa, sb, sp = a[seg], b[seg], piece[seg]
    sl = leaf[sp]
    # Each leaf's pieces as one strand, cut into strokes as the audit cuts them.
    lo, hi = strand_strokes(sa, sb, sl)  # each stroke's first and last segment
    s_a, s_b, s_leaf = sa[lo], sb[hi], sl[lo]
    joins = np.flatnonzero(sp[lo] != sp[hi])  # strokes that run across a slab boundary
    if len(joins) == 0:
        return
    # Against the column's own strands before them, as the audit checks a stroke.
    own = sample_moves(s_a, s_b)
    printed = Samples(own.points, own.move, own.points, own.points)
    after = np.zeros(len(lo), bool)
    after[1:] = s_leaf[1:] == s_leaf[:-1]  # a stroke goes on from the one before it in its leaf
    attached = np.where(after[joins], joins - 1, -1)
    written = nozzle.as_written()  # the joints' balls as the rounded G-code keeps them
    hit, _, q = move_hits(written, s_a[joins], s_b[joins], joins.astype(np.float64), printed,
                          own.move.astype(np.float64), attached=attached)
    mine = s_leaf[joins[hit]] == s_leaf[own.move[q]]
    struck[s_leaf[joins[hit[mine]]]] = True
    # Against everything else that may print before the column: earlier in slab order, or an
    # upper piece of a leaf that starts earlier and may be a column (printed at its first
    # piece; the columns are among the leaves nothing between struck). Its own pieces are
    # never earlier than its first.
    rest = sample_moves(a, b)
    p = piece[rest.move]
    when = np.where((local[p] > 0) & ~struck[leaf[p]], first[leaf[p]] + 0.5, p).astype(np.float64)
    hit, _, _ = move_hits(written, s_a[joins], s_b[joins], first[s_leaf[joins]].astype(np.float64),
                          Samples(rest.points, p, rest.points, rest.points), when)
    struck[s_leaf[joins[hit]]] = True
