"""Whole parts: which cells hold the part, piece counts, and checks before the solve.

The meshes are the bundled examples or made here with trimesh; nothing reads /work/shared.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from arxeld.errors import ArxelError, CancelToken
from arxeld.geometry.inside import inside_cells
from arxeld.geometry.parts import bridge, cell_share, count_parts, surface_cells
from arxeld.job import load_job
from arxeld.pipeline import run
from arxeld.pluginmanager import make_plugin_manager
from arxeld.profile import builtin_path, load_profile

from conftest import EXAMPLES

LATER = ("grammar", "solve", "budget", "toolpath")


def _design(job, out: Path) -> dict:
    """The report of discretise and subdivide alone (the later stages unregistered)."""
    pm = make_plugin_manager(entry_points=False)
    for stage in LATER:
        pm.unregister(name=f"arxeld.plugins.{stage}")
    return run(job, pm, out)


def _job(tmp_path: Path, mesh: trimesh.Trimesh, text: str) -> Path:
    mesh.export(tmp_path / "part.stl")
    p = tmp_path / "job.yaml"
    p.write_text("mesh: part.stl\n" + text)
    return p


def _rod(radius: float = 1.5, length: float = 80.0, tilt: float = 0.0) -> trimesh.Trimesh:
    rod = trimesh.creation.cylinder(radius=radius, height=length, sections=24)
    if tilt:
        rod.apply_transform(trimesh.transformations.rotation_matrix(tilt, [1, 1, 0]))
    return rod


@pytest.mark.parametrize("tilt", [0.0, 0.6])
def test_a_rod_thinner_than_r_stays_one_piece_and_is_kept(tmp_path, tilt):
    # A 3 mm rod in 8 mm cells: no cell centre lies inside it, upright or tilted.
    job = load_job(_job(tmp_path, _rod(tilt=tilt), "resolution: 8\n"))
    report = _design(job, tmp_path / "out")
    assert report["parts"]["mesh"] == 1
    assert report["parts"]["design"] == 1 and report["parts"]["lost"] == 0
    assert report["arxels"]["base_inside"] >= 80 / 8  # every cell along its length
    assert not any("separate pieces" in w for w in report["warnings"])


def test_the_centre_rule_loses_the_rod_which_is_what_whole_fixes(tmp_path):
    job = load_job(_job(tmp_path, _rod(), "resolution: 8\nkeep: centre\n"))
    report = _design(job, tmp_path / "out")
    assert report["arxels"]["base_inside"] == 0 and report["arxels"]["leaves"] == 0
    assert report["parts"] == report["parts"] | {"mesh": 1, "design": 0, "lost": 1}
    assert any("hold no arxel" in w for w in report["warnings"])


def test_a_ring_split_by_the_centre_rule_is_whole_and_warned_about(tmp_path):
    ring = trimesh.creation.torus(major_radius=30, minor_radius=2.5)
    job = load_job(_job(tmp_path, ring, "resolution: 8\nkeep: centre\nsupports: false\n"))
    report = _design(job, tmp_path / "out")
    assert report["parts"]["design"] > report["parts"]["mesh"] == 1
    assert any("separate pieces" in w and "keep: whole" in w for w in report["warnings"])
    job = load_job(_job(tmp_path, ring, "resolution: 8\nsupports: false\n"))
    report = _design(job, tmp_path / "out")
    assert report["parts"]["design"] == report["parts"]["mesh"] == 1
    assert report["discretise"]["keep"] == "whole"
    # Bridges, not the whole surface layer: fewer cells than the surface rule keeps.
    assert report["arxels"]["base_inside"] < report["discretise"]["surface_cells"]


def test_ulna_example_at_r8_is_as_many_pieces_as_its_mesh(tmp_path):
    report = _design(load_job(EXAMPLES / "ulna" / "job.yaml"), tmp_path / "out")
    assert report["grid"]["resolution_mm"] == 8.0
    assert report["parts"]["design"] == report["parts"]["mesh"] == 1
    assert not any("separate pieces" in w for w in report["warnings"])


def test_ulna_with_the_centre_rule_reproduces_the_paper_rule(tmp_path):
    """keep: centre is the rule arxeld had before keep existed: the same 25 base cells and
    97 leaves of the ulna example (measured on the commit before this rule), in 2 pieces."""
    text = (EXAMPLES / "ulna" / "job.yaml").read_text()
    (tmp_path / "ulna.stl").write_bytes((EXAMPLES / "meshes" / "ulna.stl").read_bytes())
    job_file = tmp_path / "job.yaml"
    job_file.write_text(text.replace("../meshes/ulna.stl", "ulna.stl") + "keep: centre\n")
    job = load_job(job_file)
    report = _design(job, tmp_path / "out")
    assert report["arxels"]["base_inside"] == 25 and report["arxels"]["leaves"] == 97
    assert report["parts"]["design"] == 2 > report["parts"]["mesh"]
    # And cell by cell: the kept base cells are exactly the centres the inside test finds,
    # the level-1 leaves exactly the children whose own centre it finds inside.
    pm = make_plugin_manager(entry_points=False)
    grid = pm.hook.arxel_discretise(job=job, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_subdivide(job=job, grid=grid, progress=None, cancel=CancelToken())
    centres, _ = inside_cells(grid.triangles, 8.0, grid.shape, grid.closed)
    assert np.array_equal(grid.inside, centres)
    fine, _ = inside_cells(grid.triangles, 4.0, tuple(2 * n for n in grid.shape), grid.closed)
    design = (grid.leaves.level == 1) & (grid.leaves.fields["region"] == grid.regions.index("radial-notch"))
    ijk = grid.leaf_ijk()[design]
    assert design.any() and fine[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all()


def test_children_follow_the_rule_too(tmp_path):
    # A 1.6 mm rod in a level-1 region (4 mm children): the centre rule keeps no child, the
    # default keeps the children the rod passes through.
    rod = _rod(radius=0.8)
    region = "regions:\n  - {sphere: {center: [0, 0, 0], radius: 20}, level: 1}\n"
    for keep, expect_children in (("centre", False), ("whole", True)):
        job = load_job(_job(tmp_path, rod, f"resolution: 8\nkeep: {keep}\nsupports: false\noutput: {{gcode: false}}\n"
                            + region))
        report = _design(job, tmp_path / "out")
        assert ("1" in report["arxels"]["by_level"]) is expect_children, (keep, report["arxels"])


def test_surface_cells_are_exact_on_a_sphere_and_skip_faces_on_grid_planes():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    sphere.apply_translation(-sphere.bounds[0] + 0.3)
    shape = (11, 11, 11)
    crossed = surface_cells(sphere.triangles, 4.0, shape)
    pts, _ = trimesh.sample.sample_surface(sphere, 100_000, seed=1)
    sampled = np.zeros(shape, bool)
    sampled[tuple(np.floor(pts / 4.0).astype(int).T)] = True
    assert (sampled <= crossed).all()  # no cell the surface passes through is missed
    assert crossed.sum() - sampled.sum() <= 0.05 * crossed.sum()  # and hardly any more (corner clips)
    # An axis-aligned box whose faces lie on grid planes only touches cells: none is crossed
    # (its inside cells hold it by their centres). Moved off the planes, it crosses its shell.
    box = trimesh.creation.box(extents=(16.0, 16.0, 16.0))
    box.apply_translation((12.0, 12.0, 12.0))  # spans 4..20: faces on the planes of 4 mm cells
    assert not surface_cells(box.triangles, 4.0, (8, 8, 8)).any()
    box.apply_translation((1.0, 1.0, 1.0))  # 5..21: cells 1..5 on each axis, the inner 2..4 not crossed
    want = np.zeros((8, 8, 8), bool)
    want[1:6, 1:6, 1:6] = True
    want[2:5, 2:5, 2:5] = False
    assert np.array_equal(surface_cells(box.triangles, 4.0, (8, 8, 8)), want)


@pytest.mark.parametrize("which", ["sphere", "ulna"])
def test_share_of_crossed_cells_in_chunks_equals_the_whole_fine_grid(which):
    # The chunked sampling takes only the triangles that reach each chunk (all of them for a
    # broken mesh, whose winding-number fallback needs them): same answer as one fine grid.
    if which == "ulna":
        mesh = trimesh.load(EXAMPLES / "meshes" / "ulna.stl", force="mesh")
        mesh.apply_scale(1000 * 0.6667)
    else:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    tri = mesh.triangles - mesh.bounds[0]
    closed = bool(mesh.is_watertight and mesh.is_winding_consistent)
    assert closed is (which == "sphere")
    res = 6.0
    shape = tuple(int(np.ceil(e / res)) for e in mesh.extents)
    centre, _ = inside_cells(tri, res, shape, closed)
    crossed = surface_cells(tri, res, shape)
    share = cell_share(tri, res, closed, centre, crossed)
    fine, _ = inside_cells(tri, res / 4, tuple(4 * n for n in shape), closed)
    want = fine.reshape(shape[0], 4, shape[1], 4, shape[2], 4).mean(axis=(1, 3, 5))
    assert np.array_equal(share[crossed], want[crossed])
    assert ((share[crossed] > 0) & (share[crossed] < 1)).mean() > 0.5  # crossed cells are mostly partial
    assert np.array_equal(share[~crossed], centre[~crossed].astype(np.float32))  # the others all in or out


def test_bridge_joins_pieces_through_the_mesh_and_keeps_lost_ones():
    mesh = np.zeros((9, 3, 3), bool)
    mesh[:, 1, 1] = True  # a line of cells, one piece
    kept = np.zeros_like(mesh)
    kept[0, 1, 1] = kept[8, 1, 1] = True  # the rule kept only its ends
    other = np.zeros_like(mesh)
    other[0, 0, 0] = other[1, 0, 0] = True  # a second piece of the mesh (no shared face), nothing kept
    out = bridge(kept, mesh | other)
    assert count_parts(out) == count_parts(mesh | other) == 2
    assert (out == (mesh | other)).all()


def test_oversized_part_is_refused_before_the_solve_with_a_scale_that_fits(tmp_path):
    # 300 x 300 mm on the generic delta (radius 140 mm): refused in discretise, so no later
    # stage starts, however long the solve would take.
    box = trimesh.creation.box(extents=(300.0, 300.0, 40.0))
    job = load_job(_job(tmp_path, box, "resolution: 20\n"))
    started = []
    with pytest.raises(ArxelError) as exc:
        run(job, make_plugin_manager(entry_points=False), tmp_path / "out",
            progress=lambda stage, done, total: started.append(stage))
    assert set(started) == {"discretise"}
    line = str(exc.value)
    assert "\n" not in line and "scale" in line and "build volume" in line
    scale = float(re.search(r"use scale: ([\d.]+)", line)[1])
    assert 0 < scale < 1
    job = load_job(_job(tmp_path, box, f"resolution: 20\nscale: {scale}\n"))
    assert _design(job, tmp_path / "out2")["parts"]["design"] == 1  # the suggested scale passes


def test_oversized_grid_only_design_plans_with_a_warning(tmp_path):
    box = trimesh.creation.box(extents=(300.0, 300.0, 40.0))
    job = load_job(_job(tmp_path, box, "resolution: 20\noutput: {gcode: false}\n"))
    report = _design(job, tmp_path / "out")
    assert any("build volume" in w and "grid only" in w for w in report["warnings"])


def test_grid_only_below_the_printable_size_plans_with_a_warning(tmp_path):
    cube = trimesh.creation.box(extents=(24.0, 24.0, 24.0))
    region = "regions:\n  - {box: {min: [-20, -20, -20], max: [20, 20, 20]}, level: 3}\n"
    # R = 8 on the stock nozzle prints level 2 (2 mm) at most; a grid-only job keeps level 3.
    job = load_job(_job(tmp_path, cube, "resolution: 8\noutput: {gcode: false}\n" + region))
    report = _design(job, tmp_path / "out")
    assert set(report["arxels"]["by_level"]) == {"3"}
    assert report["subdivide"]["level_cap"] is None
    assert any("kept for a grid only" in w for w in report["warnings"])
    # A base resolution below the printable size: planned as a grid, refused for G-code.
    job = load_job(_job(tmp_path, cube, "resolution: 1.5\noutput: {gcode: false}\n"))
    report = _design(job, tmp_path / "out")
    assert any("below the smallest arxel" in w for w in report["warnings"])
    with pytest.raises(ArxelError) as exc:
        load_job(_job(tmp_path, cube, "resolution: 1.5\n"))
    assert "resolution" in str(exc.value) and "2.0 mm" in str(exc.value)


def test_keep_is_validated(tmp_path):
    cube = trimesh.creation.box(extents=(24.0, 24.0, 24.0))
    with pytest.raises(ArxelError) as exc:
        load_job(_job(tmp_path, cube, "keep: middle\n"))
    assert "keep" in str(exc.value)
    with pytest.raises(ArxelError) as exc:
        load_job(_job(tmp_path, cube, "keep_share: 0\n"))
    assert "keep_share" in str(exc.value)


def _design_matrix():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "design_matrix.py"
    spec = importlib.util.spec_from_file_location("design_matrix", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_design_matrix_rows_read_reports_defensively(tmp_path):
    dm = _design_matrix()
    rod = dm._made("rod", _rod(), tmp_path)
    job = tmp_path / "rod.yaml"
    job.write_text(yaml.safe_dump(dm.job_text(rod, 8.0, 0, dm.STOCK, None)))
    planned = dm.row(rod, 8.0, 0, dm.STOCK, dm.plan(job, tmp_path / "out", timeout=60))
    assert planned["status"] == "planned" and planned["parts"] == planned["mesh_parts"] == 1
    assert planned["density_error"] is None or isinstance(planned["density_error"], float)  # absent on old solvers
    big = dm._made("big", trimesh.creation.box(extents=(400.0, 400.0, 20.0)), tmp_path)
    job.write_text(yaml.safe_dump(dm.job_text(big, 20.0, 0, dm.STOCK, None)))
    refused = dm.row(big, 20.0, 0, dm.STOCK, dm.plan(job, tmp_path / "out2", timeout=60))
    assert refused["status"] == "refused" and refused["stage"] == "discretise" and "scale" in refused["why"]
    table = dm.markdown([planned, refused], ["a note"])
    assert table.count("\n| ") == 2 and "refused at discretise" in table and "- a note" in table


def test_design_matrix_counts_travel_over_the_print_apart_from_homing(tmp_path):
    """Travel per printed mm over the print runs from the first printed move to the last:
    the travel from home (the top of the build volume) and back is left out of it."""
    dm = _design_matrix()
    profile = load_profile(builtin_path("anycubic-kossel"))
    top = profile.machine.build_height_mm
    gcode = tmp_path / "print.gcode"
    gcode.write_text("G28\nG1 X0 Y0 Z0.2 F6000\nG1 X10 Y0 Z0.2 E1 F300\nG1 X10 Y0 Z1.2 F6000\n"
                     "G1 X10 Y5 Z1.2\nG1 X10 Y5 Z0.2\nG1 X20 Y5 Z0.2 E2 F300\nG1 X20 Y5 Z10 F6000\nG28\n")
    figures = dm.travel_per_printed_mm(gcode, profile)
    assert figures["print"] == pytest.approx(7.0 / 20.0, abs=1e-3)  # up 1, over 5, down 1 between the strokes
    # Down from home to the first stroke; after the last, up 9.8 mm, then G28: up to the top
    # and over to the centre.
    homing = (top - 0.2) + 9.8 + (top - 10.0) + float(np.hypot(20.0, 5.0))
    assert figures["whole"] == pytest.approx((7.0 + homing) / 20.0, abs=1e-3)
