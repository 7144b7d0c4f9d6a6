"""``arxelctl audit``: replay G-code and check it against the nozzle model, chunk by chunk.

It reads only G-code and a profile, never a grid, so it checks the planner independently
of the planner's own bookkeeping. The text is replayed as it comes (``arxeld.gcode.replay``)
and checked in print order against the printed points that a later move can still reach,
so memory stays flat in the file's length. Consecutive moves in one direction and one
printing state are one stroke (see ``arxeld.geometry.nozzle``); a stroke that may go on in
the next chunk waits for it, so the findings do not depend on where the chunks are cut.

What can still be reached: a printed point is hit only by a tip below it (by less than half
a strand above it), and by nothing farther away sideways than the print head. The planner
announces, at the start of each chunk it writes, ``; floor Z``: no position from there on
is lower than Z. The audit holds the file to every floor it announced (a position below one
is a finding) and forgets the material that no tip above the floor can touch. For a file
that announces none (G-code from elsewhere), ``audit_file`` replays it once first for the
lowest position from every 2,000th line on, and the audit forgets by those
(``assume_floors``), so its memory stays flat as well.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ArxelError, CancelToken
from ..geometry.active import ActiveSet
from ..geometry.nozzle import EPS_Z, Nozzle, Samples, merge_collinear, move_hits, sample_moves, supported_starts
from .estimate import print_seconds
from .replay import Parser, Replay, _floors, replay

__all__ = ["Auditor", "Finding", "Totals", "audit", "audit_file", "replay", "Replay"]

READ_BYTES = 4 << 20  # how much of a file the audit replays at once
Progress = Callable[[str, int, int], None]  # (step, bytes done, bytes in all)


@dataclass
class Finding:
    kind: str  # collision | floating | outside | floor
    line: int
    detail: str


@dataclass
class Totals:
    """What the replay adds up over the whole file."""

    extruded_mm: float = 0.0
    travel_mm: float = 0.0
    printed_mm: float = 0.0
    retracts: int = 0
    dwell_s: float = 0.0
    print_s: float = 0.0
    lines: int = 0
    moves: int = 0


class Auditor:
    """Feed it G-code in whole lines (``feed``), then ``finish``: totals and findings, at most
    ``limit`` of each kind. Strokes are checked ``chunk`` at a time; ``cancel`` is checked
    before each of those."""

    def __init__(self, profile, limit: int = 1000, chunk: int = 2_000, cancel: CancelToken | None = None):
        self.profile, self.limit, self.chunk, self.cancel = profile, limit, chunk, cancel
        self.nozzle = Nozzle.from_profile(profile)
        self.parser = Parser.for_profile(profile)
        self.totals = Totals()
        self.findings: list[Finding] = []
        self.counts = {"collision": 0, "floating": 0, "outside": 0, "floor": 0}
        # Moves not yet cut into strokes: the last stroke may go on in the next chunk.
        self.pend_pts, self.pend_ext, self.pend_line = self.parser.pos[None].copy(), np.zeros(0, bool), np.zeros(0, np.int64)
        # The active set: printed sample points, tagged with the stroke and the line that printed
        # each and its place in print order; ``drop_z``: what lies at or below it is out of reach.
        self.active = ActiveSet(2 * self.nozzle.head_reach, tags=3)
        self.printed_samples, self.drop_z = 0, -np.inf
        self.strokes = 0  # strokes checked so far
        self.prev_printed = False  # whether the last checked stroke printed
        self.floor_lines, self.floor_z = np.array([0]), np.array([-np.inf])  # running maximum of announced floors
        self.assumed_lines, self.assumed_z = np.array([0]), np.array([-np.inf])  # floors known, not announced

    def feed(self, text: str | bytes) -> None:
        self._take(self.parser.parse(text), final=False)

    def finish(self) -> tuple[Totals, list[Finding]]:
        self._take(self.parser.parse(b""), final=True)
        self.totals.lines = self.parser.lines
        return self.totals, self.findings

    def _add(self, kind: str, line: int, detail: str) -> None:
        if self.counts[kind] < self.limit:
            self.counts[kind] += 1
            self.findings.append(Finding(kind, line, detail))

    def assume_floors(self, lines: np.ndarray, z: np.ndarray) -> None:
        """No position after line ``lines[i]`` is lower than ``z[i]`` (both rising), as the
        caller knows from the file itself: the audit forgets what lies out of reach from
        there on, and checks nothing against these floors."""
        self.assumed_lines = np.concatenate([[np.iinfo(np.int64).min], lines]).astype(np.int64)  # sorted: -inf first
        self.assumed_z = np.concatenate([[-np.inf], z])

    def _floor_at(self, lines: np.ndarray) -> np.ndarray:
        """The highest floor announced before each line (-inf before any)."""
        return self.floor_z[np.searchsorted(self.floor_lines, lines, "left") - 1]

    def _known_floor_at(self, lines: np.ndarray) -> np.ndarray:
        """The highest floor announced or assumed before each line: what the audit forgets by."""
        return np.maximum(self._floor_at(lines), self.assumed_z[np.searchsorted(self.assumed_lines, lines, "left") - 1])

    def _take(self, rp: Replay, final: bool) -> None:
        t, m = self.totals, self.profile.machine
        t.extruded_mm += rp.extruded_mm
        t.travel_mm += rp.travel_mm
        t.printed_mm += rp.printed_mm
        t.retracts += rp.retracts
        t.dwell_s += rp.dwell_s
        t.print_s += print_seconds(rp, self.profile)
        t.moves += len(rp.line)
        if len(rp.floors):
            z = np.maximum.accumulate(np.concatenate([self.floor_z[-1:], rp.floors[:, 1]]))[1:]
            self.floor_lines = np.concatenate([self.floor_lines, rp.floors[:, 0].astype(np.int64)])
            self.floor_z = np.concatenate([self.floor_z, z])
        moved = rp.points[1:]
        if len(moved):
            # A number too long for a double reads as infinity, and infinity less infinity
            # (relative moves) as NaN: no such position is inside the build volume.
            out = (np.hypot(moved[:, 0], moved[:, 1]) > m.build_radius_mm + 1e-6) | (moved[:, 2] > m.build_height_mm + 1e-6) \
                | (moved[:, 2] < -1e-6) | ~np.isfinite(moved).all(axis=1)
            for i in np.flatnonzero(out)[:self.limit - self.counts["outside"]]:
                self._add("outside", int(rp.line[i]), f"position {np.round(moved[i], 3).tolist()} is outside the build "
                          f"volume (radius {m.build_radius_mm:g}, height {m.build_height_mm:g} mm)")
            floor = self._floor_at(rp.line)
            low = np.minimum(rp.points[:-1, 2], moved[:, 2])
            for i in np.flatnonzero(low < floor - 1e-6)[:self.limit - self.counts["floor"]]:
                k = np.searchsorted(self.floor_lines, rp.line[i], "left") - 1
                self._add("floor", int(rp.line[i]), f"the move to {np.round(moved[i], 3).tolist()} goes below the floor of "
                          f"{floor[i]:g} mm announced at line {int(self.floor_lines[k])}")
        pts = np.vstack([self.pend_pts, moved])
        ext = np.concatenate([self.pend_ext, rp.extruding])
        line = np.concatenate([self.pend_line, rp.line])
        if len(ext) == 0:
            return
        cut = merge_collinear(pts, ext)  # also cut wherever printing starts or stops
        done = cut if final else cut[:-1]  # the last stroke may go on
        if len(done) >= 2:
            self._strokes(pts[done[:-1]], pts[done[1:]], ext[done[:-1]], line[done[:-1]],
                          next_line=int(line[done[-1]]) if done[-1] < len(ext) else np.iinfo(np.int64).max)
        keep_from = done[-1]
        self.pend_pts, self.pend_ext, self.pend_line = pts[keep_from:], ext[keep_from:], line[keep_from:]

    def _strokes(self, s_start: np.ndarray, s_end: np.ndarray, s_ext: np.ndarray, s_line: np.ndarray,
                 next_line: int) -> None:
        """Check strokes in print order, ``chunk`` at a time, against the active set."""
        nozzle, first = self.nozzle, self.strokes
        n = len(s_start)
        prev_printed = np.concatenate([[self.prev_printed], s_ext[:-1]])
        self.strokes += n
        self.prev_printed = bool(s_ext[-1])
        # Printed points stay in the active set only while a later stroke may go below them
        # (or within ρ or half a strand of their height, which a stroke may start on or
        # graze): the print rises slab by slab, so the set stays about one floor of material.
        # A chunk's strokes are close together, so each chunk meets only the active points
        # within the head's reach of its own box.
        later_floor = self._known_floor_at(np.concatenate([s_line[1:], [next_line]]))
        for a in range(0, n, self.chunk):
            if self.cancel is not None:
                self.cancel.check()
            b = min(a + self.chunk, n)
            mine = a + np.flatnonzero(s_ext[a:b])
            made = sample_moves(s_start[mine], s_end[mine])  # the points the printing strokes print
            seq = self.printed_samples + np.arange(len(made.move))
            self.printed_samples += len(made.move)
            new_tags = np.column_stack([first + mine[made.move], s_line[mine[made.move]], seq])
            # The chunk's nozzle positions lie on its strokes, between their ends: what they may
            # meet is what lies within the head's reach of their box, their own prints among it.
            lo = np.minimum(s_start[a:b, :2].min(axis=0), s_end[a:b, :2].min(axis=0)) - nozzle.head_reach
            hi = np.maximum(s_start[a:b, :2].max(axis=0), s_end[a:b, :2].max(axis=0)) + nozzle.head_reach
            old_q, old_tags = self.active.within(lo, hi, self.drop_z)
            q = np.concatenate([old_q, made.points])
            tags = np.concatenate([old_tags, new_tags])
            printed = Samples(q, tags[:, 0], q, q)  # move_hits reads a printed sample's point and stroke only
            # A stroke stays attached to the one just before it when that one printed and ended here.
            stroke = first + np.arange(a, b)
            attached = np.where(prev_printed[a:b], stroke - 1, -1)
            si, sk, qi = move_hits(nozzle, s_start[a:b], s_end[a:b], stroke, printed, tags[:, 0], attached=attached)
            if len(si) and self.counts["collision"] < self.limit:
                # Each stroke's first position that hits, and the earliest printed point it hits.
                by_tip = np.lexsort((tags[qi, 2], sk, si))
                si, sk, qi = si[by_tip], sk[by_tip], qi[by_tip]
                one = np.unique(si, return_index=True)[1][:self.limit]
                for i, k, j in zip(si[one], sk[one], qi[one]):
                    tip = sample_moves(s_start[a + i], s_end[a + i]).points[k]
                    self._add("collision", int(s_line[a + i]),
                              f"the nozzle at {np.round(tip, 3).tolist()} hits material printed by line "
                              f"{int(tags[j, 1])} at {np.round(q[j], 3).tolist()}")
            # Support: every printing stroke that does not continue a printing stroke starts
            # on the bed or within ρ of material printed by an earlier stroke.
            starts = mine[~prev_printed[mine] & (s_start[mine, 2] > EPS_Z)]
            if len(starts):
                supported = supported_starts(s_start[starts], first + starts, q, tags[:, 0], nozzle.joint_radius - 1e-9)
                for i in starts[~supported][:self.limit - self.counts["floating"]]:
                    self._add("floating", int(s_line[i]), f"printing starts at {np.round(s_start[i], 3).tolist()}, "
                              "neither on the bed nor on printed material")
            self.active.add(made.points, new_tags)
            self.drop_z = later_floor[b - 1] - max(nozzle.joint_radius, nozzle.strand)


def audit(text: str, profile, limit: int = 1000, chunk: int = 2_000,
          cancel: CancelToken | None = None) -> tuple[Totals, list[Finding]]:
    """Replay ``text`` and list collisions, unsupported extruding strokes, positions outside
    the build volume and below an announced floor, each with its line number (at most
    ``limit`` of each kind). ``cancel`` is checked before each chunk of strokes."""
    auditor = Auditor(profile, limit, chunk, cancel)
    auditor.feed(text)
    return auditor.finish()


def _blocks(path: Path, progress: Progress | None = None, step: str = ""):
    """The file in whole lines, ``READ_BYTES`` at a time (cut after a newline), telling
    ``progress`` (step, bytes so far, file size) after each. Raises UnicodeDecodeError, with
    its offset in the file, on a non-ASCII byte."""
    offset, tail, size = 0, b"", path.stat().st_size
    with open(path, "rb") as f:
        while True:
            block = f.read(READ_BYTES)
            data = tail + block
            end = data.rfind(b"\n") + 1 if block else len(data)
            whole, tail = data[:end], data[end:]
            try:
                whole.decode("ascii")
            except UnicodeDecodeError as exc:  # where in the file, not in the block
                raise UnicodeDecodeError("ascii", exc.object, offset + exc.start, offset + exc.end, exc.reason) from None
            offset += len(whole)
            yield whole
            if progress is not None:
                progress(step, offset, size)
            if not block:
                return


FLOOR_LINES = 2_000  # lines per floor that audit_file finds in a file that announces none


def _lowest_ahead(path: Path, profile, progress: Progress | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """For a file whose first block announces no floor (no ``; floor Z`` that reads as one):
    every ``FLOOR_LINES`` lines, the lowest position from there to the end of the file, as
    (line before, height) for ``Auditor.assume_floors`` (one replay of the file, no checks).
    None for a file that announces floors, as planned G-code does from its first lines."""
    parser, lowest = Parser.for_profile(profile), np.zeros(0)
    for block in _blocks(path, progress, "floors"):
        if parser.lines == 0 and len(_floors(block, 0)):  # planned G-code: no need to replay its first block twice
            return None
        rp = parser.parse(block)
        group = rp.line // FLOOR_LINES  # each move's group of lines, and its lower end
        if len(group):
            low = np.minimum(rp.points[:-1, 2], rp.points[1:, 2])
            lowest = np.concatenate([lowest, np.full(int(group[-1]) + 1 - len(lowest), np.inf)])
            # A position that is not a number (see Auditor._take) could be anywhere: nothing
            # printed before it is forgotten.
            np.minimum.at(lowest, group, np.where(np.isnan(low), -np.inf, low))
    lowest = np.minimum.accumulate(lowest[::-1])[::-1]
    return np.arange(len(lowest)) * FLOOR_LINES - 1, lowest


def audit_file(path: Path, profile, limit: int = 1000,
               progress: Progress | None = None) -> tuple[Totals, list[Finding]]:
    """``audit`` of a file, read ``READ_BYTES`` at a time, so that memory stays flat in the
    file's length (for a file without floors, after a first replay that finds them: see
    ``_lowest_ahead``). ``progress`` hears (step, bytes done, bytes in all) after each block,
    step "floors" for that first replay and "audit" for the audit. Raises
    UnicodeDecodeError on a non-ASCII byte."""
    auditor = Auditor(profile, limit)
    before = path.stat()
    if (found := _lowest_ahead(path, profile, progress)) is not None:
        auditor.assume_floors(*found)
    for block in _blocks(path, progress, "audit"):
        auditor.feed(block)
    after = path.stat()
    if found is not None and (before.st_size, before.st_mtime_ns) != (after.st_size, after.st_mtime_ns):
        raise ArxelError(path, None, "the file changed while it was audited (its floors were found in the first "
                         "replay)", "audit it again once it is written")
    return auditor.finish()
