"""Material: printed length, filament and mass, and fitting a solved grid under a budget.

Above the limit, leaves are picked pseudo-randomly from the job's seed (only
non-subdivided ones unless ``allow_interesting``) and each is swapped to a shorter
candidate. A swap is kept only if the total falls and the assignment stays printable: the
swapped leaf must still be allowed by its earlier neighbours and supported, and every later
neighbour must still be allowed and supported, all read from the solver's relation tables.
The same seed gives the same swaps.
"""

from __future__ import annotations

import math

import numpy as np


def filament_per_path(profile) -> float:
    """mm of filament per mm of printed path: (line width / filament diameter)² × flow."""
    flow = profile.flow_pct.up / 100.0
    return (profile.wire.line_width_mm / profile.filament.diameter_mm) ** 2 * flow


def mass_g(profile, filament_mm: float) -> float:
    area = math.pi * (profile.filament.diameter_mm / 2) ** 2
    return filament_mm * area * profile.filament.density_g_cm3 / 1000.0


def leaf_lengths(grid, sr: np.ndarray) -> np.ndarray:
    """Printed length (mm) of each leaf with shapes ``sr``."""
    return grid.grammar.length[sr] * grid.leaf_sizes()


class Fitter:
    """Swap leaves to shorter shapes while the solver's relation tables say the result prints."""

    def __init__(self, relations, sr: np.ndarray):
        self.R = relations
        self.sr = sr.astype(np.int64).tolist()
        self.in_ptr, self.in_e, self.in_key = relations.by_leaf("c")
        self.out_ptr, self.out_c, _ = relations.by_leaf("e")

    def _ok(self, leaf: int, s: int) -> bool:
        """Whether ``leaf`` with shape ``s`` is allowed by, and carried by, its earlier neighbours."""
        R = self.R
        if not R.self_ok[leaf] >> s & 1:
            return False
        carried = bool(R.on_bed[leaf])
        for p in range(self.in_ptr[leaf], self.in_ptr[leaf + 1]):
            se = self.sr[self.in_e[p]]
            if R.forbid[self.in_key[p]][se] >> s & 1:
                return False
            carried = carried or bool(R.support[self.in_key[p]][se] >> s & 1)
        return carried

    def try_swap(self, leaf: int, s: int) -> bool:
        """Give ``leaf`` shape ``s`` if it and every later neighbour stay allowed and carried."""
        old = self.sr[leaf]
        self.sr[leaf] = s
        ok = self._ok(leaf, s) and all(self._ok(self.out_c[p], self.sr[self.out_c[p]])
                                       for p in range(self.out_ptr[leaf], self.out_ptr[leaf + 1]))
        if not ok:
            self.sr[leaf] = old
        return ok


def fit(grid, fitter: Fitter, limit_path_mm: float, eligible: np.ndarray, seed: int) -> tuple[float, int]:
    """Swap eligible leaves (in a seeded random order) to shorter shapes until the printed
    path is at most ``limit_path_mm``; return the path reached and the number of swaps."""
    sizes = grid.leaf_sizes()
    length = grid.grammar.length
    total = float((length[np.array(fitter.sr)] * sizes).sum())
    swaps = 0
    rng = np.random.default_rng(seed)
    ranked, classes = grid.ranked, grid.leaf_class
    progress = True
    while total > limit_path_mm and progress:
        progress = False
        for leaf in rng.permutation(np.flatnonzero(eligible)).tolist():
            cur = fitter.sr[leaf]
            shorter = sorted((s for s in ranked[classes[leaf]] if length[s] < length[cur] - 1e-12),
                             key=lambda s: -length[s])
            for s in shorter:
                if fitter.try_swap(leaf, s):
                    total -= float((length[cur] - length[s]) * sizes[leaf])
                    swaps += 1
                    progress = True
                    break
            if total <= limit_path_mm:
                break
    return total, swaps
