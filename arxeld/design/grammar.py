"""Shape grammars: six polyline configurations in the unit cube, four rotations about Z.

A configuration is one continuous polyline, printed from its first point (the entry, on
the bottom face, so that it stands on the floor below or the bed) to its last (the exit,
on the cube's boundary). Rotations act on the numbers alone, about the cube's vertical
axis, exactly (multiples of 90°). Shape ``sr = 4·configuration + rotation index``.

Every stroke must be printable in mid-air (checked at registration, per grammar):

* UP strokes rise within the cone (angle from vertical ≤ θ);
* DOWN strokes descend *flatter* than the cone (angle from vertical > θ), since the
  material they leave stands above the descending tip;
* FLAT strokes end on a point already printed by the same shape, or on the bottom face.

Whether a shape also fits at a given arxel size (a DOWN stroke needs a horizontal run of
about its drop·tan θ plus the tip radius) is the solver's business: it checks every shape
at every size against the nozzle model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ArxelError

ROTATIONS = (0, 90, 180, 270)
N_CONFIGURATIONS = 6
N_SHAPES = N_CONFIGURATIONS * len(ROTATIONS)
TOL = 1e-9
KINDS = ("bottom", "up", "down", "flat")  # stroke kinds, as the profile's speeds name them


def rotate(points: np.ndarray, degrees: int) -> np.ndarray:
    """Rotate unit-cube points about the cube's vertical axis by a multiple of 90°.

    x' = x cos α − y sin α, y' = x sin α + y cos α about (½, ½), with exact integer cos/sin.
    """
    c, s = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[degrees]
    x, y = points[:, 0] - 0.5, points[:, 1] - 0.5
    return np.stack([0.5 + c * x - s * y, 0.5 + s * x + c * y, points[:, 2]], axis=1)


def stroke_kinds(points: np.ndarray) -> np.ndarray:
    """Kind index (into KINDS) of each segment of a polyline: up, down or flat. Whether a flat
    stroke is a bottom one, on the bed, only the toolpath knows."""
    dz = np.diff(points[:, 2])
    return np.where(dz > TOL, 1, np.where(dz < -TOL, 2, 3))


def on_path(point: np.ndarray, path: np.ndarray) -> bool:
    """Whether ``point`` lies on the polyline ``path`` (or is its only point)."""
    if len(path) == 1:
        return bool(np.linalg.norm(point - path[0]) < 1e-7)
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), TOL), 0, 1)
    return bool((np.linalg.norm(a + t[:, None] * ab - point, axis=1) < 1e-7).any())


def _opacity(points: np.ndarray, width: float = 0.1, res: int = 64) -> float:
    """Projected coverage: the share of each axis-aligned view of the unit cube that the
    strands (as bands of ``width``) cover, averaged over the three views."""
    centres = (np.arange(res) + 0.5) / res
    gu, gv = np.meshgrid(centres, centres, indexing="ij")
    grid = np.stack([gu.ravel(), gv.ravel()], axis=1)
    shares = []
    for drop in range(3):
        keep = [a for a in range(3) if a != drop]
        a, b = points[:-1][:, keep], points[1:][:, keep]
        ab = b - a
        ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), TOL)
        t = np.clip(np.einsum("mij,ij->mi", grid[:, None, :] - a[None], ab) / ab2, 0, 1)
        d = grid[:, None, :] - (a[None] + t[..., None] * ab[None])
        shares.append(float((np.einsum("mij,mij->mi", d, d).min(axis=1) < (width / 2) ** 2).mean()))
    return sum(shares) / 3


@dataclass
class Grammar:
    """A validated grammar: its 24 shapes and their per-shape figures, as arrays."""

    name: str
    configurations: list[np.ndarray]
    shapes: list[np.ndarray] = field(init=False)  # 24 polylines, sr = 4·config + rotation index
    length: np.ndarray = field(init=False)  # (24,) printed length per unit edge
    density: np.ndarray = field(init=False)  # (24,) length / max length: the scale targets use
    opacity: np.ndarray = field(init=False)  # (24,) projected coverage, 0..1

    def __post_init__(self) -> None:
        self.shapes = [rotate(c, r) for c in self.configurations for r in ROTATIONS]
        self.length = np.array([np.linalg.norm(np.diff(s, axis=0), axis=1).sum() for s in self.shapes])
        self.density = self.length / self.length.max()
        per_config = [_opacity(c) for c in self.configurations]
        self.opacity = np.repeat(per_config, len(ROTATIONS))

    def describe(self) -> list[dict]:
        """Per configuration: length, density, opacity proxy, entry and exit (rotation 0)."""
        return [{"configuration": c, "points": len(cfg), "length_per_edge": round(float(self.length[4 * c]), 6),
                 "density": round(float(self.density[4 * c]), 6),
                 "density_per_mm3_at_edge_1mm": round(float(self.length[4 * c]), 6),
                 "opacity": round(float(self.opacity[4 * c]), 6),
                 "entry": [float(v) for v in cfg[0]], "exit": [float(v) for v in cfg[-1]],
                 "strokes": [KINDS[k] for k in stroke_kinds(cfg)]}
                for c, cfg in enumerate(self.configurations)]


def validate(name: str, configurations, cone_half_angle_deg: float) -> Grammar:
    """Check a registered grammar; any fault is one ArxelError naming grammar and shape."""
    where = f"grammar '{name}'"
    try:
        configs = [np.asarray(c, dtype=np.float64) for c in configurations]
    except (TypeError, ValueError) as exc:
        raise ArxelError(None, where, f"configurations are not numeric arrays ({exc})",
                         "register 6 arrays of shape (n, 3)") from None
    if len(configs) != N_CONFIGURATIONS:
        raise ArxelError(None, where, f"has {len(configs)} configurations", f"register exactly {N_CONFIGURATIONS}")
    tan_theta = math.tan(math.radians(cone_half_angle_deg))
    for i, c in enumerate(configs):
        shape = f"{where} configuration {i}"
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2:
            raise ArxelError(None, shape, f"is an array of shape {c.shape}", "use an (n, 3) polyline with n ≥ 2")
        if not np.isfinite(c).all() or (c < -TOL).any() or (c > 1 + TOL).any():
            raise ArxelError(None, shape, "has a point outside the unit cube", "keep every coordinate in [0, 1]")
        seg = np.diff(c, axis=0)
        run, dz = np.hypot(seg[:, 0], seg[:, 1]), seg[:, 2]
        if (np.linalg.norm(seg, axis=1) < 1e-6).any():
            raise ArxelError(None, shape, "has a zero-length stroke", "remove repeated points")
        if abs(c[0, 2]) > TOL:
            raise ArxelError(None, shape, f"starts at z = {c[0, 2]:g}", "start on the bottom face (z = 0), where "
                             "the floor below or the bed supports it")
        on_boundary = np.isclose(c[[0, -1]], 0, atol=TOL) | np.isclose(c[[0, -1]], 1, atol=TOL)
        if not on_boundary.any(axis=1).all():
            raise ArxelError(None, shape, "entry or exit is not on the cube's boundary",
                             "end the polyline on a face so that arxels chain")
        for k in range(len(seg)):
            s = f"{shape} stroke {k}"
            if dz[k] < -TOL and run[k] <= -dz[k] * tan_theta + TOL:
                angle = math.degrees(math.atan2(run[k], -dz[k]))
                raise ArxelError(None, s, f"is a DOWN stroke {angle:.1f}° from vertical, steeper than the "
                                 f"{cone_half_angle_deg:g}° cone", "make it flatter than the cone")
            if dz[k] > TOL and run[k] > dz[k] * tan_theta + TOL:
                angle = math.degrees(math.atan2(run[k], dz[k]))
                raise ArxelError(None, s, f"is an UP stroke {angle:.1f}° from vertical, outside the "
                                 f"{cone_half_angle_deg:g}° cone", "make it steeper")
            if abs(dz[k]) <= TOL and abs(c[k + 1, 2]) > TOL and not on_path(c[k + 1], c[:k + 1]):
                raise ArxelError(None, s, "is a FLAT stroke that ends in mid-air",
                                 "end it on a point the shape printed before, or on the bottom face")
    grammar = Grammar(name, configs)
    if len({np.round(s, 9).tobytes() for s in grammar.shapes}) != N_SHAPES:
        raise ArxelError(None, where, "two of its 24 shapes are the same", "make configurations and rotations distinct")
    return grammar


def _basic() -> list[np.ndarray]:
    """The built-in grammar: a corner post, then short posts around it, joined on top.

    Every shape stands on its cube's A corner (0, 0) and keeps its material on the two faces
    it shares with arxels printed before it (x = 0, y = 0) and inside: the other three corner
    columns belong to the arxels printed after it, which stand their own posts there. Short
    posts rise at the face midpoints and the centre, where the A corners of the children of
    a subdivided arxel above fall, so a dense shape carries a finer floor. DOWN strokes drop
    a quarter of the edge over half of it (63.4° from vertical) and every short post is
    closed by a FLAT stroke back to a printed node.
    """
    A0, A1 = (0, 0, 0), (0, 0, 1)
    X3, X1 = (0.5, 0, 0.75), (0.5, 0, 1)  # midpoint of the y = 0 edge
    Y3, Y1 = (0, 0.5, 0.75), (0, 0.5, 1)  # midpoint of the x = 0 edge
    M3, M1 = (0.5, 0.5, 0.75), (0.5, 0.5, 1)  # centre
    configs = [
        [A0, A1],                                                        # 0 post
        [A0, A1, X3, X1, A1],                                            # 1 post and one short post
        [A0, A1, X3, X1, A1, Y3, Y1, A1],                                # 2 two short posts
        [A0, A1, X3, X1, A1, Y3, Y1, A1, M3, M1, X1],                    # 3 three: carries a finer floor
        [A0, A1, X3, X1, A1, Y3, Y1, A1, M3, M1, X1, Y1],                # 4 and a top diagonal
        [A0, A1, X3, X1, A1, Y3, Y1, A1, M3, M1, X1, Y1, M1, A1],        # 5 top closed, centre tied back
    ]
    return [np.array(c, dtype=np.float64) for c in configs]


BASIC = _basic()
