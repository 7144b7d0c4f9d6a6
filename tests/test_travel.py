"""Travel: how high each travel goes (``arxeld.design.travel.heights``: clearance off the exit
and onto the entry where the straight move between clears what is printed, else over
everything), and the tour a floor's slabs follow (``solver.tour_rank``), which decides how
far each travel goes."""

import numpy as np

from arxeld.design import travel
from arxeld.geometry.nozzle import PLAN_MARGIN_MM, Nozzle
from arxeld.profile import load_profile

NOZZLE = Nozzle.from_profile(load_profile("needle"), margin=PLAN_MARGIN_MM)
CLEARANCE = 1.0


def heights(posts: list[tuple]):
    """``travel.heights`` for vertical posts (x, height) or (x, bottom, top) printed in the
    order given, with "over everything" at 100 mm."""
    entry = np.array([[x, 0.0, p[0] if p[1:] else 0.0] for x, *p in posts])
    exit_ = np.array([[x, 0.0, p[-1]] for x, *p in posts])

    def segments(p0, p1):
        return entry[p0:p1], exit_[p0:p1], np.arange(p0, p1)

    return travel.heights(exit_, entry, np.full(len(posts), 100.0), segments, CLEARANCE, NOZZLE)


def test_two_pieces_travel_low_when_nothing_stands_between():
    rise, arrive = heights([(0.0, 2.0), (10.0, 2.0)])
    assert rise[1] == 2.0 + CLEARANCE and arrive[1] == CLEARANCE
    assert rise[0] == arrive[0] == 100.0  # the first piece has no travel before it


def test_a_travel_through_a_printed_post_goes_over_everything():
    """B (8 mm tall, x = 5) prints first; the travel from A's top (x = -20, 2 mm) straight to
    above C (x = 10) would pass through it, so it goes over. The one from B's top down to A
    leaves B behind and below the tip: low. (Steeper, from B's top to x = 0, the tip would
    graze B's strand 0.53 mm aside and 0.16 mm over its centre: over everything too.)"""
    rise, arrive = heights([(5.0, 8.0), (-20.0, 2.0), (10.0, 2.0)])
    assert (rise[1], arrive[1]) == (8.0 + CLEARANCE, CLEARANCE)
    assert (rise[2], arrive[2]) == (100.0, 100.0)
    assert heights([(5.0, 8.0), (0.0, 2.0)])[0][1] == 100.0


def test_what_a_later_low_travel_can_strike_is_kept_past_a_chunk_of_high_ones():
    """The active set forgets what lies below the lowest of all later travels, not of the
    next ones: a post (x = 0, up to 10.5 mm) printed first, then more than a chunk of travels
    between posts standing 10 mm up, far away, then a travel down to the bed through the
    post, which must go over."""
    far = [(100.0 + 5 * i, 10.0, 12.0) for i in reversed(range(travel.CHUNK + 10))]  # the nearest last
    rise, _ = heights([(0.0, 0.0, 10.5), *far, (20.0, 10.0, 12.0), (-20.0, 0.0, 2.0)])
    assert rise[-1] == 100.0
    assert (rise[2:-1] == 12.0 + CLEARANCE).all()  # the travels between the far posts stay low


def test_the_tour_is_never_longer_than_rows_and_columns_through_the_true_centres():
    """``solver.tour_rank`` on random floors of 8 × 8 base cells, some subdivided into eight
    children: per floor, the closed tour through the leaves' centres in the chosen order is
    at most that of rows and columns (the first of the orders it weighs). An empty layout
    ranks nothing; one leaf is first."""
    from arxeld.design.solver import tour_rank

    assert tour_rank(np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros((0, 3), np.int64)).shape == (0,)
    assert tour_rank(np.zeros((1, 3), np.int64), np.ones(1, np.int64), np.zeros((1, 3), np.int64)).tolist() == [0]
    rng = np.random.default_rng(5)
    children = np.array([(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    shorter = 0
    for _ in range(20):
        cells = np.array([(i, j, 0) for i in range(8) for j in range(8) if rng.random() < 0.8])
        split = rng.random(len(cells)) < 0.4
        origin = np.vstack([cells[~split] * 2, (cells[split, None] * 2 + children).reshape(-1, 3)])
        width = np.concatenate([np.full((~split).sum(), 2), np.ones(8 * split.sum(), np.int64)])
        rank = tour_rank(origin, width, origin // 2)
        assert sorted(rank.tolist()) == list(range(len(origin)))

        def tour(by):
            xy = origin[by, :2] + width[by, None] / 2
            return float(np.hypot(*(np.roll(xy, -1, axis=0) - xy).T).sum())

        rows = np.lexsort((origin[:, 1], origin[:, 0], origin[:, 2], origin[:, 1] // 2, origin[:, 0] // 2))
        chosen = tour(np.argsort(rank))
        assert chosen <= tour(rows) + 1e-9
        shorter += chosen < tour(rows) - 1e-9
    assert shorter > 10
