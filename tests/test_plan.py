"""`arxelctl plan` end to end on the bundled ulna example, as a new user runs it."""

import json
import os
import subprocess
import sys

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


def test_a_cancelled_plan_stops_inside_the_stage_and_leaves_no_artifacts(tmp_path):
    from arxeld.errors import CancelToken, Cancelled
    from arxeld.facts import ARTIFACTS, STAGES
    from arxeld.job import load_job
    from arxeld.pipeline import run
    from arxeld.pluginmanager import make_plugin_manager

    out = tmp_path / "out"
    out.mkdir()
    (out / "grid.json").write_text("{}")  # an earlier plan's file must not survive either
    cancel, seen = CancelToken(), []

    def progress(stage, done, steps):
        seen.append((stage, done))
        if stage == "solve" and done > STAGES.index("solve"):  # a report from inside the solver
            cancel.set("stopped by the test")

    try:
        run(load_job(EXAMPLES / "ulna" / "job.yaml"), make_plugin_manager(entry_points=False), out,
            progress=progress, cancel=cancel)
    except Cancelled as exc:
        assert exc.exit_code == 130 and "stopped by the test" in str(exc)
    else:
        raise AssertionError("the plan ran to the end")
    assert seen[-1][0] == "solve" and "budget" not in {s for s, _ in seen}
    assert not any((out / name).exists() for name in ARTIFACTS)


def test_the_audit_checks_the_token_between_chunks():
    from arxeld.errors import CancelToken, Cancelled
    from arxeld.gcode.audit import audit
    from arxeld.profile import load_profile

    profile, text = load_profile("generic-marlin-delta"), "G28\nG1 Z1 F600\nG1 X1 E1\nG1 Y1 E2\nG1 X0 E3\n"
    audit(text, profile, chunk=1, cancel=CancelToken())  # an unset token lets it run through
    stop = CancelToken()
    stop.set("stop")
    try:
        audit(text, profile, chunk=1, cancel=stop)
    except Cancelled:
        return
    raise AssertionError("the audit ignored the token")


def test_ctrl_c_stops_arxelctl_plan_with_130_and_writes_nothing(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    import yaml

    profile = yaml.safe_load((EXAMPLES.parent / "profiles" / "generic-marlin-delta.yaml").read_text())
    profile["machine"] = {"kind": "delta", "build_radius_mm": 5000.0, "build_height_mm": 5000.0}
    (tmp_path / "big.yaml").write_text(yaml.safe_dump(profile))
    job = tmp_path / "job.yaml"  # about 30,000 arxels: half a minute or more with its G-code
    job.write_text(yaml.safe_dump({"mesh": str(MESHES / "metacarpal3.stl"), "units": "m", "scale": 10,
                                   "profile": "big.yaml"}))
    proc = subprocess.Popen([sys.executable, "-m", "arxeld.cli", "plan", str(job), "--out", str(tmp_path / "out")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    def cpu_s():  # its own CPU time: past its imports (1 to 2 s), however loaded the machine is
        fields = open(f"/proc/{proc.pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    deadline = time.monotonic() + 60
    while proc.poll() is None and cpu_s() < 4.0 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted (Ctrl-C)" in stderr and "Traceback" not in stderr
    assert time.monotonic() - t0 < 20  # stopped at a check, not at the end
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_ctrl_c_while_grid_json_is_written_leaves_no_file_at_all(tmp_path):
    from arxeld.facts import GRID_JSON
    from arxeld.job import load_job
    from arxeld.pipeline import run
    from arxeld.pluginmanager import make_plugin_manager

    out, seen = tmp_path / "out", []

    def progress(stage, done, steps):
        if stage == GRID_JSON and done > 6:  # after grid.json's chunk was written, before it is renamed
            seen.append(sorted(p.name for p in out.iterdir()))
            raise KeyboardInterrupt

    try:
        run(load_job(EXAMPLES / "ulna" / "job.yaml"), make_plugin_manager(entry_points=False), out, progress=progress)
    except KeyboardInterrupt:
        pass
    assert seen and "grid.tmp.json" in seen[0] and "print.gcode" in seen[0]  # the interrupt came mid-write
    assert list(out.iterdir()) == []  # neither the half file nor the finished ones stay


def test_a_plan_past_its_memory_cap_stops_with_one_line_and_writes_nothing(tmp_path):
    """``--max-memory`` caps the plan's address space: the allocation past it fails, and the
    user reads one line naming the cap and what to change; the same plan passes without it."""
    trimesh.creation.box(extents=(24.0, 24.0, 16.0)).export(tmp_path / "box.stl")
    job = tmp_path / "job.yaml"
    job.write_text("mesh: box.stl\nresolution: 8\n")
    r = run_cli("plan", job, "--out", tmp_path / "out", "--max-memory", "5")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--max-memory" in lines[0] and "more memory than the 5 MB" in lines[0], r.stderr
    assert "fix: raise --max-memory" in lines[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    assert run_cli("plan", job, "--out", tmp_path / "out", "--max-memory", "2000").returncode == 0


def test_the_slab_pitch_is_measured_once_and_kept_on_disk_for_this_code_only(tmp_path, monkeypatch):
    """A plan in a new process reads the pitch its grammar and hot end were measured at; a
    torn file is measured again, and other code (another hash) never reads it."""
    from arxeld import cache
    from arxeld.design import slabs
    from arxeld.design.grammar import BASIC, validate
    from arxeld.profile import load_profile

    monkeypatch.setenv("ARXELD_CACHE_DIR", str(tmp_path / "cache"))
    grammar, profile = validate("basic", BASIC, 45), load_profile("anycubic-kossel")
    slabs._measured.clear()
    first = slabs.measure(grammar, profile, 8.0)
    files = list((tmp_path / "cache").glob("*.json"))
    assert len(files) == 1 and json.loads(files[0].read_text()) == list(first)
    slabs._measured.clear()
    files[0].write_text(json.dumps([first[0], first[1] + 7]))  # what another process left: it is read
    assert slabs.measure(grammar, profile, 8.0) == (first[0], first[1] + 7)
    slabs._measured.clear()
    files[0].write_text("{}")  # valid JSON of another shape: measured again
    assert slabs.measure(grammar, profile, 8.0) == first
    slabs._measured.clear()
    files[0].write_text("[1.0, ")  # torn: measured again and rewritten whole
    assert slabs.measure(grammar, profile, 8.0) == first and json.loads(files[0].read_text()) == list(first)
    slabs._measured.clear()
    monkeypatch.setattr(cache, "code_version", lambda: "other code")
    assert slabs.measure(grammar, profile, 8.0) == first and len(list((tmp_path / "cache").glob("*.json"))) == 2
    slabs._measured.clear()


def test_the_relation_tables_are_kept_on_disk_and_a_new_process_plans_the_same_without_building_them(
        tmp_path, monkeypatch):
    """The second plan reads the solver's relation tables (and the slab pitch) from the cache
    instead of building them: it checks no pair of shapes, and its G-code is the same. A torn
    or foreign record is built again, to the same G-code."""
    from arxeld import pipeline
    from arxeld.design import slabs, solver
    from arxeld.job import load_job
    from arxeld.pluginmanager import make_plugin_manager

    monkeypatch.setenv("ARXELD_CACHE_DIR", str(tmp_path / "cache"))
    checks = []
    real = solver.hit_pairs
    monkeypatch.setattr(solver, "hit_pairs", lambda *a, **k: checks.append(1) or real(*a, **k))
    job = load_job(EXAMPLES / "ulna" / "job.yaml")

    def plan(out: str) -> tuple[int, bytes]:
        solver.PairTables._kept.clear()  # as in a new process
        slabs._measured.clear()
        checks.clear()
        pipeline.run(job, make_plugin_manager(entry_points=False), tmp_path / out)
        return len(checks), (tmp_path / out / "print.gcode").read_bytes()

    built, gcode = plan("first")
    assert built > 0
    assert plan("second") == (0, gcode)
    kept = [f for f in (tmp_path / "cache").glob("*.json") if f.stat().st_size > 1000]
    assert len(kept) == 1 and len(json.loads(kept[0].read_text())["tables"]) > 10
    for foreign in ("{", '{"self_ok": [], "tables": []}', '{"self_ok": [[8, -1]], "tables": []}'):
        kept[0].write_text(foreign)
        again, same = plan("again")
        assert again > 0 and same == gcode, foreign


def test_a_first_matrix_product_under_a_small_cap_stops_with_the_one_line_error():
    """OpenBLAS takes its work buffers at its first call and ends the process (exit 1, its own
    message) when that fails: a plan whose first product came under a 5 MB cap did so. The
    cap lets the BLAS take them first, so the allocation past the cap is an array's, which
    stops with the cap's error."""
    code = ("import numpy as np\n"
            "from arxeld.errors import ArxelError\n"
            "from arxeld.memory import capped\n"
            "try:\n"
            "    with capped(5, None, 'max_memory_mb'):\n"
            "        for n in (300, 800, 4000):\n"
            "            a = np.ones((n, n))\n"
            "            a @ a\n"
            "except ArxelError as exc:\n"
            "    print(exc.problem)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "more memory than the 5 MB" in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert "OpenBLAS" not in r.stderr
