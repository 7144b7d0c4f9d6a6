import json

import pytest

import yaml

from arxeld.profile import Profile, builtin_names, builtin_path, load_profile

from conftest import run_cli


def test_at_least_two_builtin_delta_profiles_validate():
    names = builtin_names()
    assert {"anycubic-kossel", "generic-marlin-delta"} <= set(names)
    for name in names:
        p = load_profile(name)
        assert isinstance(p, Profile) and p.machine.kind == "delta" and p.name == name


def test_profile_numbers_from_marlin_configs():
    kossel = load_profile("anycubic-kossel")
    assert (kossel.firmware.baud, kossel.firmware.bufsize, kossel.machine.build_radius_mm) == (115200, 4, 90.0)
    generic = load_profile("generic-marlin-delta")
    assert (generic.firmware.baud, generic.machine.build_radius_mm, generic.machine.build_height_mm) == (250000, 140.0, 250.0)


def test_cli_profiles_list_show_validate(tmp_path):
    listed = run_cli("profiles", "list")
    assert listed.returncode == 0 and "anycubic-kossel" in listed.stdout
    shown = run_cli("profiles", "show", "anycubic-kossel")
    assert shown.returncode == 0
    data = yaml.safe_load(shown.stdout)
    assert data["firmware"]["baud"] == 115200 and data["wire"]["dwell_flat_s"] == 0.1
    good = tmp_path / "mine.yaml"
    good.write_text(shown.stdout)
    assert run_cli("profiles", "validate", good).returncode == 0
    good.write_text(shown.stdout.replace("cone_half_angle_deg: 45.0", "cone_half_angle_deg: 95"))
    bad = run_cli("profiles", "validate", good)
    assert bad.returncode == 2 and "nozzle.cone_half_angle_deg" in bad.stderr and "less than 90" in bad.stderr


def test_cli_profiles_and_plugins_answer_json(tmp_path):
    listed = json.loads(run_cli("profiles", "list", "--json").stdout)
    assert {p["name"] for p in listed} == set(builtin_names())
    shown = json.loads(run_cli("profiles", "show", "anycubic-kossel", "--json").stdout)
    implies = shown.pop("implies")
    assert shown == load_profile("anycubic-kossel").model_dump(mode="json")
    # What the hot end implies: 3 mm nozzle length less half a strand and the margin; posts in
    # 1 mm slabs; the basic grammar prints all six configurations at 8 mm, in four 2 mm slabs
    # beside smaller arxels, in three of 8/3 mm where all arxels are 8 mm.
    assert implies["tallest_beside_tip_mm"] == pytest.approx(2.7)
    assert implies["smallest_arxel_mm"] == 2.0 and "slab" in implies["smallest_why"]
    assert implies["per_edge_mm"]["8"] == {"slab_mm": 2.0, "pieces": 4, "alone_slab_mm": 2.666667, "alone_pieces": 3,
                                           "configurations_printing": 6, "of": 6}
    assert implies["head_reach_mm"] > 20 > implies["cone_reach_mm"]
    good = tmp_path / "mine.yaml"
    good.write_text(yaml.safe_dump(shown))
    assert json.loads(run_cli("profiles", "validate", good, "--json").stdout) == {
        "path": str(good), "ok": True, "name": shown["name"]}
    plugins = json.loads(run_cli("plugins", "--no-entry-points", "--json").stdout)
    assert {p["name"] for p in plugins} >= {"arxeld.plugins.discretise", "arxeld.plugins.toolpath"}


def test_preheat_presets_default_to_the_profiles_pla_and_marlins_abs_and_a_profile_may_name_its_own(tmp_path):
    import pytest

    from arxeld.errors import ArxelError

    for name in builtin_names():
        profile = load_profile(name)
        pla = profile.heat_presets["PLA"]
        assert (pla.hotend_c, pla.bed_c) == (profile.temperatures.hotend_c, profile.temperatures.bed_c)
        assert profile.heat_presets["ABS"].model_dump() == {"hotend_c": 240, "bed_c": 110}
    from arxeld.profile import builtin_path

    data = yaml.safe_load(builtin_path("generic-marlin-delta").read_text())
    data["presets"] = {"PETG": {"hotend_c": 235, "bed_c": 80}}
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(data))
    assert list(load_profile(tmp_path / "p.yaml").heat_presets) == ["PETG"]
    data["presets"] = {"HOT": {"hotend_c": 900}}
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ArxelError, match="presets.HOT.hotend_c"):
        load_profile(tmp_path / "p.yaml")


@pytest.mark.parametrize("polygon, words", [
    ([[".nan", 0], [10, 10], [-10, 10]], "head_polygon_mm[0][0]: Input should be a finite number"),
    ([[10, 0], [10, 10]], "the head polygon has 2 corners; give 3 to 64"),
    ([[1e9, 0], [10, 10], [-10, 10]], "within 1000 mm of the nozzle"),
])
def test_a_bad_head_polygon_is_one_line_and_exit_2(polygon, words, tmp_path):
    text = (builtin_path("anycubic-kossel").read_text().replace(
        "head_polygon_mm: [[-20, 10], [10, 10], [10, -10], [-20, -10]]",
        "head_polygon_mm: " + str(polygon).replace("'", "")))
    (tmp_path / "p.yaml").write_text(text)
    r = run_cli("profiles", "validate", tmp_path / "p.yaml")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and words in lines[0], r.stderr



def test_a_travel_clearance_under_half_a_strand_is_refused_and_half_a_strand_plans_clean(tmp_path):
    """A travel over everything printed goes ``clearance_mm`` above its top: under half the
    line width the tip sweeps through the top strand (a ring at R = 6 failed its own audit
    with 24 collisions at 0), so such a profile is refused in one line; at half the line
    width the same ring plans with a clean audit."""
    text = builtin_path("anycubic-kossel").read_text()
    assert "  clearance_mm: 1.0\n" in text
    (tmp_path / "p.yaml").write_text(text.replace("  clearance_mm: 1.0\n", "  clearance_mm: 0.1\n"))
    r = run_cli("profiles", "validate", tmp_path / "p.yaml")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "less than half the line width (0.2 mm)" in lines[0], r.stderr
    import trimesh
    trimesh.creation.torus(major_radius=20.0, minor_radius=3.0).export(tmp_path / "ring.stl")
    (tmp_path / "p.yaml").write_text(text.replace("  clearance_mm: 1.0\n", "  clearance_mm: 0.2\n"))
    (tmp_path / "job.yaml").write_text("mesh: ring.stl\nunits: mm\nresolution: 6\nprofile: p.yaml\n"
                                       "output: {grid_json: false, obj: false, preview: false}\n")
    planned = run_cli("plan", tmp_path / "job.yaml", "--out", tmp_path / "out")
    assert planned.returncode == 0 and "audit clean" in planned.stdout, planned.stderr
