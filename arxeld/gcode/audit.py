"""``arxelctl audit``: replay G-code and check it against the nozzle model.

It reads only G-code and a profile, never a grid, so it checks the planner independently
of the planner's own bookkeeping. Supported: G0/G1 (X Y Z E F), G92, G90/G91, M82/M83;
other commands are passed over. Consecutive moves in one direction and one printing state
are one stroke (see ``arxeld.geometry.nozzle``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.nozzle import EPS_Z, Nozzle, hit_pairs, merge_collinear, sample_moves

_WORD = re.compile(r"([A-Z])([-+]?\d*\.?\d+)")


@dataclass
class Replay:
    """Positions after each motion command, with its line number and whether it printed."""

    points: np.ndarray  # (m + 1, 3): the start, then the position after each move
    extruding: np.ndarray  # (m,) bool
    line: np.ndarray  # (m,) 1-based line number of each move
    extruded_mm: float = 0.0
    travel_mm: float = 0.0
    printed_mm: float = 0.0
    retracts: int = 0
    feed: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (m,) mm/s
    dwell_s: float = 0.0


def replay(text: str) -> Replay:
    pos = np.zeros(3)
    e = 0.0
    f = 0.0
    absolute, e_absolute = True, True
    points, extruding, lines, feeds = [pos.copy()], [], [], []
    extruded = 0.0
    retracts = 0
    dwell = 0.0
    for n, raw in enumerate(text.splitlines(), 1):
        code = raw.split(";", 1)[0].strip().upper()
        if not code:
            continue
        head, _, rest = code.partition(" ")
        words = {k: float(v) for k, v in _WORD.findall(rest)}
        if head in ("G0", "G1", "G00", "G01"):
            new = pos.copy()
            for i, k in enumerate("XYZ"):
                if k in words:
                    new[i] = words[k] if absolute else pos[i] + words[k]
            f = words.get("F", f * 60) / 60 if "F" in words else f
            de = 0.0
            if "E" in words:
                de = words["E"] - e if e_absolute else words["E"]
                e = words["E"] if e_absolute else e + words["E"]
            if np.allclose(new, pos):
                if de < 0:
                    retracts += 1
                continue
            extruding.append(de > 1e-9)
            extruded += max(de, 0.0)
            points.append(new)
            lines.append(n)
            feeds.append(f)
            pos = new
        elif head == "G92":
            if "E" in words:
                e = words["E"]
            for i, k in enumerate("XYZ"):
                if k in words:
                    pos[i] = words[k]
        elif head == "G90":
            absolute = True
        elif head == "G91":
            absolute = False
        elif head == "M82":
            e_absolute = True
        elif head == "M83":
            e_absolute = False
        elif head == "G4":
            dwell += words.get("P", 0.0) / 1000.0 + words.get("S", 0.0)
    pts = np.array(points)
    ext = np.array(extruding, dtype=bool)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1) if len(pts) > 1 else np.zeros(0)
    return Replay(pts, ext, np.array(lines, dtype=np.int64), extruded, float(seg[~ext].sum()),
                  float(seg[ext].sum()), retracts, np.array(feeds), dwell)


@dataclass
class Finding:
    kind: str  # collision | floating | outside
    line: int
    detail: str


def audit(text: str, profile, limit: int = 1000) -> tuple[Replay, list[Finding]]:
    """Replay ``text`` and list collisions, unsupported extruding strokes and positions
    outside the build volume, each with its line number (at most ``limit`` of each kind)."""
    rp = replay(text)
    findings: list[Finding] = []
    m = profile.machine
    if len(rp.points) > 1:
        moved = rp.points[1:]
        out = (np.hypot(moved[:, 0], moved[:, 1]) > m.build_radius_mm + 1e-6) | (moved[:, 2] > m.build_height_mm + 1e-6) \
            | (moved[:, 2] < -1e-6)
        for i in np.flatnonzero(out)[:limit]:
            findings.append(Finding("outside", int(rp.line[i]), f"position {np.round(moved[i], 3).tolist()} is outside "
                                    f"the build volume (radius {m.build_radius_mm:g}, height {m.build_height_mm:g} mm)"))
    if len(rp.extruding) == 0:
        return rp, findings
    nozzle = Nozzle.from_profile(profile)
    # Strokes: runs of collinear moves in one printing state; skip the start position.
    pts, ext, lines = rp.points, rp.extruding, rp.line
    cut = merge_collinear(pts, ext)
    cut = np.unique(np.concatenate([cut, np.flatnonzero(np.diff(ext.astype(int)) != 0) + 1]))
    s_start, s_end = pts[cut[:-1]], pts[cut[1:]]
    s_ext = ext[cut[:-1]]
    s_line = lines[cut[:-1]]
    tips = sample_moves(s_start, s_end)
    printed_idx = np.flatnonzero(s_ext)
    printed = sample_moves(s_start[printed_idx], s_end[printed_idx])
    printed.move = printed_idx[printed.move]
    # A tip stays attached to the stroke just before its own when that one printed and ended here.
    prev_printed = np.concatenate([[False], s_ext[:-1]])
    attached = np.where(prev_printed[tips.move], tips.move - 1, -1)
    ti, qi = hit_pairs(nozzle, tips, printed, attached=attached, later_only=True)
    if len(ti):
        first = np.unique(tips.move[ti], return_index=True)[1]
        for t, q in zip(ti[first][:limit], qi[first][:limit]):
            stroke = int(tips.move[t])
            findings.append(Finding("collision", int(s_line[stroke]), f"the nozzle at {np.round(tips.points[t], 3).tolist()} "
                                    f"hits material printed by line {int(s_line[printed.move[q]])} at "
                                    f"{np.round(printed.points[q], 3).tolist()}"))
    # Support: every printing stroke that does not continue the one before it.
    starts = [i for i in np.flatnonzero(s_ext) if not (i > 0 and s_ext[i - 1])]
    if starts:
        tree = cKDTree(printed.points) if len(printed.points) else None
        floating = 0
        for i in starts:
            p = s_start[i]
            if p[2] <= EPS_Z:
                continue
            ok = False
            if tree is not None:
                near = tree.query_ball_point(p, nozzle.joint_radius - 1e-9)
                ok = any(printed.move[j] < i for j in near)
            if not ok and floating < limit:
                floating += 1
                findings.append(Finding("floating", int(s_line[i]), f"printing starts at {np.round(p, 3).tolist()}, "
                                        "neither on the bed nor on printed material"))
    return rp, findings
