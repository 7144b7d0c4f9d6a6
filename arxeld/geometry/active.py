"""The printed points that later moves may still reach, kept in square cells of the plane.

Both the audit and the planner's travel check walk a print in chunks of moves and meet
each chunk with what was printed before it, minus what lies below the floor that no later
move goes under. A chunk meets only the cells under its box, so its cost follows what lies
near it, not the whole set (a floor's worth of material, which grows with the part).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ActiveSet"]


SWEEP = 64  # queries between two sweeps of every cell for what lies below the floor


class ActiveSet:
    """Points (n, 3), each with a row of whole-number tags (what printed it, when), by square
    cells ``cell`` mm wide. What lies below a query's floor is dropped from the cells it
    meets, and from all of them every ``SWEEP`` queries (the cells no query meets any more
    would keep it otherwise); dropping it sooner or later changes no result, since nothing
    from there on can reach it."""

    def __init__(self, cell: float, tags: int) -> None:
        self.cell, self.tags = cell, tags
        self.cells: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
        self.queries = 0

    def _key(self, xy: np.ndarray) -> np.ndarray:
        """Cell indices of plane positions (clipped, so that a hostile file's far coordinates
        stay whole numbers)."""
        return np.clip(np.floor(xy / self.cell), -2.0 ** 40, 2.0 ** 40).astype(np.int64)

    def add(self, points: np.ndarray, tags: np.ndarray) -> None:
        """Points (n, 3) and their tags (n, k) join their cells: one sort, then one append per
        cell they fall in."""
        if len(points) == 0:
            return
        key = self._key(points[:, :2])
        order = np.lexsort((key[:, 1], key[:, 0]))
        key, points, tags = key[order], points[order], tags[order]
        cut = np.flatnonzero(np.any(key[1:] != key[:-1], axis=1)) + 1
        for lo, hi in zip(np.concatenate([[0], cut]).tolist(), np.concatenate([cut, [len(key)]]).tolist()):
            self.cells.setdefault((int(key[lo, 0]), int(key[lo, 1])), []).append((points[lo:hi], tags[lo:hi]))

    def _merged(self, at: tuple[int, int], floor: float) -> tuple[np.ndarray, np.ndarray]:
        """One cell's points above ``floor``, stored back as one array (the cell goes when empty)."""
        parts = self.cells[at]
        pts = np.concatenate([p for p, _ in parts]) if len(parts) > 1 else parts[0][0]
        tags = np.concatenate([t for _, t in parts]) if len(parts) > 1 else parts[0][1]
        keep = pts[:, 2] > floor
        if not keep.all():
            pts, tags = pts[keep], tags[keep]
        if len(pts):
            self.cells[at] = [(pts, tags)]
        else:
            del self.cells[at]
        return pts, tags

    def within(self, lo: np.ndarray, hi: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
        """The points above ``floor`` in the cells that the box ``lo`` .. ``hi`` (xy) meets, and
        their tags: all that lie in the box, and some around it (the searches that read them
        are exact for any point; cutting them to the box costs more than searching them).
        ``floor`` never falls from one query to the next."""
        self.queries += 1
        if self.queries % SWEEP == 0:
            for at in list(self.cells):
                self._merged(at, floor)
        c0, c1 = self._key(lo), self._key(hi)
        if (c1 - c0 + 1).prod() > len(self.cells):  # a box wider than the set: visit what is there
            ats = [at for at in self.cells if c0[0] <= at[0] <= c1[0] and c0[1] <= at[1] <= c1[1]]
        else:
            ats = [at for at in ((x, y) for x in range(int(c0[0]), int(c1[0]) + 1)
                                 for y in range(int(c0[1]), int(c1[1]) + 1)) if at in self.cells]
        found = [self._merged(at, floor) for at in ats]
        if not found:
            return np.zeros((0, 3)), np.zeros((0, self.tags), np.int64)
        return np.concatenate([p for p, _ in found]), np.concatenate([t for _, t in found])
