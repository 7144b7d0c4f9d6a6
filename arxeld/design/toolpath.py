"""From a solved grid to spatial-printing G-code: one continuous path wherever shapes chain.

Leaves are walked in solved order; each shape's commanded strokes (``wire.commanded``) are
placed at the leaf, the object centred on the bed at the delta's origin with its lowest
floor on the bed. Where a leaf's entry is the previous leaf's exit the path continues;
elsewhere the nozzle retracts (beyond the profile's minimum travel), rises above everything
printed so far, moves over and comes straight down (the solver proved that descent clear).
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


def check_volume(tp: Toolpath, profile, job_file, scale: float) -> None:
    """Fail before writing G-code when a position leaves the delta's cylinder."""
    m = profile.machine
    if len(tp.points) == 0:
        return
    radius = float(np.hypot(tp.points[:, 0], tp.points[:, 1]).max())
    height = float(tp.points[:, 2].max())
    over = max(radius / m.build_radius_mm, height / m.build_height_mm)
    if over > 1.0:
        fits = scale / over * 0.99
        raise ArxelError(job_file, "scale", f"the toolpath reaches {radius:.1f} mm from the centre and {height:.1f} mm "
                         f"high, outside the build volume (radius {m.build_radius_mm:g}, height "
                         f"{m.build_height_mm:g} mm) by {(over - 1) * 100:.1f} %",
                         f"use scale: {fits:.4g} or less, or a larger printer profile")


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
    x = np.char.mod("%.3f", tp.points[:, 0])
    y = np.char.mod("%.3f", tp.points[:, 1])
    z = np.char.mod("%.3f", tp.points[:, 2])
    head = np.where(travel, "G0 X", "G1 X")
    body = np.char.add(np.char.add(np.char.add(np.char.add(head, x), " Y"), y), np.char.add(" Z", z))
    ecol = np.where(travel, "", np.char.add(" E", np.char.mod("%.5f", e)))
    feed_col = np.char.add(" F", np.char.mod("%d", np.rint(feed).astype(np.int64)))
    out = np.char.add(np.char.add(body, ecol), feed_col).astype(object)
    w = profile.wire
    dwell = np.array([0.0, w.dwell_up_s, w.dwell_down_s, w.dwell_flat_s])[k] * ~travel
    out += np.where(dwell > 0, np.char.add("\nG4 P", np.char.mod("%d", np.rint(dwell * 1000).astype(np.int64))), "")
    r = w.retract_mm
    e_text = np.char.mod("%.5f", e)
    back_text = np.char.mod("%.5f", e - r)
    retract = np.char.add(np.char.add("G1 E", back_text), " F1800")
    prime = np.char.add(np.char.add("G1 E", e_text), " F1800")
    out += np.where(tp.retract_after & (r > 0), np.char.add(np.char.add("\n", retract), np.char.add("\n", prime)), "")
    out = np.where(tp.retract_before, np.char.add(retract, "\n"), "").astype(object) + out
    out += np.where(tp.prime_after, np.char.add("\n", prime), "")
    has = tp.leaf_at >= 0
    comment = np.full(len(out), "", dtype=object)
    leaf = tp.leaf_at[has]
    comment[has] = np.char.add(np.char.add("; arxel ", np.char.mod("%d", grid.leaves.index[leaf])),
                               np.char.add(" level ", np.char.add(np.char.mod("%d", grid.leaves.level[leaf]), "\n")))
    out = comment + out
    return "\n".join(["; arxeld spatial-printing G-code", start, "G92 E0", *out.tolist(), end, ""])
