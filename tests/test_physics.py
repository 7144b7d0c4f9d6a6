"""The hard paths of the hot-end model, the solver and the audit, each with a fixture that
reaches it: a test here fails when the mechanism it names is broken (issue 13's list: the
budget's re-check of a swap, the solver's support rule and backjumps, the audit's active set
across chunks, a fixed fidelity, the travel's clearance and its length, the attached strand's exemption, and
the joint strategies other than the knot)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import trimesh
import yaml

import bruteforce as bf
from arxeld.gcode.audit import audit
from arxeld.job import load_job
from arxeld.pipeline import run
from arxeld.pluginmanager import make_plugin_manager
from arxeld.profile import builtin_path, load_profile

from conftest import EXAMPLES, MESHES, run_cli

# Level-1 arxels in the top floor of the box's corner, standing on level-0 ones that carry them.
L1_ON_TOP = ("regions:\n  - name: corner\n    box: {min: [-16, -16, 4], max: [0, 0, 12]}\n    level: 1\n"
             "    density: 0.8\n    opacity: 0.9\n")


def _box(folder, extents=(32.0, 32.0, 24.0), name="box.stl"):
    trimesh.creation.box(extents=extents).export(folder / name)
    return name


def _plan(folder, text, name="job.yaml"):
    (folder / name).write_text(text)
    job = load_job(folder / name)
    report = run(job, make_plugin_manager(entry_points=False), folder / (name + ".out"))
    out = folder / (name + ".out")
    return job, report, (out / "print.gcode").read_text(), json.loads((out / "grid.json").read_text())


def _clean(job, gcode):
    _, findings = audit(gcode, job.profile)
    rep = bf.check_gcode(gcode, job.profile)
    return findings, rep


# --- the budget re-checks every swap ----------------------------------------------------------------

def test_budget_swaps_keep_the_finer_floor_carried(tmp_path):
    """Under a budget 20 % below the unbudgeted plan's filament the budget must swap level-0
    arxels to lighter shapes, and some of them carry level-1 children: a swap that is not
    re-checked against the relation tables leaves children standing on nothing."""
    _box(tmp_path)
    _, free, _, _ = _plan(tmp_path, "mesh: box.stl\nresolution: 8\n" + L1_ON_TOP, name="free.yaml")
    limit = round(free["material"]["filament_mm"] * 0.8 / 1000, 5)
    job, report, gcode, _ = _plan(tmp_path, f"mesh: box.stl\nresolution: 8\nbudget: {{max_filament_m: {limit}}}\n"
                                            + L1_ON_TOP)
    assert report["budget"]["swaps"] > 0 and report["material"]["filament_mm"] <= limit * 1000
    assert report["grammar"]["carrying_finer"] > 0
    findings, rep = _clean(job, gcode)
    assert findings == [] and not rep.collisions and not rep.unsupported, bf.describe(rep)
    # The summary's fidelity is what prints: the budget's, below the solve's.
    assert report["budget"]["fidelity"] < report["solve"]["fidelity"]
    r = run_cli("plan", tmp_path / "job.yaml", "--out", tmp_path / "cli")
    assert r.returncode == 0, r.stderr
    assert f"design: fidelity {report['budget']['fidelity']:.1%}" in r.stdout


# --- the solver's support rule and its backjumps ------------------------------------------------

def test_without_supports_an_overhang_is_refused_by_the_solver_in_one_line(tmp_path):
    """The ulna overhangs: with ``supports: false`` its upper arxels have nothing below. The
    solver must say so itself (not leave floating strokes for the audit to find)."""
    (tmp_path / "ulna.stl").write_bytes((MESHES / "ulna.stl").read_bytes())
    job = tmp_path / "job.yaml"
    job.write_text("mesh: ulna.stl\nunits: m\nscale: 0.6667\nresolution: 8\nsupports: false\n")
    r = run_cli("plan", job, "--out", tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and ": solve: " in lines[0] and "mid-air" in lines[0], r.stderr
    assert not (tmp_path / "out" / "print.gcode").exists()


def test_without_supports_a_stacked_part_plans_carried(tmp_path):
    _box(tmp_path, (24.0, 24.0, 16.0))
    job, report, gcode, _ = _plan(tmp_path, "mesh: box.stl\nresolution: 8\nsupports: false\n")
    findings, rep = _clean(job, gcode)
    assert findings == [] and not rep.unsupported and not rep.collisions


def test_a_crowded_notch_needs_backjumps_and_plans(tmp_path):
    """The ulna with its notch at level 2 (2 mm) on the stock nozzle, kept although its arxels
    print as posts there, reaches dead ends that only backjumping resolves; a solver that gives
    up at its first one cannot plan it."""
    (tmp_path / "ulna.stl").write_bytes((MESHES / "ulna.stl").read_bytes())
    (tmp_path / "job.yaml").write_text(
        "mesh: ulna.stl\nunits: m\nscale: 0.6667\nresolution: 8\nprofile: anycubic-kossel\npost_only_levels: true\n"
        "output: {preview: false}\nregions:\n  - name: notch\n    sphere: {center: [-0.010, -0.012, 0.006], "
        "radius: 0.014}\n    level: 2\n    density: 0.8\n    opacity: 0.9\n")
    report = run(load_job(tmp_path / "job.yaml"), make_plugin_manager(entry_points=False), tmp_path / "out")
    assert report["solve"]["backtracks"] > 0 and report["solve"]["max_depth"] > 1
    assert report["audit"] | {"first": []} == {"collisions": 0, "floating": 0, "outside": 0, "below_floor": 0, "first": []}
    assert report["parts"]["design"] == report["parts"]["mesh"]


def test_levels_finer_than_the_grammars_shapes_are_capped_unless_asked(tmp_path):
    """On the stock nozzle the basic grammar keeps its shapes down to 4 mm, not 3 mm: a level-1
    region at R = 6 is capped at level 0 with a warning that names the fix, and plans at full
    fidelity; ``post_only_levels: true`` keeps the level, whose arxels then print as posts."""
    (tmp_path / "ulna.stl").write_bytes((MESHES / "ulna.stl").read_bytes())
    text = ("mesh: ulna.stl\nunits: m\nscale: 0.6667\nresolution: 6\noutput: {preview: false}\n"
            "regions:\n  - name: notch\n    sphere: {center: [-0.010, -0.012, 0.006], radius: 0.014}\n"
            "    level: 1\n    density: 0.8\n    opacity: 0.9\n")
    job, report, gcode, _ = _plan(tmp_path, text)
    assert report["arxels"]["by_level"].keys() == {"0"} and report["subdivide"]["level_cap"] == 0
    assert any("'notch'" in w and "capped at level 0" in w and "needle" in w for w in report["warnings"])
    assert report["solve"]["fidelity"] > 0.9 and audit(gcode, job.profile)[1] == []
    job, kept, _, grid = _plan(tmp_path, text + "post_only_levels: true\n", name="posts.yaml")
    assert "1" in kept["arxels"]["by_level"]
    assert {a["shape"] for a in grid["arxels"] if a["level"] == 1} == {0}  # bare posts
    assert kept["solve"]["fidelity"] < 0.5


# --- fidelity is counted, not assumed ---------------------------------------------------------------

def test_fidelity_is_the_share_of_designed_arxels_printing_their_best_fit(tmp_path):
    """Recounted from grid.json: under a 1 mm nozzle length the 8 mm arxels cannot print their
    crowns (they print posts), the finer ones can; the report's fidelity is exactly the share."""
    _box(tmp_path, (24.0, 24.0, 16.0))
    profile = yaml.safe_load(builtin_path("generic-marlin-delta").read_text())
    profile["nozzle"] |= {"tip_outer_diameter_mm": 0.4, "cone_length_mm": 1.0, "clearance_mm": 0.5}
    (tmp_path / "fine.yaml").write_text(yaml.safe_dump(profile))
    text = ("mesh: box.stl\nresolution: 8\nprofile: fine.yaml\ndefaults: {density: 0.4, opacity: 0.05}\n"
            "regions:\n  - {name: a, box: {min: [-12, -12, -8], max: [4, 4, 8]}, level: 1, density: 0.65, "
            "opacity: 0.1}\n")
    job, report, _, grid = _plan(tmp_path, text)
    from arxeld.design.grammar import BASIC, validate

    basic = validate("basic", BASIC, 45)
    designed = [a for a in grid["arxels"] if a["region"] != "support"]

    def carries_finer(a):  # a finer arxel stands on its top face
        z = a["vertices"][0][2] + a["size"]
        return any(b["size"] < a["size"] and b["vertices"][0][2] == z
                   and all(a["vertices"][0][i] <= b["vertices"][0][i] < a["vertices"][0][i] + a["size"] for i in (0, 1))
                   for b in grid["arxels"])

    kept = 0
    for a in designed:
        misfit = [abs(basic.density[4 * c] - a["density"]) + abs(basic.opacity[4 * c] - a["opacity"]) for c in range(6)]
        order = sorted(range(6), key=lambda c: (carries_finer(a) and c < 3, misfit[c], c))
        kept += a["shape"] == order[0]
    assert 0 < kept < len(designed)
    assert report["solve"]["fidelity"] == pytest.approx(kept / len(designed), abs=1e-6)
    assert report["solve"]["designed_leaves"] == len(designed)
    gaps = [abs(basic.density[4 * a["shape"] + a["rotation"] // 90] - a["density"]) for a in designed]
    assert report["solve"]["density_error"] == pytest.approx(np.mean(gaps), abs=1e-5)


def test_summary_warns_when_fidelity_is_low_or_one_shape_is_everywhere(tmp_path):
    _box(tmp_path, (24.0, 24.0, 16.0))
    profile = yaml.safe_load(builtin_path("generic-marlin-delta").read_text())
    profile["nozzle"] |= {"tip_outer_diameter_mm": 0.4, "cone_length_mm": 1.0, "clearance_mm": 0.5}
    (tmp_path / "fine.yaml").write_text(yaml.safe_dump(profile))
    (tmp_path / "job.yaml").write_text("mesh: box.stl\nresolution: 8\nprofile: fine.yaml\n"
                                       "defaults: {density: 0.9, opacity: 0.15}\n")
    r = run_cli("plan", tmp_path / "job.yaml", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning:")]
    assert any("print their best-fitting shape" in w and "fix:" in w for w in warnings), r.stderr
    assert any("of the arxels print configuration 0" in w and "fix:" in w for w in warnings), r.stderr


# --- the audit ------------------------------------------------------------------------------------

HEAD = "G21\nG90\nM82\nG92 E0\n"


def test_audit_keeps_what_later_strokes_can_hit_across_chunks():
    """A post, then 300 short strokes far away (many chunks of 16), then a tip under the post:
    the post must still be in the audit's active set when the chunk with that tip is checked."""
    lines = ["G0 X0 Y0 Z0", "G1 X0 Y0 Z6 E1 F300", "G0 X0 Y0 Z8"]
    e = 1.0
    for i in range(300):
        x = 40 + (i % 20) * 2.0
        y = -20 + (i // 20) * 2.0
        e += 0.05
        lines += [f"G0 X{x:.1f} Y{y:.1f} Z8", f"G0 X{x:.1f} Y{y:.1f} Z0", f"G1 X{x:.1f} Y{y:.1f} Z0.5 E{e:.3f}",
                  f"G0 X{x:.1f} Y{y:.1f} Z8"]
    lines += ["G0 X2 Y0 Z8", "G0 X2 Y0 Z4.5"]  # down beside the post: its top stands 1.5 mm over the tip, 2 mm away
    text = HEAD + "\n".join(lines) + "\n"
    profile = load_profile("generic-marlin-delta")
    last = text.count("\n")
    for chunk in (16, 2000):
        _, findings = audit(text, profile, chunk=chunk)
        assert [(f.kind, f.line) for f in findings] == [("collision", last)], (chunk, findings)
    assert len(text.splitlines()) > 16 * 50  # the tip is many chunks after the post


def test_a_strand_still_attached_is_exempt_only_near_the_joint():
    """After a DOWN stroke the tip may touch the strand it just laid while within ρ of the
    joint; a tip that runs back under that strand farther out strikes it."""
    text = HEAD + ("G0 X0 Y0 Z0\n"
                   "G1 X0 Y0 Z5 E1 F300\n"        # 6: a post
                   "G1 X10 Y0 Z3 E2 F300\n"       # 7: DOWN, flatter than the cone
                   "G0 X3 Y0 Z3\n")               # 8: straight back under the strand of line 7
    profile = load_profile("generic-marlin-delta")
    _, findings = audit(text, profile)
    assert [(f.kind, f.line) for f in findings] == [("collision", 8)], findings
    assert "printed by line 7" in findings[0].detail
    rep = bf.check_gcode(text, profile)
    assert {c[1] for c in rep.collisions} == {8}
    # The same DOWN stroke followed by an UP stroke from its end is clean: the joint's exemption holds.
    ok = HEAD + "G0 X0 Y0 Z0\nG1 X0 Y0 Z5 E1 F300\nG1 X10 Y0 Z3 E2 F300\nG1 X10 Y0 Z5 E3 F300\n"
    assert audit(ok, profile)[1] == []
    assert not bf.check_gcode(ok, profile).collisions


def test_every_travel_lifts_the_clearance_off_the_exit_and_onto_the_entry(tmp_path):
    """The travel between pieces rises ``clearance_mm`` straight up off the piece's end before
    it moves over, and comes straight down onto the next piece's start from at least
    ``clearance_mm`` above it, so the tip never leaves or meets a joint sideways; what lies
    between is proven clear by the nozzle model (the audit)."""
    _box(tmp_path, (24.0, 24.0, 16.0))
    job, _, gcode, _ = _plan(tmp_path, "mesh: box.stl\nresolution: 8\n")
    clearance = job.profile.nozzle.clearance_mm
    assert _clean(job, gcode)[0] == []
    moves = []  # (G0 or G1 with E, position) of every move
    for raw in gcode.splitlines():
        m = re.match(r"G([01]) X([-\d.]+) Y([-\d.]+) Z([-\d.]+)( E)?", raw)
        if m:
            moves.append((m[1] == "1" and bool(m[5]), np.array([float(m[2]), float(m[3]), float(m[4])])))
    checked = 0
    for i in range(1, len(moves) - 1):
        if moves[i - 1][0] and not moves[i][0]:  # a travel starts at a piece's end
            j = i
            while not moves[j + 1][0]:
                j += 1
            rise, path, drop = moves[i][1] - moves[i - 1][1], moves[j - 1][1] - moves[i][1], moves[j - 1][1] - moves[j][1]
            assert np.hypot(*rise[:2]) < 1e-6 and rise[2] >= clearance - 1e-3, (i, rise)
            assert np.hypot(*drop[:2]) < 1e-6 and drop[2] >= clearance - 1e-3, (j, drop)
            checked += np.hypot(*path[:2]) > 1e-6
    assert checked > 40  # (a turned slab starts at the exit the slab below ended at: straight up and down)


def test_travel_per_printed_mm_stays_low_on_a_ring(tmp_path):
    """A ring of 8 mm arxels on the needle nozzle: each slab goes round the ring (not along
    rows across its hole and back), and the travel between two arxels goes straight from one
    post's top to above the next one's foot where nothing stands in the way (not up over
    everything and down the whole arxel). Travel per printed mm from the G-code, between the
    first printed stroke and the last: 0.77; with the lift over everything, 0.95."""
    trimesh.creation.torus(major_radius=20.0, minor_radius=3.0).export(tmp_path / "ring.stl")
    job, report, gcode, _ = _plan(tmp_path, "mesh: ring.stl\nresolution: 8\nprofile: needle\n")
    _, findings = audit(gcode, job.profile)
    assert findings == [] and report["solve"]["fidelity"] == 1.0
    # From the first printed stroke to the last: homing and the start and end blocks are the
    # same for every order, and not what this measures.
    moves = [(bool(m[4]), np.array([float(m[1]), float(m[2]), float(m[3])])) for m in
             re.finditer(r"^G[01] X([-\d.]+) Y([-\d.]+) Z([-\d.]+)( E)?", gcode, re.MULTILINE)]
    printing = [i for i, (extrudes, _) in enumerate(moves) if extrudes]
    lengths = {True: 0.0, False: 0.0}
    for i in range(printing[0], printing[-1] + 1):
        lengths[moves[i][0]] += float(np.linalg.norm(moves[i][1] - moves[i - 1][1]))
    assert lengths[False] / lengths[True] < 0.9


# --- the joint strategies -------------------------------------------------------------------------

@pytest.mark.parametrize("strategy", ["retract", "compensate"])
def test_other_joint_strategies_plan_clean_or_say_why(strategy, tmp_path):
    _box(tmp_path, (24.0, 24.0, 16.0))
    profile = yaml.safe_load(builtin_path("generic-marlin-delta").read_text())
    profile["wire"]["strategy"] = strategy
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(profile))
    text = "mesh: box.stl\nresolution: 8\nprofile: p.yaml\n"
    job, report, gcode, grid = _plan(tmp_path, text)
    findings, rep = _clean(job, gcode)
    assert findings == [] and not rep.collisions and not rep.unsupported, bf.describe(rep)
    lines = gcode.splitlines()
    if strategy == "retract":
        # A retract and prime at the top of every UP stroke: an E move back, then forward again.
        pairs = sum(1 for a, b in zip(lines, lines[1:]) if a.startswith("G1 E") and b.startswith("G1 E")
                    and float(a.split("E")[1].split()[0]) < float(b.split("E")[1].split()[0]))
        assert pairs >= len(grid["arxels"])
    else:
        # Compensation raises the tops of UP strokes that a DOWN stroke follows: some printed
        # point stands above its arxel's cube.
        tops = [float(m[1]) for m in re.finditer(r"^G1 X[-\d.]+ Y[-\d.]+ Z([-\d.]+) E", gcode, flags=re.M)]
        assert max(tops) > 16.0 + 1e-6


def test_the_papers_case_study_plans_whole_and_head_clean_on_the_needle(tmp_path):
    """The ulna at two thirds, R = 8, the notch at level 2 and the coronoid spline at level 1,
    on the needle profile: at least 80 % of the designed arxels print their best fit, the part
    is one piece like its mesh, and the G-code is clean under the whole print head."""
    job = load_job(EXAMPLES / "case-study" / "job.yaml")
    report = run(job, make_plugin_manager(entry_points=False), tmp_path / "out")
    assert report["arxels"]["by_level"].keys() == {"0", "1", "2"}
    assert report["solve"]["fidelity"] >= 0.8
    assert report["parts"]["design"] == report["parts"]["mesh"]
    assert report["audit"] | {"first": []} == {"collisions": 0, "floating": 0, "outside": 0, "below_floor": 0, "first": []}
