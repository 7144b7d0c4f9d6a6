"""`arxelctl plan` end to end on the bundled ulna example, as a new user runs it."""

import json

import jsonschema
import numpy as np
import trimesh

from arxeld import gridjson

from conftest import EXAMPLES, MESHES, run_cli


def test_plan_ulna_example_writes_grid_and_report(tmp_path):
    out = tmp_path / "out"
    result = run_cli("plan", EXAMPLES / "ulna" / "job.yaml", "--out", out)
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    grid = json.loads((out / "grid.json").read_text())
    jsonschema.validate(grid, gridjson.schema())

    a = report["arxels"]
    assert a["base_cells"] == np.prod(report["grid"]["shape"])
    assert 0 < a["base_inside"] < a["base_cells"]
    assert a["leaves"] == len(grid["arxels"]) == sum(a["by_level"].values())
    assert set(a["by_level"]) == {"0", "1"}
    assert report["grid"]["resolution_mm"] == 8.0
    assert report["mesh"] == report["mesh"] | {"watertight": False, "bodies": 6}
    assert set(report["stages"]) == {"discretise", "subdivide", "grammar", "solve", "budget", "toolpath"}
    assert report["stages"]["discretise"]["seconds"] >= 0
    assert report["stages"]["toolpath"]["plugin"] == "arxeld.plugins.toolpath"
    assert isinstance(report["warnings"], list)
    assert sorted(p.name for p in out.iterdir()) == ["arxels.obj", "grid.json", "grid.npz", "preview.png", "print.gcode", "report.json",
                                                         "toolpath.obj"]

    # The extents after units and the 2/3 scale, and the origin at the scaled bounding-box minimum.
    raw = trimesh.load(MESHES / "ulna.stl")
    assert np.allclose(report["grid"]["origin_mm"], raw.bounds[0] * 1000 * 0.6667)
    assert report["grid"]["shape"] == [int(np.ceil(e * 1000 * 0.6667 / 8.0)) for e in raw.extents]

    # Level-2 arxels are the notch sphere's, with its attributes; sizes follow the level.
    for arxel in grid["arxels"]:
        assert arxel["size"] == 8.0 / 2 ** arxel["level"]
        v = np.array(arxel["vertices"])
        assert np.allclose(v.mean(axis=0), arxel["centre"]) and np.allclose(np.ptp(v, axis=0), arxel["size"])
        if arxel["level"] == 1:
            assert arxel["region"] in ("radial-notch", "support")
            assert arxel["density"] == (0.8 if arxel["region"] == "radial-notch" else 0.0)
        if arxel["region"] is None:
            assert arxel["level"] == 0 and arxel["density"] == 0.3


def test_wrong_units_warn_without_failing(tmp_path):
    job = tmp_path / "job.yaml"
    job.write_text(f"mesh: {MESHES / 'metacarpal3.stl'}\nunits: mm\nresolution: 4\n")
    result = run_cli("plan", job, "--out", tmp_path / "out", "--json")
    assert result.returncode == 0, result.stderr
    assert "warning:" in result.stderr and "set units: m" in result.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert any("set units: m" in w for w in report["warnings"])
    assert json.loads(result.stdout) == report  # --json prints the report, and only it, on stdout


def test_inside_out_mesh_is_flipped(tmp_path):
    box = trimesh.creation.box(extents=(30.0, 30.0, 30.0))
    box.invert()
    box.export(tmp_path / "box.stl")
    job = tmp_path / "job.yaml"
    job.write_text("mesh: box.stl\nresolution: 10\n")
    result = run_cli("plan", job, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["arxels"]["base_inside"] == 27


def test_unreadable_mesh_is_one_line_exit_2(tmp_path):
    (tmp_path / "broken.stl").write_bytes(b"solid nothing\nthis is not an stl\n")
    job = tmp_path / "job.yaml"
    job.write_text("mesh: broken.stl\nresolution: 10\n")
    result = run_cli("plan", job, "--out", tmp_path / "out")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.startswith(f"error: {job}: mesh: ")


def test_a_grid_over_the_cell_limit_is_refused_before_allocating(tmp_path):
    job = tmp_path / "job.yaml"
    job.write_text(f"mesh: {MESHES / 'ulna.stl'}\nunits: m\nscale: 100000\nresolution: 8\n")
    result = run_cli("plan", job, "--out", tmp_path / "out", timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    line = result.stderr.strip()
    assert line.startswith(f"error: {job}: scale: the base grid would have ") and "over the limit of 50,000,000" in line
    suggested = float(line.split("use scale: ")[1].split(" ")[0])
    assert 0 < suggested < 100000 and not (tmp_path / "out").exists()


def test_an_absurd_scale_is_refused_by_the_schema(tmp_path):
    job = tmp_path / "job.yaml"
    job.write_text(f"mesh: {MESHES / 'ulna.stl'}\nunits: m\nscale: 1e300\n")
    result = run_cli("plan", job, "--out", tmp_path / "out", timeout=60)
    assert result.returncode == 2 and result.stderr.strip().count("\n") == 0 and "Warning" not in result.stderr
    assert result.stderr.startswith(f"error: {job}: scale: ") and "1000000" in result.stderr


def test_a_density_field_from_a_file_sets_density_where_no_region_does(tmp_path):
    trimesh.creation.box(extents=(40.0, 40.0, 16.0)).export(tmp_path / "box.stl")
    # A "stress" field rising along y, sampled on a 2 mm lattice in the mesh's own frame.
    g = np.arange(-20.0, 20.01, 2.0)
    x, y, z = np.meshgrid(g, g, np.arange(-8.0, 8.01, 2.0), indexing="ij")
    rows = np.stack([x.ravel(), y.ravel(), z.ravel(), (y.ravel() + 20) * 2.5], axis=1)  # 0 .. 100
    np.savetxt(tmp_path / "stress.csv", rows, delimiter=",", header="x,y,z,value", comments="")
    job = tmp_path / "job.yaml"
    job.write_text("mesh: box.stl\nresolution: 8\ndensity_field: {path: stress.csv, low: 0, high: 100}\n"
                   "regions:\n  - {name: fixed, box: {min: [-20, -20, -8], max: [-12, 20, 8]}, level: 0, density: 0.9}\n")
    result = run_cli("plan", job, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    arxels = json.loads((tmp_path / "out" / "grid.json").read_text())["arxels"]
    free = [a for a in arxels if a["region"] is None]
    assert free and all(a["region"] != "fixed" for a in free)
    # Each arxel's density is the field at its centre, mapped linearly: y from 0 to 40 mm.
    for a in free:
        expected = np.clip(a["centre"][1] * 2.5 / 100, 0, 1)
        assert abs(a["density"] - expected) < 0.03, a
    assert {a["density"] for a in arxels if a["region"] == "fixed"} == {0.9}
    low = [a["shape"] for a in free if a["centre"][1] < 10]
    high = [a["shape"] for a in free if a["centre"][1] > 30]
    assert np.mean(high) > np.mean(low)  # denser shapes where the field is high


def test_a_bad_density_field_is_one_line(tmp_path):
    trimesh.creation.box(extents=(16.0, 16.0, 8.0)).export(tmp_path / "box.stl")
    (tmp_path / "f.csv").write_text("1,2,3\n")
    job = tmp_path / "job.yaml"
    job.write_text("mesh: box.stl\nresolution: 8\ndensity_field: {path: f.csv, low: 0, high: 1}\n")
    result = run_cli("plan", job, "--out", tmp_path / "out")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "density_field.path" in result.stderr and "rows of 4 numbers" in result.stderr
    job.write_text("mesh: box.stl\nresolution: 8\ndensity_field: {path: f.csv, low: 1, high: 1}\n")
    result = run_cli("plan", job, "--out", tmp_path / "out")
    assert result.returncode == 2 and "high must be above" in result.stderr
