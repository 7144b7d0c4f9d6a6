"""Turns: a slab printed in another tour, or backwards, where nothing then strikes or floats
(``arxeld.design.turns``), and the plans they make."""

import numpy as np
import pytest

import bruteforce as bf
from arxeld.design import joins, toolpath, turns
from arxeld.gcode.replay import Parser
from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle, same_direction
from arxeld.profile import load_profile

from conftest import MESHES, ROOT, plan_with_and_without, post, segments_of

STOCK = load_profile("anycubic-kossel")
NOZZLE = Nozzle.from_profile(STOCK, margin=PLAN_MARGIN_MM)


def fixture(pieces: list[tuple]):
    """(slab, segments) for pieces given in slab order as (slab, polyline)."""
    return np.array([s for s, _ in pieces]), segments_of([p for _, p in pieces])


def prints(pieces: list[tuple], when: list[int]) -> bool:
    """``turns._prints`` for the last slab of ``pieces`` at the times ``when``."""
    slab, segments = fixture(pieces)
    a = int(np.searchsorted(slab, slab[-1]))
    return turns._prints(a, len(slab), np.array(when, float), slab, segments, NOZZLE, 2)


def decide(pieces: list[tuple]) -> tuple[list[int], int]:
    """``turns.order`` with no other tour: the solver's order of each slab or its reverse."""
    slab, segments = fixture(pieces)
    by, turned = turns.order(slab, lambda t: None, 0, segments, NOZZLE, 2.0, 1.0)
    return by.tolist(), turned


def test_a_low_stroke_printed_after_a_post_beside_it_strikes_it():
    """1.5 mm from a 2 mm post, a stroke on the bed has the post inside its cone once the
    post stands (the cone reaches 1.5 mm sideways 1 mm above the tip); printed first, the
    stroke lies below the post's tip, which meets nothing."""
    low = [(1.5, -2.0, 0.0), (1.5, 2.0, 0.0)]
    assert prints([(0, low), (0, post(0, 0, 2))], [0, 1]) is True
    assert prints([(0, low), (0, post(0, 0, 2))], [1, 0]) is False


def test_a_descent_onto_an_entry_beside_a_post_counts():
    """Y rises 0.45 mm beside a 2.8 mm post X from 1.2 mm: its stroke exempts what lies
    within ρ of its top, all of X it could meet, so only the descent onto its entry (which
    exempts the ball of ρ round the entry alone) meets X's top."""
    y = [(0.45, 0.0, 1.2), (0.45, 0.0, 2.4)]
    assert prints([(0, y), (0, post(0, 0, 2.8))], [1, 0]) is False


def test_the_rise_off_an_exit_counts():
    """P runs on the bed to its exit at the origin; Y, a 1.1 mm post 1.3 mm back along P, lies
    wholly within ρ of P's start, so P's stroke exempts it, but the rise off P's exit meets
    it when Y printed first (found by a reviewer: the audit and the brute-force checker
    both flag that order). In the solver's order, Y last, nothing meets anything."""
    p, q, y = [(-1.5, 0.0, 0.0), (0.0, 0.0, 0.0)], post(10, 0, 2), post(-1.3, 0, 1.1)
    assert prints([(0, p), (0, q), (0, y)], [0, 1, 2]) is True
    assert prints([(0, p), (0, q), (0, y)], [1, 2, 0]) is False
    assert prints([(0, q), (0, y), (0, p)], [2, 0, 1]) is False  # P last in slab order: its rise too


def test_strokes_are_cut_as_the_audit_cuts_them():
    """A stroke on the bed planned as two collinear segments is one stroke in the G-code:
    the joint between them exempts nothing. A short stroke printed before it (on a post of
    the slab below), 0.8 mm beside that joint and 0.7 mm up, within ρ of the joint but of
    neither end, is struck."""
    under, short = [(1.7, 0.8, 0.0), (1.7, 0.8, 0.7)], [(1.7, 0.8, 0.7), (2.3, 0.8, 0.7)]
    for bed in ([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (4.0, 0.0, 0.0)], [(0.0, 0.0, 0.0), (4.0, 0.0, 0.0)]):
        assert prints([(0, under), (1, short), (1, bed)], [0, 1]) is False


def test_a_first_piece_carried_by_its_slab_needs_its_carrier_first():
    """A stroke that starts off the bed 0.2 mm up, within ρ of the end of a stroke on the bed
    only, and runs away from it: carried when the stroke on the bed prints first, floating
    when it prints first itself (the stroke on the bed, after it, meets it only within ρ of
    its own end). A leaf's upper piece is carried by its own piece below, a slab before."""
    carrier, away = [(-4.0, 0.0, 0.0), (0.0, 0.0, 0.0)], [(1.0, 0.0, 0.2), (4.0, 0.0, 0.2)]
    assert prints([(0, carrier), (0, away)], [0, 1]) is True
    assert prints([(0, carrier), (0, away)], [1, 0]) is False
    below = [(1, post(0, 0, 1)), (2, [(0.0, 0.0, 1.0), (0.0, 0.0, 2.0)]), (2, post(8, 0, 2))]
    assert prints(below, [1, 0]) is True


def test_a_path_of_one_piece_or_none_is_left_as_it_is():
    """Nothing to turn (a mutmut survivor: an empty or one-piece path never reached it)."""
    assert decide([(0, post(0, 0, 2))]) == ([0], 0)
    slab, segments = fixture([(0, post(0, 0, 2))])
    by, turned = turns.order(slab[:0], lambda t: None, 0, segments, NOZZLE, 2.0, 1.0)
    assert by.tolist() == [] and turned == 0


def test_a_slab_turns_to_start_where_the_one_below_ended():
    """Two posts 10 mm apart in two slabs: one slab prints backwards so that the upper one
    starts on the post the lower one ended at (there the post goes on with no travel)."""
    pieces = [(0, post(0, 0, 2)), (0, post(10, 0, 2)), (1, post(0, 2, 4)), (1, post(10, 2, 4))]
    by, turned = decide(pieces)
    assert turned == 1 and by[2] == by[1] + 2


def test_the_path_chooses_each_slabs_end_for_the_slab_above():
    """The same, with a third leaf in the upper slab: a flat stroke that starts 1 mm from the
    second post's top (carried by it) and runs away from it. Walking slab by slab, the
    lower slab keeps its order and the upper one prints backwards from the second post
    (32.4 mm); over the whole path it is shorter (28.4 mm) to turn the lower slab, ending
    at the first post, and print the upper slab in the solver's order from there."""
    flat = [(9.0, 0.0, 2.0), (9.0, -3.0, 2.0)]
    pieces = [(0, post(0, 0, 2)), (0, post(10, 0, 2)), (1, post(0, 2, 4)), (1, flat),
              (1, post(10, 2, 4))]
    assert decide(pieces) == ([1, 0, 2, 3, 4], 1)


def test_a_slab_that_would_strike_backwards_keeps_the_solvers_order():
    """On the bed: a low stroke, a 2 mm post 1.5 mm beside it, and a long stroke that ends
    4 mm from the post. Backwards saves 15 mm, but would print the post before the low
    stroke, which then has the post inside its cone: that order is struck off, and the
    slab keeps the solver's."""
    low = [(1.5, -2.0, 0.0), (1.5, 2.0, 0.0)]
    far = [(20.0, 0.0, 0.0), (1.0, -4.0, 0.0)]
    assert decide([(0, low), (0, post(0, 0, 2)), (0, far)]) == ([0, 1, 2], 0)


@pytest.fixture(scope="module")
def ulna_stock(tmp_path_factory):
    """The bundled ulna at 130 mm, R = 8, on the stock profile: a strip of a floor, two
    arxels wide and broken on one side, in three slabs of 8/3 mm a floor; planned with
    turns and without."""
    job = {"mesh": str(MESHES / "ulna.stl"), "units": "m", "scale": 0.5005, "resolution": 8,
           "profile": "anycubic-kossel", "output": {"grid_json": False, "obj": False, "preview": False}}
    return plan_with_and_without(tmp_path_factory, job, ("turns", "solver's order"), toolpath.turns, "order",
                                 lambda slab, *_: (np.arange(len(slab)), 0))


def test_turns_cut_the_travel_and_print_clean(ulna_stock):
    """The same solve, with some slabs turned: the same printed length, less travel per
    printed mm, and both the audit and the independent brute-force checker find nothing in
    the whole file."""
    (turned, text), (kept, _) = ulna_stock["turns"], ulna_stock["solver's order"]
    assert turned["solve"] == kept["solve"]
    assert turned["path"]["turned_slabs"] > 3 and kept["path"]["turned_slabs"] == 0
    pieces = [p["path"]["travels"] + p["path"]["joins"] for p in (turned, kept)]
    assert pieces[0] == pieces[1]
    assert turned["path"]["joins"] > kept["path"]["joins"], "turns chose no slab that goes on from the one below"
    assert abs(turned["path"]["printed_mm"] - kept["path"]["printed_mm"]) < 1e-6 * kept["path"]["printed_mm"]
    assert turned["path"]["travel_mm"] < 0.85 * kept["path"]["travel_mm"]
    clean = {"collisions": 0, "floating": 0, "outside": 0, "below_floor": 0, "first": []}
    assert turned["audit"] | {"first": []} == clean
    rep = bf.check_gcode(text, STOCK)
    assert rep.moves > 800 and not rep.collisions and not rep.unsupported, bf.describe(rep)


def travels_to_where_they_left(text: str, profile) -> tuple[int, int]:
    """(travels that come down where they left, of those how many between two printed moves
    in one direction) in a G-code: a run of travel moves between two printed moves that
    starts and ends at one point."""
    rp = Parser.for_profile(profile).parse(text.encode())
    ext = rp.extruding.astype(np.int8)
    starts = np.flatnonzero(np.diff(np.concatenate([[0], ext])) == 1)
    ends = np.flatnonzero(np.diff(np.concatenate([ext, [0]])) == -1)
    nowhere = np.linalg.norm(rp.points[starts[1:]] - rp.points[ends[:-1] + 1], axis=1) < 1e-3
    a, b = ends[:-1][nowhere], starts[1:][nowhere]  # the printed move before and after each
    before, after = rp.points[a + 1] - rp.points[a], rp.points[b + 1] - rp.points[b]
    return int(nowhere.sum()), int(same_direction(before, after).sum())


def test_no_travel_lifts_off_a_point_only_to_come_down_onto_it(ulna_stock):
    """Where a piece starts at the exit before it, the strand goes on (``joins``): in either
    plan, a travel that comes down where it left lies only between two strokes in one
    direction (which the audit reads as one, and ``joins`` found to strike), and the ulna
    has pieces that go on (``path.joins``)."""
    for report, text in ulna_stock.values():
        nowhere, straight = travels_to_where_they_left(text, STOCK)
        assert report["path"]["joins"] > 0
        assert nowhere == straight, f"{nowhere - straight} travels go nowhere"


def plan_box(tmp_path, changes: dict):
    """A 24 mm cube at R = 8 on a copy of the stock profile with ``changes`` (section:
    {key: value}); (report, G-code text, profile)."""
    import trimesh
    import yaml

    from arxeld.job import load_job
    from arxeld.pipeline import run
    from arxeld.pluginmanager import make_plugin_manager

    trimesh.creation.box(extents=[24.0] * 3).export(tmp_path / "box.stl")
    profile = yaml.safe_load((ROOT / "profiles" / "anycubic-kossel.yaml").read_text())
    profile["name"] = "changed"
    for section, values in changes.items():
        profile[section].update(values)
    (tmp_path / "changed.yaml").write_text(yaml.safe_dump(profile))
    job = {"mesh": "box.stl", "units": "mm", "resolution": 8, "profile": "changed.yaml",
           "output": {"grid_json": False, "obj": False, "preview": False}}
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(job))
    report = run(load_job(tmp_path / "job.yaml"), make_plugin_manager(entry_points=False), tmp_path)
    return report, (tmp_path / "print.gcode").read_text(), load_profile(tmp_path / "changed.yaml")


@pytest.mark.parametrize("changes", [{"wire": {"knot_mm": 1.3}}, {"nozzle": {"joint_radius_mm": 0.6}}],
                         ids=["knot over rho", "knot at rho"])
def test_a_knot_as_deep_as_the_joint_radius_keeps_its_travel(tmp_path, changes):
    """A knot of 1.3 mm, more than ρ (1.2 mm), or of 0.6 mm with ρ = 0.6 mm, on a 24 mm box
    at R = 8: each post's knot rises straight to the slab boundary and the piece above
    rises straight on from it. As one strand the audit reads one stroke there, which no
    longer exempts the ball of ρ round the boundary, and the post's top, ρ or more above the
    knot's foot, strikes (found by two reviewers: the plans failed their own audit; at ρ
    exactly, the planner's unrounded numbers put the top just inside ρ, the G-code's 3
    decimals just outside). Such pieces keep their travel: the plan is clean, and it has
    travels that come down where they left between two strokes in one direction."""
    report, text, profile = plan_box(tmp_path, changes)
    assert report["audit"]["collisions"] == 0 and report["audit"]["floating"] == 0
    nowhere, straight = travels_to_where_they_left(text, profile)
    assert straight > 0 and nowhere == straight


def test_a_slab_that_goes_on_from_the_one_below_saves_its_lift():
    """Slab 1's solver order starts 0.5 mm from where slab 0 ended; backwards it starts there,
    for 1 mm more of steps inside the slab. Straight steps alone favour the solver's order
    (by more than ``GAIN_MM``); with a lift of 1 mm off each exit and onto each entry, but
    none where the strand goes on, backwards saves 1.5 mm and wins."""
    entry = np.array([[0, 0, 0], [5, 0, 0], [10.5, 0, 2], [10, 0, 2]], float)
    exit_ = np.array([[0, 0, 2], [10, 0, 2], [10.5, 0, 4], [10, 0, 4]], float)
    # option 0: the solver's order (slab 1: piece 2, then 3); option 1: backwards (3, then 2)
    first, last = np.array([[0, 2], [1, 3]]), np.array([[1, 3], [0, 2]])

    def walk(clearance: float) -> list[int]:
        inner = np.array([[0.0, 0.0], [0.0, 11.0 + 2 * clearance]])  # slab 0 is one order's
        inner[0, 1] = inner[1, 1] - 1.0
        ends = turns.Ends(entry, exit_, clearance)
        return turns._walk(inner, first, last, ends, np.zeros((2, 2), bool)).tolist()

    assert walk(0.0)[1] == 0
    assert walk(1.0)[1] == 1


def test_a_piece_out_of_place_moves_to_where_it_travels_least():
    """Four pieces on the bed, the third printed between the second and the last although it
    lies between the first and the second: moved there (``_relocate``), 2.4 mm and two lifts
    less, the last piece kept last. The same with a post for the third, 1.5 mm beside the
    second (a low stroke): printed before it, the post would have the stroke's tip under its
    cone, so that order is struck and the solver's kept."""
    low = [(21.5, -2.0, 0.0), (21.5, 2.0, 0.0)]
    first, last = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)], [(40.0, 0.0, 0.0), (41.0, 0.0, 0.0)]
    flat = [(20.0, 0.0, 0.0), (20.0, 0.5, 0.0)]
    assert decide([(0, first), (0, low), (0, flat), (0, last)]) == ([0, 2, 1, 3], 1)
    assert decide([(0, first), (0, low), (0, post(20, 0, 2)), (0, last)]) == ([0, 1, 2, 3], 0)


def test_relocating_never_lengthens_and_ends_where_no_single_move_saves():
    """``_relocate`` on random slabs of 3 to 8 pieces (some that start where another ended),
    from the piece before (the last, ``n``) or none: a
    permutation that keeps the last piece last, never longer than the order it was given,
    and where moving any one piece elsewhere saves nothing."""
    rng = np.random.default_rng(7)

    def total(order, start, ends):
        way_in = 0.0 if start is None else ends.travel(np.array([start]), order[:1])[0]
        return way_in + ends.travel(order[:-1], order[1:]).sum()

    moved = 0
    for trial in range(150):
        n = int(rng.integers(3, 9))
        entry = rng.random((n + 1, 3)) * 20
        exit_ = entry + rng.normal(size=(n + 1, 3))
        if trial % 3 == 0:
            entry[2] = exit_[0]
        ends = turns.Ends(entry, exit_, 1.0)
        start = None if trial % 2 else n
        given = rng.permutation(n)
        new = turns._relocate(given, start, ends)
        if new is None:
            new = given
        else:
            moved += 1
            assert total(new, start, ends) < total(given, start, ends) - turns.GAIN_MM
        assert sorted(new.tolist()) == list(range(n)) and new[-1] == given[-1]
        if new is not given:
            best = total(new, start, ends)
            for i in range(n - 1):
                for k in range(n - 1):
                    cand = np.insert(np.delete(new, i), k, new[i])
                    assert total(cand, start, ends) > best - 1e-9, (trial, i, k)
    assert moved > 50


def test_a_travel_costs_its_step_and_both_lifts_unless_the_pieces_meet():
    """``Ends.travel``: nothing from a piece's exit to an entry there, the step and both lifts
    to one 0.1 mm away."""
    entry = np.array([[0, 0, 0], [0, 0, 2], [0.1, 0, 2]], float)
    exit_ = np.array([[0, 0, 2], [5, 0, 2], [3, 0, 2]], float)
    ends = turns.Ends(entry, exit_, 1.0)
    i, j = np.zeros(2, int), np.arange(1, 3)
    assert ends.meet(i, j).tolist() == [True, False]
    assert np.allclose(ends.travel(i, j), [0.0, 2.1])


def joins_at(pieces: list) -> list[bool]:
    """``joins.goes_on`` for polylines in print order, each starting where the one before
    ended."""
    near = np.array([False] + [True] * (len(pieces) - 1))
    seg_n = np.array([len(p) - 1 for p in pieces])
    return joins.goes_on(near, np.zeros(len(pieces), bool), seg_n, segments_of(pieces), NOZZLE).tolist()


def test_a_post_goes_on_over_a_knot_within_the_joint_radius_only():
    """A post rises to 16/3 mm, drops a knot and rises back, and the piece above rises on:
    the audit reads the last rise and the next piece as one stroke from the knot's foot. A
    knot of 0.6 mm leaves the post's top within ρ (1.2 mm) of that foot: it goes on. One of
    1.3 mm leaves the top outside it, under the rising tip, and so does one of 1.1999 mm
    once written: the G-code's 3 decimals put the top and the foot 1.200 mm apart (5.333
    and 4.133). They keep their travel."""
    top = 16 / 3
    for knot, goes in ((0.6, True), (1.3, False), (1.1999, False)):
        below = [(0.0, 0.0, 0.0), (0.0, 0.0, top), (0.0, 0.0, top - knot), (0.0, 0.0, top)]
        assert joins_at([below, post(0, top, top + 2)]) == [False, goes], knot


def test_a_stroke_over_a_joint_keeps_the_stroke_before_it_attached():
    """A diagonal falls to 1 mm, a rise to 2 mm ends the piece and the next rises on: one
    stroke from 1 mm, with the diagonal's points above its first millimetre outside ρ of its
    foot but inside the cone. The audit exempts the stroke just before while the tip is
    within ρ of its start, so this goes on."""
    below = [(-3.0, 0.0, 4.0), (0.0, 0.0, 1.0), (0.0, 0.0, 2.0)]
    assert joins_at([below, post(0, 2, 3)]) == [False, True]


def test_the_points_near_a_joint_are_all_found():
    """``joins._near``: a 1.6 mm segment that ends 1.19 mm from a joint, its middle about 2 mm
    away, is sampled and its end kept (the grid's cells are 2ρ wide, so a short segment
    with a point within ρ has its middle in a joint's cell or a neighbour); a segment
    farther than 2ρ + half its length is not sampled; one longer than 2ρ always is."""
    segments = segments_of([[(-2.79, 0.0, 0.0), (-1.19, 0.0, 0.0)], [(5.0, 0.0, 0.0), (6.0, 0.0, 0.0)]])
    points, place = joins._near(segments, 1, np.array([0, 1]), np.zeros((1, 3)), 1.2)
    assert np.isclose(np.linalg.norm(points, axis=1).min(), 1.19) and set(place.tolist()) == {0}
    # A 5 mm segment, longer than 2ρ, whose middle lies outside the grid but whose end is
    # 0.1 mm from the joint: sampled whole.
    joint = np.array([[2.6, 0.0, 0.0]])
    points, _ = joins._near(segments_of([[(-2.5, 0.0, 0.0), (2.5, 0.0, 0.0)]]), 0, np.array([0]), joint, 1.2)
    assert np.isclose(np.linalg.norm(points - joint, axis=1).min(), 0.1)
    # A short segment through a joint 5 mm out: its middle, not its half-difference, is near.
    joint = np.array([[5.0, 0.0, 0.0]])
    points, _ = joins._near(segments_of([[(3.9, 0.0, 0.0), (5.4, 0.0, 0.0)]]), 0, np.array([0]), joint, 1.2)
    assert len(points) > 0
