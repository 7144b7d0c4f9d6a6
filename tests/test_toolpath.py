"""The toolpath: G-code that matches the toolpath arrays, its own audit (seeded faults), the
trapezoid time estimate, the build volume, line lengths, arxel comments and the end block."""

import json
import math
import re

import numpy as np
import pytest
import trimesh

import bruteforce as bf
from arxeld.design.grammar import KINDS
from arxeld.design.toolpath import TRAVEL, build
from arxeld.design.wire import LeafStrokes, Templates, commanded, split_at_slabs
from arxeld.errors import ArxelError, CancelToken
from arxeld.gcode import audit as audit_module
from arxeld.gcode.audit import Auditor, audit, audit_file, replay
from arxeld.gcode.estimate import move_seconds, print_seconds
from arxeld.gcode.replay import Parser
from arxeld.job import load_job
from arxeld.pipeline import collect_grammars, run
from arxeld.pluginmanager import make_plugin_manager
from arxeld.profile import load_profile

from conftest import EXAMPLES, run_cli

PROFILE = "generic-marlin-delta"


def _stages_by_hand(job, pm):
    """The grid the built-in stages make for ``job`` (discretise to budget)."""
    grammars = collect_grammars(pm, job.profile.nozzle.cone_half_angle_deg)
    grid = pm.hook.arxel_discretise(job=job, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_subdivide(job=job, grid=grid, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_grammar(job=job, grid=grid, grammars=grammars, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_solve(job=job, grid=grid, progress=None, cancel=CancelToken())
    return pm.hook.arxel_budget(job=job, grid=grid, progress=None, cancel=CancelToken())


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    """A 24 x 24 x 16 mm box at R = 8 with one level-1 corner: the plan, its grid and its G-code."""
    d = tmp_path_factory.mktemp("box")
    trimesh.creation.box(extents=(24.0, 24.0, 16.0)).export(d / "box.stl")
    (d / "job.yaml").write_text("mesh: box.stl\nresolution: 8\nregions:\n  - name: corner\n"
                                "    box: {min: [-12, -12, -8], max: [-4, -4, 0]}\n    level: 1\n    density: 0.8\n")
    job = load_job(d / "job.yaml")
    report = run(job, make_plugin_manager(entry_points=False), d / "out")
    grid = _stages_by_hand(job, make_plugin_manager(entry_points=False))
    return {"dir": d, "job": job, "report": report, "grid": grid, "profile": job.profile,
            "gcode": (d / "out" / "print.gcode").read_text()}


def motion_lines(text):
    """(line number, command word, {letter: value}) of every G0/G1 line."""
    out = []
    for n, raw in enumerate(text.splitlines(), 1):
        code = raw.split(";")[0].strip()
        if code.startswith(("G0 ", "G1 ")):
            words = code.split()
            out.append((n, words[0], {w[0]: float(w[1:]) for w in words[1:]}))
    return out


# --- the leaves' placed strokes ----------------------------------------------------------------

def test_leaf_strokes_hold_each_leafs_commanded_strokes_in_print_order(box):
    """Offsets plus one segment array, filled per (shape, edge): checked leaf by leaf against
    ``commanded`` of the shape cut at its slab boundaries, placed at the leaf's corner, and
    against grid.npz."""
    grid, profile = box["grid"], box["profile"]
    wire = profile.wire
    templates = Templates.of(grid, profile)
    st = LeafStrokes.of(grid, templates)
    f = grid.leaves.fields
    assert np.array_equal(f["order"][st.rows], np.arange(len(st.rows)))
    sizes, corners = grid.leaf_sizes(), grid.leaf_ijk() * grid.leaf_sizes()[:, None]
    assert any(templates.pieces(e) > 1 for e in set(sizes.tolist()))  # the cut is exercised
    for i, leaf in enumerate(st.rows.tolist()):
        shape = grid.grammar.shapes[int(f["shape"][leaf]) * 4 + int(f["rotation"][leaf]) // 90] * sizes[leaf]
        pitch = templates.pitch(sizes[leaf])
        want = commanded(split_at_slabs(shape, pitch) if templates.pieces(sizes[leaf]) > 1 else shape, wire)
        assert np.allclose(st.points[st.pptr[i]:st.pptr[i + 1]], want.points + corners[leaf])
        assert np.array_equal(st.kind[st.sptr[i]:st.sptr[i + 1]], want.kind)
        assert np.array_equal(st.whole("flow")[st.sptr[i]:st.sptr[i + 1]], want.flow)
    npz = np.load(box["dir"] / "out" / "grid.npz")
    assert np.array_equal(npz["stroke_pptr"], st.pptr) and np.array_equal(npz["stroke_points"], st.points)
    assert np.array_equal(npz["stroke_rows"], st.rows) and np.array_equal(npz["stroke_kind"], st.kind)


# --- G-code against the toolpath ---------------------------------------------------------------

def test_gcode_positions_and_extrusion_match_the_toolpath(box):
    profile, grid = box["profile"], box["grid"]
    assert box["report"]["arxels"]["by_level"] == {"0": 17, "1": 8}
    tp = build(grid, profile)
    moves = [m for m in motion_lines(box["gcode"]) if "X" in m[2]]
    assert len(moves) == len(tp.points) > 50
    xyz = np.array([[m[2]["X"], m[2]["Y"], m[2]["Z"]] for m in moves])
    assert np.abs(xyz - tp.points).max() <= 0.0005 + 1e-9  # the toolpath, rounded to 3 decimals
    assert [m[1] for m in moves] == ["G0" if k == TRAVEL else "G1" for k in tp.kind]
    # Absolute E on every printing line: cumulative (line width / filament diameter)² × flow × length.
    per_mm = (profile.wire.line_width_mm / profile.filament.diameter_mm) ** 2
    flows = np.array([getattr(profile.flow_pct, k) for k in KINDS]) / 100
    prev = np.vstack([tp.start[None], tp.points[:-1]])
    length = np.linalg.norm(tp.points - prev, axis=1)
    printing = tp.kind != TRAVEL
    de = np.where(printing, length * per_mm * flows[np.where(printing, tp.kind, 0)] * tp.flow, 0)
    e_lines = np.array([m[2]["E"] for m in moves if m[1] == "G1"])
    assert np.allclose(e_lines, np.cumsum(de)[printing], atol=1e-5, rtol=0)
    # Total: printed length × (w/d)² × flow, from the G-code alone and from the toolpath.
    total = bf.total_extrusion(box["gcode"])
    assert total == pytest.approx(float(de.sum()), abs=1e-4)
    assert total == pytest.approx(box["report"]["estimate"]["filament_mm"], abs=2e-3)
    assert box["report"]["path"]["printed_mm"] == pytest.approx(float(length[printing].sum()), abs=2e-3)
    # Each printing move extrudes (w/d)² per mm, twice that on the ease-up part of an UP stroke.
    ease = 0
    pos = np.zeros(3)
    e = 0.0
    for _, word, w in motion_lines(box["gcode"]):
        new = np.array([w.get("X", pos[0]), w.get("Y", pos[1]), w.get("Z", pos[2])])
        d = float(np.linalg.norm(new - pos))
        if word == "G1" and d > 0:
            ratio = (w["E"] - e) / d / per_mm
            assert ratio == pytest.approx(1.0, abs=0.02) or ratio == pytest.approx(2.0, abs=0.04), (w, ratio)
            if ratio > 1.5:
                ease += 1
                assert new[2] > pos[2] and d == pytest.approx(profile.wire.ease_up_mm, abs=2e-3)
        if "E" in w:
            e = w["E"]
        pos = new
    assert ease > 0


def test_retracts_are_primed_before_printing_and_flat_strokes_dwell(box):
    profile = box["profile"]
    lines = box["gcode"].splitlines()
    e, retracted = 0.0, False
    for n, line in enumerate(lines, 1):
        m = re.fullmatch(r"G1 E([-\d.]+) F\d+", line)
        if m:
            new = float(m[1])
            if new < e:
                assert new == pytest.approx(e - profile.wire.retract_mm, abs=1e-5) and not retracted, n
                retracted = True
            else:
                assert new == pytest.approx(e + profile.wire.retract_mm, abs=1e-5) and retracted, n
                retracted = False
            e = new
        elif line.startswith("G1 X"):
            assert not retracted, f"line {n} prints while retracted"
            e = float(re.search(r" E([-\d.]+)", line)[1])
    tp = build(box["grid"], profile)
    assert sum(line == "G4 P100" for line in lines) == int((tp.kind == KINDS.index("flat")).sum()) > 0


def test_toolpath_is_centred_with_its_lowest_floor_on_the_bed(box):
    tp = build(box["grid"], box["profile"])
    prev = np.vstack([tp.start[None], tp.points[:-1]])
    printing = tp.kind != TRAVEL
    printed = np.vstack([prev[printing], tp.points[printing]])
    assert printed[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert tp.points[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    # Every stroke stays inside the arxel boxes: 3 x 3 cells of 8 mm centred on the origin.
    assert np.all(np.abs(printed[:, :2]) <= 12 + 1e-9)
    assert box["grid"].leaves is not None and len(tp.points) > 0


# --- line lengths, comments, start and end ------------------------------------------------------

@pytest.fixture(scope="module")
def ulna_gcode(tmp_path_factory):
    out = tmp_path_factory.mktemp("ulna") / "out"
    job = load_job(EXAMPLES / "ulna" / "job.yaml")
    report = run(job, make_plugin_manager(entry_points=False), out)
    return {"out": out, "report": report, "profile": job.profile, "gcode": (out / "print.gcode").read_text(),
            "grid": json.loads((out / "grid.json").read_text())}


@pytest.mark.parametrize("which", ["box", "ulna_gcode"])
def test_lines_fit_the_firmware_and_arxels_are_marked(which, request):
    p = request.getfixturevalue(which)
    text, profile = p["gcode"], p["profile"]
    limit = profile.firmware.max_cmd_size - 20  # room for "N<n> " and "*<checksum>"
    lines = text.splitlines()
    assert max(len(line.encode("ascii")) for line in lines) <= limit
    assert text.endswith("\n") and text.isascii()
    marks = [line for line in lines if line.startswith("; arxel ")]
    assert marks and all(re.fullmatch(r"; arxel \d+ level \d+ piece \d+", m) for m in marks)
    # Every arxel's first piece is marked once, and every piece starts with a mark.
    assert sum(m.endswith(" piece 0") for m in marks) == p["report"]["arxels"]["leaves"]
    rep = p["report"]
    pieces = {int(lv): rep["slabs"]["pieces"][f"{rep['grid']['resolution_mm'] / 2 ** int(lv):g}"]
              for lv in rep["arxels"]["by_level"]}
    assert len(marks) == sum(n * pieces[int(lv)] for lv, n in rep["arxels"]["by_level"].items())
    assert max(pieces.values()) > 1
    # Heaters: set in the start block, off after the last move.
    last_move = max(i for i, line in enumerate(lines) if line.startswith(("G0 ", "G1 ")))
    for off in ("M104 S0", "M140 S0"):
        assert off in lines[last_move + 1:], off
    t = profile.temperatures
    first_move = min(i for i, line in enumerate(lines) if line.startswith(("G0 ", "G1 ")))
    assert f"M104 S{t.hotend_c:g}" in lines[:first_move] and f"M109 S{t.hotend_c:g}" in lines[:first_move]


def test_every_printed_position_is_inside_the_build_volume(ulna_gcode):
    m = ulna_gcode["profile"].machine
    rp = bf.read_gcode(ulna_gcode["gcode"])
    ends = np.array([mv.end for mv in rp])
    assert np.hypot(ends[:, 0], ends[:, 1]).max() <= m.build_radius_mm
    assert 0 <= ends[:, 2].min() and ends[:, 2].max() <= m.build_height_mm


# --- the audit ------------------------------------------------------------------------------------

HEAD = "G21\nG90\nM82\nG92 E0\n"
CLEAN = HEAD + ("G0 X0 Y0 Z1\nG0 X0 Y0 Z0\n"
                "G1 X0 Y0 Z10 E1 F300\n"            # a post from the bed
                "G0 X0 Y0 Z12\nG0 X30 Y0 Z12\nG0 X30 Y0 Z0\n"
                "G1 X30 Y0 Z10 E2 F300\n"           # another, 30 mm away: beyond the print head
                "G0 X30 Y0 Z12\n"
                "M104 S0\n")
COLLISION = HEAD + ("G0 X0 Y0 Z0\n"
                    "G1 X0 Y0 Z10 E1 F300\n"        # a post from the bed
                    "G0 X0 Y0 Z12\nG0 X5 Y0 Z12\nG0 X5 Y0 Z8\n"
                    "G0 X1 Y0 Z8\n")                # line 10: the tip slides under the post's cone
HEAD_STRIKE = HEAD + ("G0 X0 Y0 Z0\n"
                      "G1 X0 Y0 Z10 E1 F300\n"      # a post from the bed
                      "G0 X0 Y0 Z12\nG0 X8 Y0 Z12\n"
                      "G0 X8 Y0 Z0\n")              # line 9: 8 mm beside the post, far outside the cone,
#                                                      but the post stands 10 mm over the tip, into the head
SWEEP = HEAD + ("G0 X0 Y0 Z0\n"
                "G1 X0 Y0 Z10 E1 F300\n"            # a post from the bed
                "G0 X0 Y0 Z12\nG0 X-5 Y0 Z12\nG0 X-5 Y0 Z10\n"
                "G0 X5 Y0 Z10\n")                   # line 10: a sweep across the post's top at its height
FLOATING = HEAD + ("G0 X30 Y0 Z5\n"
                   "G1 X30 Y0 Z10 E1 F300\n")       # line 6: printing starts 5 mm up, on nothing
OUTSIDE = HEAD + ("G0 X0 Y0 Z0\nG1 X0 Y0 Z5 E1 F300\nG0 X0 Y0 Z6\n"
                  "G0 X150 Y0 Z6\n"                 # line 8: beyond the 140 mm radius
                  "G0 X0 Y0 Z6\n")
SEEDED = {"collision": (COLLISION, 10), "floating": (FLOATING, 6), "outside": (OUTSIDE, 8),
          "head": (HEAD_STRIKE, 9), "sweep": (SWEEP, 10)}


def test_replay_follows_relative_modes_feeds_and_comments():
    """Found by mutation testing: the replay's relative XYZ and E, feed units, comments,
    retract count and start position were not pinned down by any test."""
    text = ("G21\nG90\nM83\nG92 E0\n"
            "G1 X10 Y0 Z0 E1 F600 ; a comment: X99 E9\n"   # 10 mm at 10 mm/s, relative E
            "G91\nG1 X5 E0.5\n"                            # relative: to X15
            "G1 E-0.3\nG1 E0.3\n"                          # a retract and a prime, no move
            "G90\nM82\nG1 X0 Y5 Z0 E2.5 F1200\n")  # absolute again: E 1.5 so far, 1 more
    rp = replay(text)
    assert rp.points.tolist() == [[0, 0, 0], [10, 0, 0], [15, 0, 0], [0, 5, 0]]
    assert rp.extruding.tolist() == [True, True, True] and rp.line.tolist() == [5, 7, 12]
    assert rp.feed.tolist() == [10.0, 10.0, 20.0]
    assert rp.retracts == 1 and rp.extruded_mm == pytest.approx(2.5)
    assert rp.printed_mm == pytest.approx(15 + math.hypot(15, 5)) and rp.travel_mm == 0


def test_replay_reads_loose_text_as_it_reads_strict_text():
    """Spaces after letters, line numbers, checksums, lower case and G01 go through the
    replay's general tokeniser; the same moves written strictly through its fast one."""
    strict = "G90\nM83\nG1 X10 Y0 Z0 E1 F600\nG92 X0\nG1 X2 Y1 E0.5\nG91\nG1 Z1\nG4 P250 S1\n"
    loose = "g90\nM83\nG1 X 10 Y0 Z0 E1 F600\nN7 G1 X99 *12\nG92 X0\nG01 X2 Y1 E0.5 *71\nG91\nG1 Z1\nG4 P250 S1\n"
    a, b = replay(strict), replay(loose)
    assert a.points.tolist() == b.points.tolist() == [[0, 0, 0], [10, 0, 0], [12, 1, 0], [12, 1, 1]]
    assert a.line.tolist() == [3, 5, 7] and b.line.tolist() == [3, 6, 8]
    assert a.extruded_mm == b.extruded_mm == 1.5 and a.dwell_s == b.dwell_s == 1.25
    parser = Parser()
    assert len(parser.parse("T0\nN5 X3\n").line) == 0 and parser.lines == 2  # words, but no command


def test_the_numpy_replay_reads_a_malformed_number_without_raising(monkeypatch):
    """Strictly formed but for the number: newer numpy raises where it used to warn."""
    from arxeld.gcode import text

    monkeypatch.setattr(text, "_lib", None)
    rp = replay("G1 X1-2 Y3 Z4\nG1 X5 Y6 Z7\n")
    assert rp.points.tolist() == [[0, 0, 0], [1, 3, 4], [5, 6, 7]] and rp.line.tolist() == [1, 2]
    # A stray byte is not strictly formed text either (numpy 1.26's fromstring read "#" as -1).
    assert replay("\n#G0 X2 Y0 Z1\n").points.tolist() == [[0, 0, 0], [2, 0, 1]]


def test_the_replay_starts_at_home_and_g28_rises_before_it_moves_over():
    text = "G1 X10 Y0 Z5 F600\nG28\nG1 X0 Y0 Z200\n"
    rp = Parser(home=(0.0, 0.0, 250.0)).parse(text)
    assert rp.points.tolist() == [[0, 0, 250], [10, 0, 5], [10, 0, 250], [0, 0, 250], [0, 0, 200]]
    assert rp.line.tolist() == [1, 2, 2, 3]


def test_g28_clears_the_offsets_of_g92_as_marlin_does():
    """Marlin's homing zeroes the position shift that G92 set (set_axis_is_at_home), so after
    G28 the coordinates are the machine's again; before it they are shifted."""
    text = "G1 X10 Y0 Z5 F600\nG92 X0 Z0\nG1 X5 Z1\nG28\nG1 X5 Y0 Z1\n"
    for cut in range(text.count("\n") + 1):  # the same wherever the text is cut
        parser = Parser(home=(0.0, 0.0, 250.0))
        lines = text.splitlines(keepends=True)
        points = np.vstack([parser.parse("".join(lines[:cut])).points[1:], parser.parse("".join(lines[cut:])).points[1:]])
        assert points.tolist() == [[10, 0, 5], [15, 0, 6], [15, 0, 250], [0, 0, 250], [5, 0, 1]], cut


def test_the_audit_does_not_depend_on_where_the_text_is_cut(box):
    """Fed at every cut of a seeded fault, and a planned file in blocks of a few lines, the
    streaming audit finds what the whole text gives: strokes that run on over a cut wait for
    the next chunk, and the active set and modal state carry over."""
    profile = box["profile"]
    # A sweep through a post in two collinear moves is one stroke, found at its first line
    # (10) wherever the text is cut, also between its two moves.
    through = HEAD + "G0 X0 Y0 Z0\nG1 X0 Y0 Z10 E1 F300\nG0 X0 Y0 Z12\nG0 X-5 Y0 Z12\nG0 X-5 Y0 Z9\n" \
        "G0 X-2 Y0 Z9\nG0 X5 Y0 Z9\n"
    for text, line in (SEEDED["collision"], (through, 10)):
        lines = text.splitlines(keepends=True)
        for cut in range(len(lines) + 1):
            auditor = Auditor(profile, chunk=1)
            auditor.feed("".join(lines[:cut]))
            auditor.feed("".join(lines[cut:]))
            totals, findings = auditor.finish()
            assert [(f.kind, f.line) for f in findings] == [("collision", line)], cut
    whole_totals, whole = audit(box["gcode"], profile)
    auditor = Auditor(profile, chunk=7)
    planned = box["gcode"].splitlines(keepends=True)
    for i in range(0, len(planned), 37):
        auditor.feed("".join(planned[i:i + 37]))
    totals, findings = auditor.finish()
    assert findings == whole == [] and totals.lines == whole_totals.lines == len(planned)
    assert totals.printed_mm == pytest.approx(whole_totals.printed_mm, rel=1e-12)
    assert totals.print_s == pytest.approx(whole_totals.print_s, rel=1e-12)


def test_audit_file_reads_in_blocks_and_names_the_byte_that_is_not_ascii(box, tmp_path, monkeypatch):
    monkeypatch.setattr(audit_module, "READ_BYTES", 1000)  # many blocks, cut mid-line
    reads = []

    class Recorded:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def read(self, size=-1):
            reads.append(size)
            return self.f.read(size)

    monkeypatch.setattr(audit_module, "open", lambda *a, **k: Recorded(open(*a, **k)), raising=False)
    f = tmp_path / "print.gcode"
    f.write_text(box["gcode"])
    totals, findings = audit_file(f, box["profile"])
    assert findings == [] and totals.lines == box["gcode"].count("\n")
    assert set(reads) == {1000} and len(reads) > len(box["gcode"]) // 1000  # never the whole file at once
    assert totals.printed_mm == pytest.approx(audit(box["gcode"], box["profile"])[0].printed_mm, rel=1e-12)
    f.write_bytes(box["gcode"].encode()[:2500] + b"\xe9" + box["gcode"].encode()[2500:])
    with pytest.raises(UnicodeDecodeError) as err:
        audit_file(f, box["profile"])
    assert (err.value.encoding, err.value.start, err.value.end) == ("ascii", 2500, 2501)  # in the file, not the block
    f.write_text(HEAD + "G0 X0 Y0 Z5\nG0 X500 Y0 Z5")  # the last line without its newline is read too
    assert [(x.kind, x.line) for x in audit_file(f, box["profile"])[1]] == [("outside", 6)]


def _tower(floors: bool) -> str:
    """A tower of posts, 40 slabs of 2 mm, each slab announcing its floor (or not)."""
    rows, e = [], 0.0
    for slab in range(40):
        z = slab * 2.0
        rows.append(f"; floor {z:.3f}" if floors else "; slab")
        for i in range(6):
            x = -50 + 20 * i
            e += 0.1
            rows += [f"G0 X{x} Y0 Z{z + 4:.1f}", f"G0 X{x} Y0 Z{z:.1f}", f"G1 X{x} Y0 Z{z + 2:.1f} E{e:.2f} F300",
                     f"G0 X{x} Y0 Z{z + 4:.1f}"]
    return HEAD + "G0 X-50 Y0 Z0\n" + "\n".join(rows) + "\n"


def _held_span(auditor) -> float:
    held = np.concatenate([p for parts in auditor.active.cells.values() for p, _ in parts])
    return float(held[:, 2].max() - held[:, 2].min())


def test_the_audit_holds_a_file_to_its_floors_and_forgets_what_lies_below_them():
    """A tower of posts, slab after slab, each slab announcing its floor: the active set stays
    one slab deep. A move below an announced floor is a finding at its line."""
    profile = load_profile(PROFILE)
    text = _tower(floors=True)
    auditor = Auditor(profile, chunk=6)
    auditor.feed(text)
    _, findings = auditor.finish()
    assert findings == []
    span = _held_span(auditor)
    assert span < 2.0 + 2 * profile.nozzle.joint_radius_mm, span  # not the whole 80 mm tower
    dipped = text.replace("; floor 40.000\n", "; floor 40.000\nG0 X-50 Y0 Z38\n")
    line = dipped.splitlines().index("G0 X-50 Y0 Z38") + 1
    _, findings = audit(dipped, profile)
    assert ("floor", line) in [(f.kind, f.line) for f in findings]
    assert "below the floor of 40 mm" in next(f.detail for f in findings if f.kind == "floor")


def test_audit_file_finds_the_floors_of_a_file_that_announces_none(tmp_path, monkeypatch):
    """G-code from elsewhere has no ``; floor`` lines: ``audit_file`` replays it once for the
    lowest position from every ``FLOOR_LINES``-th line on, and forgets by those, so the
    active set stays a few slabs deep, not the whole tower; the findings are those of the
    plain audit."""
    profile = load_profile(PROFILE)
    text = _tower(floors=False) + "G0 X-50 Y0 Z90\nG0 X-50 Y0 Z77\n"  # last line: down into the top post
    f = tmp_path / "other.gcode"
    f.write_text(text)
    monkeypatch.setattr(audit_module, "READ_BYTES", 600)  # blocks of about 2 slabs, cut mid-line
    monkeypatch.setattr(audit_module, "FLOOR_LINES", 50)  # a floor every 3 slabs: the tower has 1,000 lines
    made = []

    class Kept(Auditor):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(audit_module, "Auditor", Kept)
    want = [(x.kind, x.line) for x in audit(text, profile)[1]]
    heard = []
    got = [(x.kind, x.line) for x in audit_file(f, profile, progress=lambda *a: heard.append(a))[1]]
    size = len(text)  # ASCII: one byte a character
    for step in ("floors", "audit"):  # both passes report, block by block, up to the whole file
        done = [d for s, d, n in heard if s == step and n == size]
        assert len(done) > 5 and done == sorted(done) and done[-1] == size, step
    assert got == want and ("collision", text.count("\n")) in got
    assert len(made[-1].assumed_z) > 15 and _held_span(made[-1]) < 12.0  # a few blocks of the 80 mm tower
    edge = Auditor(profile)  # a floor found for lines 2,000 on holds from line 2,000, not before
    edge.assume_floors(np.array([-1, 1999]), np.array([1.0, 5.0]))
    assert edge._known_floor_at(np.array([1, 1999, 2000, 10**6])).tolist() == [1.0, 1.0, 5.0, 5.0]
    monkeypatch.setattr(audit_module, "_lowest_ahead", lambda *a: None)  # without the first replay
    assert [(x.kind, x.line) for x in audit_file(f, profile)[1]] == want and _held_span(made[-1]) > 70.0


def test_a_straight_line_written_in_short_moves_is_one_stroke():
    """Found by mutmut: collinear moves shorter than 1 mm were never merged in any test. Split
    into strokes, a line on the bed in 0.55 mm moves would strike its own strand: each tip
    past ρ from its move's start lies within the tip's width of the previous move's end."""
    steps = "".join(f"G1 X{0.55 * i:.2f} Y0 Z0 E{0.02 * i:.2f} F600\n" for i in range(1, 40))
    text = HEAD + "G0 X0 Y0 Z0\n" + steps
    totals, findings = audit(text, load_profile(PROFILE))
    assert findings == [] and totals.printed_mm == pytest.approx(0.55 * 39)
    from arxeld.geometry.nozzle import merge_collinear

    points = np.column_stack([np.arange(40) * 0.55, np.zeros(40), np.zeros(40)])
    assert merge_collinear(points).tolist() == [0, 39]


@pytest.mark.parametrize("tail", ["", "G91\nG1 X1 Z" + "9" * 400 + "\nG1 X1 Z-" + "9" * 400 + "\n"],
                         ids=["dip", "dip-then-nan"])
def test_audit_file_keeps_what_a_late_dip_reaches_in_a_file_without_floors(tmp_path, monkeypatch, tail):
    """A post, then many lines of travel high above, then a dip into the post: the floors
    found for the high lines must come from all that follows them (a suffix minimum), or
    the post is forgotten and the dip passes. A number too long for a double reads as
    infinity, and a relative move of infinity less infinity lands on NaN: that position is
    outside the build volume, and nothing printed before it is forgotten (found by a
    helper's review: one NaN height hid every collision before it)."""
    profile = load_profile(PROFILE)
    travel = "".join(f"G0 X{30 + i % 20} Y{i % 2} Z20\n" for i in range(300))  # a zig-zag: a stroke a move
    text = HEAD + "G0 X0 Y0 Z0\nG1 X0 Y0 Z5 E1 F300\nG0 X0 Y0 Z20\n" + travel + "G0 X0 Y0 Z20\nG0 X0 Y0 Z3\n" + tail
    f = tmp_path / "dip.gcode"
    f.write_text(text)
    want = [(x.kind, x.line) for x in audit(text, profile)[1]]
    # Floors every 50 lines, strokes checked 20 at a time: the travel's chunks meet the
    # post's cell and would forget it by a floor that the dip does not lower.
    monkeypatch.setattr(audit_module, "FLOOR_LINES", 50)
    monkeypatch.setattr(audit_module, "Auditor", lambda profile, limit: Auditor(profile, limit, chunk=20))
    dip = text[:text.index("G0 X0 Y0 Z3")].count("\n") + 1
    assert ("collision", dip) in want and (("outside" in {k for k, _ in want}) == bool(tail))
    if tail:  # the position that is not a number, on the last line, is outside too
        assert ("outside", text.count("\n")) in want
    assert [(x.kind, x.line) for x in audit_file(f, profile)[1]] == want


def test_a_comment_that_starts_like_a_floor_is_no_floor(tmp_path):
    """Only a ``; floor Z`` that reads as a floor makes a file one that announces its floors;
    a header such as ``; floor plan`` leaves it to the first replay."""
    profile = load_profile(PROFILE)
    f = tmp_path / "other.gcode"
    f.write_text("; floor plan: the part's footprint\n" + _tower(floors=False))
    assert audit_module._lowest_ahead(f, profile) is not None
    f.write_text(_tower(floors=True))
    assert audit_module._lowest_ahead(f, profile) is None


def test_audit_file_refuses_a_file_that_changes_between_its_two_replays(tmp_path, monkeypatch):
    profile = load_profile(PROFILE)
    f = tmp_path / "growing.gcode"
    f.write_text(_tower(floors=False))
    first = audit_module._lowest_ahead

    def and_then_append(*args):
        found = first(*args)
        with open(f, "a") as out:
            out.write("G0 X0 Y0 Z0\n")
        return found

    monkeypatch.setattr(audit_module, "_lowest_ahead", and_then_append)
    with pytest.raises(ArxelError, match="changed while it was audited"):
        audit_file(f, profile)


def test_audit_passes_a_clean_snippet():
    profile = load_profile(PROFILE)
    rp, findings = audit(CLEAN, profile)
    assert findings == []
    assert rp.printed_mm == pytest.approx(20.0) and rp.extruded_mm == pytest.approx(2.0)
    rep = bf.check_gcode(CLEAN, profile)
    assert not rep.collisions and not rep.unsupported


def test_the_audit_adds_up_every_total_over_the_text_fed_in_parts(box):
    """Fed a planned file in five parts, the audit's totals are the whole text's, every one."""
    text, profile = box["gcode"], box["profile"]
    whole, _ = audit(text, profile)
    lines = text.splitlines(keepends=True)
    auditor = Auditor(profile)
    for part in np.array_split(np.arange(len(lines)), 5):
        auditor.feed("".join(lines[i] for i in part))
    parts, findings = auditor.finish()
    assert findings == [] and whole.retracts > 0 and whole.dwell_s > 0 and whole.travel_mm > 0
    for name in ("extruded_mm", "travel_mm", "printed_mm", "dwell_s", "print_s"):
        assert getattr(parts, name) == pytest.approx(getattr(whole, name), rel=1e-9), name
    assert (parts.retracts, parts.moves, parts.lines) == (whole.retracts, whole.moves, whole.lines)
    rp = Parser.for_profile(profile).parse(text)  # the whole text replayed at once, outside the audit
    assert parts.moves == len(rp.line) > 0 and parts.print_s == pytest.approx(print_seconds(rp, profile), rel=1e-9)


def test_the_build_volume_ends_at_its_radius_its_height_and_the_bed():
    """Travels to the edge of the build volume are inside it; half a millimetre past the
    radius, above the top or below the bed, outside."""
    profile = load_profile(PROFILE)
    r, h = profile.machine.build_radius_mm, profile.machine.build_height_mm
    text = HEAD + (f"G0 X{r} Y0 Z10\nG0 X{r + 0.5} Y0 Z10\nG0 X0 Y0 Z{h}\nG0 X0 Y0 Z{h + 0.5}\n"
                   f"G0 X0 Y0 Z0\nG0 X0 Y0 Z-0.5\nG0 X0 Y{-r} Z5\n")
    assert [(f.kind, f.line) for f in audit(text, profile)[1]] == [("outside", 6), ("outside", 8), ("outside", 10)]


def test_the_audit_lists_at_most_limit_findings_of_a_kind_and_counts_as_many():
    """Four posts that start in mid-air, far apart: all four by default, the first ``limit``
    otherwise, and the count says as many."""
    spots = ((60, 0), (0, 60), (-60, 0), (0, -60))
    text = HEAD + "".join(f"G0 X{x} Y{y} Z30\nG0 X{x} Y{y} Z5\nG1 X{x} Y{y} Z10 E{i + 1} F300\n"
                          for i, (x, y) in enumerate(spots))
    profile = load_profile(PROFILE)
    assert [(f.kind, f.line) for f in audit(text, profile)[1]] == [("floating", n) for n in (7, 10, 13, 16)]
    for limit in (1, 2, 3):
        auditor = Auditor(profile, limit=limit)
        auditor.feed(text)
        _, findings = auditor.finish()
        assert [f.line for f in findings] == [7, 10, 13, 16][:limit] and auditor.counts["floating"] == limit


@pytest.fixture(params=["compiled", "numpy"])
def search(request, monkeypatch):
    """The seeded-fault audits run with the compiled search and G-code reader, and with numpy's, as
    on a machine where the C files could not be built."""
    from arxeld.gcode import text
    from arxeld.geometry import kernel

    if request.param == "numpy":
        monkeypatch.setattr(kernel, "_lib", None)
        monkeypatch.setattr(text, "_lib", None)
    else:
        assert kernel.available() and text.available(), "the C files were not built (pip install -e .)"
    return request.param


@pytest.mark.parametrize("kind", sorted(SEEDED))
def test_audit_catches_a_seeded_fault_with_its_line(kind, search):
    text, line = SEEDED[kind]
    profile = load_profile(PROFILE)
    _, findings = audit(text, profile)
    found = "collision" if kind in ("head", "sweep") else kind
    assert [(f.kind, f.line) for f in findings] == [(found, line)], findings
    rep = bf.check_gcode(text, profile)  # the brute-force checker agrees
    if found == "collision":
        assert {c[1] for c in rep.collisions} == {line} and not rep.unsupported
    elif kind == "floating":
        assert [u[1] for u in rep.unsupported] == [line] and not rep.collisions
    else:
        assert not rep.collisions and not rep.unsupported


def test_a_move_to_the_far_end_of_the_number_line_is_a_finding_not_a_hang(search):
    """A hostile file's move 10^15 mm away (G-code has no exponents, so a long digit string)
    is outside the build volume and is reported so, within seconds and little memory: the
    move is sampled at most ``MAX_STEPS`` times, and the search's cells stay bounded when
    the points lie along one line (found by a reviewer: the C search looped 4·10^12 times,
    and numpy allocated without end)."""
    import time

    far = "1" + "0" * 15
    text = HEAD + f"G0 X0 Y0 Z0.2\nG1 X10 Y0 Z0.2 E1 F600\nG1 X{far} Y0 Z0.2 E2\nG1 X10 Y5 Z0.2 E3\n"
    t0 = time.perf_counter()
    _, findings = audit(text, load_profile(PROFILE))
    assert time.perf_counter() - t0 < 30
    line = text.splitlines().index(f"G1 X{far} Y0 Z0.2 E2") + 1
    assert ("outside", line) in [(f.kind, f.line) for f in findings]


def test_audit_catches_a_fault_seeded_into_a_planned_gcode(box, search):
    """A planned file is clean; one inserted travel under the finished print is caught at its line."""
    profile = box["profile"]
    lines = box["gcode"].splitlines()
    assert audit(box["gcode"], profile)[1] == []
    at = max(i for i, line in enumerate(lines) if line.startswith("G1 X")) + 1
    x, y, z = (float(v) for v in re.search(r"X([-\d.]+) Y([-\d.]+) Z([-\d.]+)", lines[at - 1]).groups())
    # From the last printed point straight down to the bed, 0.8 mm beside the part's top corner strokes.
    seeded = lines[:at] + [f"G0 X{x + 0.8:.3f} Y{y:.3f} Z{z:.3f}", f"G0 X{x + 0.8:.3f} Y{y:.3f} Z0.500"] + lines[at:]
    text = "\n".join(seeded) + "\n"
    _, findings = audit(text, profile)
    hits = [f for f in findings if f.kind == "collision"]
    homing = seeded.index("G28", at) + 1  # the end block's G28 rises from the seeded point, up through the part
    assert hits and {f.line for f in hits} <= {at + 1, at + 2, homing} and at + 2 in {f.line for f in hits}, findings
    rep = bf.check_gcode(text, profile)
    assert rep.collisions and {c[1] for c in rep.collisions} <= {at + 1, at + 2}


# Two posts and a bar, then one fault of each kind, each travel clear of everything but its own.
EVERY_FAULT = HEAD + ("G0 X0 Y0 Z0\n"
                      "G1 X0 Y0 Z10 E1 F300\n"                              # 6: post A, from the bed
                      "G0 X0 Y0 Z12\nG0 X30 Y0 Z12\nG0 X30 Y0 Z0\n"
                      "G1 X30 Y0 Z4 E2 F300\n"                              # 10: post B
                      "G1 X36 Y0 Z4 E3 F300\n"                              # 11: a bar off its top
                      "G0 X36 Y0 Z6\nG0 X33 Y-5 Z6\nG0 X33 Y-5 Z4.1\n"
                      "G0 X33 Y5 Z4.1\n"                                    # 15: grazes the bar's strand
                      "G0 X33 Y5 Z14\nG0 X1.8 Y-6 Z14\nG0 X1.8 Y-6 Z8.5\n"
                      "G0 X1.8 Y6 Z8.5\n"                                   # 19: the cone strikes post A
                      "G0 X1.8 Y6 Z14\nG0 X15 Y-15 Z14\nG0 X15 Y-15 Z2\n"
                      "G0 X15 Y15 Z2\n"                                     # 23: the head strikes post A
                      "G0 X15 Y15 Z14\nG0 X50 Y0 Z14\nG0 X50 Y0 Z5\n"
                      "G1 X50 Y0 Z8 E4 F300\n"                              # 27: printing starts on nothing
                      "G0 X50 Y0 Z10\n; floor 3.000\nG0 X80 Y40 Z10\n"
                      "G0 X80 Y40 Z2.5\n")                                  # 31: below the floor


def test_the_audit_agrees_with_brute_force_on_a_fault_of_every_kind():
    """A strand grazed, a cone and a head strike, a floating start and a move below a floor,
    each at its line: the brute-force checker (no k-d tree, every 0.1 mm) finds the same
    collisions and unsupported starts, the audit the same findings in chunks of any size and
    cut anywhere, and each collision names the line that printed what it hits."""
    profile = load_profile(PROFILE)
    want = [("collision", 15), ("collision", 19), ("collision", 23), ("floating", 27), ("floor", 31)]
    rep = bf.check(bf.read_gcode(EVERY_FAULT), bf.Tool.of(profile), limit=10**6)
    assert {c[1] for c in rep.collisions} == {15, 19, 23} and [u[1] for u in rep.unsupported] == [27], bf.describe(rep)
    lines = EVERY_FAULT.splitlines(keepends=True)
    for chunk in (1, 3, 2000):
        for cut in (0, 12, 20, 26, len(lines)):
            auditor = Auditor(profile, chunk=chunk)
            auditor.feed("".join(lines[:cut]))
            auditor.feed("".join(lines[cut:]))
            _, findings = auditor.finish()
            assert sorted((f.kind, f.line) for f in findings) == want, (chunk, cut, findings)
            by_line = {f.line: f.detail for f in findings}
            assert "printed by line 11" in by_line[15] and "printed by line 6" in by_line[19] \
                and "printed by line 6" in by_line[23], by_line


def test_audit_cli_exit_code_and_lines(tmp_path):
    (tmp_path / "clean.gcode").write_text(CLEAN)
    r = run_cli("audit", tmp_path / "clean.gcode", "--profile", PROFILE)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stdout + r.stderr
    # All three faults in one file: outside, then floating (far from the post), then the collision.
    faulty = HEAD + ("G0 X0 Y0 Z0\n"
                     "G1 X0 Y0 Z10 E1 F300\n"          # 6: a post from the bed
                     "G0 X0 Y0 Z12\nG0 X150 Y0 Z12\n"  # 8: beyond the 140 mm radius
                     "G0 X30 Y0 Z5\n"
                     "G1 X30 Y0 Z10 E2 F300\n"         # 10: printing starts 5 mm up, on nothing
                     "G0 X30 Y0 Z12\nG0 X5 Y0 Z12\nG0 X5 Y0 Z8\n"
                     "G0 X1 Y0 Z8\n")                  # 14: under the post's cone
    f = tmp_path / "faulty.gcode"
    f.write_text(faulty)
    _, findings = audit(faulty, load_profile(PROFILE))
    assert sorted((x.line, x.kind) for x in findings) == [(8, "outside"), (10, "floating"), (14, "collision")]
    r = run_cli("audit", f, "--profile", PROFILE)
    assert r.returncode != 0 and "Traceback" not in r.stderr, (r.stdout, r.stderr)
    for line, kind in [(8, "outside"), (10, "floating"), (14, "collision")]:
        assert f"{f}:{line}: {kind}" in r.stdout, r.stdout


def test_planned_example_passes_the_audit_cli(ulna_gcode):
    r = run_cli("audit", ulna_gcode["out"] / "print.gcode", "--profile", "anycubic-kossel")
    assert r.returncode == 0, r.stdout + r.stderr
    assert ulna_gcode["report"]["audit"] | {"first": []} == {"collisions": 0, "floating": 0, "outside": 0,
                                                             "below_floor": 0, "first": []}
    rep = bf.check_gcode(ulna_gcode["gcode"], ulna_gcode["profile"])
    assert not rep.collisions and not rep.unsupported, bf.describe(rep)


# --- the time estimate -------------------------------------------------------------------------

def test_move_time_is_the_trapezoid():
    # 100 mm at 50 mm/s with 1000 mm/s²: it reaches the feed (needs v²/a = 2.5 mm): d/v + v/a.
    assert move_seconds(100.0, 50.0, 1000.0) == pytest.approx(100 / 50 + 50 / 1000, rel=1e-12)
    assert float(move_seconds(100.0, 50.0, 1000.0)) == pytest.approx(2.05, rel=1e-12)
    # 1 mm at the same feed never reaches it: a triangle, 2·√(d/a).
    assert float(move_seconds(1.0, 50.0, 1000.0)) == pytest.approx(2 * math.sqrt(1 / 1000), rel=1e-12)
    assert float(move_seconds(1.0, 50.0, 1000.0)) == pytest.approx(0.0632456, rel=1e-6)
    # The two agree where the move just reaches the feed (d = v²/a), vectorised.
    t = move_seconds(np.array([2.5, 2.5 - 1e-9, 0.0]), np.array([50.0, 50.0, 50.0]), np.array([1000.0] * 3))
    assert t[0] == pytest.approx(0.1) and t[1] == pytest.approx(0.1, rel=1e-6) and t[2] == 0


def test_print_time_of_a_gcode_is_the_sum_of_trapezoids_and_dwells():
    profile = load_profile(PROFILE)
    a = profile.motion.acceleration_mm_s2
    text = "G90\nM82\nG92 E0\nG1 X100 Y0 Z0 E5 F3000\nG4 P500\nG1 X100 Y0.5 Z0 E5.1 F3000\n"
    rp = replay(text)
    assert 0.5 < 50 ** 2 / a < 100  # one move reaches the feed, the other does not
    want = (100 / 50 + 50 / a) + 0.5 + 2 * math.sqrt(0.5 / a)
    assert print_seconds(rp, profile) == pytest.approx(want, rel=1e-9)


def test_the_estimate_times_retracts_and_primes_and_the_first_move_from_home():
    """The moves of the extruder alone take time too (at the retract acceleration), and the
    first move starts where G28 left the nozzle, not at (0, 0, 0)."""
    profile = load_profile(PROFILE)
    m, home_z = profile.motion, profile.machine.build_height_mm
    auditor = Auditor(profile)
    auditor.feed("G28\nG90\nM82\nG92 E0\nG1 X0 Y0 Z10 F6000\nG1 E-1 F1800\nG1 E0 F1800\n")
    totals, _ = auditor.finish()
    down = float(move_seconds(home_z - 10, 100.0, m.travel_acceleration_mm_s2))
    e_move = float(move_seconds(1.0, 30.0, m.retract_acceleration_mm_s2))
    assert totals.print_s == pytest.approx(down + 2 * e_move, rel=1e-9)
    assert totals.retracts == 1 and e_move > 0.04


# --- the build volume ------------------------------------------------------------------------------

def test_too_big_a_part_fails_with_a_suggested_scale(tmp_path):
    trimesh.creation.box(extents=(300.0, 300.0, 40.0)).export(tmp_path / "big.stl")
    job = tmp_path / "job.yaml"
    job.write_text("mesh: big.stl\nresolution: 20\n")
    r = run_cli("plan", job, "--out", tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {job}: scale: "), r.stderr
    m = re.search(r"use scale: ([\d.]+)", lines[0])
    assert m and 0 < float(m[1]) < 1, lines[0]
    assert "140" in lines[0] and "%" in lines[0]
    assert not (tmp_path / "out" / "print.gcode").exists()


def test_the_suggested_scale_fits(tmp_path):
    trimesh.creation.box(extents=(300.0, 300.0, 20.0)).export(tmp_path / "big.stl")
    job = tmp_path / "job.yaml"
    job.write_text("mesh: big.stl\nresolution: 20\n")
    with pytest.raises(ArxelError) as exc:
        run(load_job(job), make_plugin_manager(entry_points=False), tmp_path / "out")
    scale = float(re.search(r"use scale: ([\d.]+)", str(exc.value))[1])
    job.write_text(f"mesh: big.stl\nresolution: 20\nscale: {scale}\n")
    run(load_job(job), make_plugin_manager(entry_points=False), tmp_path / "out2")
    assert (tmp_path / "out2" / "print.gcode").exists()


def test_an_end_block_that_parks_low_beside_the_part_is_no_floor_finding(tmp_path):
    """The floors each chunk announces cover the profile's end block too: a custom end that
    parks the head low beside a tall part is the user's G-code, not a planner bug."""
    import trimesh
    import yaml

    from conftest import run_cli

    trimesh.creation.box(extents=(24.0, 24.0, 64.0)).export(tmp_path / "box.stl")  # past 2,000 moves: floors rise
    from conftest import ROOT

    profile = yaml.safe_load((ROOT / "profiles" / "generic-marlin-delta.yaml").read_text())
    profile["gcode"]["end"] = "M104 S0\nM140 S0\nG91\nG1 Z10 F3000\nG90\nG1 X60 Y60 F3000\nG1 Z0.5 F3000"
    (tmp_path / "low.yaml").write_text(yaml.safe_dump(profile))
    (tmp_path / "job.yaml").write_text("mesh: box.stl\nresolution: 8\nprofile: low.yaml\noutput: {preview: false}\n")
    r = run_cli("plan", tmp_path / "job.yaml", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    assert "G1 Z0.5 F3000" in (tmp_path / "out" / "print.gcode").read_text().splitlines()
    audited = run_cli("audit", tmp_path / "out" / "print.gcode", "--profile", tmp_path / "low.yaml")
    assert audited.returncode == 0 and "0 below a floor" in audited.stdout, audited.stdout + audited.stderr
