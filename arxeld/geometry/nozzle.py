"""The hot-end collision model: one implementation for the solver, the budget and the audit.

The hot end, with its tip at p, is three solids (DESIGN.md, "The hot end"):

* the tip, a flat disc of outer radius r;
* the cone of half-angle θ (from vertical) above it, up to the nozzle length L: Cura's
  "Nozzle Length", the height of the lowest part of the print head above the tip;
* the print head above L: heater block, fan duct and effector, whose footprint is a polygon
  around the nozzle (Cura's ``machine_head_with_fans_polygon``), never narrower than the
  cone's top.

Printed material is a strand of width w around its sampled centre line, so a printed point
q is hit when its strand reaches above the tip and into the hot end's outline there::

    dz = q.z - p.z > -w/2   and   |q.xy - p.xy| < r + w/2 + max(dz, 0)·tan θ      (dz ≤ L)
    dz > L                 and   q.xy - p.xy inside the head's footprint (or the cone's top)

A move is the straight motion between two points, printing or not. Its nozzle positions are
checked against everything printed by earlier moves, with two exemptions that let strokes
meet at nodes:

* printed points within the joint radius ρ of the move's start or end (a stroke may touch
  the nodes it leaves and reaches);
* while the tip is within ρ of the move's start, the strand of the move just before it,
  when that move printed and ended there (the strand is still attached to the tip; without
  this, no move could follow a DOWN stroke, whose strand rises from the tip at its end).

An extruding move is *supported* when it starts on the bed or within ρ of printed material.

Paths are sampled: nozzle positions and printed points every ``step`` mm along each move,
endpoints included. Planning uses ``margin`` mm on the tip radius so that the emitted
G-code, resampled and rounded by the audit, stays clean under the exact numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from . import kernel

EPS_Z = 0.001  # mm: what "above" means where the strand has no width (tests of the bare model)
STEP_MM = 0.25  # sampling step along moves
PLAN_MARGIN_MM = 0.1  # extra tip radius while planning: covers sampling and the G-code's rounding
TEXT_MM = 0.002  # how far the G-code's 3 decimals may move two points apart (√3 × 0.001, rounded up)
SLACK_MM = 1e-6  # how much wider than the exact test the searches' windows are (as in _hits.c)
MAX_STEPS = 400_000  # samples of one move at most (100 km at STEP_MM): a far position is already a finding
SLICE_MM = 1.6  # height of the slices of the cone that hit_pairs searches one at a time (measured: 1 to 4 mm alike)


@dataclass(frozen=True)
class Nozzle:
    tip_radius: float
    tan_theta: float
    cone_length: float
    joint_radius: float
    strand: float = 0.0  # half the line width: a strand whose centre is this far below the tip still touches it
    head: tuple[tuple[float, float], ...] = ()  # footprint polygon around the nozzle (mm), () for none

    @classmethod
    def from_profile(cls, profile, margin: float = 0.0) -> "Nozzle":
        n = profile.nozzle
        return cls(tip_radius=n.tip_outer_diameter_mm / 2 + margin,
                   tan_theta=math.tan(math.radians(n.cone_half_angle_deg)),
                   cone_length=n.cone_length_mm, joint_radius=n.joint_radius_mm,
                   strand=profile.wire.line_width_mm / 2,
                   head=tuple((float(x), float(y)) for x, y in n.head_polygon_mm))

    def as_written(self) -> "Nozzle":
        """This model with the ball of ρ that a stroke's ends exempt shrunk by ``TEXT_MM``:
        for a check of planned strokes that must hold in the written G-code, where a point
        just inside ρ of a stroke's end may land just outside it (a knot exactly ρ deep
        passed the planner's check and failed the audit: found by a reviewer). Never below
        nothing: the searches square the radius, so a negative one would exempt a ball."""
        return replace(self, joint_radius=max(self.joint_radius - TEXT_MM, 0.0))

    @property
    def reach(self) -> float:
        """How far sideways the cone reaches: nothing farther can be hit by the tip or cone."""
        return self.tip_radius + self.strand + self.cone_length * self.tan_theta

    @property
    def head_reach(self) -> float:
        """How far sideways the head reaches above the nozzle length (at least the cone's top)."""
        far = max((math.hypot(x, y) for x, y in self.head), default=0.0)
        return max(far + self.strand, self.reach)

    def bounds(self, dz: float | None) -> tuple[float, float, float, float]:
        """Sideways bounds (x0, y0, x1, y1) of the offsets of printed points that the cone, up
        to ``dz`` above the tip, or the head (``dz`` None) can hit: the cone's width there, or
        the footprint and the cone's top, with half a strand around them."""
        if dz is not None:
            r = self.tip_radius + self.strand + max(dz, 0.0) * self.tan_theta
            return (-r, -r, r, r)
        r = self.reach
        if len(self.head) < 3:
            return (-self.head_reach, -self.head_reach, self.head_reach, self.head_reach)
        xs, ys = [x for x, _ in self.head] + [-r, r], [y for _, y in self.head] + [-r, r]
        w = self.strand
        return (min(xs) - w, min(ys) - w, max(xs) + w, max(ys) + w)

    def _under_head(self, dxy: np.ndarray) -> np.ndarray:
        """Whether offsets (k, 2) of printed points from the tip lie under the head: inside its
        footprint polygon (even-odd crossings, vectorised per edge) or the cone's top disc."""
        inside = np.hypot(dxy[:, 0], dxy[:, 1]) < self.reach
        if len(self.head) >= 3:
            poly = np.asarray(self.head)
            x, y = dxy[:, 0], dxy[:, 1]
            cross = np.zeros(len(dxy), bool)
            for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0)):
                if y0 == y1:
                    continue
                spans = (y0 > y) != (y1 > y)
                at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
                cross ^= spans & (x < at)
            inside |= cross
        return inside


@dataclass
class Samples:
    """Points sampled along moves, each tagged with its move and that move's endpoints."""

    points: np.ndarray  # (n, 3)
    move: np.ndarray  # (n,) int: index of the move the point belongs to
    start: np.ndarray  # (n, 3): that move's start
    end: np.ndarray  # (n, 3): that move's end


def sample_moves(starts: np.ndarray, ends: np.ndarray, step: float = STEP_MM, first_move: int = 0) -> Samples:
    """Sample the moves ``starts[i] -> ends[i]`` every ``step`` mm or less, both ends included
    (at most ``MAX_STEPS`` steps: a hostile file's move to the far end of the number line is
    checked at its ends and sparsely between, not sampled into all memory)."""
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
    length = np.linalg.norm(ends - starts, axis=1)
    with np.errstate(invalid="ignore"):  # a NaN length casts to the smallest integer: 2 samples, as in _hits.c
        count = np.maximum(1, np.minimum(np.ceil(length / step - 1e-9), MAX_STEPS).astype(np.int64)) + 1
    move = np.repeat(np.arange(len(starts)), count)
    first = np.cumsum(count) - count
    t = (np.arange(len(move)) - first[move]) / (count[move] - 1)
    points = starts[move] + t[:, None] * (ends - starts)[move]
    return Samples(points, move + first_move, starts[move], ends[move])


def same_direction(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Whether each move of ``u`` and the one of ``v`` after it ((k, 3) each) run in one
    direction: the audit reads two such moves as one stroke (``merge_collinear``)."""
    with np.errstate(invalid="ignore"):  # a move to or from a position that is not a number is a stroke alone
        unit_u = u / np.maximum(np.linalg.norm(u, axis=1), 1e-12)[:, None]
        unit_v = v / np.maximum(np.linalg.norm(v, axis=1), 1e-12)[:, None]
        return np.einsum("ij,ij->i", unit_v, unit_u) > 1 - 1e-9


def merge_collinear(points: np.ndarray, extruding: np.ndarray | None = None) -> np.ndarray:
    """Indices of the vertices where a polyline's strokes begin and end.

    Consecutive moves in the same direction (and, given ``extruding``, the same printing
    state) are one stroke: splitting a straight stroke for a change of speed or flow (ease-up)
    changes nothing the nozzle can hit.
    """
    seg = np.diff(points, axis=0)
    same = same_direction(seg[:-1], seg[1:])
    if extruding is not None:
        same &= extruding[1:] == extruding[:-1]
    return np.concatenate([[0], np.flatnonzero(~same) + 1, [len(points) - 1]])


def strand_ends(strand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first and the last segment of each strand (each run of one id in ``strand``)."""
    cut = strand[1:] != strand[:-1]
    return np.flatnonzero(np.concatenate([[True], cut])), np.flatnonzero(np.concatenate([cut, [True]]))


def strand_moves(starts: np.ndarray, ends: np.ndarray,
                 strand: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The nozzle's moves along strands that each print after a travel, as a check of them
    against material printed before must search them: (starts, ends, strand of each, how
    many of them, first, are strokes).

    First the strokes as the audit cuts them (``strand_strokes``), then a move that stays at
    each strand's entry (the descent onto it) and one that stays at its exit (the rise off
    it). A vertical move meets nothing its lowest position does not (the cone and the head
    rise with the tip), and exempts the balls of ρ round its two ends; a move that stays put
    exempts only its own ball, so it meets all that the descent, or a rise of any height,
    may meet (a rise is not as clear as the stroke it leaves: the stroke also exempts what
    lies within ρ of its start)."""
    first_seg, last_seg = strand_strokes(starts, ends, strand)
    entry, exit_ = strand_ends(strand)
    stays = (entry, exit_)  # the descents onto the entries, the rises off the exits
    stay = np.concatenate([starts[stays[0]], ends[stays[1]]])
    return (np.concatenate([starts[first_seg], stay]), np.concatenate([ends[last_seg], stay]),
            np.concatenate([strand[first_seg], strand[stays[0]], strand[stays[1]]]), len(first_seg))


def strand_strokes(starts: np.ndarray, ends: np.ndarray, strand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The strokes the audit reads from printed segments: (first, last) segment of each.

    The segments are in print order and each ``strand`` (a run of one id) is one polyline,
    every segment starting where the one before it ended; between strands the G-code
    travels, so no stroke runs from one into the next. Within a strand the moves are cut
    as ``merge_collinear`` cuts them, so a check of these strokes has the audit's
    exemptions (a stroke's ends), not the segments' finer ones.
    """
    if len(starts) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    opens = np.concatenate([[True], strand[1:] != strand[:-1]])  # the segment that starts a strand
    at_b = np.arange(len(starts)) + np.cumsum(opens)  # where each segment's end goes in the polyline
    pts = np.empty((len(starts) + int(opens.sum()), 3))
    pts[at_b], pts[at_b[opens] - 1] = ends, starts[opens]
    prints = np.ones(len(pts) - 1, bool)
    prints[at_b[opens][1:] - 2] = False  # the travels between strands
    cut = merge_collinear(pts, prints)
    first, last = cut[:-1][prints[cut[:-1]]], cut[1:][prints[cut[:-1]]]  # each stroke's first and last point
    seg_at = np.zeros(len(pts), np.int64)
    seg_at[at_b] = np.arange(len(starts))
    return seg_at[first + 1], seg_at[last]


def _lowest_on_verticals(tips: Samples, nozzle: Nozzle) -> np.ndarray:
    """The tips worth searching: all but those of vertical moves that cannot hit anything a
    lower tip of the move misses.

    On a vertical move every tip has the same xy, and the lower the tip the larger both the
    height of a point above it and the nozzle's width there: the lowest tip hits all that
    any tip hits. Exemptions differ only inside ρ of the start (the attached strand), so one
    lowest tip is kept inside that ball and one outside. The result is exact: the indices
    of the kept tips, in order.
    """
    vertical = np.flatnonzero(np.hypot(*(tips.end - tips.start)[:, :2].T) < 1e-9)
    if len(vertical) == 0:
        return np.arange(len(tips.points))
    d = tips.points[vertical] - tips.start[vertical]
    near = np.einsum("ij,ij->i", d, d) < nozzle.joint_radius ** 2
    group = tips.move[vertical] * 2 + near
    order = np.lexsort((tips.points[vertical, 2], group))
    first = np.concatenate([[True], group[order][1:] != group[order][:-1]])
    lowest = np.ones(len(tips.points), bool)  # every tip not on a vertical move, and the lowest of each group
    lowest[vertical[order[~first]]] = False
    return np.flatnonzero(lowest)


def _in_boxes(tips: np.ndarray, points: np.ndarray, bounds: tuple[float, float, float, float], z_lo: float,
              z_hi: float, times: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The (tip, point) index pairs with the point's offset from the tip inside the box
    ``bounds`` (x0, y0, x1, y1) sideways and ``[z_lo, z_hi]`` in height, and, given
    ``times = (tip_time, point_time)`` in whole numbers, with the point's time before the
    tip's: one k-d tree query in the Chebyshev norm, each axis scaled so that the box is the
    unit cube around its centre (time is a fourth axis, its window as long as the times span)."""
    x0, y0, x1, y1 = bounds
    centre = [(x0 + x1) / 2, (y0 + y1) / 2, (z_lo + z_hi) / 2]
    half = [(x1 - x0) / 2, (y1 - y0) / 2, max((z_hi - z_lo) / 2, 1e-9)]
    if times is not None:
        tip_time, point_time = (np.asarray(t, dtype=np.float64)[:, None] for t in times)
        span = max(float(tip_time.max() - point_time.min()), 1.0)
        centre.append(-(span + 0.5) / 2)  # the window [t - span, t - 0.5]
        half.append((span - 0.5) / 2)
        tips, points = np.hstack([tips, tip_time]), np.hstack([points, point_time])
    c, h = np.array(centre), np.array(half) * (1 + 1e-9) + 1e-12
    # Midpoint splits: quicker to build, as quick to search; leaves of 32 points: the search
    # spends less time between nodes (measured on a planned G-code: a fifth quicker than 16).
    fast = {"balanced_tree": False, "compact_nodes": False, "leafsize": 32}
    return cKDTree((tips + c) / h, **fast).sparse_distance_matrix(cKDTree(points / h, **fast), 1.0, p=np.inf,
                                                                  output_type="ndarray")


def hit_pairs(nozzle: Nozzle, tips: Samples, printed: Samples, attached: np.ndarray | None = None,
              later_only: bool = False, order: tuple[np.ndarray, np.ndarray] | None = None,
              blocks: int = 16, compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The (tip, printed point) index pairs where the hot end at the tip hits the point.

    Candidates come from one 3-D k-d tree query per part of the hot end: for each tip, the
    points in a box around it, as wide as that part's outline and as tall as the heights it
    can meet (up to L above the tip for the cone, above L for the head). Nothing outside
    the box can be hit; inside it the exact outline decides. ``attached[i]`` is the move
    whose strand tip ``i`` is still attached to (or -1): that strand is exempt while the tip
    is within ρ of its move's start. With ``later_only`` a tip only meets points printed
    before it: of moves before its own (time is then a fourth axis of the box), or, given
    ``order = (tip_time, printed_time)``, of an earlier time (pieces of two arxels
    interleaved slab by slab). Then tips are searched in ``blocks`` runs of time, each
    against what was printed before the run ends: material printed later (the slabs above)
    never enters the search, which matters for the head's wide reach.

    The search runs compiled (``arxeld.geometry.kernel``) where that was built, unless
    ``compiled`` is false; both searches give the same pairs, in any order.
    """
    empty = np.zeros(0, np.int64)
    if len(tips.points) == 0 or len(printed.points) == 0:
        return empty, empty
    kept = _lowest_on_verticals(tips, nozzle)
    above = EPS_Z - nozzle.strand  # a point's height over the tip from which its strand touches the tip
    if compiled and kernel.available():
        tip_time, q_time = (tips.move[kept], printed.move) if order is None else (order[0][kept], order[1])
        ti, qi = kernel.search(nozzle, above, tips.points[kept], tips.start[kept], tips.end[kept], tip_time,
                               None if attached is None else attached[kept], printed.points, q_time,
                               printed.move, later_only)
        return kept[ti], qi
    few = tips.points[kept]
    q = printed.points
    # Moves are whole numbers, so "printed before the tip" is a fourth axis of the search
    # (``_in_boxes``): a tip never meets the points of its own move or of later ones.
    by_move = later_only and order is None
    if later_only and not by_move:
        tip_time, q_time = order[0][kept], order[1]
        by_time = np.argsort(tip_time, kind="stable")
        q_by_time = np.argsort(q_time, kind="stable")
        runs = np.array_split(by_time, min(blocks, len(by_time)))
    else:
        runs = [np.arange(len(kept))]
    # The cone in slices 1 mm tall, each searched as wide as the cone is at its top (a box
    # around the whole cone holds about three times the points it can hit); then the head.
    edges = np.linspace(above, nozzle.cone_length, max(1, math.ceil((nozzle.cone_length - above) / SLICE_MM)) + 1)
    parts = [(lo, hi, True) for lo, hi in zip(edges[:-1], edges[1:])] + [(nozzle.cone_length, None, False)]
    found_t, found_q = [], []
    for run in runs:
        if later_only and not by_move:
            latest = tip_time[run].max()
            q_run = q_by_time[:np.searchsorted(q_time[q_by_time], latest, "left")]
        else:
            q_run = np.arange(len(q))
        if len(q_run) == 0:
            continue
        tz = few[run, 2]
        qz = q[q_run, 2]
        # The cone (dz ≤ L), then the head (dz > L): only points above the lowest tip, and
        # tips below the highest point, by that much can meet; among those, each tip meets
        # the points in its own box: the outline's xy bounds and its window of heights.
        for lift, top, cone in parts:
            # A hair wider than the exact test below, which alone decides: "q - p > lift" and
            # "q > p + lift" round differently at the threshold.
            q_keep = q_run[qz > tz.min() + lift - SLACK_MM]
            t_keep = run[tz < qz.max() - lift + SLACK_MM]
            if len(q_keep) == 0 or len(t_keep) == 0:
                continue
            if not cone:
                top = q[q_keep, 2].max() - few[t_keep, 2].min()
            times = (tips.move[kept[t_keep]], printed.move[q_keep]) if by_move else None
            pairs = _in_boxes(few[t_keep], q[q_keep], nozzle.bounds(top if cone else None), lift, top, times)
            ti, qi = kept[t_keep[pairs["i"]]], q_keep[pairs["j"]]
            p = tips.points[ti]
            dz = q[qi, 2] - p[:, 2]
            dxy = q[qi, :2] - p[:, :2]
            if cone:
                hit = (dz > lift) & (dz <= top) & (np.hypot(dxy[:, 0], dxy[:, 1]) < nozzle.tip_radius + nozzle.strand
                                                   + np.maximum(dz, 0) * nozzle.tan_theta)
            else:
                hit = dz > nozzle.cone_length
                hit[hit] = nozzle._under_head(dxy[hit])
            found_t.append(ti[hit]), found_q.append(qi[hit])
    if not found_t:
        return empty, empty
    ti, qi = np.concatenate(found_t), np.concatenate(found_q)
    if later_only:
        keep = (printed.move[qi] < tips.move[ti]) if order is None else (order[1][qi] < order[0][ti])
        ti, qi = ti[keep], qi[keep]
    rho2 = nozzle.joint_radius ** 2
    for ends in (tips.start, tips.end):
        d = q[qi] - ends[ti]
        keep = np.einsum("ij,ij->i", d, d) >= rho2
        ti, qi = ti[keep], qi[keep]
    if attached is not None:
        d = tips.points[ti] - tips.start[ti]
        near_start = np.einsum("ij,ij->i", d, d) < rho2
        keep = ~(near_start & (printed.move[qi] == attached[ti]))
        ti, qi = ti[keep], qi[keep]
    return ti, qi


def move_hits(nozzle: Nozzle, starts: np.ndarray, ends: np.ndarray, time: np.ndarray, printed: Samples,
              printed_time: np.ndarray, attached: np.ndarray | None = None, later_only: bool = True,
              compiled: bool = True,
              groups: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``hit_pairs`` for the moves ``starts[i] -> ends[i]``, sampled by ``sample_moves``:
    (move, sample, printed point) index triples, sample ``k`` of move ``i`` being
    ``sample_moves`` position ``k`` along it. ``time[i]`` is move ``i``'s time against
    ``printed_time`` (with ``later_only``, a move meets only points of an earlier time), and
    ``attached[i]`` the printed move whose strand it leaves (or -1). With ``groups`` (one per
    move, one per printed point) a move never meets a point of its own group: a search of
    many parts at once, each against the others only. Compiled, the samples are never made:
    the C search walks each move's positions itself (and skips a group's points unseen)."""
    if compiled and kernel.available():
        return kernel.move_hits(nozzle, EPS_Z - nozzle.strand, starts, ends, time, attached, STEP_MM,
                                printed.points, printed_time, printed.move, later_only, groups)
    tips = sample_moves(starts, ends)
    ti, qi = hit_pairs(nozzle, tips, printed, attached=None if attached is None else attached[tips.move],
                       later_only=later_only, order=(np.asarray(time, np.float64)[tips.move], printed_time),
                       compiled=False)
    move = tips.move[ti]
    if groups is not None:
        other = np.asarray(groups[0])[move] != np.asarray(groups[1])[qi]
        move, ti, qi = move[other], ti[other], qi[other]
    return move, ti - np.searchsorted(tips.move, move), qi


def supported_starts(starts: np.ndarray, s_time: np.ndarray, points: np.ndarray, p_time: np.ndarray,
                     radius: float, compiled: bool = True) -> np.ndarray:
    """Whether each start (k, 3) has a printed point of an earlier time at most ``radius``
    away: the support rule, with ``radius`` just under ρ. Compiled where that was built."""
    if len(starts) == 0 or len(points) == 0:
        return np.zeros(len(starts), bool)
    if compiled and kernel.available():
        return kernel.supported(starts, s_time, points, p_time, radius)
    supported = np.zeros(len(starts), bool)
    # Only the points in the starts' box, grown by the radius, can be that close.
    near = np.flatnonzero(np.all((points >= starts.min(axis=0) - radius) & (points <= starts.max(axis=0) + radius),
                                 axis=1))
    if len(near):
        fast = {"balanced_tree": False, "compact_nodes": False}
        pairs = cKDTree(starts, **fast).sparse_distance_matrix(cKDTree(points[near], **fast), radius,
                                                               output_type="ndarray")
        earlier = p_time[near[pairs["j"]]] < s_time[pairs["i"]]
        supported[pairs["i"][earlier]] = True
    return supported
