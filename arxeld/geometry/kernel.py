"""The compiled collision search (``_hits.c``), loaded with ctypes.

``nozzle.hit_pairs``, ``nozzle.move_hits`` and ``nozzle.supported_starts`` use it when it
was built (``pip install`` compiles it; a machine without a C compiler still installs, and
then searches with numpy and k-d trees, several times slower: README, "Libraries and
why"). Both searches apply the one rule of ``nozzle.py``;
``ARXELD_KERNEL=0`` in the environment makes every search use numpy, which is how the
tests and the benchmarks compare them.

The printed points are sorted into square cells of the plane, and by height within each
cell: a nozzle position reads only the cells under the cone's or the head's outline and,
in each, only the heights that part can meet.
"""

from __future__ import annotations

import ctypes

import numpy as np

from ..native import F64, I64, U8, load

__all__ = ["available", "move_hits", "search", "supported"]

CELL = 1.0  # cell side over the cone's reach (measured on a planned G-code: 0.5 to 1.5 alike, within noise)

_i64, _ptr = ctypes.c_int64, ctypes.c_void_p
_lib = load("arxeld.geometry._hits", {
    "arxeld_hit_pairs": (_i64, [F64, F64, _i64, _i64, F64, F64, F64, F64, _ptr, _i64, F64, F64, I64, _i64, I64, I64,
                                _i64]),
    "arxeld_move_hits_grouped": (_i64, [F64, F64, _i64, _i64, F64, F64, F64, _ptr, _ptr, _i64, ctypes.c_double,
                                        F64, F64, I64, _ptr, _i64, I64, I64, I64, _i64]),
    "arxeld_supported": (_i64, [F64, F64, _i64, F64, F64, _i64, ctypes.c_double, U8]),
}, "collision search")


def available() -> bool:
    """Whether searches run compiled."""
    return _lib is not None


def _f64(a, n: int | None = None, columns: int = 1) -> np.ndarray:
    """A C-ordered float array; given ``n``, it must hold ``n`` rows of ``columns`` (C reads
    that many, so a wrong length is refused here, not read past)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    if n is not None and a.size != n * columns:
        raise ValueError(f"the collision search needs {n} rows of {columns}, got shape {a.shape}")
    return a


def _i64(a, n: int | None = None) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.int64)
    if n is not None and a.size != n:
        raise ValueError(f"the collision search needs {n} values, got shape {a.shape}")
    return a


def supported(starts: np.ndarray, s_time: np.ndarray, points: np.ndarray, p_time: np.ndarray,
              radius: float) -> np.ndarray:
    """Whether each start has a point of an earlier time at most ``radius`` away."""
    k, m = len(starts), len(points)
    out = np.zeros(k, np.uint8)
    if _lib.arxeld_supported(_f64(starts, k, 3), _f64(s_time, k), k, _f64(points, m, 3), _f64(p_time, m), m,
                             float(radius), out) < 0:
        raise MemoryError("the support search ran out of memory")
    return out.astype(bool)


def _model(nozzle, above: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The nozzle's numbers as the C search reads them, its head polygon and corner count."""
    model = _f64([nozzle.tip_radius + nozzle.strand, nozzle.tan_theta, nozzle.cone_length, above,
                  nozzle.joint_radius ** 2, nozzle.reach, *nozzle.bounds(None), max(CELL * nozzle.reach, 0.1)])
    n_poly = len(nozzle.head) if len(nozzle.head) >= 3 else 0
    poly = _f64(np.asarray(nozzle.head, dtype=np.float64).reshape(-1) if n_poly else np.zeros(2))
    return model, poly, n_poly


def _collect(call, columns: int, cap: int) -> list[np.ndarray]:
    """Run a search that writes ``columns`` index arrays of at most ``cap`` rows and says how
    many it found: again with room for all of them when they did not fit."""
    while True:
        out = [np.empty(cap, np.int64) for _ in range(columns)]
        found = call(*out, cap)
        if found < 0:
            raise MemoryError("the collision search ran out of memory")
        if found <= cap:
            return [o[:found] for o in out]
        cap = found


def search(nozzle, above: float, tips: np.ndarray, t_start: np.ndarray, t_end: np.ndarray, t_time: np.ndarray,
           attached: np.ndarray | None, points: np.ndarray, p_time: np.ndarray, p_move: np.ndarray,
           later_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """The (tip, point) index pairs where the hot end at ``tips[i]`` hits ``points[j]`` under
    ``nozzle.hit_pairs``'s rule (``above``: the height over the tip from which a strand
    touches it): with ``later_only``, only points whose time is below the tip's; never
    points within ρ of the tip's move's ends, nor, while the tip is within ρ of its move's
    start, the points of move ``attached[i]``."""
    model, poly, n_poly = _model(nozzle, above)
    n, m = len(tips), len(points)
    att = _i64(attached, n) if attached is not None else None
    args = (model, poly, n_poly, int(later_only), _f64(tips, n, 3), _f64(t_start, n, 3), _f64(t_end, n, 3),
            _f64(t_time, n), att.ctypes.data if att is not None else None, n, _f64(points, m, 3), _f64(p_time, m),
            _i64(p_move, m), m)
    ti, qi = _collect(lambda *out: _lib.arxeld_hit_pairs(*args, *out), 2, max(1024, n))
    return ti, qi


def move_hits(nozzle, above: float, starts: np.ndarray, ends: np.ndarray, time: np.ndarray,
              attached: np.ndarray | None, step: float, points: np.ndarray, p_time: np.ndarray,
              p_move: np.ndarray, later_only: bool,
              groups: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``search`` for whole moves, sampled and thinned in C as ``nozzle.move_hits`` says:
    (move, sample, point) index triples; with ``groups`` (per move, per point), never a
    move and a point of one group."""
    model, poly, n_poly = _model(nozzle, above)
    n, m = len(starts), len(points)
    att = _i64(attached, n) if attached is not None else None
    g_move, g_point = (_i64(groups[0], n), _i64(groups[1], m)) if groups is not None else (None, None)
    args = (model, poly, n_poly, int(later_only), _f64(starts, n, 3), _f64(ends, n, 3), _f64(time, n),
            att.ctypes.data if att is not None else None, g_move.ctypes.data if g_move is not None else None,
            n, float(step), _f64(points, m, 3), _f64(p_time, m), _i64(p_move, m),
            g_point.ctypes.data if g_point is not None else None, m)
    mi, ki, qi = _collect(lambda *out: _lib.arxeld_move_hits_grouped(*args, *out), 3, max(1024, n))
    return mi, ki, qi
