"""From a solved grid to spatial-printing G-code: one continuous path wherever shapes chain.

Leaves are taken with their placed commanded strokes (``wire.LeafStrokes``, from the same
templates the solver proved), piece by piece in print order (slab by slab, see
``wire.Templates``; where a floor may stand beside the tip whole, a leaf's pieces one
after another wherever nothing between them in slab order comes near, ``columns``;
elsewhere each slab in the order of the tours that travels least and prints, ``turns``), the
object centred on the bed at the delta's origin with its lowest floor on the bed. Before
each piece that does not go on from the one before (its column's, or a piece that starts
where the one before ended, ``joins``) the nozzle retracts (beyond the profile's minimum
travel), rises, moves over and comes straight down: only
``clearance_mm`` off the exit and onto the entry where the straight move between clears
what is printed (``travel.heights``), else above everything printed so far. The solver
checked the piece's entry, the lowest point of that descent; the audit checks the whole
travel.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..gcode import text
from ..gcode.replay import replay
from ..geometry.nozzle import PLAN_MARGIN_MM, Nozzle
from . import columns, joins, travel, turns
from .grammar import KINDS
from .solver import Layout, tour_ranks
from .wire import BOTTOM, FLAT, LeafStrokes, Templates

TRAVEL = -1
PIECES_PER_BATCH = 16_384  # pieces whose segments are looked at at once while the path is planned


@dataclass
class Toolpath:
    """Moves in print order: the whole path (``build``), or a run of it (``Pieces.moves``)."""

    points: np.ndarray  # (m, 3) positions after each move (printer frame, mm)
    kind: np.ndarray  # (m,) KINDS index, or TRAVEL
    flow: np.ndarray  # (m,) factor on the kind's flow
    speed: np.ndarray  # (m,) factor on the kind's speed
    retract_after: np.ndarray  # (m,) bool
    leaf_at: np.ndarray  # (m,) leaf whose strokes (one piece of them) start at this move, else -1
    piece_at: np.ndarray  # (m,) which piece of that leaf, counted from its bottom, else -1
    retract_before: np.ndarray  # (m,) bool: a travel that retracts first
    prime_after: np.ndarray  # (m,) bool: the end of that travel, which primes again
    start: np.ndarray  # (3,) where the first move starts
    offset: np.ndarray  # (3,) grid frame to printer frame


@dataclass
class Pieces:
    """The path in print order, one row per piece, not per move: a travel block before every
    piece (up from the last exit, over, straight down onto the entry; the first only over and
    down; none before a piece that goes on from the one before, ``joined``), then the
    piece's strokes, read from the leaves' placed strokes (``LeafStrokes``, kept on the
    grid) when a run of moves is asked for (``moves``). So the G-code can be made a run of
    moves at a time, and the stage holds the pieces, never the whole path's moves (about 60
    bytes a piece against 50 a move, some eight moves a piece)."""

    strokes: LeafStrokes
    offset: np.ndarray  # (3,) grid frame to printer frame
    first_pt: np.ndarray  # (k,) index in strokes.points of each piece's entry (its exit: first_pt + seg_n)
    seg_n: np.ndarray  # (k,) segments of each piece; its first segment is first_pt - pos
    pos: np.ndarray  # (k,) the piece's leaf's place in the solver's order (strokes.rows[pos] is the leaf)
    local: np.ndarray  # (k,) int32: which piece of that leaf, counted from its bottom
    rise: np.ndarray  # (k,) height the travel before the piece rises to (unused for piece 0)
    arrive: np.ndarray  # (k,) height it moves over at, above the entry
    long: np.ndarray  # (k,) bool: that travel is long enough to retract before it
    out: np.ndarray  # (k + 1,) index of each piece's first move; out[-1] moves in all
    lowest: np.ndarray  # (k + 1,) the lowest position of the moves from piece p on (inf after the last)
    joined: np.ndarray  # (k,) bool: the piece goes on from the one before (its column's, or it starts there), no travel
    columns: int = 0  # leaves printed as columns (their pieces one strand, ``columns``)
    turned: int = 0  # slabs printed in another order than the solver's (``turns``)
    joins: int = 0  # pieces outside columns that go on from the piece before, with no travel (``joins``)

    @classmethod
    def of(cls, grid, profile) -> "Pieces":
        """Plan the pieces in print order: slab by slab, in each slab the leaves in solved order,
        the leaves that may print as columns each at its first piece (``columns.order``) or,
        where columns are not tried, each slab in the order ``turns.order`` chooses, and the
        height of every travel (``travel.heights``). Arrays over pieces, the leaves'
        segments a batch of pieces at a time; no loop over leaves or moves."""
        wire, clearance = profile.wire, profile.nozzle.clearance_mm
        templates = Templates.of(grid, profile)
        grid.strokes = st = LeafStrokes.of(grid, templates)
        n = len(st.rows)
        if n == 0:
            none = np.zeros(0, np.int64)
            return cls(st, np.zeros(3), none, none, none, none.astype(np.int32), np.zeros(0), np.zeros(0),
                       np.zeros(0, bool), np.zeros(1, np.int64), np.full(1, np.inf), np.zeros(0, bool))
        sizes = grid.leaf_sizes()[:, None]
        corners = grid.leaf_ijk() * sizes  # the offset follows the cubes, not the strokes
        lo, hi = corners.min(axis=0), (corners + sizes).max(axis=0)
        offset = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
        # Pieces in print order, each a run of one leaf's segments in one piece (pieces are
        # non-decreasing along a leaf's strokes).
        layout = Layout.of(grid, templates.pitches)
        position = np.empty(n, dtype=np.int64)
        position[st.rows] = np.arange(n)
        leaf_p, local_p, slab_p = layout.pieces()
        pos_p = position[leaf_p]
        run_lo, run_leaf, run_piece = st.runs()
        span = int(local_p.max()) + 2 if len(local_p) else 1
        run_key = run_leaf * span + run_piece
        at = np.searchsorted(run_key, pos_p * span + local_p)
        keep = at < len(run_key)
        keep[keep] = run_key[at[keep]] == (pos_p * span + local_p)[keep]
        pos_p, local_p, slab_p, at = pos_p[keep], local_p[keep].astype(np.int32), slab_p[keep], at[keep]
        floor_p = layout.base_ijk[leaf_p[keep], 2]
        s_lo = run_lo[at]
        seg_n = np.append(run_lo, len(st.kind))[at + 1] - s_lo
        first_pt = s_lo + pos_p
        del run_lo, run_leaf, run_piece, run_key, at, s_lo, keep, position, leaf_p
        k = len(pos_p)
        path = cls(st, offset, first_pt, seg_n, pos_p, local_p, np.zeros(k), np.zeros(k), np.zeros(k, bool),
                   np.zeros(k + 1, np.int64), np.full(k + 1, np.inf), np.zeros(k, bool))
        nozzle = Nozzle.from_profile(profile, margin=PLAN_MARGIN_MM)
        # Under a head lower than the floor, any later neighbour strikes a column: not tried.
        # There a slab may print in another tour, or backwards (``turns``).
        if grid.resolution_mm <= profile.tallest_beside_tip_mm and (local_p > 0).any():
            by, path.joined = columns.order(pos_p, local_p, floor_p, path.segments, nozzle)
            path.columns = len(np.unique(pos_p[by][path.joined]))
        else:
            ranks = tour_ranks(layout.origin, layout.width, layout.base_ijk)[0][:, st.rows]  # by place (pos)
            by, path.turned = turns.order(slab_p, lambda t: ranks[t][pos_p], len(ranks), path.segments, nozzle,
                                          layout.slab * layout.unit_mm, clearance)
            del ranks
        for name in ("first_pt", "seg_n", "pos", "local"):
            setattr(path, name, getattr(path, name)[by])
        first_pt, seg_n = path.first_pt, path.seg_n
        del floor_p, slab_p
        entry, exit_ = st.points[first_pt] + offset, st.points[first_pt + seg_n] + offset
        # Where a piece starts at the exit before it, the strand may go on with no travel (``joins``).
        near = np.zeros(k, bool)
        near[1:] = turns.Ends(entry, exit_, clearance).meet(np.arange(k - 1), np.arange(1, k))
        on = joins.goes_on(near, path.joined, seg_n, path.segments, nozzle)
        path.joins, path.joined = int(on.sum()), path.joined | on
        # The highest and lowest stroke end of each piece, a batch of pieces at a time.
        top, low = np.empty(k), np.empty(k)
        for p0 in range(0, k, PIECES_PER_BATCH):
            p1 = min(p0 + PIECES_PER_BATCH, k)
            a, b, _ = path.segments(p0, p1)
            starts = np.cumsum(seg_n[p0:p1]) - seg_n[p0:p1]
            top[p0:p1] = np.maximum.reduceat(np.maximum(a[:, 2], b[:, 2]), starts)
            low[p0:p1] = np.minimum.reduceat(b[:, 2], starts)
        lift = np.maximum(0.0, np.concatenate([[0.0], np.maximum.accumulate(top)[:-1]])) + clearance
        del top
        rise, arrive = travel.heights(exit_, entry, lift, path.segments, clearance, nozzle)
        hops = path.hops(0, k)
        rise[path.joined] = arrive[path.joined] = entry[path.joined, 2]  # no travel: the strand goes on
        dist = np.abs(rise[1:] - exit_[:-1, 2]) + np.linalg.norm(
            np.column_stack([entry[1:, :2], arrive[1:]]) - np.column_stack([exit_[:-1, :2], rise[1:]]), axis=1) \
            + np.abs(arrive[1:] - entry[1:, 2])
        path.long[1:] = (dist > wire.retract_min_travel_mm) & (wire.retract_mm > 0)
        path.rise, path.arrive = rise, arrive
        path.out[1:] = np.cumsum(hops + seg_n)
        # The lowest move of each piece: its travel's heights, its entry, its strokes' ends.
        own = np.minimum(np.minimum(arrive, entry[:, 2]), low)
        own[1:] = np.minimum(own[1:], rise[1:])
        own[path.joined] = low[path.joined]  # no travel: its strokes alone
        path.lowest[:-1] = np.minimum.accumulate(own[::-1])[::-1]
        return path

    def __len__(self) -> int:
        """Moves in the whole path."""
        return int(self.out[-1])

    def print_order(self) -> np.ndarray:
        """Each leaf's place in print order, by its first piece printed (grid leaf order): the
        solver's order, but for the slabs that ``turns`` printed in another."""
        positions, first = np.unique(self.pos, return_index=True)
        order = np.empty(len(self.strokes.rows), np.int64)
        order[self.strokes.rows[positions]] = np.argsort(np.argsort(first))
        return order

    @property
    def travel_count(self) -> int:
        """Travels in the path: one before every piece that does not go on from the one before."""
        return int(len(self.joined) - self.joined.sum())

    def hops(self, p0: int, p1: int) -> np.ndarray:
        """Travel moves before each of pieces p0 .. p1 - 1: three, two before the first (it
        starts above the first entry), none before a piece that goes on from the one before."""
        hops = np.where(self.joined[p0:p1], 0, 3)
        if p0 == 0 and p1 > 0:
            hops[0] = 2
        return hops

    def segments(self, p0: int, p1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The printed segments of pieces p0 .. p1 - 1 in print order: their starts, their ends
        (printer frame) and the piece of each."""
        a_pt, seg_p, _ = self._segment_index(p0, p1)
        return self.strokes.points[a_pt] + self.offset, self.strokes.points[a_pt + 1] + self.offset, seg_p + p0

    def _segment_index(self, p0: int, p1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(point index of each segment's start, its piece counted from p0, its place in that
        piece) for the segments of pieces p0 .. p1 - 1."""
        n = self.seg_n[p0:p1]
        seg_p = np.repeat(np.arange(p1 - p0), n)
        j = np.arange(len(seg_p)) - np.repeat(np.cumsum(n) - n, n)
        return self.first_pt[p0:p1][seg_p] + j, seg_p, j

    def moves(self, a: int = 0, b: int | None = None) -> Toolpath:
        """Moves ``a`` to ``b - 1`` (by default all): the pieces whose blocks they fall in,
        filled as arrays, cut to the run. Its ``start`` is where move ``a`` starts (the first
        move of the path starts where it ends)."""
        b = len(self) if b is None else b
        p0 = max(int(np.searchsorted(self.out, a, "right")) - 1, 0)
        p1 = int(np.searchsorted(self.out, b, "left"))
        tp = self._fill(p0, p1)
        lo, hi = a - int(self.out[p0]), b - int(self.out[p0])
        if lo > 0:
            start = tp.points[lo - 1].copy()
        elif p0 > 0:  # the exit of the piece before
            start = self.strokes.points[self.first_pt[p0 - 1] + self.seg_n[p0 - 1]] + self.offset
        else:
            start = tp.points[0].copy() if len(tp.points) else np.zeros(3)
        return Toolpath(*(getattr(tp, name)[lo:hi] for name in _PER_MOVE), start, self.offset)

    def lowest_after(self, b: int) -> float:
        """The lowest position of moves ``b`` onward (inf past the end): the rest of the piece
        that move ``b`` falls in, filled alone, then the pieces after it."""
        p = int(np.searchsorted(self.out, b, "left"))
        if p == 0 or self.out[p] == b:
            return float(self.lowest[p])
        z = self._fill(p - 1, p).points[b - int(self.out[p - 1]):, 2]
        return float(min(z.min(), self.lowest[p]))

    def _fill(self, p0: int, p1: int) -> Toolpath:
        """Every move of pieces p0 .. p1 - 1 (``start`` is left at zero)."""
        st, offset = self.strokes, self.offset
        hops = self.hops(p0, p1)
        out = self.out[p0:p1 + 1] - self.out[p0]
        m = int(out[-1])
        points = np.empty((m, 3))
        kind = np.full(m, TRAVEL, dtype=np.int8)
        flow, speed = np.zeros(m), np.ones(m)
        retract, pre, post = np.zeros(m, bool), np.zeros(m, bool), np.zeros(m, bool)
        leaf_at, piece_at = np.full(m, -1, dtype=np.int32), np.full(m, -1, dtype=np.int32)
        # Travel: up from the last exit, over, straight down onto the entry.
        moved = np.flatnonzero(hops > 0)
        entry = st.points[self.first_pt[p0:p1][moved]] + offset
        last = out[:-1][moved] + hops[moved] - 1
        points[last] = entry
        points[last - 1] = np.column_stack([entry[:, :2], self.arrive[p0:p1][moved]])
        t3 = np.flatnonzero(hops == 3)
        before = p0 + t3 - 1  # the piece whose exit each of these travels leaves
        exit_ = st.points[self.first_pt[before] + self.seg_n[before]] + offset
        points[out[t3]] = np.column_stack([exit_[:, :2], self.rise[p0 + t3]])
        long = t3[self.long[p0 + t3]]
        pre[out[long]] = True
        post[out[long] + 2] = True
        # Strokes: the j-th segment of a piece ends its block's (hops + j)-th move.
        a_pt, seg_p, j = self._segment_index(p0, p1)
        dst = out[:-1][seg_p] + hops[seg_p] + j
        pos = self.pos[p0:p1][seg_p]
        seg = a_pt - pos
        del seg_p, j
        end = st.points[a_pt + 1] + offset
        points[dst] = end
        on_bed = (np.abs(st.points[a_pt, 2] + offset[2]) < 1e-9) & (np.abs(end[:, 2]) < 1e-9) & (st.kind[seg] == FLAT)
        del a_pt, end
        kind[dst] = np.where(on_bed, BOTTOM, st.kind[seg])
        flow[dst], speed[dst], retract[dst] = (st.at(name, seg, pos) for name in ("flow", "speed", "retract_after"))
        leaf_at[out[:-1] + hops] = st.rows[self.pos[p0:p1]]
        piece_at[out[:-1] + hops] = self.local[p0:p1]
        return Toolpath(points, kind, flow, speed, retract, leaf_at, piece_at, pre, post, np.zeros(3), offset)


_PER_MOVE = ("points", "kind", "flow", "speed", "retract_after", "leaf_at", "piece_at", "retract_before", "prime_after")


def build(grid, profile) -> Toolpath:
    """The whole path's moves at once (``Pieces.of`` filled), for tests, tools and the exports."""
    return Pieces.of(grid, profile).moves()


MOVES_PER_CHUNK = 50_000  # moves filled, formatted, written and audited at once: what the stage holds of the path
MOVES_PER_FLOOR = 2_000  # moves between two announced floors: the audit forgets what lies below each


def gcode_chunks(path: Pieces, grid, profile, moves: int = MOVES_PER_CHUNK) -> Iterator[str]:
    """The G-code text in print order, a chunk of ``moves`` moves at a time: the profile's
    start block, the moves, the end block (heaters off). Every ``MOVES_PER_FLOOR``-th move of
    the file opens with ``; floor Z``, the lowest position from there to the end: the audit
    holds the file to them, and forgets the material below (``arxeld.gcode.audit``). The text
    does not depend on ``moves``, only how much of the path is held at once."""
    t = profile.temperatures
    fill = {"hotend_c": f"{t.hotend_c:g}", "bed_c": f"{t.bed_c:g}"}
    start = profile.gcode.start.format(**fill).strip()
    end = profile.gcode.end.format(**fill).strip()
    per_mm = (profile.wire.line_width_mm / profile.filament.diameter_mm) ** 2
    flows = np.array([getattr(profile.flow_pct, k) for k in KINDS]) / 100.0
    speeds = np.array([getattr(profile.speeds_mm_s, k) for k in KINDS])
    w = profile.wire
    dwells = np.array([0.0, w.dwell_up_s, w.dwell_down_s, w.dwell_flat_s])
    r = w.retract_mm
    total = len(path)
    # The end block comes after every chunk: a profile's end may park low beside the part.
    end_low = replay(end, home=tuple(path.moves(total - 1, total).points[-1])).points[:, 2].min() if total else np.inf
    index, level = grid.leaves.index, grid.leaves.level
    yield "\n".join(["; arxeld spatial-printing G-code", start, "G92 E0", ""])
    e_before = 0.0
    # Everything per chunk, so that the stage holds only one chunk's moves beside the pieces:
    # the extrusion carries over, and the floors come from the chunk and the lowest after it.
    for a in range(0, total, moves):
        b = min(a + moves, total)
        tp = path.moves(a, b)
        pts = tp.points
        prev = np.vstack([tp.start[None], pts[:-1]])
        travel = tp.kind == TRAVEL
        k = np.where(travel, 0, tp.kind)
        de = np.where(travel, 0.0, np.linalg.norm(pts - prev, axis=1) * per_mm * flows[k] * tp.flow)
        e = np.cumsum(np.concatenate([[e_before], de]))[1:]
        feed = np.rint(np.where(travel, profile.speeds_mm_s.travel, speeds[k] * tp.speed) * 60).astype(np.int64)
        dwell_ms = np.rint(dwells[k] * ~travel * 1000).astype(int)
        retract_after = tp.retract_after & (r > 0)
        # A floor also covers where its move starts (the previous move's end).
        later = min(path.lowest_after(b), end_low)
        floor = np.minimum(np.minimum(np.minimum.accumulate(pts[::-1, 2])[::-1], prev[:, 2]), later)
        # A ``; floor`` every MOVES_PER_FLOOR-th move of the file, rounded down past the
        # text's 3 decimals, so that no printed position is below it.
        floor_z = np.full(b - a, np.nan)
        at = np.arange(-a % MOVES_PER_FLOOR, b - a, MOVES_PER_FLOOR)
        floor_z[at] = np.floor(floor[at] * 1000 - 1) / 1000
        leaf = np.maximum(tp.leaf_at, 0)
        fields = (travel, pts[:, 0], pts[:, 1], pts[:, 2], e, feed, floor_z, np.where(tp.leaf_at >= 0, index[leaf], -1),
                  level[leaf], tp.piece_at, tp.retract_before, dwell_ms, retract_after, tp.prime_after, r)
        yield text.move_lines(*fields).decode("ascii") if text.available() else _move_lines(*fields)
        e_before = float(e[-1])
    yield end + "\n"


def _move_lines(travel, x, y, z, e, feed, floor_z, arxel, level, piece, retract_before, dwell_ms, retract_after,
                prime_after, r: float) -> str:
    """``arxeld.gcode.text.move_lines`` in Python, where it was not built: one %-format a line
    (numpy's string functions format element by element too, and measured slower by an
    order of magnitude)."""
    rows = zip(travel.tolist(), x.tolist(), y.tolist(), z.tolist(), e.tolist(), feed.tolist())
    out = [("G0 X%.3f Y%.3f Z%.3f F%d" % (px, py, pz, f)) if t else ("G1 X%.3f Y%.3f Z%.3f E%.5f F%d" % (px, py, pz, pe, f))
           for t, px, py, pz, pe, f in rows]
    special = ~np.isnan(floor_z) | (arxel >= 0) | retract_before | (dwell_ms > 0) | retract_after | prime_after
    for j in np.flatnonzero(special).tolist():  # the lines with something before or after them
        before, after = [], []
        if not np.isnan(floor_z[j]):
            before.append("; floor %.3f" % floor_z[j])
        if arxel[j] >= 0:
            before.append("; arxel %d level %d piece %d" % (arxel[j], level[j], piece[j]))
        if retract_before[j]:
            before.append("G1 E%.5f F1800" % (e[j] - r))
        if dwell_ms[j] > 0:
            after.append("G4 P%d" % dwell_ms[j])
        if retract_after[j]:
            after += ["G1 E%.5f F1800" % (e[j] - r), "G1 E%.5f F1800" % e[j]]
        if prime_after[j]:
            after.append("G1 E%.5f F1800" % e[j])
        out[j] = "\n".join(before + [out[j]] + after)
    return "\n".join(out) + "\n" if out else ""


def gcode(path: Pieces, grid, profile) -> str:
    """The whole G-code text at once (``gcode_chunks`` joined), for tests and tools."""
    return "".join(gcode_chunks(path, grid, profile))
