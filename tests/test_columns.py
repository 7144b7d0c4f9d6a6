"""Columns: a leaf's pieces printed one after another where nothing printed between them in
slab order strikes its upper pieces (``arxeld.design.columns``), and the plans they make."""

import re
from dataclasses import replace

import numpy as np
import pytest
import trimesh

import bruteforce as bf
from arxeld.design import columns, toolpath
from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle
from arxeld.profile import load_profile

from conftest import MESHES, plan_with_and_without, post, segments_of

NEEDLE = load_profile("needle")


def decide(pieces: list[tuple]) -> list[bool]:
    """``columns.order``'s columns for pieces given in slab order as (leaf, polyline) or
    (leaf, polyline, floor); each leaf's pieces are counted from its bottom in the order
    given, in floor 0 unless said."""
    floor = np.array([p[2] if len(p) > 2 else 0 for p in pieces])
    pieces = [p[:2] for p in pieces]
    leaf = np.array([lf for lf, _ in pieces])
    local = np.array([int((leaf[:i] == lf).sum()) for i, lf in enumerate(leaf)])
    segments = segments_of([p for _, p in pieces])
    nozzle = Nozzle.from_profile(NEEDLE, margin=PLAN_MARGIN_MM)
    by, joined = columns.order(leaf, local, floor, segments, nozzle)
    return [bool(joined[leaf[by] == lf].any()) for lf in range(int(leaf.max()) + 1)]


def test_a_post_alone_is_one_column_whatever_its_pieces():
    """Its own pieces stand over each other: they never count against it."""
    assert decide([(0, post(0, z, z + 1)) for z in range(4)]) == [True]


def test_a_neighbour_printed_between_keeps_a_leaf_in_slab_order():
    """Slab order A0 B0 A1 B1. 1.5 mm apart, B's lower piece would print beside A's full
    height (the cone at B0's foot reaches 2.06 mm at A's top): A stays in slab order. B may
    still be a column: only A1 prints between its pieces, and its cone, at most 2 mm below
    B's top, reaches 1.33 mm. 4 mm apart both are columns."""
    def two(d):
        return decide([(0, post(0, 0, 2)), (1, post(d, 0, 2)), (0, post(0, 2, 4)), (1, post(d, 2, 4))])

    assert two(1.5) == [False, True]
    assert two(4.0) == [True, True]


def test_an_upper_piece_printed_between_keeps_a_leaf_in_slab_order():
    """A's short upper piece A1 (x = 0, z 2 to 2.2) prints between B's pieces (x = 1.2): as a
    column B would stand 4 mm tall when A1 prints, and A1's cone, 2 mm below B's top, reaches
    1.33 mm. A stays too: B0 prints between its pieces, its cone reaching 1.4 mm at A1's top."""
    a0 = [(-2.0, 0.0, 0.0), (0.0, 0.0, 2.0)]
    assert decide([(0, a0), (1, post(1.2, 0, 2)), (0, [(0.0, 0.0, 2.0), (0.0, 0.0, 2.2)]),
                   (1, post(1.2, 2, 4))]) == [False, False]


def test_only_the_pieces_between_count():
    """What prints before a leaf's first piece, or after its last, keeps its order either
    way: Z's short post (1.2 mm from X, up to 1 mm, its cone reaching X's upper piece) prints
    before X's pieces, and W (1 mm from X) after them."""
    z = [(0, post(1.2, 0, 0.5)), (0, post(1.2, 0.5, 1.0))]
    x = [(1, post(0, 0, 2)), (1, post(0, 2, 4))]
    w = [(2, post(-1.0, 0, 4))]
    assert decide(z + x + w) == [True, True, False]


def test_a_joined_strand_is_checked_as_the_audit_reads_it():
    """A knot (down 1.2 mm and up again) at the slab boundary, under a joint radius of 1 mm:
    joined, its re-rise and the next piece's rise are one straight stroke, whose tip at the
    knot's foot meets the strand at its top (no longer within ρ of a stroke's end): not a
    column. A knot of 0.6 mm stays within ρ and is one."""
    def knot(depth):
        return decide([(0, [(0.0, 0.0, 0.0), (0.0, 0.0, 2.0), (0.0, 0.0, 2.0 - depth), (0.0, 0.0, 2.0)]),
                       (0, post(0, 2, 4))])

    assert knot(1.2) == [False]
    assert knot(0.6) == [True]


def test_a_knot_as_deep_as_the_joint_radius_once_written_is_no_column():
    """The same at 16/3 mm with a knot of 0.9999 mm, just under ρ (1 mm): the post's top
    lies within ρ of the knot's foot, but the G-code's 3 decimals put them 1.000 mm apart
    (5.333 and 4.333), where the audit reads a strike (a reviewer's needle plan with a knot
    of ρ failed its own audit so), so the check keeps ``TEXT_MM`` off the ball."""
    top = 16 / 3
    below = [(0.0, 0.0, 0.0), (0.0, 0.0, top), (0.0, 0.0, top - 0.9999), (0.0, 0.0, top)]
    assert decide([(0, below), (0, post(0, top, top + 2))]) == [False]


def test_the_written_ball_of_a_joint_radius_under_the_rounding_is_none():
    """``Nozzle.as_written`` with ρ of 0 or 0.001 mm (a profile may give 0): no ball at all,
    not one of the rounding's size (the searches square the radius)."""
    nozzle = Nozzle.from_profile(NEEDLE)
    for rho in (0.0, 0.001):
        assert replace(nozzle, joint_radius=rho).as_written().joint_radius == 0.0
    assert nozzle.as_written().joint_radius == pytest.approx(nozzle.joint_radius - 0.002)


def test_a_joined_stroke_stays_attached_to_the_stroke_it_leaves():
    """X's strand comes down a diagonal to (0, 0, 1.4) and rises from there through its slab
    boundary: the joined rise starts where the diagonal's strand leaves the tip, which the
    audit exempts while the tip is within ρ of the rise's start."""
    x0 = [(1.2, 0.0, 0.0), (1.2, 0.0, 2.6), (0.0, 0.0, 1.4), (0.0, 0.0, 2.0)]
    assert decide([(0, x0), (0, post(0, 2, 4))]) == [True]
    far = [(0, post(50, 0, 2)), (0, post(50, 2, 4))]  # a column before it, far away
    assert decide([*far, (1, x0), (1, post(0, 2, 4))]) == [True, True]


def test_every_floor_is_checked_past_one_without_pieces_to_join():
    """Floor 0 holds only leaves of one piece; floor 1 the two posts 1.5 mm apart, of which
    the first must stay in slab order."""
    below = [(0, post(0, -2, -1), 0), (1, post(5, -2, -1), 0)]
    two = [(2, post(0, 0, 2), 1), (3, post(1.5, 0, 2), 1), (2, post(0, 2, 4), 1), (3, post(1.5, 2, 4), 1)]
    assert decide(below + two) == [False, False, False, True]


def test_a_joined_strand_is_checked_against_what_stands_at_its_joint():
    """Z's short post, 0.5 mm from X and ending at X's slab boundary, prints before X: it lies
    within ρ of the boundary, where X's separate strokes end and start, but not of the ends
    of X's joined stroke: not a column."""
    assert decide([(0, post(0.5, 1.6, 2.0)), (1, post(0, 0, 2)), (1, post(0, 2, 4))]) == [False, False]
    assert decide([(0, post(1.5, 1.6, 2.0)), (1, post(0, 0, 2)), (1, post(0, 2, 4))]) == [False, True]


def test_a_descent_onto_a_piece_between_counts():
    """Y (0.45 mm beside X) starts at 1.2 mm: its strokes exempt X's upper piece near their
    end, its descent from above only what lies within ρ of its entry, and that descent, with
    X standing whole, meets X's top."""
    assert decide([(0, post(0, 0, 2)), (1, [(0.45, 0.0, 1.2), (0.45, 0.0, 2.4)]), (0, post(0, 2, 2.8))])[0] is False


def test_a_piece_between_is_cut_as_the_audit_cuts_it():
    """Z, printed between X's pieces, runs 4 mm on the bed as two collinear segments, one
    stroke in the G-code: its joint exempts nothing. X's upper piece stands 0.5 mm beside
    that joint, within ρ of it but of neither end, and Z's cone reaches it: X keeps slab
    order, as it does beside Z planned whole."""
    x0, x1 = post(0.5, 0, 0.6), post(0.5, 0.6, 0.8)
    for z in ([(0.0, -2.0, 0.0), (0.0, 0.0, 0.0), (0.0, 2.0, 0.0)], [(0.0, -2.0, 0.0), (0.0, 2.0, 0.0)]):
        assert decide([(0, x0), (1, z), (0, x1)]) == [False, False]


def test_the_rise_off_a_piece_between_counts():
    """Z, printed between X's pieces in slab order, runs 0.5 mm on the bed to its exit; X's
    upper piece stands 0.92 to 0.98 mm up, 0.1 mm from Z's start: within ρ (1 mm) of Z's
    start, so Z's stroke and its descent exempt it, but not of Z's exit, whose rise the
    cone carries up to it. A column would stand there before Z: X keeps slab order."""
    z = [(-0.5, 0.0, 0.0), (0.0, 0.0, 0.0)]
    assert decide([(0, post(-0.4, 0, 0.92)), (1, z), (0, post(-0.4, 0.92, 0.98))]) == [False, False]
    assert decide([(0, post(-0.4, 0, 0.92)), (0, post(-0.4, 0.92, 0.98))]) == [True]


@pytest.fixture(scope="module")
def metacarpal_needle(tmp_path_factory):
    """The metacarpal at 50 mm, R = 4 with a level-1 sphere, on the needle profile: 4 mm
    arxels in four 1 mm pieces, 2 mm ones in two, planned with columns and without."""
    mesh = trimesh.load(MESHES / "metacarpal3.stl", force="mesh")
    centre = mesh.bounds.mean(axis=0)
    job = {"mesh": str(MESHES / "metacarpal3.stl"), "units": "m", "scale": round(0.05 / float(np.max(mesh.extents)), 4),
           "resolution": 4, "profile": "needle", "output": {"grid_json": False, "obj": False, "preview": False},
           "regions": [{"name": "fine", "level": 1, "density": 0.8,
                        "sphere": {"center": centre.tolist(), "radius": float(np.max(mesh.extents)) / 4}}]}
    return plan_with_and_without(tmp_path_factory, job, ("columns", "slab order"), toolpath.columns, "order",
                                 lambda leaf, *_: (np.arange(len(leaf)), np.zeros(len(leaf), bool)))


def test_columns_cut_the_travel_and_print_clean(metacarpal_needle):
    """The same solve, printed with columns: fewer travels and less travel per printed mm,
    some leaves kept in slab order, and both the audit and the independent brute-force
    checker find nothing."""
    (cols, text), (slab, _) = metacarpal_needle["columns"], metacarpal_needle["slab order"]
    assert cols["solve"] == slab["solve"]
    assert all(n > 1 for n in cols["slabs"]["pieces"].values())  # every leaf may become a column
    assert 0 < cols["path"]["columns"] < cols["arxels"]["leaves"] and slab["path"]["columns"] == 0
    assert cols["path"]["travels"] < slab["path"]["travels"]

    def per_mm(report):
        return report["path"]["travel_mm"] / report["path"]["printed_mm"]

    assert per_mm(cols) < 0.8 * per_mm(slab)
    assert abs(cols["path"]["printed_mm"] - slab["path"]["printed_mm"]) < 1e-6 * slab["path"]["printed_mm"]
    clean = {"collisions": 0, "floating": 0, "outside": 0, "below_floor": 0, "first": []}
    assert cols["audit"] | {"first": []} == clean
    # The brute-force checker is quadratic: the first floors, columns among them (a prefix of
    # a print is a print).
    head = "\n".join(text.splitlines()[:3000])
    went_on = re.findall(r"\nG1 X[^\n]* E[^\n]*\n; arxel \d+ level \d+ piece [1-9]", head)  # after a printed move
    assert len(went_on) > 10
    rep = bf.check_gcode(head, NEEDLE)
    assert rep.moves > 1000 and not rep.collisions and not rep.unsupported, bf.describe(rep)
