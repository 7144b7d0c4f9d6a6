"""Replaying G-code text into moves, chunk by chunk, with numpy over the whole chunk.

Supported: G0/G1 (X Y Z E F), G4 (P S), G28 (home), G92 (X Y Z E), G90/G91, M82/M83; other
commands are passed over, and so is any line whose first word is not a G or M command (a
line number ``N..`` included). A chunk is tokenised at once, in one pass of C where
``arxeld.gcode.text`` was built; else in numpy: the common, strictly formed text (every
letter directly followed by its number) by one ``np.fromstring`` over the chunk, anything
else by one regular expression over the chunk. The modal state (absolute
or relative axes and extruder, G92 offsets, feed) is carried by cumulative sums and
forward fills, so no Python code runs per line. Only G92 with an axis word splits a chunk
(its offsets depend on the position reached), one numpy pass per split.

G28 homes: the nozzle rises straight up to the homed height, then moves over to the homed
position (a delta's carriages all run up to their end stops), both as travel moves, and
G92's offsets are cleared, as Marlin clears them. A replay starts at the homed position
too, so the first move of a file is timed from there.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from . import text

_LETTER = np.zeros(256, bool)
_LETTER[ord("A"):ord("Z") + 1] = True
_NUMBER = np.zeros(256, bool)
_NUMBER[[ord(c) for c in "0123456789.+-"]] = True
_TO_SPACE = bytes(32 if (65 <= i <= 90 or i in (9, 10, 13)) else i for i in range(256))
_STRICT = _LETTER | _NUMBER  # the bytes of strictly formed text, with blanks and line ends
_STRICT[[9, 10, 13, 32]] = True
_COMMENT = re.compile(rb";[^\n]*")
_TOKEN = re.compile(rb"([A-Z])[ \t]*([-+]?\d*\.?\d+)|\n")
_FLOOR = re.compile(rb"; floor ([-+]?\d*\.?\d+)")
_G, _M = ord("G"), ord("M")
HOMING_MM_S = 50.0  # the feed of G28's moves when the caller gives none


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
    e_only_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) filament of each move of E alone
    e_only_feed: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (k,) its feed, mm/s
    floors: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (f, 2): line, announced floor (mm)


def _tokens(raw: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(letter, value, 0-based line) of every word of ``raw`` (upper case, comments removed)."""
    b = np.frombuffer(raw, np.uint8)
    newlines = np.flatnonzero(b == 10)
    letters = np.flatnonzero(_LETTER[b])
    number = _NUMBER[b]
    starts = np.flatnonzero(number & ~np.concatenate([[False], number[:-1]]))
    # Strict: every letter directly followed by a number, and no other byte than those and
    # blanks (numpy 1.26's fromstring reads a stray "#" as -1, and only warns).
    strict = len(starts) == len(letters) and (len(letters) == 0 or (letters[-1] + 1 < len(b) and np.array_equal(
        letters + 1, starts))) and bool(_STRICT[b].all())
    if strict:
        # A malformed number ("X1-2") ends the parse early with a DeprecationWarning, or with
        # a ValueError in numpy 2: either way the count differs, and the expression below
        # reads the chunk.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            try:
                values = np.fromstring(raw.translate(_TO_SPACE), sep=" ") if len(letters) else np.zeros(0)
            except ValueError:
                values = np.zeros(0)
        if len(values) == len(letters):
            return b[letters], values, np.searchsorted(newlines, letters)
    # Anything else (spaces after a letter, letters without numbers, checksums, stray
    # characters): one regular expression over the chunk, newlines matched to count lines.
    found = _TOKEN.findall(raw)
    if not found:
        return np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, np.int64)
    letter_s, value_s = (np.array(col, dtype=bytes) for col in zip(*found))
    is_nl = letter_s == b""
    line = np.cumsum(is_nl)[~is_nl]
    words = ~is_nl
    return np.frombuffer(letter_s[words].astype("S1").tobytes(), np.uint8), value_s[words].astype(np.float64), line


def _commands(raw: bytes) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """``text.commands`` in numpy: each line's first word, coded (G n as n for n in 0 to
    999, M n as 1000 + n, -1 for anything else), its 0-based line and its words."""
    raw = raw.upper()
    if b";" in raw:
        raw = _COMMENT.sub(b"", raw)
    letter, value, line = _tokens(raw)
    if not len(letter):
        return np.zeros(0), np.zeros(0, np.int64), {w: np.zeros(0) for w in text.WORDS}
    first = np.concatenate([[True], line[1:] != line[:-1]])
    cmd_of = np.cumsum(first) - 1
    head_letter, head_value = letter[first], value[first]
    whole = (head_value == np.floor(head_value)) & (head_value >= 0)
    code = np.where(whole & (head_letter == _G) & (head_value < 1000), head_value,
                    np.where(whole & (head_letter == _M), 1000 + head_value, -1))
    words = {}
    param = ~first
    for ch in text.WORDS:
        v = np.full(len(code), np.nan)
        sel = param & (letter == ord(ch))
        v[cmd_of[sel]] = value[sel]  # the last of a repeated word wins
        words[ch] = v
    return code, line[first], words


def _floors(raw: bytes, first_line: int) -> np.ndarray:
    """(line, height) of every ``; floor Z`` that starts a line of ``raw``. Found with
    ``bytes.find``: planned G-code has one in 2,000 moves, and a regular expression anchored
    at every line start tries every byte of the chunk."""
    found, line, counted = [], first_line + 1, 0
    at = raw.find(b"; floor ")
    while at >= 0:
        m = _FLOOR.match(raw, at) if at == 0 or raw[at - 1] == 10 else None
        if m:
            line += raw.count(b"\n", counted, at)
            counted = at
            found.append((line, float(m[1])))
        at = raw.find(b"; floor ", at + 1)
    return np.array(found, dtype=np.float64).reshape(-1, 2)


def _last_index(mask: np.ndarray) -> np.ndarray:
    """For each position, the index of the last True at or before it, or -1."""
    return np.maximum.accumulate(np.where(mask, np.arange(len(mask)), -1)) if len(mask) else np.zeros(0, np.int64)


class Parser:
    """Replays G-code chunk after chunk; the modal state carries over between chunks.

    ``parse`` takes whole lines (a chunk that does not end with a newline ends the file).
    ``home`` is where G28 sends the nozzle and where the replay starts.
    """

    def __init__(self, home: tuple[float, float, float] = (0.0, 0.0, 0.0), homing_mm_s: float = HOMING_MM_S):
        self.home = np.asarray(home, dtype=np.float64)
        self.homing_mm_s = homing_mm_s
        self.pos = self.home.copy()  # physical position
        self.offset = np.zeros(3)  # physical minus logical position, set by G92
        self.e = 0.0
        self.feed = 0.0  # mm/s
        self.absolute = True
        self.e_absolute = True
        self.lines = 0  # lines consumed so far

    @classmethod
    def for_profile(cls, profile) -> "Parser":
        """A delta homes to the top of its build volume, over the bed's centre."""
        return cls((0.0, 0.0, profile.machine.build_height_mm), profile.speeds_mm_s.travel)

    def parse(self, chunk: str | bytes) -> Replay:
        """The moves of the next chunk of whole lines, from where the last chunk left off
        (its start position, modes, offsets, feed and line count)."""
        raw = chunk.encode("ascii", "replace") if isinstance(chunk, str) else bytes(chunk)
        first_line = self.lines
        self.lines += raw.count(b"\n") + (0 if raw.endswith(b"\n") or not raw else 1)
        floors = _floors(raw, first_line)
        start = self.pos.copy()
        code, line, words = text.commands(raw) if text.available() else _commands(raw)
        keep = code >= 0
        if not keep.any():  # no G or M command (only comments, T0, N12 ...)
            return Replay(start[None], np.zeros(0, bool), np.zeros(0, np.int64), floors=floors)
        code, cmd_line = code[keep], line[keep] + first_line + 1
        words = {k: v[keep] for k, v in words.items()}
        with np.errstate(invalid="ignore", over="ignore"):  # a number too long for a double is infinite
            return self._run(code, cmd_line, words, start, floors)

    def _run(self, code: np.ndarray, cmd_line: np.ndarray, words: dict, start: np.ndarray, floors: np.ndarray) -> Replay:
        # G28 is two rows: up to the homed height, then over to the homed position.
        g28 = code == 28
        rows = np.repeat(np.arange(len(code)), np.where(g28, 2, 1))
        second = np.concatenate([[False], rows[1:] == rows[:-1]])
        code, cmd_line = code[rows], cmd_line[rows]
        w = {k: v[rows] for k, v in words.items()}
        g28 = code == 28
        move = (code == 0) | (code == 1)
        absolute = self._mode(code, 90, 91, self.absolute)
        e_absolute = self._mode(code, 1082, 1083, self.e_absolute)
        # Positions, one numpy pass per run between G92s that set an axis and homings, which
        # clear G92's offsets (Marlin's set_axis_is_at_home zeroes its position shift).
        g92 = code == 92
        g92_axes = g92 & ~(np.isnan(w["X"]) & np.isnan(w["Y"]) & np.isnan(w["Z"]))
        homed = g28 & second
        pos = np.empty((len(code), 3))
        cuts = np.concatenate([[0], np.flatnonzero(g92_axes | homed) + 1, [len(code)]])
        at = self.pos.copy()
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            if hi <= lo:
                continue
            s = slice(lo, hi)
            for a, ch in enumerate("XYZ"):
                given = move[s] & ~np.isnan(w[ch][s])
                home = g28[s] & (second[s] if a < 2 else True)
                sets = (given & absolute[s]) | home
                set_to = np.where(home, self.home[a], w[ch][s] + self.offset[a])
                adds = np.where(given & ~absolute[s], w[ch][s], 0.0)
                pos[s, a] = _restart_sum(sets, set_to, adds, at[a])
            at = pos[hi - 1].copy()
            if homed[hi - 1]:
                self.offset[:] = 0.0
            elif g92_axes[hi - 1]:
                for a, ch in enumerate("XYZ"):
                    if not np.isnan(w[ch][hi - 1]):
                        self.offset[a] = at[a] - w[ch][hi - 1]
        # The extruder: absolute values and G92 set it, relative values add to it.
        e_given = ~np.isnan(w["E"])
        e_sets = (move & e_given & e_absolute) | (g92 & e_given)
        e_adds = np.where(move & e_given & ~e_absolute, w["E"], 0.0)
        e = _restart_sum(e_sets, np.nan_to_num(w["E"]), e_adds, self.e)
        de = np.where(move, np.diff(np.concatenate([[self.e], e])), 0.0)
        f_given = move & ~np.isnan(w["F"])
        last_f = _last_index(f_given)
        feed = np.where(last_f >= 0, w["F"][np.maximum(last_f, 0)] / 60.0, self.feed)
        feed = np.where(g28, self.homing_mm_s, feed)
        dwell = code == 4
        dwell_s = float(np.nansum(w["P"][dwell]) / 1000.0 + np.nansum(w["S"][dwell]))
        # Moves: rows that go somewhere; the others may still move the extruder alone.
        motion = move | g28
        prev = np.vstack([start[None], pos[:-1]])
        went = motion & np.any(np.abs(pos - prev) >= 1e-9, axis=1)
        # A row that does not move keeps the position it started from, so "went" compares
        # with the last position reached, as the firmware does.
        still = move & ~went
        extruding = de[went] > 1e-9
        pts = np.vstack([start[None], pos[went]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self.pos = pos[-1].copy()
        self.e = float(e[-1])
        self.feed = float(feed[move][-1]) if move.any() else self.feed
        self.absolute, self.e_absolute = bool(absolute[-1]), bool(e_absolute[-1])
        e_only = still & (de != 0)
        return Replay(pts, extruding, cmd_line[went], float(np.maximum(de[went], 0).sum()), float(seg[~extruding].sum()),
                      float(seg[extruding].sum()), int((de[still] < 0).sum()), feed[went], dwell_s,
                      np.abs(de[e_only]), feed[e_only], floors)

    @staticmethod
    def _mode(code: np.ndarray, on: int, off: int, state: bool) -> np.ndarray:
        """A modal flag after each row: set by ``on``, cleared by ``off``."""
        event = (code == on) | (code == off)
        last = _last_index(event)
        return np.where(last >= 0, code[np.maximum(last, 0)] == on, state)


def _restart_sum(sets: np.ndarray, set_to: np.ndarray, adds: np.ndarray, start: float) -> np.ndarray:
    """A value after each row, where rows set it (``sets``, to ``set_to``) or add ``adds`` to it:
    a cumulative sum that restarts at every set."""
    cs = np.cumsum(np.where(sets, 0.0, adds))
    last = _last_index(sets)
    base = np.where(last >= 0, set_to[np.maximum(last, 0)] - cs[np.maximum(last, 0)], start)
    return base + cs


def replay(text: str, home: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Replay:
    """Positions, printing state, line numbers and feeds of every motion command of ``text``."""
    return Parser(home).parse(text)
