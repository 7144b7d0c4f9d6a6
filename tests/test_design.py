"""The design core: the grammar's 24 shapes, bad grammars, solved fixtures checked by an
independent brute-force nozzle checker (tests/bruteforce.py), unsolvable fixtures, the
material budget and the report."""

import collections
import json
import math
import re
from itertools import combinations

import numpy as np
import pytest
import trimesh
import yaml

import bruteforce as bf
from arxeld.design.grammar import BASIC, MAX_CONFIGURATIONS, ROTATIONS, Grammars, rotate, validate
from arxeld.design.slabs import choose
from arxeld.design.wire import Templates, commanded, slab_of, split_at_slabs
from arxeld.errors import ArxelError, CancelToken
from arxeld.hookspecs import hookimpl
from arxeld.job import load_job
from arxeld.pipeline import collect_grammars, run
from arxeld.pluginmanager import make_plugin_manager
from arxeld.profile import builtin_path, load_profile

from conftest import EXAMPLES, run_cli

BOX_L0 = (24.0, 24.0, 16.0)  # 3 x 3 x 2 base cells of 8 mm
BOX_L1 = (32.0, 32.0, 24.0)  # 4 x 4 x 3 base cells of 8 mm
L1_REGION = ("regions:\n  - name: corner\n    box: {min: [-16, -16, -12], max: [0, 0, 0]}\n    level: 1\n"
             "    density: 0.8\n    opacity: 0.9\n")


def write_box(folder, extents, name="box.stl"):
    trimesh.creation.box(extents=extents).export(folder / name)
    return name


def write_profile(folder, nozzle: dict, name="custom.yaml", wire: dict | None = None):
    """The generic delta profile with some nozzle (and wire) numbers changed."""
    profile = yaml.safe_load(builtin_path("generic-marlin-delta").read_text())
    profile["nozzle"] = profile["nozzle"] | nozzle
    profile["wire"] = profile["wire"] | (wire or {})
    (folder / name).write_text(yaml.safe_dump(profile))
    return name


def write_job(folder, text, name="job.yaml"):
    path = folder / name
    path.write_text(text)
    return path


def plan(job_path, out):
    """Plan in-process with the built-in plugins only; return the report."""
    return run(load_job(job_path), make_plugin_manager(entry_points=False), out)


class Planned:
    """A planned job's artifacts, read once."""

    def __init__(self, job_path, out):
        self.job = load_job(job_path)
        self.report = plan(job_path, out)
        self.out = out
        self.grid = json.loads((out / "grid.json").read_text())
        self.gcode = (out / "print.gcode").read_text()
        self.profile = self.job.profile


@pytest.fixture(scope="module")
def box_l0(tmp_path_factory):
    d = tmp_path_factory.mktemp("box_l0")
    write_box(d, BOX_L0)
    return Planned(write_job(d, "mesh: box.stl\nresolution: 8\n"), d / "out")


@pytest.fixture(scope="module")
def box_l1(tmp_path_factory):
    d = tmp_path_factory.mktemp("box_l1")
    write_box(d, BOX_L1)
    return Planned(write_job(d, "mesh: box.stl\nresolution: 8\n" + L1_REGION), d / "out")


@pytest.fixture(scope="module")
def box_fine(tmp_path_factory):
    """Levels 0, 1 and 2 (8, 4 and 2 mm) under a short, fine nozzle (0.4 mm tip, 1 mm cone), where
    the 4 mm arxels get a dense configuration."""
    d = tmp_path_factory.mktemp("box_fine")
    write_box(d, BOX_L0)
    write_profile(d, {"tip_outer_diameter_mm": 0.4, "cone_length_mm": 1.0, "clearance_mm": 0.5}, "fine.yaml")
    text = ("mesh: box.stl\nresolution: 8\nprofile: fine.yaml\nregions:\n"
            "  - {name: a, box: {min: [-12, -12, -8], max: [4, 4, 8]}, level: 1, density: 0.8, opacity: 0.9}\n"
            "  - {name: b, box: {min: [-12, -12, -8], max: [-4, -4, 0]}, level: 2, density: 0.9, opacity: 0.9}\n")
    return Planned(write_job(d, text), d / "out")


@pytest.fixture(scope="module")
def ulna(tmp_path_factory):
    return Planned(EXAMPLES / "ulna" / "job.yaml", tmp_path_factory.mktemp("ulna") / "out")


@pytest.fixture(scope="module")
def basic():
    return validate("basic", BASIC, 45)


# --- the brute-force checker can fail --------------------------------------------------------

TOOL = bf.Tool(r=0.5, tan=1.0, L=3.0, rho=0.5)  # the stock nozzle: 1 mm tip, 45°, 3 mm cone


def M(a, b, extruding=True):
    return bf.Move(np.array(a, float), np.array(b, float), extruding)


def test_bruteforce_finds_a_tip_under_a_post_and_a_floating_start():
    post = M((0, 0, 0), (0, 0, 10))
    up, over, down = M((0, 0, 10), (0, 0, 12), False), M((0, 0, 12), (1, 0, 12), False), M((1, 0, 12), (1, 0, 2), False)
    rep = bf.check([post, up, over, down], TOOL)
    assert rep.collisions and {c[0] for c in rep.collisions} == {3}
    # 1 mm beside the post: hit while 1 < 0.5 + min(dz, 3); at 4 mm it clears (reach 3.5 mm).
    assert not bf.check([post, up, M((0, 0, 12), (4, 0, 12), False), M((4, 0, 12), (4, 0, 2), False)], TOOL).collisions
    # Beyond the cone length the hot end is a cylinder of radius r + L·tan θ = 3.5 mm.
    assert bf.check([post, up, M((0, 0, 12), (3.4, 0, 12), False), M((3.4, 0, 12), (3.4, 0, 2), False)],
                    TOOL).collisions
    rep = bf.check([M((5, 0, 0), (5, 0, 3), False), M((5, 0, 3), (5, 0, 8))], TOOL)
    assert len(rep.unsupported) == 1 and rep.unsupported[0][0] == 1
    assert not bf.check([post, M((0, 0, 10), (0, 0, 11), False), M((0, 0, 11), (0, 0, 10), False),
                         M((0, 0, 10), (3, 0, 9))], TOOL).unsupported  # starts on the post's top


def test_bruteforce_exemptions_are_the_documented_two():
    # A DOWN stroke flatter than the cone leaves a strand that rises from the tip at its end.
    base, down = M((0, 0, 0), (0, 0, 8)), M((0, 0, 8), (4, 0, 6))
    up = M((4, 0, 6), (4, 0, 8))
    assert not bf.check([base, down], TOOL).collisions
    # Attached: the strand of the move just before is exempt while the tip is within ρ of the start.
    assert not bf.check([base, down, up], TOOL).collisions
    # After a (tiny) travel the strand is no longer attached, and the same UP stroke hits it.
    hop = M((4, 0, 6), (4, 0.0001, 6), False)
    rep = bf.check([base, down, hop, M((4, 0.0001, 6), (4, 0.0001, 8))], TOOL)
    assert rep.collisions and {c[0] for c in rep.collisions} == {3}
    # Attached, but going back under the strand beyond ρ: hit, and only beyond ρ.
    rep = bf.check([base, down, M((4, 0, 6), (2, 0, 6))], TOOL)
    assert rep.collisions and all(np.linalg.norm(c[2] - np.array([4, 0, 6])) >= 0.5 for c in rep.collisions)
    # Points within ρ of a move's end are exempt: a move may reach a printed node from below it...
    post, lift = M((0, 0, 0), (0, 0, 4)), M((0, 0, 4), (0, 0, 5), False)
    assert not bf.check([post, lift, M((0, 0, 5), (0.3, 0, 3.9), False)], TOOL).collisions
    # ...but not material farther from it.
    assert bf.check([post, lift, M((0, 0, 5), (0.3, 0, 2), False)], TOOL).collisions


def test_bruteforce_joins_collinear_moves_of_one_state():
    # Ease-up splits an UP stroke in two; as one move its start's exemption covers the whole.
    split = [M((0, 0, 8), (4, 0, 6)), M((4, 0, 6), (4, 0, 6.3)), M((4, 0, 6.3), (4, 0, 8))]
    assert len(bf.merge(split)) == 2
    assert len(bf.merge([M((0, 0, 0), (0, 0, 1)), M((0, 0, 1), (0, 0, 2), False)])) == 2  # not across states
    assert len(bf.merge([M((0, 0, 0), (0, 0, 1)), M((0, 0, 1), (0, 0, 0.5))])) == 2  # not back on itself


# --- the grammar ----------------------------------------------------------------------------------

def test_24_shapes_are_pairwise_distinct(basic):
    assert len(basic.shapes) == basic.n_shapes == 24 and basic.distinct.all()
    for a, b in combinations(range(24), 2):
        same = basic.shapes[a].shape == basic.shapes[b].shape and np.allclose(basic.shapes[a], basic.shapes[b])
        assert not same, f"shapes {a} and {b} are the same"


def test_rotation_is_exact(basic):
    rng = np.random.default_rng(7)
    pts = rng.random((50, 3))
    r90 = rotate(pts, 90)
    assert np.allclose(r90, np.stack([1 - pts[:, 1], pts[:, 0], pts[:, 2]], axis=1), atol=1e-15, rtol=0)
    assert np.allclose(rotate(r90, 90), rotate(pts, 180), atol=1e-15, rtol=0)
    assert np.allclose(rotate(pts, 270), np.stack([pts[:, 1], 1 - pts[:, 0], pts[:, 2]], axis=1), atol=1e-15, rtol=0)
    for c, config in enumerate(basic.configurations):
        # The grammar's numbers are dyadic: rotations are exact, bit for bit.
        assert np.array_equal(rotate(config, 90), np.stack([1 - config[:, 1], config[:, 0], config[:, 2]], axis=1))
        four = config
        for _ in range(4):
            four = rotate(four, 90)
        assert np.array_equal(four, config)
        for r, deg in enumerate(ROTATIONS):
            turned = config
            for _ in range(deg // 90):
                turned = rotate(turned, 90)
            assert np.array_equal(basic.shapes[4 * c + r], turned), (c, deg)
            assert np.array_equal(rotate(config, deg), turned)


def test_lengths_are_rotation_invariant_and_density_grows_with_configuration(basic):
    for sr in range(24):
        own = sum(math.dist(a, b) for a, b in zip(basic.shapes[sr][:-1], basic.shapes[sr][1:]))
        assert basic.length[sr] == pytest.approx(own, abs=1e-12)
        assert basic.length[sr] == pytest.approx(basic.length[4 * (sr // 4)], abs=1e-12)
        assert basic.opacity[sr] == basic.opacity[4 * (sr // 4)] and 0 < basic.opacity[sr] <= 1
    per_config = basic.density[::4]
    assert np.all(np.diff(per_config) > 0), per_config
    assert np.all(np.diff(basic.length[::4]) > 0)
    assert per_config[-1] == pytest.approx(1.0)


def test_basic_shapes_are_printable_in_mid_air(basic):
    t = math.tan(math.radians(45))
    for sr, s in enumerate(basic.shapes):
        assert s[0, 2] == 0, f"shape {sr} does not enter on the bottom face"
        assert np.all((s >= 0) & (s <= 1))
        ends = s[[0, -1]]
        assert np.all(np.any((ends == 0) | (ends == 1), axis=1)), f"shape {sr}: entry/exit not on the boundary"
        for a, b in zip(s[:-1], s[1:]):
            run_xy, dz = math.hypot(*(b - a)[:2]), b[2] - a[2]
            if dz > 0:
                assert run_xy <= dz * t + 1e-12, f"shape {sr}: UP stroke outside the cone"
            elif dz < 0:
                assert run_xy > -dz * t, f"shape {sr}: DOWN stroke steeper than the cone"


@pytest.mark.parametrize("change, config, words", [
    ("outside", 2, "outside the unit cube"),
    ("steep_down", 3, "DOWN stroke"),
])
def test_bad_grammar_is_refused_with_its_name_and_configuration(change, config, words):
    configs = [c.copy() for c in BASIC]
    if change == "outside":
        configs[config] = np.vstack([configs[config], [[1.2, 0.0, 1.0]]])
    else:
        configs[config] = np.array([[0, 0, 0], [0, 0, 1], [0.2, 0, 0]], float)
    with pytest.raises(ArxelError) as exc:
        validate("wobbly", configs, 45)
    text = str(exc.value)
    assert "'wobbly'" in text and f"configuration {config}" in text and words in text, text
    assert "\n" not in text and "fix:" in text


def test_grammar_with_no_or_too_many_configurations_is_refused():
    for configs, count in (([], 0), ([BASIC[0] + [0, 0.004 * i, 0] for i in range(MAX_CONFIGURATIONS + 1)], 129)):
        with pytest.raises(ArxelError) as exc:
            validate("odd", configs, 45)
        text = str(exc.value)
        assert "'odd'" in text and f"{count} configurations" in text and "\n" not in text


CENTRE_POST = np.array([[0.5, 0.5, 0], [0.5, 0.5, 1]])


@pytest.mark.parametrize("n", [1, 3, 5, 7, 12])
def test_any_number_of_configurations_is_a_grammar(n):
    configs = [c.copy() for c in BASIC] + [BASIC[0] + [0, 0.05 * i, 0] for i in range(1, max(n - 5, 1))]
    g = validate("many", configs[:n], 45)
    assert g.n_configurations == n and g.n_shapes == 4 * n == len(g.shapes) == len(g.length) == len(g.distinct)
    assert g.distinct.all() and len(g.describe()) == n


def test_rotations_that_coincide_are_merged_into_the_first():
    # A centre post is one shape at every rotation; a post at an edge midpoint differs at each.
    mid = np.array([[0.5, 0, 0], [0.5, 0, 1]])
    g = validate("sym", [BASIC[1], CENTRE_POST, mid], 45)
    assert g.n_shapes == 12
    assert g.distinct.tolist() == [True] * 4 + [True, False, False, False] + [True] * 4
    assert g.representative.tolist() == [0, 1, 2, 3, 4, 4, 4, 4, 8, 9, 10, 11]
    assert g.rotations(1) == [0] and g.rotations(0) == [0, 90, 180, 270]
    assert [c["rotations"] for c in g.describe()] == [[0, 90, 180, 270], [0], [0, 90, 180, 270]]
    # The same strands in another order are another toolpath: not merged.
    there_and_back = np.array([[0.5, 0.5, 0], [0.5, 0.5, 1], [1, 0.5, 0.75], [1, 0.5, 1], [0.5, 0.5, 1],
                               [0, 0.5, 0.75], [0, 0.5, 1]])
    assert validate("arms", [there_and_back], 45).distinct.tolist() == [True, True, True, True]


def test_a_configuration_that_repeats_a_rotated_earlier_one_is_refused():
    with pytest.raises(ArxelError) as exc:
        validate("twice", [BASIC[0], BASIC[1], rotate(BASIC[1], 270)], 45)
    text = str(exc.value)
    assert "'twice' configuration 2" in text and "is configuration 1 rotated by 270°" in text and "\n" not in text


def test_bad_grammar_is_refused_at_registration_alone():
    class BadGrammar:
        @hookimpl
        def arxel_register_grammars(self, register):
            register("steep", [c.copy() for c in BASIC[:4]] + [np.array([[0, 0, 0], [0, 0, 1], [0.2, 0, 0]]), BASIC[5]])
            register("sym", [CENTRE_POST, BASIC[1]])

    pm = make_plugin_manager(entry_points=False, plugins=(BadGrammar(),))
    grammars = collect_grammars(pm, 45)  # does not raise
    assert set(grammars) == {"basic", "sym"} and grammars["sym"].plugin != grammars["basic"].plugin
    [refused] = grammars.refused
    assert refused.name == "steep" and refused.plugin == grammars["sym"].plugin
    assert refused.reason.startswith("configuration 4 stroke 1 is a DOWN stroke") and "\n" not in refused.reason
    assert set(collect_grammars(make_plugin_manager(entry_points=False), 45)) == {"basic"}


def test_a_later_grammar_under_a_taken_name_is_refused_naming_both_plugins():
    g = Grammars(45)
    assert g.register("basic", BASIC, "arxeld.plugins.grammar") is not None
    assert g.register("basic", [CENTRE_POST], "impostor") is None
    assert g["basic"].plugin == "arxeld.plugins.grammar" and g["basic"].n_configurations == 6
    # A broken first registration still claims its name: a later good copy does not take over.
    assert g.register("dup", [np.array([[0, 0, 0.5], [0, 0, 1]])], "first") is None
    assert g.register("dup", [CENTRE_POST], "second") is None
    assert [(r.name, r.plugin) for r in g.refused] == [("basic", "impostor"), ("dup", "first"), ("dup", "second")]
    assert "already registered by plugin 'arxeld.plugins.grammar'" in g.refused[0].reason
    assert "'impostor'" in g.refused[0].fix and "'arxeld.plugins.grammar'" in g.refused[0].fix
    assert "starts at z = 0.5" in g.refusal("dup").reason
    with pytest.raises(ArxelError, match=r"^grammar.name: grammar 'dup' of plugin 'first' was refused: "
                                         r"configuration 0 starts at z = 0.5 \(fix: start on the bottom face"):
        g.select("dup", None)
    for name in ("", " padded", "two\nlines", None):
        assert g.register(name, [CENTRE_POST], "odd") is None
    assert set(g) == {"basic"}


def test_a_registration_hook_that_raises_is_refused_and_the_others_register():
    class Crashing:
        @hookimpl
        def arxel_register_grammars(self, register):
            register("early", [CENTRE_POST])
            raise RuntimeError("lost\nits data")

    class Junk:
        @hookimpl
        def arxel_register_grammars(self, register):
            register("junk", object())
            register("ragged", [[[0, 0, 0], [0, 0]]])

    grammars = collect_grammars(make_plugin_manager(entry_points=False, plugins=(Crashing(), Junk())), 45)
    assert set(grammars) == {"basic", "early"}
    crash = next(r for r in grammars.refused if r.name is None)
    assert crash.reason == "its arxel_register_grammars raised RuntimeError: lost its data"
    assert {r.name for r in grammars.refused} == {None, "junk", "ragged"}


def test_the_jobs_configurations_are_checked_against_its_grammar():
    g = Grammars(45)
    g.register("basic", BASIC, "arxeld.plugins.grammar")
    g.register("sym", [CENTRE_POST, BASIC[1], BASIC[2]], "third")
    assert g.select("sym", None) is g["sym"] and g.select("sym", [0, 2]) is g["sym"]
    assert g.select("basic", [5]) is g["basic"]
    with pytest.raises(ArxelError) as exc:
        g.select("sym", [1, 3], "job.yaml")
    assert str(exc.value) == ("job.yaml: grammar.configurations: configuration 3 does not exist in grammar 'sym', "
                              "which has 3 (fix: use configurations 0 to 2, or leave the key out to use them all)")
    with pytest.raises(ArxelError, match=r"^grammar.name: no grammar named 'nope' \(fix: use one of: basic, sym\)$"):
        g.select("nope", None)


def test_a_symmetric_grammar_ranks_each_shape_once_and_plans(tmp_path):
    from plugins_for_tests import axis_grammar

    text = (EXAMPLES / "grammar-plugin" / "job.yaml").read_text().replace(
        "../meshes/ulna.stl", str(EXAMPLES / "meshes" / "ulna.stl")).replace("name: comb", "name: axis")
    job = load_job(write_job(tmp_path, text))
    pm = make_plugin_manager(entry_points=False, plugins=(axis_grammar,))
    grammars = collect_grammars(pm, job.profile.nozzle.cone_half_angle_deg)
    grid = pm.hook.arxel_discretise(job=job, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_subdivide(job=job, grid=grid, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_grammar(job=job, grid=grid, grammars=grammars, progress=None, cancel=CancelToken())
    axis = grid.grammar
    assert axis.name == "axis" and axis.n_shapes == 12 and int(axis.distinct.sum()) == 9
    for candidates in grid.ranked + grid.fallback:
        assert sorted(candidates) == np.flatnonzero(axis.distinct).tolist(), candidates
    report = run(job, pm, tmp_path / "out")
    assert report["grammar"]["name"] == "axis" and set(report["shapes"]["histogram"]) == {"0", "1", "2"}
    assert report["audit"] | {"first": []} == {"collisions": 0, "floating": 0, "outside": 0, "below_floor": 0, "first": []}
    arxels = json.loads((tmp_path / "out" / "grid.json").read_text())["arxels"]
    on_axis = [a["rotation"] for a in arxels if a["shape"] == 0]
    assert on_axis and set(on_axis) == {0}  # the centre post is printed, always as rotation 0
    assert sum(report["shapes"]["histogram"].values()) == report["arxels"]["leaves"] == len(arxels)


# --- solved fixtures are collision-free ------------------------------------------------------------

def assert_collision_free(p: Planned):
    rep = bf.check_gcode(p.gcode, p.profile)
    assert rep.moves > 10 and rep.printed_samples > 100
    assert not rep.collisions and not rep.unsupported, bf.describe(rep)


def assert_solved_fields(p: Planned):
    arxels = p.grid["arxels"]
    assert len(arxels) == p.report["arxels"]["leaves"] > 0
    assert all(a["shape"] in range(6) and a["rotation"] in (0, 90, 180, 270) for a in arxels)
    assert sorted(a["order"] for a in arxels) == list(range(len(arxels)))
    # The G-code visits the arxels in that order, each marked by its comment.
    # The G-code prints every arxel in pieces, one per slab it spans, slab by slab: its first
    # pieces come in grid.json's order (the solver's, as turned slabs print it), and each
    # arxel has the pieces its size is cut into.
    marks = re.findall(r"^; arxel (\d+) level (\d+) piece (\d+)$", p.gcode, flags=re.M)
    by_order = sorted(arxels, key=lambda a: a["order"])
    firsts = [(int(i), int(lv)) for i, lv, k in marks if k == "0"]
    assert firsts == [(a["index"], a["level"]) for a in by_order]
    pieces = p.report["slabs"]["pieces"]
    count = collections.Counter((int(i), int(lv)) for i, lv, _ in marks)
    assert all(count[(a["index"], a["level"])] == pieces[f"{a['size']:g}"] for a in arxels)


@pytest.mark.parametrize("fixture", ["box_l0", "box_l1", pytest.param("box_fine", marks=pytest.mark.slow), "ulna"])
def test_solved_fixture_is_collision_free_by_brute_force(fixture, request):
    p = request.getfixturevalue(fixture)
    assert_solved_fields(p)
    assert_collision_free(p)
    assert p.report["audit"] == p.report["audit"] | {"collisions": 0, "floating": 0, "outside": 0}


def test_one_size_of_arxel_prints_in_the_tallest_whole_part_of_its_edge(box_l0, box_l1):
    """8 mm arxels alone print in three slabs of 8/3 mm under the 2.7 mm that may stand beside
    the stock tip; beside 4 mm arxels the pitches stay powers of two of the edges, so that
    slab boundaries fall on the faces of both (four of 2 mm)."""
    assert box_l0.report["slabs"]["pitch_mm"] == {"8": pytest.approx(8 / 3, abs=1e-6)}
    assert box_l0.report["slabs"]["pieces"] == {"8": 3}
    assert box_l1.report["slabs"]["pieces"]["8"] in (4, 8) and box_l1.report["slabs"]["pieces"]["4"] in (2, 4)
    assert box_l0.report["audit"]["collisions"] == box_l0.report["audit"]["floating"] == 0


def test_an_edge_alone_tries_few_whole_parts_whatever_the_shortest_slab():
    """Each pitch tried costs a measurement of seconds: a profile with a tiny shortest slab
    adds whole parts only from the fewest pieces the head allows to twice as many (8/3, 8/4,
    8/5, 8/6 under the stock head), never one per step of its shortest slab."""
    from arxeld.design.slabs import ALONE_PARTS, candidates
    from arxeld.profile import Profile

    data = load_profile("anycubic-kossel").model_dump(mode="json")
    data["wire"]["min_slab_mm"] = 0.0001
    tiny = Profile.model_validate(data)
    alone, halvings = candidates(8.0, tiny, alone=True), candidates(8.0, tiny)
    assert 8 / 3 in alone and set(halvings) < set(alone) and len(alone) - len(halvings) <= ALONE_PARTS
    assert [round(8 / h, 6) for h in alone if h not in halvings] == [3, 5, 6]


def test_multi_level_fixture_has_both_levels(box_l1, box_fine, ulna):
    assert box_l1.report["arxels"]["by_level"] == {"0": 44, "1": 32}
    assert box_fine.report["arxels"]["by_level"] == {"0": 10, "1": 56, "2": 64}
    # Not only posts: the checked fixtures print configurations beyond the bare post at every level
    # where the head allows it. Under the fine nozzle's 1 mm nozzle length, an 8 mm arxel's crown
    # (its DOWN strokes drop 2 mm beside its own post top) would drive the head into the post, so
    # level 0 stays posts there, and 4 and 2 mm arxels (crowns of 1 and 0.5 mm) keep their shapes.
    assert {a["level"] for a in box_fine.grid["arxels"] if a["shape"] > 0} == {1, 2}
    assert {a["level"] for a in box_l1.grid["arxels"] if a["shape"] > 0} == {0, 1}
    assert set(ulna.report["arxels"]["by_level"]) == {"0", "1"}
    sizes = {a["size"] for a in box_l1.grid["arxels"]}
    assert sizes == {8.0, 4.0}
    assert {(int(lv)) for lv in re.findall(r"^; arxel \d+ level (\d+) piece \d+$", box_l1.gcode, flags=re.M)} == {0, 1}


def test_print_order_is_floors_then_a_tour_shorter_than_rows_and_columns(box_l0):
    """Floors print bottom up; within a floor every slab follows one order, from whose last
    arxel the head returns to the first for the next slab: the closed tour through the
    arxels' centres is shorter than that of rows and columns (a serpentine on this box)."""
    arxels = sorted(box_l0.grid["arxels"], key=lambda a: a["order"])
    floors = [a["centre"][2] for a in arxels]
    assert floors == sorted(floors)

    def tour(xy):
        return float(np.hypot(*(np.roll(xy, -1, axis=0) - xy).T).sum())

    for z in sorted(set(floors)):
        xy = np.array([a["centre"][:2] for a in arxels if a["centre"][2] == z])
        rows = xy[np.lexsort((xy[:, 1], xy[:, 0]))]
        assert tour(xy) < tour(rows) - 1e-6, z


def test_stroke_geometry_of_each_arxel_is_its_shape(box_l0, basic):
    """The G-code prints, after each arxel's comment, the commanded strokes of its shape at its place."""
    arxels = {(a["index"], a["level"]): a for a in box_l0.grid["arxels"]}
    lines = box_l0.gcode.splitlines()
    corners = np.array([a["vertices"][0] for a in arxels.values()])
    lo, hi = corners.min(axis=0), (corners + np.array([[a["size"]] * 3 for a in arxels.values()])).max(axis=0)
    offset = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    checked = 0
    pitch = box_l0.report["slabs"]["pitch_mm"]
    for n, line in enumerate(lines):
        m = re.fullmatch(r"; arxel (\d+) level (\d+) piece (\d+)", line)
        if not m:
            continue
        a = arxels[(int(m[1]), int(m[2]))]
        h = pitch[f"{a['size']:g}"]
        pieces = round(a["size"] / h)
        assert pieces > 1
        st = commanded(split_at_slabs(basic.shapes[4 * a["shape"] + a["rotation"] // 90] * a["size"], h),
                       box_l0.profile.wire)
        # The piece's strokes: those printed in its slab, each UP stroke cut at the slab's bounds.
        mine = slab_of(st.points, h, pieces) == int(m[3])
        want = np.round(st.points[1:][mine] + np.array(a["vertices"][0]) + offset, 3)
        got = []
        for later in lines[n + 1:]:
            if later.startswith("; arxel") or later.startswith("G0"):
                break
            if later.startswith("G1 X"):
                got.append([float(w[1:]) for w in later.split()[1:4]])
        assert np.allclose(got, want, atol=1.5e-3), (a, got, want)
        checked += 1
    assert checked == sum(round(a["size"] / pitch[f"{a['size']:g}"]) for a in arxels.values())


# --- unsolvable fixtures -----------------------------------------------------------------------------

def test_resolution_below_the_nozzle_reach_is_refused_in_one_line(tmp_path):
    # A 75° cone, printed in slabs of at least 2 mm: posts s apart clear only if
    # s > r + w/2 + 2·tan 75° = 0.6 (with the planner's margin) + 0.2 + 7.464 = 8.264 mm,
    # rounded up to 0.01 mm; 8 mm posts must collide.
    write_box(tmp_path, BOX_L0)
    write_profile(tmp_path, {"cone_half_angle_deg": 75}, wire={"min_slab_mm": 2.0})
    job = write_job(tmp_path, "mesh: box.stl\nresolution: 8\nprofile: custom.yaml\n")
    r = run_cli("plan", job, "--out", tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {job}: resolution: "), r.stderr
    assert "(8.27 mm for profile" in lines[0] and "fix: use at least 8.27" in lines[0]
    assert not (tmp_path / "out" / "print.gcode").exists()


def test_unsolvable_fixture_names_the_arxel_and_a_fix(tmp_path):
    # A 60° cone passes the resolution check (0.5 + 3·tan 60° = 5.7 mm < 8 mm), but only the
    # densest configuration is allowed, and under that cone it hits its own strokes at 8 mm.
    write_box(tmp_path, BOX_L0)
    write_profile(tmp_path, {"cone_half_angle_deg": 60})
    job = write_job(tmp_path, "mesh: box.stl\nresolution: 8\nprofile: custom.yaml\n"
                              "grammar: {configurations: [5]}\n")
    r = run_cli("plan", job, "--out", tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    line = lines[0]
    m = re.search(r"arxel (\d+) \(level (\d+), ([\d.]+) mm, centre \[([-\d.]+), ([-\d.]+), ([-\d.]+)\] mm\) "
                  r"cannot be placed", line)
    assert m, line
    index, level, size = int(m[1]), int(m[2]), float(m[3])
    centre = np.array([float(m[4]), float(m[5]), float(m[6])])
    # The index is the flat C-order index on the level's grid (3 x 3 x 2 base cells here).
    ijk = np.unravel_index(index, (3 << level, 3 << level, 2 << level))
    assert size == 8 / 2 ** level
    assert np.allclose(centre, (np.array(ijk) + 0.5) * size)
    assert "fix:" in line and "cone" in line and "resolution" in line
    assert not (tmp_path / "out" / "print.gcode").exists()
    # The brute-force checker agrees: that shape alone, commanded at 8 mm, hits itself.
    profile = load_profile(tmp_path / "custom.yaml")
    s = validate("basic", BASIC, 60).shapes[20]
    pts = commanded(s * 8.0, profile.wire).points
    assert bf.check([bf.Move(a, b, True) for a, b in zip(pts[:-1], pts[1:])], bf.Tool.of(profile)).collisions
    # And under the stock 45° cone the same job plans.
    write_profile(tmp_path, {}, name="stock.yaml")
    ok = write_job(tmp_path, "mesh: box.stl\nresolution: 8\nprofile: stock.yaml\ngrammar: {configurations: [5]}\n",
                   name="ok.yaml")
    assert plan(ok, tmp_path / "ok")["solve"]["fidelity"] >= 0


# --- budget -----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def budgeted(tmp_path_factory, box_l0):
    d = tmp_path_factory.mktemp("budget")
    write_box(d, BOX_L0)
    unbudgeted = box_l0.report["material"]["filament_mm"]
    limit_m = round(unbudgeted * 0.7 / 1000, 6)
    text = f"mesh: box.stl\nresolution: 8\nbudget: {{max_filament_m: {limit_m}, seed: 3}}\n"
    a = Planned(write_job(d, text, "a.yaml"), d / "a")
    b = Planned(write_job(d, text, "b.yaml"), d / "b")
    c = Planned(write_job(d, text.replace("seed: 3", "seed: 4"), "c.yaml"), d / "c")
    return limit_m, unbudgeted, a, b, c


def test_budget_is_met_and_stays_collision_free(budgeted):
    limit_m, unbudgeted, a, _, c = budgeted
    for p in (a, c):
        assert p.report["material"]["filament_mm"] <= limit_m * 1000 < unbudgeted
        assert p.report["budget"]["swaps"] > 0
        assert p.report["budget"]["limit_filament_mm"] == pytest.approx(limit_m * 1000)
        assert_collision_free(p)
        assert_solved_fields(p)


def test_budget_limit_holds_for_the_filament_the_gcode_extrudes(budgeted):
    limit_m, _, a, _, _ = budgeted
    extruded = bf.total_extrusion(a.gcode)
    assert extruded <= limit_m * 1000 + 1e-3, (extruded, limit_m * 1000, a.report["material"])


def test_same_seed_gives_the_same_bytes(budgeted):
    _, _, a, b, c = budgeted
    assert (a.out / "grid.json").read_bytes() == (b.out / "grid.json").read_bytes()
    assert (a.out / "print.gcode").read_bytes() == (b.out / "print.gcode").read_bytes()
    assert a.report["budget"] == b.report["budget"] and a.report["material"] == b.report["material"]


def test_mass_budget_is_met(tmp_path, box_l0):
    write_box(tmp_path, BOX_L0)
    limit_g = round(box_l0.report["material"]["mass_g"] * 0.75, 4)
    p = Planned(write_job(tmp_path, f"mesh: box.stl\nresolution: 8\nbudget: {{max_mass_g: {limit_g}}}\n"),
                tmp_path / "out")
    assert p.report["material"]["mass_g"] <= limit_g and p.report["budget"]["swaps"] > 0
    assert p.report["budget"]["limit_mass_g"] == limit_g
    assert_collision_free(p)


def test_unreachable_budget_exits_2_naming_the_limit_and_the_smallest_length(tmp_path):
    write_box(tmp_path, BOX_L0)
    job = write_job(tmp_path, "mesh: box.stl\nresolution: 8\nbudget: {max_filament_m: 0.001}\n")
    r = run_cli("plan", job, "--out", tmp_path / "out")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "budget.max_filament_m" in lines[0], r.stderr
    m = re.search(r"smallest design reached needs ([\d.]+) m", lines[0])
    assert m and float(m[1]) > 0.001, lines[0]
    assert "0.001" in lines[0] and "fix:" in lines[0]
    # The smallest reached is the sparsest design: a post (length 1 per edge) in each of the 18
    # arxels, printed in one piece per slab as the knot strategy prints it: 8 mm up in all, and
    # in each piece its first 0.3 mm at double flow and a 0.6 mm knot down and up again.
    basic = validate("basic", BASIC, 45)
    per_path = (0.4 / 1.75) ** 2
    assert basic.length[0] == 1.0
    pieces = round(8.0 / choose(basic, load_profile("generic-marlin-delta"), 8.0, alone=True))
    assert pieces == 3  # 8/3 mm slabs, in a grid of 8 mm arxels only: the tallest 8/n under the 2.7 mm beside the tip
    assert float(m[1]) == pytest.approx(18 * (8 + pieces * (0.3 + 2 * 0.6)) * per_path / 1000, abs=2e-4)


# --- report -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fixture", ["box_l0", "box_l1", "box_fine", "ulna"])
def test_report_has_material_budget_solve_and_shapes(fixture, request, basic):
    p = request.getfixturevalue(fixture)
    r = p.report
    n = r["arxels"]["leaves"]
    mat = r["material"]
    # The budget counts what the G-code prints and extrudes (knots, ease-up and all), read
    # back from print.gcode by the independent reader; at least the bare shapes' length.
    bare = sum(basic.length[4 * a["shape"] + a["rotation"] // 90] * a["size"] for a in p.grid["arxels"])
    assert mat["path_mm"] == pytest.approx(r["path"]["printed_mm"], rel=1e-4) and mat["path_mm"] > bare
    assert mat["filament_mm"] == pytest.approx(bf.total_extrusion(p.gcode), rel=1e-4)
    area = math.pi * (p.profile.filament.diameter_mm / 2) ** 2
    assert mat["mass_g"] == pytest.approx(mat["filament_mm"] * area * p.profile.filament.density_g_cm3 / 1000, abs=2e-3)
    assert r["budget"]["swaps"] == 0 and "limit_filament_mm" not in r["budget"]
    s = r["solve"]
    assert 0 <= s["fidelity"] <= 1 and isinstance(s["backtracks"], int) and isinstance(s["max_depth"], int)
    assert s["backtracks"] >= 0 and s["max_depth"] >= 0
    hist = r["shapes"]["histogram"]
    assert set(hist) == {str(c) for c in range(6)} and sum(hist.values()) == n
    counts = np.bincount([a["shape"] for a in p.grid["arxels"]], minlength=6)
    assert [hist[str(c)] for c in range(6)] == counts.tolist()


# --- the solver's tables against the brute-force checker --------------------------------------------

def _pieces(template, shift=(0.0, 0.0, 0.0)) -> list[list]:
    """A template's strokes as brute-force moves, one list per slab piece."""
    pts = template.points + np.asarray(shift, float)
    out = [[] for _ in range(template.pieces)]
    for k, (a, b) in zip(template.piece.tolist(), zip(pts[:-1], pts[1:])):
        out[k].append(bf.Move(a, b, True))
    return out


def _print(pieces: list[tuple[str, list]], clearance: float) -> list:
    """Pieces in order as the toolpath prints them: each after a travel that rises above all
    that is printed, moves over and comes straight down."""
    moves, top, here = [], 0.0, None
    for who, piece in pieces:
        if not piece:
            continue
        entry = piece[0].start
        if here is not None:
            lift = top + clearance
            hops = [here, (here[0], here[1], lift), (entry[0], entry[1], lift), entry]
            for a, b in zip(hops[:-1], hops[1:]):
                moves.append(bf.Move(np.array(a, float), np.array(b, float), False))
        moves += piece
        top = max(top, max(max(m.start[2], m.end[2]) for m in piece))
        here = piece[-1].end
    return moves


@pytest.mark.parametrize("size", [
    8.0,
    4.0,
])
def test_shapes_the_solver_accepts_do_not_hit_themselves(size, basic):
    """Each shape the tables accept, printed piece by piece with the travels between, is clean
    under the brute-force checker; at 8 mm every configuration is accepted."""
    from arxeld.design.solver import PairTables
    from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle

    profile = load_profile("generic-marlin-delta")
    pitch = choose(basic, profile, size)
    templates = Templates(basic, profile.wire, {size: pitch})
    w = round(size / pitch)
    tables = PairTables(templates, Nozzle.from_profile(profile, margin=PLAN_MARGIN_MM), pitch, [w], {w: 1}, 1)
    tool = bf.Tool.of(profile)
    accepted = [sr for sr in range(24) if tables.self_ok[w] >> sr & 1]
    assert {0, 4, 8, 12, 16, 20} <= set(accepted) or size < 8  # the basic grammar prints whole at 8 mm
    assert 0 in accepted  # the post always stands
    bad = {}
    for sr in accepted:
        rep = bf.check(_print([("self", p) for p in _pieces(templates(sr, size))], profile.nozzle.clearance_mm), tool)
        if rep.collisions or rep.unsupported:
            bad[sr] = bf.describe(rep, 1)
    assert not bad, bad


def test_pair_tables_agree_with_brute_force(basic):
    """Pairs of 8 mm neighbours that the solver's tables let stand together (sampled, seeded):
    printed as the toolpath does, piece by piece and slab by slab, each piece after a
    lift-travel-descend, neither one's hot end meets the other's strands, and the later one
    is carried."""
    from arxeld.design.solver import PairTables
    from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle

    profile = load_profile("generic-marlin-delta")
    size = 8.0
    pitch = choose(basic, profile, size)
    templates = Templates(basic, profile.wire, {size: pitch})
    w = round(size / pitch)
    assert w == 4
    tables = PairTables(templates, Nozzle.from_profile(profile, margin=PLAN_MARGIN_MM), pitch, [w], {w: 1}, 1)
    tool = bf.Tool.of(profile)
    rng = np.random.default_rng(11)
    checked, bad = 0, []
    for offset, e_first in [((0, -1, 0), True), ((-1, 0, 0), True), ((-1, 1, 0), True), ((-1, -1, 0), True),
                            ((1, -1, 0), False), ((0, 0, -1), True)]:
        forbid, support = tables.table(w, w, tuple(v * w for v in offset), 0, e_first)
        shift = np.array(offset, float) * size
        pairs = [(se, sc) for se in range(24) for sc in range(24)
                 if tables.self_ok[w] >> se & 1 and tables.self_ok[w] >> sc & 1 and not forbid[se] >> sc & 1
                 and (offset[2] == 0 or support[se] >> sc & 1)]
        assert pairs, offset
        for k in rng.choice(len(pairs), size=min(30, len(pairs)), replace=False):
            se, sc = pairs[k]
            e_pieces, c_pieces = _pieces(templates(se, size), shift), _pieces(templates(sc, size))
            if offset[2] < 0:  # e is the floor below: all of it first
                order = [("e", p) for p in e_pieces] + [("c", p) for p in c_pieces]
            else:
                pair = (("e", "c") if e_first else ("c", "e"))
                order = [(who, (e_pieces if who == "e" else c_pieces)[j]) for j in range(w) for who in pair]
            # Each shape alone is clean (the test above), so any finding is the pair's.
            rep = bf.check(_print(order, profile.nozzle.clearance_mm), tool)
            if rep.collisions or rep.unsupported:
                bad.append((offset, se, sc, bf.describe(rep, 1)))
            checked += 1
    assert checked > 150
    assert not bad, bad[:3]


def test_dense_sampling_finds_no_collision_in_a_small_dense_plan(tmp_path):
    write_box(tmp_path, (16.0, 16.0, 8.0))
    # Dense targets at 4 mm: the solver keeps what fits (configuration 3 does not at this
    # size, under the planner's margin) and the result is clean under dense sampling.
    job = write_job(tmp_path, "mesh: box.stl\nresolution: 4\ndefaults: {density: 0.75}\n"
                    "grammar: {configurations: [0, 1, 2, 3]}\n")
    p = Planned(job, tmp_path / "out")
    assert_collision_free(p)


def test_the_smallest_admitted_resolution_plans(tmp_path):
    # The stock nozzle, in its shortest slabs (1 mm): posts clear at r + w/2 + 1·tan 45° =
    # 0.6 (with the planner's 0.1 mm margin) + 0.2 + 1 = 1.8 mm, but never below the tip plus
    # the travel clearance, 2 mm: that is the smallest R accepted, and it plans.
    e = 2.0
    write_box(tmp_path, (4 * e, 4 * e, 2 * e))
    job = write_job(tmp_path, f"mesh: box.stl\nresolution: {e}\n")
    loaded = load_job(job)
    assert loaded.profile.min_arxel_edge_mm == e
    with pytest.raises(ArxelError, match="below the smallest printable arxel"):
        load_job(write_job(tmp_path, f"mesh: box.stl\nresolution: {e - 0.01:.2f}\n", name="below.yaml"))
    # Under the exact model an all-post lattice that far apart prints clean, so a solution exists.
    # Printed slab by slab (1 mm here: the tallest R/2^k at which posts 2 mm apart clear).
    h = 1.0
    moves, here = [], None
    for k in range(int(2 * e / h)):
        for i in range(4):
            for j in range(4):
                a = np.array([i * e, j * e, k * h])
                if here is not None:
                    top = h * (k + 1) + 1.0
                    hops = [here, (here[0], here[1], top), (a[0], a[1], top), a]
                    moves += [bf.Move(np.array(p, float), np.array(q, float), False) for p, q in zip(hops[:-1], hops[1:])]
                moves.append(bf.Move(a, a + [0, 0, h], True))
                here = a + [0, 0, h]
    rep = bf.check(moves, bf.Tool.of(loaded.profile))
    assert not rep.collisions and not rep.unsupported, bf.describe(rep)
    p = Planned(job, tmp_path / "out")
    assert_collision_free(p)


def test_plan_of_small_dense_arxels_is_collision_free(tmp_path):
    """4 mm arxels (R = 4) without the bare post: the solver must keep posts and short posts of
    neighbours apart, and its G-code must pass both its own audit and the brute-force checker."""
    write_box(tmp_path, (16.0, 16.0, 8.0))
    job = write_job(tmp_path, "mesh: box.stl\nresolution: 4\ngrammar: {configurations: [1, 2, 3, 4, 5]}\n")
    p = Planned(job, tmp_path / "out")
    assert_solved_fields(p)
    assert_collision_free(p)


@pytest.mark.parametrize("which", ["ulna", "box_fine"])
def test_neighbour_pairs_are_every_pair_within_reach(which, ulna, box_fine):
    """The banded pair search (a few base cells around each leaf) against all n² pairs, in mm."""
    from arxeld.design.solver import Layout, PairTables, neighbour_pairs
    from arxeld.errors import CancelToken
    from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle

    job = {"ulna": ulna, "box_fine": box_fine}[which].job
    pm = make_plugin_manager(entry_points=False)
    grid = pm.hook.arxel_discretise(job=job, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_subdivide(job=job, grid=grid, progress=None, cancel=CancelToken())
    grid.grammar = collect_grammars(pm, 45)["basic"]
    nozzle = Nozzle.from_profile(job.profile, margin=PLAN_MARGIN_MM)
    templates = Templates.of(grid, job.profile)
    layout = Layout.of(grid, templates.pitches)
    heights = dict(zip(layout.width.tolist(), layout.height.tolist()))
    tables = PairTables(templates, nozzle, layout.unit_mm, sorted(heights), heights, layout.slab)
    pad, reach = tables.pad_mm, tables.reach_mm
    # On the stock nozzle slabs keep what stands beside the tip within the cone; under the fine
    # one's 1 mm nozzle length an 8 mm arxel's crown stands higher, and the search takes the head's reach.
    assert reach == (nozzle.reach if which == "ulna" else nozzle.head_reach)
    e, c = neighbour_pairs(layout, grid.shape, reach, pad)
    size = grid.leaf_sizes()
    lo = grid.leaf_ijk() * size[:, None]
    hi = lo + size[:, None]
    E, C = np.meshgrid(np.arange(len(size)), np.arange(len(size)), indexing="ij")
    E, C = E.ravel(), C.ravel()
    earlier = layout.order[E] < layout.order[C]
    gap = np.maximum(0, np.maximum(lo[E, :2] - pad - hi[C, :2], lo[C, :2] - hi[E, :2] - pad))
    # Pieces of the two interleave slab by slab: either may stand over the other's tip.
    near = (np.hypot(gap[:, 0], gap[:, 1]) < reach) & (hi[E, 2] + pad > lo[C, 2]) & (hi[C, 2] + pad > lo[E, 2])
    below = np.isclose(hi[E, 2], lo[C, 2]) & np.all(gap == 0, axis=1)
    want = earlier & (near | below)
    assert len(set(zip(e.tolist(), c.tolist()))) == len(e)  # no pair twice
    assert set(zip(e.tolist(), c.tolist())) == set(zip(E[want].tolist(), C[want].tolist()))
    assert len(grid.level_counts()) >= 2 and want.sum() > len(size)


# Heads beside the stock ones: off centre on both axes and not a box; a triangle off to one
# side that does not cover the cone's top disc (which the head always includes).
ODD_HEADS = {"skewed": [[-20, 14], [12, 10], [16, -6], [0, -25], [-22, -8]], "triangle": [[2, -3], [22, 4], [6, 20]]}
WIDE_CONE = {"cone_half_angle_deg": 60}  # wider than 45°: the cone's width per mm over the tip above 1


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
@pytest.mark.parametrize("name", ["anycubic-kossel", "needle", *ODD_HEADS, "wide-cone"])
def test_hit_pairs_agree_with_bruteforce_on_random_points(name, compiled, tmp_path):
    """Every (tip, point) pair of random tips and points, with no exemption in play: the
    compiled search with its cells and height windows, and the k-d search with its boxes,
    slices and runs, each find exactly the pairs the brute-force formula (cone, cone-top disc
    and head polygon by winding number) says are hit. A box or cell range too narrow or a
    polygon test gone wrong loses pairs; a wrong exact test adds some. The stock heads are
    boxes symmetric in y around the cone's top disc: a box centred wrongly in y, a crossing
    test wrong on slanted edges, or the disc left out of the head keeps every pair of theirs
    (found by mutmut), not of ``ODD_HEADS``."""
    from arxeld.geometry import kernel
    from arxeld.geometry.nozzle import Nozzle, Samples, hit_pairs

    assert kernel.available() or not compiled, "the compiled search was not built (pip install -e .)"

    if name in ODD_HEADS or name == "wide-cone":
        name = str(tmp_path / write_profile(tmp_path, WIDE_CONE if name == "wide-cone" else
                                            {"head_polygon_mm": ODD_HEADS[name]}))
    profile = load_profile(name)
    tool = bf.Tool.of(profile)
    nozzle = Nozzle.from_profile(profile)
    rng = np.random.default_rng(7)
    tips = rng.uniform([-5, -5, 0], [5, 5, 6], (300, 3))
    points = rng.uniform([-35, -35, 0], [35, 35, 20], (6000, 3))
    far = np.full((len(tips), 3), 1e4)  # moves' ends far away: no joint is exempt
    got = set(zip(*map(np.ndarray.tolist, hit_pairs(nozzle, Samples(tips, np.arange(len(tips)), far, far),
                                                   Samples(points, np.zeros(len(points), int), points, points),
                                                   compiled=compiled))))
    dz = points[None, :, 2] - tips[:, None, 2]
    dx, dy = points[None, :, 0] - tips[:, None, 0], points[None, :, 1] - tips[:, None, 1]
    dxy = np.hypot(dx, dy)
    cone = (dz > bf.EPS - tool.w) & (dz <= tool.L) & (dxy < tool.r + tool.w + np.maximum(dz, 0) * tool.tan)
    head = (dz > tool.L) & ((dxy < tool.r + tool.w + tool.L * tool.tan) | tool.under_head(dx, dy))
    want = set(zip(*map(np.ndarray.tolist, np.nonzero(cone | head))))
    assert len(want) > 1000 and {(int(a), int(b)) for a, b in got} == want


@pytest.mark.parametrize("name", ["anycubic-kossel", "needle"])
def test_the_compiled_search_gives_the_numpy_pairs_with_exemptions_and_time(name):
    """Random moves, sampled, against the points of other random moves: with both joint
    exemptions, the attached strand, time by move and by a given order, the compiled search
    gives the same pairs as the numpy one, and the fixture makes every rule decide some pairs
    (a rule the kernel skipped, or applied to the wrong index, changes the set)."""
    from arxeld.geometry import kernel
    from arxeld.geometry.nozzle import Nozzle, hit_pairs, sample_moves

    assert kernel.available(), "the compiled search was not built (pip install -e .)"
    nozzle = Nozzle.from_profile(load_profile(name))
    rng = np.random.default_rng(11)
    # Short moves in a small box, so that joints, attached strands and earlier moves all matter.
    start = rng.uniform([-10, -10, 0], [10, 10, 5], (120, 3))
    end = start + rng.normal(0, 1.5, (120, 3))
    end[::5, :2] = start[::5, :2]  # some vertical moves: their tips are thinned first
    start[1::2] = end[::2]  # every other move starts where the one before ended: a joint
    vertical = np.arange(8, 120, 14)  # more vertical moves, two apart from some of the others
    end[vertical, :2] = start[vertical, :2]
    start[vertical + 1] = end[vertical]
    exact = np.arange(4, 120, 10)  # moves of exactly 1.5 mm, six samples' steps: no seventh sample
    end[exact] = start[exact] + [0.9, 1.2, 0.0]
    start[exact + 1] = end[exact]
    tips = sample_moves(start, end)
    printed = sample_moves(start, end)
    attached = np.where(tips.move % 2 == 1, tips.move - 1, -1)
    order = (tips.move * 0.5, printed.move * 0.5 + rng.uniform(-3, 3, len(printed.move)).round())
    for kwargs in ({}, {"attached": attached, "later_only": True}, {"later_only": True, "order": order}):
        want = hit_pairs(nozzle, tips, printed, compiled=False, **kwargs)
        got = hit_pairs(nozzle, tips, printed, **kwargs)
        key = [np.sort(ti * len(printed.points) + qi) for ti, qi in (got, want)]
        assert len(want[0]) > 10_000 and np.array_equal(*key)
    # Points all later than the earliest tips: the numpy search's first runs of tips meet none.
    late = (order[0], order[1] + 20)
    want, got = (hit_pairs(nozzle, tips, printed, later_only=True, order=late, compiled=c) for c in (False, True))
    key = [np.sort(ti * len(printed.points) + qi) for ti, qi in (got, want)]
    assert len(want[0]) > 1000 and np.array_equal(*key)
    # Whole moves, sampled and thinned in C: the same triples as sampling them in numpy.
    from arxeld.geometry.nozzle import move_hits

    time, attached_move = np.arange(len(start)) * 0.5, np.where(np.arange(len(start)) % 2 == 1,
                                                                np.arange(len(start)) - 1, -1)
    groups = (np.arange(len(start)) // 3, printed.move // 3)  # three moves a group: a move meets no point of its own
    for kwargs in ({"later_only": False}, {"attached": attached_move}, {}, {"groups": groups}):
        want = move_hits(nozzle, start, end, time, printed, order[1], compiled=False, **kwargs)
        got = move_hits(nozzle, start, end, time, printed, order[1], **kwargs)
        key = [np.sort((m * 10_000 + k) * len(printed.points) + q) for m, k, q in (got, want)]
        assert len(want[0]) > 10_000 and np.array_equal(*key)
    ungrouped = move_hits(nozzle, start, end, time, printed, order[1], compiled=False)
    same = groups[0][ungrouped[0]] == groups[1][ungrouped[2]]
    assert same.sum() > 1000 and len(want[0]) == (~same).sum()  # the last ``want``: grouped
    # The support rule: starts on and off the printed moves, of earlier and later times.
    from arxeld.geometry.nozzle import supported_starts

    probe = np.vstack([start, rng.uniform([-12, -12, 0], [12, 12, 6], (200, 3))])
    probe_time = np.concatenate([time, rng.uniform(0, 60, 200)])
    want, got = (supported_starts(probe, probe_time, printed.points, order[1], nozzle.joint_radius - 1e-9,
                                  compiled=c) for c in (False, True))
    assert np.array_equal(got, want) and 50 < want.sum() < len(want) - 50
    for c in (False, True):  # one printed point, nothing printed yet, or nothing to check
        one = supported_starts(probe[:1] + [0.2, 0, 0], np.ones(1), probe[:1], np.zeros(1), 0.5, compiled=c)
        assert one.tolist() == [True]
        none = supported_starts(probe, probe_time, np.zeros((0, 3)), np.zeros(0), 0.5, compiled=c)
        assert none.dtype == bool and not none.any() and len(none) == len(probe)
        assert supported_starts(probe[:0], probe_time[:0], printed.points, order[1], 0.5, compiled=c).shape == (0,)
    # Each rule decides pairs here: without it the numpy search finds more.
    every = hit_pairs(nozzle, tips, printed, compiled=False)
    later = hit_pairs(nozzle, tips, printed, later_only=True, compiled=False)
    held = hit_pairs(nozzle, tips, printed, later_only=True, attached=attached, compiled=False)
    assert len(every[0]) > len(later[0]) > len(held[0])


def test_the_planners_margin_widens_the_tip_it_plans_with():
    """The solver plans with the tip widened by ``PLAN_MARGIN_MM`` (found by mutmut: a margin
    that narrowed it passed every test): a point that far beside the audit's tip is hit only
    by the planner's."""
    from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle, Samples, hit_pairs

    profile = load_profile("anycubic-kossel")
    audit_tip, plan_tip = Nozzle.from_profile(profile), Nozzle.from_profile(profile, margin=PLAN_MARGIN_MM)
    side = audit_tip.tip_radius + audit_tip.strand + PLAN_MARGIN_MM / 2
    far = np.full((1, 3), 1e4)
    tip = Samples(np.zeros((1, 3)), np.zeros(1, int), far, far)
    point = np.array([[side, 0.0, 0.0]])
    printed = Samples(point, np.ones(1, int), point, point)
    for compiled in (False, True):
        assert len(hit_pairs(audit_tip, tip, printed, compiled=compiled)[0]) == 0
        assert len(hit_pairs(plan_tip, tip, printed, compiled=compiled)[0]) == 1


def test_both_searches_decide_a_point_at_a_threshold_by_the_exact_test():
    """A point whose height over the tip is just past ``above`` (the strand's reach below
    the tip), a cone slice's edge or L, where ``q > p + lift`` and ``q - p > lift`` round
    differently: both searches count it as the rule says (a reviewer's case: numpy's
    windows used to drop it)."""
    from arxeld.geometry.nozzle import EPS_Z, Nozzle, Samples, hit_pairs

    nozzle = Nozzle(tip_radius=0.5, tan_theta=0.5, cone_length=5.0, joint_radius=0.0, strand=0.2)
    above = EPS_Z - nozzle.strand
    rng = np.random.default_rng(1)
    checked = 0
    for lift, dx in ((above, 0.1), (nozzle.cone_length, 3.0)):
        for p in rng.uniform(0, 10, 4000):
            q = p + lift
            if not q - p > lift:  # q is p + lift rounded: not above it, yet q - p rounds above lift
                continue
            tips, points = (Samples(np.array([xyz]), np.zeros(1, int), np.full((1, 3), 1e4), np.full((1, 3), 1e4))
                            for xyz in ([0.0, 0.0, p], [dx, 0.0, q]))
            for compiled in (True, False):
                assert len(hit_pairs(nozzle, tips, points, compiled=compiled)[0]) == 1, (lift, p, compiled)
            checked += 1
            break
    assert checked == 2


@pytest.mark.parametrize("name", ["anycubic-kossel", "needle"])
def test_the_compiled_search_skips_no_cell_at_the_edges_of_the_heads_reach(name):
    """One post, and nozzle positions on a fine grid around it, low enough that only the
    head reaches its top and high enough for the cone: the compiled search skips a position
    by the highest point its cells' window holds, so a window one cell short loses exactly
    the pairs at the edges of the head's footprint and of the cone. It finds the numpy
    search's pairs, and some at each edge."""
    from arxeld.geometry import kernel
    from arxeld.geometry.nozzle import Nozzle, Samples, hit_pairs

    assert kernel.available(), "the compiled search was not built (pip install -e .)"
    nozzle = Nozzle.from_profile(load_profile(name))
    top = nozzle.cone_length + 6
    post = np.column_stack([np.zeros(41), np.zeros(41), np.linspace(0, top, 41)])
    # Four low points far out put the post inside the cells, not at their edge.
    post = np.vstack([post, [[-41.3, -40.9, 0], [41.1, -40.7, 0], [-40.8, 40.6, 0], [40.5, 41.2, 0]]])
    g = np.arange(-26, 26, 0.37)
    x, y = np.meshgrid(g, g)
    far = np.full((x.size * 2, 3), 1e4)
    tips = np.vstack([np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)]) for z in (0.5, top - 1)])
    printed = Samples(post, np.zeros(len(post), int), post, post)
    got, want = (hit_pairs(nozzle, Samples(tips, np.arange(len(tips)), far, far), printed, compiled=c)
                 for c in (True, False))
    assert np.array_equal(np.sort(got[0] * len(post) + got[1]), np.sort(want[0] * len(post) + want[1]))
    hit = tips[np.unique(want[0])]
    low = hit[hit[:, 2] == 0.5]
    x0, y0, x1, y1 = nozzle.bounds(None)
    # The head's footprint is hit from both sides in both directions, out to its edges (within
    # a grid step), and the cone from the post's top.
    assert -low[:, 0].max() < x0 + 0.6 and -low[:, 0].min() > x1 - 0.6
    assert -low[:, 1].max() < y0 + 0.6 and -low[:, 1].min() > y1 - 0.6
    assert (hit[:, 2] == top - 1).sum() > 10


def test_the_budget_swaps_the_heaviest_lighter_shape_in_seeded_order_and_stops_at_the_limit():
    """``budget.fit`` alone, on stand-ins for the grid, the solver's fitter and the material:
    each swap takes the heaviest shape lighter than the current one that the fitter allows
    (the least change to the design), leaves are tried in the seed's order, and the swaps
    stop as soon as the filament is at most the limit (found by mutation testing: the order,
    the seed, the stop and the swap count were not pinned)."""
    from types import SimpleNamespace

    from arxeld.design.budget import fit

    per_shape = np.array([[10.0], [4.0], [1.0], [7.0]])  # filament of shapes 0..3: ids do not follow weight
    material = SimpleNamespace(filament=per_shape, edge_of=np.zeros(10, np.int64),
                               of=lambda sr: (0.0, float(per_shape[sr, 0].sum())))
    grid = SimpleNamespace(ranked=[[0, 3, 1, 2]], leaf_class=np.zeros(10, np.int64))

    class Fitter:
        def __init__(self, refuse=()):
            self.sr, self.refuse = [0] * 10, set(refuse)

        def try_swap(self, leaf, s):
            if (leaf, s) in self.refuse:
                return False
            self.sr[leaf] = s
            return True

    def run(limit, seed=7, eligible=np.ones(10, bool), refuse=()):
        fitter = Fitter(refuse)
        total, swaps = fit(grid, fitter, material, limit, eligible, seed, CancelToken())
        return total, swaps, fitter.sr

    total, swaps, sr = run(91.0)  # 100 to at most 91: three swaps of 10 to 7
    assert (total, swaps) == (91.0, 3) and sorted(sr) == [0] * 7 + [3] * 3
    order = np.random.default_rng(7).permutation(10)
    assert [leaf for leaf in range(10) if sr[leaf] == 3] == sorted(order[:3].tolist())
    assert run(91.0)[2] == sr and run(91.0, seed=8)[2] != sr  # the same seed, the same design
    assert run(100.0)[:2] == (100.0, 0)  # at the limit already: nothing to swap
    # A swap the fitter refuses falls to the next lighter shape; ineligible leaves keep theirs.
    first = int(order[0])
    total, swaps, sr = run(91.0, refuse={(first, 3)})
    assert sr[first] == 1 and total == 100.0 - 6 - 3 and swaps == 2
    keep = np.ones(10, bool)
    keep[:5] = False
    total, swaps, sr = run(0.0, eligible=keep)  # as far as it goes: the lightest shape everywhere it may
    assert sr == [0] * 5 + [2] * 5 and total == 50.0 + 5 * 1.0 and swaps == 15
    # The cancel token is checked before the first leaf and every 4096 leaves after: a set one
    # stops the fit before any swap, and a pass over 8193 leaves checks it three times.
    cancel = CancelToken()
    cancel.set("stopped")
    fitter = Fitter()
    with pytest.raises(ArxelError, match="stopped"):
        fit(grid, fitter, material, 0.0, np.ones(10, bool), 7, cancel)
    assert fitter.sr == [0] * 10
    checks = []
    many = SimpleNamespace(ranked=[[0, 1]], leaf_class=np.zeros(8193, np.int64))
    big = SimpleNamespace(filament=per_shape, edge_of=np.zeros(8193, np.int64),
                          of=lambda sr: (0.0, float(per_shape[sr, 0].sum())))
    fitter = Fitter()
    fitter.sr = [0] * 8193
    fit(many, fitter, big, 4.0 * 8193, np.ones(8193, bool), 7, SimpleNamespace(check=lambda: checks.append(1)))
    assert len(checks) == 3 and fitter.sr == [1] * 8193
