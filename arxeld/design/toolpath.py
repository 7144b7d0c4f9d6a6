"""From a solved grid to spatial-printing G-code: one continuous path wherever shapes chain.

Leaves are walked in solved order; each shape's commanded strokes (``wire.commanded``) are
placed at the leaf, the object centred on the bed at the delta's origin with its lowest
floor on the bed. Where a leaf's entry is the previous leaf's exit the path continues;
elsewhere the nozzle retracts (beyond the profile's minimum travel), rises above everything
printed so far, moves over and comes straight down. The solver checked the arxel's entry,
the lowest point of that descent; the audit checks the whole travel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ArxelError
from ..geometry.nozzle import merge_collinear
from .grammar import KINDS
from .solver import chains, unit
from .wire import BOTTOM, FLAT, commanded

TRAVEL = -1


@dataclass
class Toolpath:
    points: np.ndarray  # (m, 3) positions after each move (printer frame, mm)
    kind: np.ndarray  # (m,) KINDS index, or TRAVEL
    flow: np.ndarray  # (m,) factor on the kind's flow
    speed: np.ndarray  # (m,) factor on the kind's speed
    retract_after: np.ndarray  # (m,) bool
    leaf_at: np.ndarray  # (m,) leaf whose strokes start at this move, else -1
    retract_before: np.ndarray  # (m,) bool: a travel that retracts first
    prime_after: np.ndarray  # (m,) bool: the end of that travel, which primes again
    start: np.ndarray  # (3,) where the first move starts
    offset: np.ndarray  # (3,) grid frame to printer frame


def build(grid, profile) -> Toolpath:
    leaves = grid.leaves
    order = np.argsort(leaves.fields["order"], kind="stable")
    sizes = grid.leaf_sizes()
    sr = leaves.fields["shape"].astype(np.int64) * 4 + leaves.fields["rotation"].astype(np.int64) // 90
    corners = grid.leaf_ijk() * sizes[:, None]
    lo, hi = corners.min(axis=0), (corners + sizes[:, None]).max(axis=0)
    offset = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    templates: dict[tuple[int, float], object] = {}
    wire = profile.wire
    pts, kind, flow, speed, retract, leaf_at, pre, post = [], [], [], [], [], [], [], []
    top = 0.0
    here = here_dir = None
    for leaf in order.tolist():  # one block of arrays per leaf; formatting is vectorised later
        key = (int(sr[leaf]), float(sizes[leaf]))
        if key not in templates:
            templates[key] = commanded(grid.grammar.shapes[key[0]] * key[1], wire)
        st = templates[key]
        p = st.points + corners[leaf] + offset
        first = merge_collinear(p)
        if here is None or not chains(here, here_dir, p[0], unit(p[first[1]] - p[0])):
            lift = max(top, here[2] if here is not None else 0.0) + profile.nozzle.clearance_mm
            hops = [p[0] if here is None else [here[0], here[1], lift], [p[0][0], p[0][1], lift], p[0]]
            if here is None:
                hops = [[p[0][0], p[0][1], lift], p[0]]
            hops = np.asarray(hops, float)
            dist = float(np.linalg.norm(np.diff(np.vstack([here if here is not None else hops[0], hops]), axis=0),
                                        axis=1).sum())
            long = here is not None and dist > wire.retract_min_travel_mm and wire.retract_mm > 0
            n = len(hops)
            pts.append(hops), kind.append(np.full(n, TRAVEL)), flow.append(np.zeros(n)), speed.append(np.ones(n))
            retract.append(np.zeros(n, bool)), leaf_at.append(np.full(n, -1))
            pre.append(np.arange(n) == 0 if long else np.zeros(n, bool))
            post.append(np.arange(n) == n - 1 if long else np.zeros(n, bool))
        k = st.kind.astype(np.int64).copy()
        on_bed = (np.abs(p[:-1, 2]) < 1e-9) & (np.abs(p[1:, 2]) < 1e-9) & (k == FLAT)
        k[on_bed] = BOTTOM
        pts.append(p[1:]), kind.append(k), flow.append(st.flow), speed.append(st.speed)
        retract.append(st.retract_after)
        la = np.full(len(k), -1)
        la[0] = leaf
        leaf_at.append(la), pre.append(np.zeros(len(k), bool)), post.append(np.zeros(len(k), bool))
        top = max(top, float(p[:, 2].max()))
        here, here_dir = p[-1], unit(p[-1] - p[first[-2]])
    if not pts:
        none = np.zeros(0, bool)
        return Toolpath(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), none,
                        np.zeros(0, np.int64), none, none, np.zeros(3), offset)
    return Toolpath(np.concatenate(pts), np.concatenate(kind), np.concatenate(flow), np.concatenate(speed),
                    np.concatenate(retract), np.concatenate(leaf_at), np.concatenate(pre), np.concatenate(post),
                    np.concatenate(pts)[0].copy(), offset)


def check_volume(tp: Toolpath, grid, profile, job_file, scale: float) -> None:
    """Fail before writing G-code when a position leaves the delta's cylinder, suggesting the
    largest ``scale`` that fits for sure: at scale s the grid spans at most extent·s + R per
    axis (whole cells), and travel rises ``clearance`` above the top."""
    m = profile.machine
    if len(tp.points) == 0:
        return
    radius = float(np.hypot(tp.points[:, 0], tp.points[:, 1]).max())
    height = float(tp.points[:, 2].max())
    if radius <= m.build_radius_mm and height <= m.build_height_mm:
        return
    unit = np.asarray(grid.info["mesh"]["extents_mm"], dtype=np.float64) / scale  # extents at scale 1
    r, lift = grid.resolution_mm, profile.nozzle.clearance_mm

    def fits(s: float) -> bool:
        span = unit * s + r
        return bool(np.hypot(span[0], span[1]) / 2 <= m.build_radius_mm and span[2] + lift <= m.build_height_mm)

    lo, hi = 0.0, scale
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    fix = f"use scale: {np.floor(lo * 1e4) / 1e4:.4g} or less, or a larger printer profile" if lo > 0 else \
        "the resolution alone is larger than the build volume: use a smaller resolution or a larger printer"
    over = max(radius / m.build_radius_mm, height / m.build_height_mm)
    raise ArxelError(job_file, "scale", f"the toolpath reaches {radius:.1f} mm from the centre and {height:.1f} mm "
                     f"high, outside the build volume (radius {m.build_radius_mm:g}, height {m.build_height_mm:g} mm) "
                     f"by {(over - 1) * 100:.1f} %", fix)


def gcode(tp: Toolpath, grid, profile) -> str:
    """The G-code text: the profile's start block, the moves, the end block (heaters off)."""
    t = profile.temperatures
    fill = {"hotend_c": f"{t.hotend_c:g}", "bed_c": f"{t.bed_c:g}"}
    start = profile.gcode.start.format(**fill).strip()
    end = profile.gcode.end.format(**fill).strip()
    per_mm = (profile.wire.line_width_mm / profile.filament.diameter_mm) ** 2
    flows = np.array([getattr(profile.flow_pct, k) for k in KINDS]) / 100.0
    speeds = np.array([getattr(profile.speeds_mm_s, k) for k in KINDS])
    prev = np.vstack([tp.start[None], tp.points[:-1]])
    length = np.linalg.norm(tp.points - prev, axis=1)
    travel = tp.kind == TRAVEL
    k = np.where(travel, 0, tp.kind)
    de = np.where(travel, 0.0, length * per_mm * flows[k] * tp.flow)
    e = np.cumsum(de)
    feed = np.where(travel, profile.speeds_mm_s.travel, speeds[k] * tp.speed) * 60
    # The numbers are arrays; the text is one %-format per line. numpy's string functions
    # format element by element too, and measured slower by an order of magnitude.
    w = profile.wire
    dwell_ms = np.rint(np.array([0.0, w.dwell_up_s, w.dwell_down_s, w.dwell_flat_s])[k] * ~travel * 1000).astype(int)
    r = w.retract_mm
    retract_after = tp.retract_after & (r > 0)
    special = np.flatnonzero((dwell_ms > 0) | retract_after | tp.retract_before | tp.prime_after | (tp.leaf_at >= 0))
    rows = zip(tp.points[:, 0].tolist(), tp.points[:, 1].tolist(), tp.points[:, 2].tolist(), e.tolist(),
               np.rint(feed).astype(np.int64).tolist())
    out = [("G0 X%.3f Y%.3f Z%.3f F%d" % (x, y, z, f)) if t else ("G1 X%.3f Y%.3f Z%.3f E%.5f F%d" % (x, y, z, ee, f))
           for t, (x, y, z, ee, f) in zip(travel.tolist(), rows)]
    index, level = grid.leaves.index, grid.leaves.level
    for i in special.tolist():  # the few lines with something before or after them
        before, after = [], []
        if tp.leaf_at[i] >= 0:
            before.append("; arxel %d level %d" % (index[tp.leaf_at[i]], level[tp.leaf_at[i]]))
        if tp.retract_before[i]:
            before.append("G1 E%.5f F1800" % (e[i] - r))
        if dwell_ms[i] > 0:
            after.append("G4 P%d" % dwell_ms[i])
        if retract_after[i]:
            after += ["G1 E%.5f F1800" % (e[i] - r), "G1 E%.5f F1800" % e[i]]
        if tp.prime_after[i]:
            after.append("G1 E%.5f F1800" % e[i])
        out[i] = "\n".join(before + [out[i]] + after)
    return "\n".join(["; arxeld spatial-printing G-code", start, "G92 E0", *out, end, ""])
