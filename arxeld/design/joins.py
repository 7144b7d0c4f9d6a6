"""Joins: a piece that starts where the one before it ended goes on from it, with no travel.

The travel there would only lift off the point and come down onto it again, and leaving it
out only takes moves away: every position of the joined strand is one the nozzle had
already. But the audit reads a strand as strokes (``nozzle.merge_collinear``): where the
last segment of one piece and the first of the next run on in one direction, the two are
one stroke, which no longer exempts the ball of ρ round the joint as the two strokes' ends
did (a knot taller than ρ just below the joint then strikes: found by a reviewer on a
profile with a 1.3 mm knot, whose plans failed their own audit). Only material within ρ of
a joint can be met by the joined stroke and not by the two apart, so a joint inside such a
stroke is kept only where the stroke, read as the audit reads it (its time, the stroke
before it still attached near its start), meets nothing printed before it within ρ of its
joints, the ball shrunk by what the G-code's rounding may move a point (``Nozzle.as_written``:
a knot exactly ρ deep failed the audit too); elsewhere the piece keeps its travel.
``columns`` checks its own joins alike. The check holds the segments of every strand with
a new joint, and the printed points near the joints, at once: few in large plans (107 joints
at 10^5 arxels), a whole path's segments only where every piece joins.
"""

from __future__ import annotations

import numpy as np

from ..geometry.nozzle import Nozzle, Samples, move_hits, sample_moves, strand_strokes
from .travel import Segments

PIECES_PER_BATCH = 16_384  # pieces whose segments are read at once


def goes_on(near: np.ndarray, joined: np.ndarray, seg_n: np.ndarray, segments: Segments, nozzle: Nozzle) -> np.ndarray:
    """Per piece in print order, whether it goes on from the piece before with no travel, of
    those that start where it ended (``near``) and do not already (``joined``: a column's
    pieces, which ``columns`` checked). ``seg_n``: each piece's segments; ``segments(p0, p1)``
    the printed segments of pieces p0 .. p1 - 1 (starts, ends, piece of each)."""
    on = near & ~joined
    if not on.any():
        return on
    k = len(near)
    first_seg = np.cumsum(seg_n) - seg_n  # each piece's first segment in the whole path
    strand = np.cumsum(~(joined | on)) - 1  # the strand each piece prints in, if every join holds
    picked = np.zeros(int(strand[-1]) + 1, bool)
    picked[strand[on]] = True
    sa, sb, sp = _read(segments, k, picked[strand])  # the segments of those strands
    g = first_seg[sp] + np.arange(len(sp)) - np.searchsorted(sp, sp)  # each one's place in the whole path
    lo, hi = strand_strokes(sa, sb, strand[sp])  # the audit's strokes: first and last segment
    count = np.cumsum(on)
    across = np.flatnonzero(count[sp[hi]] > count[sp[lo]])  # strokes that run over a new joint
    if len(across) == 0:
        return on
    # Each new joint inside those strokes: where its piece starts.
    joint = np.flatnonzero(on)
    seg_of = np.searchsorted(sp, joint)  # the joint piece's first segment among those read
    stroke = np.searchsorted(hi, seg_of)  # the stroke that holds it
    inside = np.isin(stroke, across)
    joint, stroke, seg_of = joint[inside], stroke[inside], seg_of[inside]
    material, m_g = _near(segments, int(sp[hi[across]].max()), first_seg, sa[seg_of], nozzle.joint_radius)
    # A printed point is known by its stroke (the first segment's place) where it is in one
    # of these strands, else by its own segment; it is older than a stroke whose first
    # segment comes after it.
    at = np.minimum(np.searchsorted(g, m_g), len(g) - 1)
    mine = g[at] == m_g
    m_id = np.where(mine, g[lo[np.minimum(np.searchsorted(hi, at), len(lo) - 1)]], m_g)
    same_strand = np.zeros(len(lo), bool)
    same_strand[1:] = strand[sp[lo[1:]]] == strand[sp[hi[:-1]]]
    attached = np.where(same_strand[across], g[lo[np.maximum(across - 1, 0)]], -1)
    hit, _, _ = move_hits(nozzle.as_written(), sa[lo[across]], sb[hi[across]], g[lo[across]].astype(np.float64),
                          Samples(material, m_id, material, material), m_g.astype(np.float64), attached=attached)
    struck = across[np.unique(hit)]
    # Every new joint inside a stroke that strikes keeps its travel.
    on[joint[np.isin(stroke, struck)]] = False
    return on


def _read(segments: Segments, k: int, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The printed segments of the pieces ``keep`` marks, in print order (starts, ends,
    piece of each), read a batch of pieces at a time."""
    parts = []
    for p0 in range(0, k, PIECES_PER_BATCH):
        p1 = min(p0 + PIECES_PER_BATCH, k)
        if keep[p0:p1].any():
            a, b, piece = segments(p0, p1)
            mask = keep[piece]
            parts.append((a[mask], b[mask], piece[mask]))
    return tuple(np.concatenate(x) for x in zip(*parts))


def _near(segments: Segments, last: int, first_seg: np.ndarray, joints: np.ndarray,
          radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The points sampled along the segments of pieces 0 .. ``last`` that may lie within
    ``radius`` of a joint (all that do, and some farther), and each one's segment's place in
    the whole path; a batch of pieces at a time. A grid of cells twice ``radius`` wide marks
    the joints' cells and their neighbours: a point within ``radius`` of a joint lies in
    one, and so does the midpoint of a segment no longer than ``2 radius`` with such a
    point, so only those segments and the longer ones are sampled."""
    cell = 2 * radius
    lo = joints.min(axis=0) - cell
    cells = np.floor((joints - lo) / cell).astype(np.int64)
    marked = np.zeros(tuple(cells.max(axis=0) + 2), bool)
    for d in _AROUND:
        marked[tuple((cells + d).T)] = True

    def near(p: np.ndarray) -> np.ndarray:
        """Whether points (n, 3) lie in a marked cell."""
        c = np.floor((p - lo) / cell)
        inside = np.all((c >= 0) & (c < marked.shape), axis=1)
        out = np.zeros(len(p), bool)
        out[inside] = marked[tuple(c[inside].astype(np.int64).T)]
        return out

    points, place = [], []
    for p0 in range(0, last + 1, PIECES_PER_BATCH):
        a, b, piece = segments(p0, min(p0 + PIECES_PER_BATCH, last + 1))
        seg = np.flatnonzero(near((a + b) / 2) | (np.linalg.norm(b - a, axis=1) > cell))
        smp = sample_moves(a[seg], b[seg])
        hit = near(smp.points)
        seg = seg[smp.move[hit]]
        points.append(smp.points[hit])
        place.append(first_seg[piece[seg]] + seg - np.searchsorted(piece, piece[seg]))
    return np.concatenate(points), np.concatenate(place)


_AROUND = np.stack(np.meshgrid(*(np.arange(-1, 2),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
