"""The nozzle collision model: one implementation for the solver, the budget and the audit.

The hot end is a cone of half-angle θ (from vertical) on a flat tip of outer radius r, and a
cylinder of radius r + L·tan θ above the cone's height L. With the tip at p, a printed point q
is hit when it lies more than ``EPS_Z`` above p and closer to p's vertical axis than the
nozzle is wide at q's height::

    q.z - p.z > EPS_Z   and   |q.xy - p.xy| < r + min(q.z - p.z, L)·tan θ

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
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

EPS_Z = 0.001  # mm: a printed point must lie this far above the tip to count as above it
STEP_MM = 0.25  # sampling step along moves
PLAN_MARGIN_MM = 0.1  # extra tip radius while planning: covers sampling and the G-code's rounding


@dataclass(frozen=True)
class Nozzle:
    tip_radius: float
    tan_theta: float
    cone_length: float
    joint_radius: float

    @classmethod
    def from_profile(cls, profile, margin: float = 0.0) -> "Nozzle":
        n = profile.nozzle
        return cls(tip_radius=n.tip_outer_diameter_mm / 2 + margin,
                   tan_theta=math.tan(math.radians(n.cone_half_angle_deg)),
                   cone_length=n.cone_length_mm, joint_radius=n.joint_radius_mm)

    @property
    def reach(self) -> float:
        """How far sideways the hot end reaches: no point farther than this can be hit."""
        return self.tip_radius + self.cone_length * self.tan_theta


@dataclass
class Samples:
    """Points sampled along moves, each tagged with its move and that move's endpoints."""

    points: np.ndarray  # (n, 3)
    move: np.ndarray  # (n,) int: index of the move the point belongs to
    start: np.ndarray  # (n, 3): that move's start
    end: np.ndarray  # (n, 3): that move's end
    keep: np.ndarray | None = None  # indices into the samples these were taken from, if a subset


def sample_moves(starts: np.ndarray, ends: np.ndarray, step: float = STEP_MM, first_move: int = 0) -> Samples:
    """Sample the moves ``starts[i] -> ends[i]`` every ``step`` mm or less, both ends included."""
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
    length = np.linalg.norm(ends - starts, axis=1)
    count = np.maximum(1, np.ceil(length / step - 1e-9).astype(np.int64)) + 1
    move = np.repeat(np.arange(len(starts)), count)
    first = np.cumsum(count) - count
    t = (np.arange(len(move)) - first[move]) / (count[move] - 1)
    points = starts[move] + t[:, None] * (ends - starts)[move]
    return Samples(points, move + first_move, starts[move], ends[move])


def merge_collinear(points: np.ndarray, extruding: np.ndarray | None = None) -> np.ndarray:
    """Indices of the vertices where a polyline's strokes begin and end.

    Consecutive moves in the same direction (and, given ``extruding``, the same printing
    state) are one stroke: splitting a straight stroke for a change of speed or flow (ease-up)
    changes nothing the nozzle can hit.
    """
    seg = np.diff(points, axis=0)
    unit = seg / np.maximum(np.linalg.norm(seg, axis=1), 1e-12)[:, None]
    same = np.einsum("ij,ij->i", unit[1:], unit[:-1]) > 1 - 1e-9
    if extruding is not None:
        same &= extruding[1:] == extruding[:-1]
    return np.concatenate([[0], np.flatnonzero(~same) + 1, [len(points) - 1]])


def _lowest_on_verticals(tips: Samples, nozzle: Nozzle) -> Samples:
    """Drop tips of vertical moves that cannot hit anything a lower tip of the move misses.

    On a vertical move every tip has the same xy, and the lower the tip the larger both the
    height of a point above it and the nozzle's width there: the lowest tip hits all that
    any tip hits. Exemptions differ only inside ρ of the start (the attached strand), so one
    lowest tip is kept inside that ball and one outside. The result is exact, and the
    returned samples carry ``keep``, the indices of the kept tips in the original samples.
    """
    vertical = np.hypot(*(tips.end - tips.start)[:, :2].T) < 1e-9
    d = tips.points - tips.start
    near = np.einsum("ij,ij->i", d, d) < nozzle.joint_radius ** 2
    group = tips.move * 2 + near
    order = np.lexsort((tips.points[:, 2], group))
    first = np.concatenate([[True], group[order][1:] != group[order][:-1]])
    lowest = np.zeros(len(group), bool)
    lowest[order[first]] = True
    keep = np.flatnonzero(~vertical | lowest)
    if len(keep) == len(group):
        return tips
    out = Samples(tips.points[keep], tips.move[keep], tips.start[keep], tips.end[keep])
    out.keep = keep
    return out


def hit_pairs(nozzle: Nozzle, tips: Samples, printed: Samples, attached: np.ndarray | None = None,
              later_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The (tip, printed point) index pairs where the tip hits the point.

    Candidates come from a k-d tree over the xy plane (nothing beyond the reach can be hit).
    ``attached[i]`` is the move whose strand tip ``i`` is still attached to (or -1): that
    strand is exempt while the tip is within ρ of its move's start. With ``later_only`` a tip
    only meets points of moves before its own (one path checked against itself).
    """
    empty = np.zeros(0, np.int64)
    if len(tips.points) == 0 or len(printed.points) == 0:
        return empty, empty
    few = _lowest_on_verticals(tips, nozzle)
    # Only points above the lowest tip, and tips below the highest point, can meet.
    q_keep = np.flatnonzero(printed.points[:, 2] > few.points[:, 2].min() + EPS_Z)
    t_keep = np.flatnonzero(few.points[:, 2] < printed.points[:, 2].max() - EPS_Z)
    if len(q_keep) == 0 or len(t_keep) == 0:
        return empty, empty
    q = printed.points
    tree_q = cKDTree(q[q_keep, :2])
    tree_p = cKDTree(few.points[t_keep, :2])
    pairs = tree_p.sparse_distance_matrix(tree_q, nozzle.reach, output_type="ndarray")
    ti, qi = t_keep[pairs["i"]], q_keep[pairs["j"]]
    if few.keep is not None:
        ti = few.keep[ti]
    if later_only:
        keep = printed.move[qi] < tips.move[ti]
        ti, qi = ti[keep], qi[keep]
    p = tips.points[ti]
    dz = q[qi, 2] - p[:, 2]
    dxy = np.hypot(q[qi, 0] - p[:, 0], q[qi, 1] - p[:, 1])
    hit = (dz > EPS_Z) & (dxy < nozzle.tip_radius + np.minimum(dz, nozzle.cone_length) * nozzle.tan_theta)
    ti, qi = ti[hit], qi[hit]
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


def supported(nozzle: Nozzle, point: np.ndarray, printed: np.ndarray) -> np.ndarray:
    """For each point (n, 3): on the bed (z ≤ 0) or within ρ of a printed point (m, 3)."""
    point = np.atleast_2d(point)
    ok = point[:, 2] <= EPS_Z
    if len(printed) and not ok.all():
        d = point[:, None, :] - printed[None, :, :]
        ok |= (np.einsum("ijk,ijk->ij", d, d) < nozzle.joint_radius ** 2).any(axis=1)
    return ok
