"""Spatial-printing motion: how a shape's polyline becomes the strokes the printer makes.

The profile's ``wire`` block chooses the joint strategy and its numbers (defaults are Cura
Wire Printing's). What this module returns is the *commanded* geometry, which the solver
checks against the nozzle model and the toolpath emits unchanged, so that what was proved
collision-free is what is printed:

* ease-up: the first ``ease_up_mm`` of each UP stroke at half speed and double flow;
* straight-before-down: the first ``straight_before_down_pct`` of a DOWN stroke's run flat;
* ``knot``: a small drop of ``knot_mm`` and back at the top of each UP stroke;
* ``retract``: the filament is retracted and primed again at the top of each UP stroke;
* ``compensate``: an UP stroke followed by a DOWN one ends higher by
  fall_down·length/height and ``drag_along_mm`` back against the DOWN stroke's direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .grammar import TOL, stroke_kinds

BOTTOM, UP, DOWN, FLAT = range(4)  # indices into grammar.KINDS


@dataclass
class Strokes:
    """A polyline of commanded points and, per segment, how it is printed."""

    points: np.ndarray  # (m + 1, 3) mm
    kind: np.ndarray  # (m,) index into KINDS
    flow: np.ndarray  # (m,) factor on the kind's flow
    speed: np.ndarray  # (m,) factor on the kind's speed
    retract_after: np.ndarray  # (m,) bool: retract and prime after this segment (strategy retract)


def commanded(points: np.ndarray, wire) -> Strokes:
    """The commanded strokes of one shape, given as a polyline in mm (its own arxel's frame)."""
    height = max(float(np.ptp(points[:, 2])), TOL)
    out = [points[0]]
    kind, flow, speed, retract = [], [], [], []

    def add(p, k, f=1.0, v=1.0, r=False):
        out.append(np.asarray(p, dtype=np.float64))
        kind.append(k), flow.append(f), speed.append(v), retract.append(r)

    n = len(points) - 1
    seg_kinds = [int(k) for k in stroke_kinds(points)]
    for i in range(n):
        a, b, k = out[-1], points[i + 1].astype(np.float64), seg_kinds[i]
        if k == UP:
            nxt = seg_kinds[i + 1] if i + 1 < n else None
            if wire.strategy == "compensate" and nxt == DOWN:
                run = points[i + 2, :2] - points[i + 1, :2]
                back = -run / max(float(np.linalg.norm(run)), TOL)
                lift = wire.fall_down_mm * float(np.linalg.norm(b - a)) / height
                b = b + np.array([back[0] * wire.drag_along_mm, back[1] * wire.drag_along_mm, lift])
            length = float(np.linalg.norm(b - a))
            if 0 < wire.ease_up_mm < length:
                add(a + (b - a) * (wire.ease_up_mm / length), UP, 2.0, 0.5)
            add(b, UP, r=wire.strategy == "retract")
            if wire.strategy == "knot" and wire.knot_mm > 0:
                add(b - np.array([0.0, 0.0, min(wire.knot_mm, length / 2)]), DOWN)
                add(b, UP)
        elif k == DOWN:
            pct = wire.straight_before_down_pct / 100.0
            if pct > 0:
                add(np.array([a[0] + (b[0] - a[0]) * pct, a[1] + (b[1] - a[1]) * pct, a[2]]), FLAT)
            add(b, DOWN)
        else:
            add(b, k)
    return Strokes(np.array(out), np.array(kind, dtype=np.int8), np.array(flow), np.array(speed),
                   np.array(retract, dtype=bool))
