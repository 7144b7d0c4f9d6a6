"""The compiled G-code reader and writer (``_text.c``), loaded with ctypes.

``replay.Parser`` reads a chunk's commands with it, and ``toolpath.gcode_chunks`` writes a
chunk's move lines with it, when it was built; each falls back to its numpy code
otherwise (``ARXELD_KERNEL=0`` forces that), with the same result, byte for byte.
"""

from __future__ import annotations

import ctypes

import numpy as np

from ..native import F64, I64, U8, load

WORDS = "XYZEFPS"  # the parameter words of each command, as _text.c's WORDS

_i64, _ptr = ctypes.c_int64, ctypes.c_char_p
_lib = load("arxeld.gcode._text", {
    "arxeld_commands": (_i64, [_ptr, _i64, F64, I64, F64, _i64]),
    "arxeld_move_lines": (_i64, [_i64, U8, F64, F64, F64, F64, I64, F64, I64, I64, I64, U8, I64, U8, U8,
                                 ctypes.c_double, ctypes.c_void_p, _i64]),
}, "G-code reader and writer")


def available() -> bool:
    """Whether G-code text is read and written compiled."""
    return _lib is not None


def commands(raw: bytes) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Every G or M command of ``raw``: its code (G n as n, M n as 1000 + n), its 0-based
    line in ``raw`` and its words (NaN where absent), as ``replay.Parser.parse`` reads them."""
    cap = raw.count(b"\n") + 1
    code, line = np.empty(cap), np.empty(cap, np.int64)
    words = np.empty((len(WORDS), cap))
    n = _lib.arxeld_commands(raw, len(raw), code, line, words, cap)
    return code[:n], line[:n], {w: words[i, :n] for i, w in enumerate(WORDS)}


def move_lines(travel, x, y, z, e, feed, floor_z, arxel, level, piece, retract_before, dwell_ms, retract_after,
               prime_after, retract_mm: float) -> bytes:
    """The lines of each move and what goes before and after it, as ``toolpath.gcode_chunks``
    writes them: one array per field, one row per move (``floor_z`` NaN and ``arxel`` -1
    where a move has no such comment)."""
    n = len(x)
    f64 = [np.ascontiguousarray(a, np.float64) for a in (x, y, z, e, floor_z)]
    i64 = [np.ascontiguousarray(a, np.int64) for a in (feed, arxel, level, piece, dwell_ms)]
    u8 = [np.ascontiguousarray(a, np.uint8) for a in (travel, retract_before, retract_after, prime_after)]
    if any(len(a) != n for a in f64 + i64 + u8):
        raise ValueError("every field of the G-code writer needs one value per move")
    cap = 96 * n + 8192
    while True:
        buf = ctypes.create_string_buffer(cap)
        size = _lib.arxeld_move_lines(n, u8[0], *f64[:4], i64[0], f64[4], *i64[1:4], u8[1], i64[4], u8[2], u8[3],
                                      float(retract_mm), buf, cap)
        if size >= 0:
            return ctypes.string_at(buf, size)
        cap *= 2
