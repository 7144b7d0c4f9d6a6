"""The printability solver: a banded constraint search over leaves in print order.

Print order is slabs (Z) outermost, then, in every slab of a floor, one tour of the floor's
leaves (``tour_rank``: rows (X) and columns (Y) base cell by base cell with a subdivided
arxel's children in the same order, a serpentine, or a closed space-filling curve, whichever
travels least). A slab is no taller than what may stand beside the tip under the print head
(the nozzle length, less half a strand), so with the tip in a slab nothing printed rises into
the head, only into the cone, which reaches ``r + w/2 + L·tan θ`` sideways. A leaf's choice
therefore interacts only with the few leaves of its own floor within that reach whose pieces
interleave with its own (and with those right below it, which must support its first
stroke). The search is banded:

* ``PairTables`` precomputes, per relation between two leaves (their sizes, relative
  offset, slab phase and which comes first within a slab), which (shape, rotation) of the
  earlier leaf forbids which of the later one (either one's tips striking what the other
  printed before them), or supports it. Each is
  computed once with numpy from the commanded strokes and the nozzle model, then every
  solver step is a few bitmask lookups;
* a dead end backjumps to the latest earlier leaf that constrains it (conflict-directed
  backjumping with an explicit stack), so depth stays small and cost linear in leaves;
* a leaf that cannot be placed is reported with the neighbour and stroke that stopped it.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

import numpy as np

from scipy.spatial import cKDTree

from .. import cache
from ..errors import ArxelError

from ..geometry.nozzle import Nozzle, Samples, hit_pairs, merge_collinear, sample_moves
from .wire import Templates



@dataclass
class Layout:
    """Leaf geometry in integer units of the finest level (or slab) present, and the print order.

    A floor taller than the slab pitch is printed slab by slab: every leaf's strokes are
    cut into pieces, one per slab it spans (``wire.Templates``), and pieces print in order
    of slab, then in one order of the leaves that every slab of a floor follows
    (``tour_rank``: rows (X), columns (Y) and, inside a subdivided arxel, its children
    (Z, X, Y), or a serpentine over them, or a closed space-filling curve, whichever travels
    least on that floor). Leaves are solved in order of their first piece.
    """

    unit_mm: float  # edge of the finest unit
    origin: np.ndarray  # (n, 3) int64 leaf corner
    width: np.ndarray  # (n,) int64 leaf edge
    base_ijk: np.ndarray  # (n, 3) int64
    order: np.ndarray  # (n,) int64: position of each leaf in solving order
    by_position: np.ndarray  # (n,) int64: leaf at each position
    slab: int  # the shortest slab pitch present: pieces are ordered by these slabs
    height: np.ndarray  # (n,) int64: each leaf's piece height (its pitch, or its edge if shorter)
    first_slab: np.ndarray  # (n,) int64: the slab in which each leaf's first piece is printed
    in_slab: np.ndarray  # (n,) int64: rank of each leaf within any slab it shares with others

    @classmethod
    def of(cls, grid, pitches: dict[float, float] | None = None) -> "Layout":
        """``pitches`` maps arxel edges (mm) to their slab pitch (``wire.Templates.pitches``);
        without it every arxel is one piece."""
        leaves = grid.leaves
        top = int(leaves.level.max()) if len(leaves) else 0
        # Units per base edge: a whole number of them in every level's edge and every pitch
        # (a pitch R/3 in a grid of one level makes it 3).
        per_pitch = {e: int(round(grid.resolution_mm / p)) for e, p in (pitches or {}).items()}
        units = math.lcm(1 << top, *per_pitch.values())
        width = units >> leaves.level.astype(np.int64)
        origin = grid.leaf_ijk() * width[:, None]
        base = origin // units
        height = width.copy()
        sizes = grid.leaf_sizes()
        for e, n in per_pitch.items():
            mine = np.isclose(sizes, e)
            height[mine] = np.minimum(width[mine], units // n)
        slab = int(height.min()) if len(height) else 1
        first_slab = (origin[:, 2] + height - 1) // slab
        in_slab = tour_rank(origin, width, base)
        by_position = np.lexsort((in_slab, first_slab))
        order = np.empty(len(leaves), dtype=np.int64)
        order[by_position] = np.arange(len(leaves))
        return cls(grid.resolution_mm / units, origin, width, base, order, by_position, slab, height,
                   first_slab, in_slab)

    def pieces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The print order of pieces: (leaf, piece index from the leaf's bottom, the slab that
        holds the piece's top) each, by that slab, then by the leaves' order within a slab
        (the relation tables assume this)."""
        count = self.width // self.height
        leaf = np.repeat(np.arange(len(self.width)), count)
        local = np.arange(len(leaf)) - np.repeat(np.cumsum(count) - count, count)
        slab = (self.origin[leaf, 2] + self.height[leaf] * (local + 1) - 1) // self.slab
        srt = np.lexsort((self.in_slab[leaf], slab))
        return leaf[srt], local[srt], slab[srt]


def _hilbert(x: np.ndarray, y: np.ndarray, bits: int) -> np.ndarray:
    """Position of cells (x, y) along the Hilbert curve over a 2^bits square, one numpy pass per bit."""
    x, y = x.astype(np.int64), y.astype(np.int64)
    d = np.zeros(len(x), dtype=np.int64)
    s = 1 << bits
    while s > 1:
        s >>= 1
        rx, ry = (x & s) > 0, (y & s) > 0
        d += s * s * ((3 * rx) ^ ry)
        x, y = x & (s - 1), y & (s - 1)
        flip = ~ry & rx
        x, y = np.where(flip, s - 1 - x, x), np.where(flip, s - 1 - y, y)
        x, y = np.where(~ry, y, x), np.where(~ry, x, y)
    return d


def _moore(x: np.ndarray, y: np.ndarray, bits: int) -> np.ndarray:
    """Position of cells (x, y) along the Moore curve over a 2^bits square: the closed form of
    the Hilbert curve (four of half the size; its last cell is next to its first), so a tour
    that every slab repeats ends beside where the next slab starts."""
    if bits < 1:
        return np.zeros(len(x), dtype=np.int64)
    m = 1 << (bits - 1)
    qx, qy = x >= m, y >= m
    quadrant = np.where(qx, np.where(qy, 2, 3), np.where(qy, 1, 0))  # lower left, upper left, upper right, lower right
    lx, ly = x - qx * m, y - qy * m
    turned = (quadrant == 0) | (quadrant == 3)  # the lower quadrants' curves run turned by 180°
    lx, ly = np.where(turned, m - 1 - lx, lx), np.where(turned, m - 1 - ly, ly)
    return quadrant * m * m + _hilbert(lx, ly, bits - 1)


def tour_ranks(origin: np.ndarray, width: np.ndarray, base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each leaf's rank in each of the tours (m, n), floor by floor, and each tour's closed
    length through the leaves' centres on each floor (m, floors): see ``tour_rank``."""
    n = len(width)
    o, b, floor = origin, base, base[:, 2]
    centre = o[:, :2] * 2 + width[:, None]  # doubled, so that every centre is a whole cell
    bits = max(1, int(centre.max()).bit_length())
    orders = [np.lexsort((o[:, 1], o[:, 0], o[:, 2], b[:, 1], b[:, 0])),
              np.lexsort((o[:, 1], o[:, 0], o[:, 2], np.where(b[:, 0] % 2, -b[:, 1], b[:, 1]), b[:, 0])),
              np.lexsort((o[:, 0], o[:, 1], o[:, 2], np.where(b[:, 1] % 2, -b[:, 0], b[:, 0]), b[:, 1])),
              np.lexsort((o[:, 2], _moore(centre[:, 0], centre[:, 1], bits)))]
    floors = int(floor.max()) + 1
    cost, rank = np.zeros((len(orders), floors)), np.empty((len(orders), n), dtype=np.int64)
    for i, by in enumerate(orders):
        by = by[np.argsort(floor[by], kind="stable")]
        rank[i, by] = np.arange(n)
        f, p = floor[by], centre[by].astype(np.float64)
        first = np.flatnonzero(np.concatenate([[True], f[1:] != f[:-1]]))
        nxt = np.arange(1, n + 1)
        nxt[np.concatenate([first[1:], [n]]) - 1] = first  # each floor's last leaf returns to its first
        np.add.at(cost[i], f, np.hypot(*(p[nxt] - p).T))
    return rank, cost


def tour_rank(origin: np.ndarray, width: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Each leaf's rank in the order that every slab prints its pieces in.

    The relation tables take one order of two leaves for every slab they share, so a floor's
    slabs all follow one order, and the head goes back from the last leaf of a slab to the
    first of the next: a closed tour travels least. Rows and columns (the paper's order)
    travel back along every row; a serpentine over the base cells (by rows, or by columns)
    does not on a plain floor; the Moore curve through the leaves' centres is closed, steps
    between neighbours, goes round rings and keeps a subdivided arxel's children together.
    Per floor (floors share no slab) the order whose closed tour through the leaves'
    centres is shortest is taken, the rows on a tie. Vectorised: a few sorts per order, no
    loop over leaves. (Where the tour is not closed, ``turns`` may print a slab in another
    of these tours, or backwards, once the solver has chosen the shapes.)
    """
    n = len(width)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    rank, cost = tour_ranks(origin, width, base)
    chosen = np.argmin(cost, axis=0)[base[:, 2]]  # the first of equals: the rows
    # Each order's ranks run floor by floor over the same positions, so taking every floor's
    # ranks from its chosen order is again a permutation.
    return rank[chosen, np.arange(n)]


def neighbour_pairs(layout: Layout, grid_shape: tuple[int, int, int], reach_mm: float,
                    pad_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """All (earlier e, later c) leaf pairs that can interact, sorted by c's position.

    Boxes are padded by ``pad_mm``, how far commanded strokes leave their cube (the wire
    strategy's compensation; ``PairTables.pad_mm``). A pair interacts when e's padded box
    comes within the hot end's reach of c's sideways and the two overlap in height (pieces
    of the two interleave slab by slab, so either may stand above the other's tip), or when
    e touches c's bottom from below (a possible support). Vectorised over leaves, one pass
    per neighbouring base cell offset.
    """
    n = len(layout.order)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    nx, ny, nz = grid_shape
    base_flat = np.ravel_multi_index(layout.base_ijk.T, grid_shape)
    by_base = np.argsort(base_flat, kind="stable")
    starts = np.searchsorted(base_flat[by_base], np.arange(nx * ny * nz + 1))
    # Base cells d apart leave a gap of at least (|d| - 1) cells: within reach while |d| ≤ m.
    m = int(np.ceil((reach_mm + 2 * pad_mm) / (layout.unit_mm * int(layout.width.max()))))
    pad = pad_mm / layout.unit_mm
    reach = reach_mm / layout.unit_mm
    lo, hi = layout.origin.astype(np.float64), (layout.origin + layout.width[:, None]).astype(np.float64)
    es, cs = [], []
    for dk in (-1, 0, 1):
        for di in range(-m, m + 1):
            for dj in range(-m, m + 1):
                nb = layout.base_ijk + np.array([di, dj, dk])
                ok = np.all((nb >= 0) & (nb < np.array(grid_shape)), axis=1)
                c_idx = np.flatnonzero(ok)
                nbf = np.ravel_multi_index(nb[c_idx].T, grid_shape)
                cnt = starts[nbf + 1] - starts[nbf]
                c_rep = np.repeat(c_idx, cnt)
                first = np.repeat(starts[nbf], cnt)
                local = np.arange(len(c_rep)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
                e_rep = by_base[first + local]
                keep = layout.order[e_rep] < layout.order[c_rep]
                e_rep, c_rep = e_rep[keep], c_rep[keep]
                gap = np.maximum(0.0, np.maximum(lo[e_rep, :2] - pad - hi[c_rep, :2], lo[c_rep, :2] - hi[e_rep, :2] - pad))
                near = np.hypot(gap[:, 0], gap[:, 1]) < reach
                overlap = (hi[e_rep, 2] + pad > lo[c_rep, 2]) & (hi[c_rep, 2] + pad > lo[e_rep, 2])
                below = (hi[e_rep, 2] == lo[c_rep, 2]) & np.all(gap == 0, axis=1)
                keep = (near & overlap) | below
                es.append(e_rep[keep].astype(np.int32)), cs.append(c_rep[keep].astype(np.int32))
    e, c = np.concatenate(es), np.concatenate(cs)
    del es, cs
    # By c's position, then the latest e first: one int64 key sorts faster than a lexsort.
    srt = np.argsort(layout.order[c] * n + (n - 1 - layout.order[e]))
    return e[srt], c[srt]


class PairTables:
    """Per-shape commanded samples per width, and the lazily built relation tables."""

    _kept: dict[tuple, "PairTables"] = {}  # the last few, by what they are built from

    @classmethod
    def of(cls, templates: Templates, nozzle: Nozzle, unit_mm: float, heights: dict[int, int],
           slab: int) -> "PairTables":
        """Tables for a grid, kept across plans in this process and, once ``keep`` is called,
        on disk (``arxeld.cache``): the same grammar, wire, slab pitches, hot end and sizes
        give the same tables (the daemon plans each job in a new process, and building tables
        is most of a small plan's solve)."""
        key = (templates.grammar.fingerprint, templates.wire, tuple(sorted(templates.pitches.items())), nozzle,
               float(unit_mm), tuple(sorted(heights.items())), int(slab))
        if key not in cls._kept:
            if len(cls._kept) >= 8:
                cls._kept.pop(next(iter(cls._kept)))
            inputs = repr((key[0], templates.wire.model_dump_json(), key[2:]))
            n, widths = len(templates.grammar.shapes), sorted(int(w) for w in heights)
            known = cache.recall(TABLES_KIND, inputs, lambda v: _valid_kept(v, n, widths))
            cls._kept[key] = cls(templates, nozzle, unit_mm, widths, heights, slab, known=known)
            cls._kept[key]._inputs = inputs
        return cls._kept[key]

    def keep(self) -> None:
        """Write the tables built so far to the disk cache, if this process built new ones."""
        if self._inputs is not None and len(self._tables) > self._kept_count:
            cache.keep(TABLES_KIND, self._inputs, {
                "self_ok": [[w, m] for w, m in self.self_ok.items()],
                "tables": [[w_e, w_c, *map(int, offset), int(phase), bool(e_first), forbid, support]
                           for (w_e, w_c, offset, phase, e_first), (forbid, support) in self._tables.items()]})
            self._kept_count = len(self._tables)

    def __init__(self, templates: Templates, nozzle: Nozzle, unit_mm: float, widths,
                 heights: dict[int, int] | None = None, slab: int | None = None, known: dict | None = None):
        """``known``: tables this code built before for the same inputs (``keep``'s record)."""
        self.nozzle = nozzle
        self.unit_mm = unit_mm
        self.heights = {int(w): int((heights or {}).get(w, w)) for w in widths}  # piece height per width
        self.slab = slab or min(self.heights.values())  # the slabs pieces are ordered by
        self.n_shapes = len(templates.grammar.shapes)
        # width (fine units) -> per sr: (Samples, piece per sample, entry point)
        self.shapes: dict[int, list] = {}
        for w in widths:
            per = []
            for sr in range(self.n_shapes):
                t = templates(sr, w * unit_mm)
                cut = np.union1d(merge_collinear(t.points), np.flatnonzero(np.diff(t.piece)) + 1)
                pts = t.points[cut]
                smp = sample_moves(pts[:-1], pts[1:])
                per.append((smp, t.piece[cut[:-1]][smp.move], pts[0]))
            self.shapes[w] = per
        self._tables: dict[tuple, tuple[list[int], list[int]]] = {
            (w_e, w_c, (ox, oy, oz), phase, e_first): (forbid, support)
            for w_e, w_c, ox, oy, oz, phase, e_first, forbid, support in (known or {}).get("tables", [])}
        self._kept_count = len(self._tables)
        self._inputs: str | None = None  # what ``of`` keeps these tables on disk by
        # How far any commanded point leaves its own cube, at any width (plus a hair).
        self.pad_mm = 1e-6 + max((float(max(-smp.points.min(), (smp.points - w * unit_mm).max(), 0.0))
                                  for w, per in self.shapes.items() for smp, *_ in per), default=0.0)
        # How tall printed material may stand over a tip: in a slab, nothing printed rises
        # above the top of the piece printing now, so the tallest piece from its lowest point
        # to its top, and the pad. Past the nozzle length the head reaches farther than the
        # cone, and so must the neighbour search.
        self.stand_mm = self.pad_mm + max((float(((piece + 1) * self.heights[w] * unit_mm - smp.points[:, 2]).max())
                                           for w, per in self.shapes.items() for smp, piece, _ in per), default=0.0)
        self.reach_mm = nozzle.reach if self.stand_mm <= nozzle.cone_length - nozzle.strand else nozzle.head_reach
        # The tips: every printed sample, and before each piece the travel's descent onto its
        # entry, from higher than anything printed can stand (so that, as for the real descent
        # from the travel height, only the entry's ball of ρ is exempt).
        drop = self.stand_mm + nozzle.joint_radius + 1.0
        self.tips: dict[int, list] = {}
        for w, per in self.shapes.items():
            self.tips[w] = []
            for smp, piece, entry in per:
                first = np.flatnonzero(np.diff(np.concatenate([[-1], smp.move])) > 0)  # each move's first sample
                starts = first[np.concatenate([[True], np.diff(piece[first]) != 0])]
                onto = smp.points[starts]
                down = sample_moves(onto + np.array([0.0, 0.0, drop]), onto, first_move=int(smp.move.max()) + 1)
                both = Samples(np.concatenate([smp.points, down.points]), np.concatenate([smp.move, down.move]),
                               np.concatenate([smp.start, down.start]), np.concatenate([smp.end, down.end]))
                which = down.move - down.move.min()
                # In the shape's own order a descent comes just before its piece's first move.
                time = np.concatenate([smp.move, smp.move[starts][which] - 0.5])
                self.tips[w].append((both, np.concatenate([piece, piece[starts][which]]), entry, time))
        self_ok = dict(known["self_ok"]) if known else {}
        self.self_ok = {w: self_ok[w] if w in self_ok else self._self_ok(w) for w in widths}

    def _self_ok(self, w: int) -> int:
        """Bitmask of shapes that do not hit themselves at width ``w``. A piece begins after a
        travel's descent, so its first stroke is attached to nothing."""
        mask = 0
        for sr, (tips, piece, _, time) in enumerate(self.tips[w]):
            printed = self.shapes[w][sr][0]
            first_move = np.zeros(int(tips.move.max()) + 1, bool)
            move_piece = np.full(len(first_move), -1)
            move_piece[printed.move] = self.shapes[w][sr][1]
            first_move[1:] = move_piece[1:] != move_piece[:-1]
            first_move[0] = True
            attached = np.where(first_move[tips.move] | (time != tips.move), -1, tips.move - 1)
            ti, _ = hit_pairs(self.nozzle, tips, printed, attached=attached, later_only=True,
                              order=(time, printed.move.astype(np.float64)))
            if len(ti) == 0:
                mask |= 1 << sr
        return mask

    def table(self, w_e: int, w_c: int, offset: tuple[int, int, int], phase: int = 0, e_first: bool = True):
        """(forbid, support) rows for a relation: row ``sr_e`` is a bitmask over ``sr_c``.

        ``offset`` is e's corner relative to c's, ``phase`` how far c's bottom lies above a
        slab boundary, ``e_first`` whether e's piece comes first in a slab both occupy. The
        two leaves' pieces are interleaved in that order, and each one's tips are checked
        against what the other printed before them.
        """
        key = (w_e, w_c, offset, phase, e_first)
        if key in self._tables:
            return self._tables[key]
        n = self.n_shapes
        shift = np.asarray(offset, dtype=np.float64) * self.unit_mm
        c, c_tips = _stack(self.shapes[w_c], 0.0), _stack(self.tips[w_c], 0.0)
        e, e_tips = _stack(self.shapes[w_e], shift), _stack(self.tips[w_e], shift)
        # Time of a sample: the slab its piece is printed in (the one holding the piece's top),
        # then who prints first in that slab.
        def when(stack: dict, bottom: int, height: int, first: bool) -> np.ndarray:
            return 2 * ((bottom + height * (stack["piece"] + 1) - 1) // self.slab) + (0 if first else 1)

        c_time, c_tip_time = (when(x, phase, self.heights[w_c], not e_first) for x in (c, c_tips))
        e_time, e_tip_time = (when(x, phase + offset[2], self.heights[w_e], e_first) for x in (e, e_tips))
        collide = np.zeros((n, n), bool)
        for tips, tips_time, printed, printed_time, tips_are_c in ((c_tips, c_tip_time, e, e_time, True),
                                                                   (e_tips, e_tip_time, c, c_time, False)):
            ti, qi = hit_pairs(self.nozzle, tips["samples"], printed["samples"], later_only=True,
                               order=(tips_time, printed_time))
            if tips_are_c:
                collide[printed["sr"][qi], tips["sr"][ti]] = True
            else:
                collide[tips["sr"][ti], printed["sr"][qi]] = True
        # Support: c's entry within ρ of what e printed before c's first piece.
        touch = np.zeros((n, n), bool)
        before = e_time < c_tip_time.min()  # printed before c's first piece
        if before.any():
            q_pts, q_sr = e["samples"].points[before], e["sr"][before]
            entries = np.array([s[2] for s in self.shapes[w_c]])
            near = cKDTree(q_pts).query_ball_point(entries, self.nozzle.joint_radius - 1e-9)
            for sr_c, idx in enumerate(near):
                if idx:
                    touch[np.unique(q_sr[idx]), sr_c] = True
        tables = ([_mask(row) for row in collide], [_mask(row) for row in touch])
        self._tables[key] = tables
        return tables


TABLES_KIND = "relation-tables"


def _valid_kept(value, n_shapes: int, widths: list[int]) -> bool:
    """Whether a record read from the disk cache has ``keep``'s form for these tables: masks
    over ``n_shapes`` shapes, for these widths only (anything else is built again)."""
    def mask(m) -> bool:
        return type(m) is int and 0 <= m < 1 << n_shapes

    def masks(row) -> bool:
        return isinstance(row, list) and len(row) == n_shapes and all(map(mask, row))

    try:
        ok = [w for w, m in value["self_ok"] if type(w) is int and mask(m)]
        rows = value["tables"]
        return sorted(ok) == widths and len(value) == 2 and all(
            len(r) == 9 and r[0] in widths and r[1] in widths and all(type(v) is int for v in r[2:6])
            and type(r[6]) is bool and masks(r[7]) and masks(r[8]) for r in rows)
    except (TypeError, KeyError, ValueError):
        return False


def _stack(per_shape: list, shift) -> dict:
    """All shapes' samples of one width in one Samples (moves numbered apart per shape), with
    each sample's shape and slab piece."""
    pts, sr_of, piece, starts, ends, ids = [], [], [], [], [], []
    offset = 0
    for sr, (smp, pc, *_) in enumerate(per_shape):
        pts.append(smp.points + shift)
        sr_of.append(np.full(len(smp.points), sr))
        piece.append(pc)
        starts.append(smp.start + shift), ends.append(smp.end + shift)
        ids.append(smp.move + offset)
        offset += int(smp.move.max()) + 1
    pts, sr_of, piece, starts, ends, ids = (np.concatenate(x) for x in (pts, sr_of, piece, starts, ends, ids))
    return {"samples": Samples(pts, ids, starts, ends), "sr": sr_of, "piece": piece}


def _or(rows: list[int]) -> int:
    out = 0
    for r in rows:
        out |= r
    return out


def _mask(bools: np.ndarray) -> int:
    return int(sum(1 << int(i) for i in np.flatnonzero(bools)))


def _unique_rows(columns) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique`` of the rows of small integer ``columns`` (callables, each making one
    column, so that only one is held at a time), with the inverse: through one int64 code
    per row, since sorting 10^7 codes takes a second and sorting rows as records a minute."""
    code, lows, dims = None, [], []
    for make in columns:
        col = make().astype(np.int64)
        lo = int(col.min()) if len(col) else 0
        dim = int(col.max()) - lo + 1 if len(col) else 1
        col -= lo
        code = col if code is None else code * dim + col
        lows.append(lo), dims.append(dim)
    codes, key_of = np.unique(code, return_inverse=True)
    return np.stack(np.unravel_index(codes, dims), axis=1) + np.array(lows), key_of.ravel().astype(np.int32)


class Relations:
    """A layout's neighbour pairs with their relation tables, read by the solver and the budget.

    Pairs are sorted by the later leaf's print position (as ``neighbour_pairs`` returns them).
    """

    def __init__(self, layout: Layout, pairs: tuple[np.ndarray, np.ndarray], tables: PairTables):
        e, c = pairs
        self.e, self.c = e, c
        origin, width = layout.origin, layout.width
        uniq, key_of = _unique_rows([lambda: width[e], lambda: width[c]]
                                    + [lambda a=a: origin[e, a] - origin[c, a] for a in range(3)]
                                    + [lambda: origin[c, 2] % layout.slab,
                                       lambda: layout.in_slab[e] < layout.in_slab[c]])
        self.tables = tables
        made = [tables.table(int(u[0]), int(u[1]), (int(u[2]), int(u[3]), int(u[4])), int(u[5]), bool(u[6]))
                for u in uniq]
        self.forbid = [t[0] for t in made]
        self.support = [t[1] for t in made]
        self.may_support = [_or(t[1]) for t in made]  # shapes of c that some shape of e carries
        self.key = key_of
        self.on_bed = layout.origin[:, 2] == 0
        self.self_ok = [tables.self_ok[int(w)] for w in layout.width]

    def by_leaf(self, side: str) -> tuple[list[int], list[int], list[int]]:
        """CSR lists of pairs grouped by leaf ``c`` (side 'c') or ``e``: (ptr, other leaf, key)."""
        mine, other = (self.c, self.e) if side == "c" else (self.e, self.c)
        srt = np.argsort(mine, kind="stable")
        ptr = np.searchsorted(mine[srt], np.arange(len(self.on_bed) + 1))
        return ptr.tolist(), other[srt].tolist(), self.key[srt].tolist()


class Fitter:
    """Swap leaves to shorter shapes while the solver's relation tables say the result prints."""

    def __init__(self, relations, sr: np.ndarray):
        self.R = relations
        self.sr = sr.astype(np.int64).tolist()
        self.in_ptr, self.in_e, self.in_key = relations.by_leaf("c")
        self.out_ptr, self.out_c, _ = relations.by_leaf("e")

    def _ok(self, leaf: int, s: int) -> bool:
        """Whether ``leaf`` with shape ``s`` is allowed by, and carried by, its earlier neighbours."""
        R = self.R
        if not R.self_ok[leaf] >> s & 1:
            return False
        carried = bool(R.on_bed[leaf])
        for p in range(self.in_ptr[leaf], self.in_ptr[leaf + 1]):
            se = self.sr[self.in_e[p]]
            if R.forbid[self.in_key[p]][se] >> s & 1:
                return False
            carried = carried or bool(R.support[self.in_key[p]][se] >> s & 1)
        return carried

    def try_swap(self, leaf: int, s: int) -> bool:
        """Give ``leaf`` shape ``s`` if it and every later neighbour stay allowed and carried."""
        old = self.sr[leaf]
        self.sr[leaf] = s
        ok = self._ok(leaf, s) and all(self._ok(self.out_c[p], self.sr[self.out_c[p]])
                                       for p in range(self.out_ptr[leaf], self.out_ptr[leaf + 1]))
        if not ok:
            self.sr[leaf] = old
        return ok


def polish(fitter: "Fitter", ranked: list[list[int]], leaf_class: np.ndarray, by_position: np.ndarray,
           cancel=None, passes: int = 4) -> int:
    """Give each leaf, in print order, the best-ranked candidate it can take now: one that
    its earlier neighbours allow and carry and that leaves every later neighbour allowed and
    carried. The search falls back to sparse shapes wherever a band was crowded; once the
    whole print is placed, many of those leaves can take their best fit again. Returns how
    many leaves moved up their ranking; ``cancel.check()`` runs once per pass."""
    moved = 0
    classes = leaf_class.tolist()
    for _ in range(passes):
        if cancel is not None:
            cancel.check()
        changed = 0
        for leaf in by_position.tolist():
            ranking = ranked[classes[leaf]]
            current = fitter.sr[leaf]
            for s in ranking:
                if s == current:
                    break
                if fitter.try_swap(leaf, s):
                    changed += 1
                    break
        moved += changed
        if not changed:
            break
    return moved



@dataclass
class Solution:
    shape_rotation: np.ndarray  # (n,) int64 sr per leaf
    order: np.ndarray  # (n,) int64 print position per leaf
    backtracks: int
    max_depth: int


class Unsolvable(Exception):
    """``why`` may name the blocking neighbour as ``{neighbour}``; ``neighbour`` is its row."""

    def __init__(self, leaf: int, why: str, neighbour: int | None = None):
        self.leaf = leaf
        self.why = why
        self.neighbour = neighbour
        super().__init__(why)


def solve(layout: Layout, relations: Relations, ranked: list[list[int]], leaf_class: np.ndarray,
          fallback: list[list[int]], progress=None, max_backtracks: int | None = None,
          stuck_after: int = 64, cancel=None) -> Solution:
    """Assign a shape to every leaf in print order so that no leaf hits another or floats.

    ``ranked[c]`` lists the candidate shapes of class ``c`` best fit first; ``leaf_class``
    gives each leaf's class. Conflict-directed backjumping: a position that runs out of
    candidates jumps to the latest position among those that excluded one of them (the
    neighbours whose strokes forbid it, or the ones below that failed to carry it), and
    hands its conflict set on. Raises Unsolvable naming the first leaf that could not be
    placed, with the reason for its best candidate.

    Best-fit shapes are dense and crowd their neighbours. When a dead end is not resolved
    within ``stuck_after`` backjumps, the leaves from its earliest culprit to it give up
    their design order for ``fallback`` (per class, the shapes that leave neighbours most
    room first), and the search resumes from there: fidelity is spent only where printing needs it.
    ``cancel.check()`` runs with each progress report and every 1024 backjumps.
    """
    n = len(layout.order)
    R = relations
    # Flat int arrays, read one item at a time as fast as lists, at 4-8 bytes per pair
    # instead of a Python int each.
    ptr = _ints(np.searchsorted(layout.order[R.c], np.arange(n + 1)), "q")
    e_list, key_list, order_l = _ints(R.e, "q"), _ints(R.key, "i"), _ints(layout.order, "q")
    forbid_t, support_t, self_ok, on_bed = R.forbid, R.support, R.self_ok, R.on_bed.tolist()
    may_support = R.may_support
    sr = [-1] * n
    cursor = [0] * n
    tried: list[list[int] | None] = [None] * n
    conf: list[set[int] | None] = [None] * n
    by_pos = layout.by_position.tolist()
    classes = leaf_class.tolist()
    backtracks = depth = max_seen = 0
    limit = max_backtracks if max_backtracks is not None else 200 * n + 200_000
    first_failure: tuple | None = None
    report_every = max(1, n // 200)
    safe = [False] * n
    stuck = 0
    k = 0
    while k < n:
        leaf = by_pos[k]
        if tried[k] is None:
            pool = fallback if safe[leaf] else ranked
            tried[k] = pool[classes[leaf]]
            cursor[k] = 0
            conf[k] = set()
        forbidden, supp = 0, 0
        for p in range(ptr[k], ptr[k + 1]):
            se = sr[e_list[p]]
            forbidden |= forbid_t[key_list[p]][se]
            supp |= support_t[key_list[p]][se]
        allowed = self_ok[leaf] & ~forbidden & (-1 if on_bed[leaf] else supp)
        cands = tried[k]
        chosen = -1
        while cursor[k] < len(cands):
            s = cands[cursor[k]]
            cursor[k] += 1
            if allowed >> s & 1:
                chosen = s
                break
        if chosen >= 0:
            sr[leaf] = chosen
            k += 1
            if k > max_seen:
                max_seen = k
                stuck = 0
                if progress and k % report_every == 0:
                    progress(k, n)
            continue
        # Dead end: collect who excluded the candidates, jump to the latest of them.
        if first_failure is None:
            first_failure = _why(leaf, cands[0], self_ok[leaf], on_bed[leaf], ptr[k], ptr[k + 1], e_list, key_list,
                                 sr, forbid_t, support_t)
        every = 0
        for s in cands:
            every |= 1 << s
        culprits = conf[k]
        floating = 0 if on_bed[leaf] else every & ~supp
        for p in range(ptr[k], ptr[k + 1]):
            # A neighbour that forbids a candidate, or one that could have carried a candidate
            # that nothing carried.
            if forbid_t[key_list[p]][sr[e_list[p]]] & every or may_support[key_list[p]] & floating:
                culprits.add(order_l[e_list[p]])
        target = max(culprits, default=-1)
        backtracks += 1
        stuck += 1
        if cancel is not None and backtracks % 1024 == 0:
            cancel.check()
        if target < 0 or backtracks > limit:
            raise Unsolvable(*first_failure)
        band = range(min(culprits), k + 1)
        if stuck > stuck_after and not all(safe[by_pos[j]] for j in band):
            for j in band:
                safe[by_pos[j]] = True
            target = band.start
            culprits = set()
            stuck = 0
            tried[target] = None
        depth = max(depth, k - target)
        culprits.discard(target)
        if tried[target] is not None:
            conf[target] |= culprits
        for j in range(target + 1, k + 1):
            sr[by_pos[j]] = -1
            tried[j] = None
            conf[j] = None
        sr[by_pos[target]] = -1
        k = target
    return Solution(np.array(sr, dtype=np.int64), layout.order.copy(), backtracks, depth)


def _ints(values: np.ndarray, code: str) -> array:
    out = array(code)
    out.frombytes(np.ascontiguousarray(values, dtype=np.int64 if code == "q" else np.int32).tobytes())
    return out


def _why(leaf, s, self_ok, on_bed, p0, p1, e_list, key_list, sr, forbid_t, support_t) -> tuple:
    """Why candidate ``s`` (the best fit) of ``leaf`` is not allowed: itself, a neighbour or
    no support; as (leaf, reason, blocking neighbour's row or None)."""
    shape = f"shape {s // 4} rotation {90 * (s % 4)}"
    if not self_ok >> s & 1:
        return leaf, f"its best fit, {shape}, hits its own strokes at this size, and no other candidate fits", None
    for p in range(p0, p1):
        e = e_list[p]
        if forbid_t[key_list[p]][sr[e]] >> s & 1:
            return leaf, (f"its best fit, {shape}, would bring the nozzle into {{neighbour}}, printed before it as "
                          f"shape {sr[e] // 4} rotation {90 * (sr[e] % 4)}, and no other candidate fits"), e
    if not on_bed:
        return leaf, (f"its best fit, {shape}, would start in mid-air (nothing printed below carries it), and no "
                      "other candidate fits"), None
    return leaf, "no candidate shape fits", None


def unsolvable_error(job_file, grid, exc: Unsolvable) -> ArxelError:
    """The one-line error for a leaf that cannot be placed, naming arxels as grid.json does."""
    leaf = exc.leaf
    centre = grid.leaf_centres()[leaf]
    level = int(grid.leaves.level[leaf])
    size = grid.resolution_mm / 2 ** level
    why = exc.why
    if exc.neighbour is not None:
        n = exc.neighbour
        why = why.replace("{neighbour}", f"arxel {int(grid.leaves.index[n])} (level {int(grid.leaves.level[n])})")
    return ArxelError(job_file, "solve", f"arxel {int(grid.leaves.index[leaf])} (level {level}, {size:g} mm, centre "
                      f"[{centre[0]:.1f}, {centre[1]:.1f}, {centre[2]:.1f}] mm) cannot be placed: {why}",
                      "use a coarser base resolution, a smaller level or region there, more grammar.configurations "
                      "(denser ones carry finer arxels), supports: true, or a profile whose cone "
                      "(cone_half_angle_deg, tip_outer_diameter_mm, cone_length_mm) reaches less far")
