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

Slabs. Anything printed that stands more than the nozzle length above the tip is struck by
the print head, so an arxel taller than the slab pitch h is printed in pieces, one per slab
of its floor: UP strokes are cut where they cross a slab boundary (each part an UP stroke of
its own, printed upward from its supported end), and every stroke is printed in the slab of
its highest point, or a later one, so that a piece always starts where the one before it
ended (a DOWN stroke that dips below its slab goes with the slab it leaves).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .grammar import TOL, stroke_kinds

BOTTOM, UP, DOWN, FLAT = range(4)  # indices into grammar.KINDS
LEAVES_PER_FILL = 8_192  # leaves of one (shape, edge) placed at once by LeafStrokes.of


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


def split_at_slabs(points: np.ndarray, slab: float) -> np.ndarray:
    """The polyline with a vertex added wherever an UP stroke crosses a slab boundary
    (z = k·slab in the arxel's frame), so that each part can be printed in its own slab."""
    out = [points[0]]
    for a, b in zip(points[:-1], points[1:]):
        if b[2] - a[2] > TOL:
            k = np.arange(np.floor(a[2] / slab + 1e-9) + 1, np.ceil(b[2] / slab - 1e-9))
            for z in k * slab:
                out.append(a + (b - a) * ((z - a[2]) / (b[2] - a[2])))
        out.append(b)
    return np.array(out)


def slab_of(points: np.ndarray, slab: float, pieces: int) -> np.ndarray:
    """Per segment, the slab (0 .. pieces - 1, from the arxel's bottom) it is printed in: that
    of its highest point (a point on a boundary belongs to the slab below it), never before
    the segment's predecessor's."""
    top = np.maximum(points[:-1, 2], points[1:, 2])
    natural = np.clip(np.ceil(top / slab - 1e-9).astype(np.int64) - 1, 0, pieces - 1)
    return np.maximum.accumulate(natural)


@dataclass
class Template(Strokes):
    """One (shape, edge)'s commanded strokes in its arxel's frame, and per segment the slab
    piece it is printed in (0 for an arxel no taller than one slab)."""

    piece: np.ndarray  # (m,) int64, non-decreasing
    pieces: int  # how many slabs the arxel spans


class Templates:
    """The commanded strokes of every (shape, edge) for one grammar, wire strategy and slab
    pitch per edge, computed once: the solver's relation tables, the material count and the
    toolpath all read these, so that what was proved collision-free and counted is what is
    printed."""

    def __init__(self, grammar, wire, pitches: dict[float, float]) -> None:
        self.grammar, self.wire = grammar, wire
        self.pitches = {float(e): float(p) for e, p in pitches.items()}
        self._made: dict[tuple[int, float], Template] = {}

    @classmethod
    def of(cls, grid, profile) -> "Templates":
        """The grid's templates (kept on the grid, so every stage shares them), with the slab
        pitch of ``slabs.for_grid`` (recorded in ``grid.info['slabs']``)."""
        from .slabs import for_grid

        edges = sorted({float(e) for e in np.unique(grid.leaf_sizes())}) if len(grid.leaves) else []
        pitches = for_grid(grid.grammar, profile, edges)
        grid.info["slabs"] = {"pitch_mm": {f"{e:g}": round(p, 6) for e, p in pitches.items()},
                              "pieces": {f"{e:g}": int(round(e / p)) for e, p in pitches.items()},
                              "tallest_beside_tip_mm": round(profile.tallest_beside_tip_mm, 6)}
        t = grid.templates
        if t is None or t.grammar is not grid.grammar or t.wire != profile.wire or t.pitches != pitches:
            grid.templates = cls(grid.grammar, profile.wire, pitches)
        return grid.templates

    def pitch(self, edge: float) -> float:
        return self.pitches.get(float(edge), float(edge))

    def pieces(self, edge: float) -> int:
        p = self.pitch(edge)
        return max(1, int(round(edge / p))) if edge > p * (1 + 1e-9) else 1

    def __call__(self, sr: int, edge: float) -> Template:
        key = (int(sr), float(edge))
        if key not in self._made:
            n, pitch = self.pieces(key[1]), self.pitch(key[1])
            shape = self.grammar.shapes[key[0]] * key[1]
            st = commanded(split_at_slabs(shape, pitch) if n > 1 else shape, self.wire)
            piece = slab_of(st.points, pitch, n) if n > 1 else np.zeros(len(st.kind), np.int64)
            self._made[key] = Template(st.points, st.kind, st.flow, st.speed, st.retract_after, piece, n)
        return self._made[key]


PER_SEGMENT = ("flow", "speed", "retract_after", "piece")  # what a segment takes from its template alone


@dataclass
class LeafStrokes:
    """Every leaf's commanded strokes, placed, in one segment array with offsets.

    Leaf ``rows[i]`` (the i-th in the solver's order) owns points ``points[pptr[i]:pptr[i + 1]]``
    (grid frame, mm) and segments ``kind[sptr[i]:sptr[i + 1]]``, with ``sptr[i] = pptr[i] - i``:
    variable length per leaf, no Python object per leaf. Written to grid.npz when G-code is
    made. A segment's flow, speed, retract_after and piece are its template's, so they are
    kept once per template (``templates[key[i]]`` is leaf i's) and read for the segments asked
    for (``at``): whole arrays of them would be some 25 bytes a segment more, kept for the
    plan's whole life.
    """

    rows: np.ndarray  # (n,) leaf row at each place in the solver's order
    pptr: np.ndarray  # (n + 1,) int64
    points: np.ndarray  # (P, 3)
    kind: np.ndarray  # (P - n,) int8
    key: np.ndarray  # (n,) which of ``templates`` each print position's leaf places
    templates: list[Template]

    def __post_init__(self) -> None:
        """Every template's per-segment arrays joined once, and where each template's start."""
        self._first = np.concatenate([[0], np.cumsum([len(t.kind) for t in self.templates], dtype=np.int64)])
        self._joined = {name: np.concatenate([getattr(t, name) for t in self.templates]) if self.templates
                        else np.zeros(0) for name in PER_SEGMENT}

    @property
    def sptr(self) -> np.ndarray:
        return self.pptr - np.arange(len(self.pptr))

    def at(self, name: str, seg: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """``name`` (one of ``PER_SEGMENT``) of segments ``seg``, which belong to the leaves at
        print positions ``pos``, from their templates."""
        return self._joined[name][self._first[self.key[pos]] + seg - (self.pptr[pos] - pos)]

    def whole(self, name: str) -> np.ndarray:
        """``name`` for every segment at once, for tests and tools."""
        pos = np.repeat(np.arange(len(self.rows)), np.diff(self.sptr))
        return self.at(name, np.arange(len(self.kind)), pos)

    def runs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each run of one leaf's segments in one piece, in segment order: its first segment,
        the print position of its leaf and its piece. From each template's runs, placed."""
        sptr = self.sptr
        lo, pos, piece = [], [], []
        for j, t in enumerate(self.templates):
            if len(t.piece) == 0:
                continue
            start = np.flatnonzero(np.concatenate([[True], t.piece[1:] != t.piece[:-1]]))
            at = np.flatnonzero(self.key == j)
            lo.append((sptr[at][:, None] + start).ravel())
            pos.append(np.repeat(at, len(start)))
            piece.append(np.tile(t.piece[start], len(at)))
        if not lo:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
        lo, pos, piece = np.concatenate(lo), np.concatenate(pos), np.concatenate(piece)
        order = np.argsort(lo, kind="stable")
        return lo[order], pos[order], piece[order]

    @classmethod
    def of(cls, grid, templates: Templates) -> "LeafStrokes":
        """Place every leaf's template at the leaf, in print order: vectorised fills per
        (shape, edge) present, ``LEAVES_PER_FILL`` leaves each, never a loop over leaves."""
        leaves = grid.leaves
        rows = np.argsort(leaves.fields["order"], kind="stable")
        sizes = grid.leaf_sizes()[rows]
        sr = (leaves.fields["shape"].astype(np.int64) * 4 + leaves.fields["rotation"].astype(np.int64) // 90)[rows]
        corners = grid.leaf_ijk()[rows] * sizes[:, None]
        # One int code per (shape, level): np.unique over rows sorts records, far slower.
        keys, key_of = np.unique(sr * 256 + leaves.level[rows].astype(np.int64), return_inverse=True)
        key_of = key_of.ravel()
        made = [templates(int(k) // 256, grid.resolution_mm / 2.0 ** (int(k) % 256)) for k in keys]
        counts = np.array([len(t.points) for t in made], dtype=np.int64)[key_of]
        pptr = np.concatenate([[0], np.cumsum(counts)])
        n, total = len(rows), int(pptr[-1])
        points = np.empty((total, 3))
        kind = np.empty(total - n, dtype=np.int8)
        sptr = pptr[:-1] - np.arange(n)
        for j, t in enumerate(made):
            every = np.flatnonzero(key_of == j)
            for b in range(0, len(every), LEAVES_PER_FILL):  # so the fill's index arrays stay small beside the result
                at = every[b:b + LEAVES_PER_FILL]
                points[pptr[at][:, None] + np.arange(len(t.points))] = t.points[None] + corners[at][:, None]
                kind[sptr[at][:, None] + np.arange(len(t.kind))] = t.kind[None]
        return cls(rows, pptr, points, kind, key_of, made)
