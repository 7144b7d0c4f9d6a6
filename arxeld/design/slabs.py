"""The slab pitch: how tall a piece of an arxel is printed at once.

Anything printed that stands more than the nozzle length above the tip is struck by the
print head (DESIGN.md, "The hot end"), so a floor is printed in slabs no taller than
``Profile.tallest_beside_tip_mm``. Within that bound a taller slab means fewer pieces and
less travel, a shorter one lets the cone clear what the grammar places close together. The
pitch is chosen by measuring, per arxel edge: among the pitches that fit under the head and
are at least the profile's shortest slab, the tallest at which as many of the grammar's
configurations as at any of them print beside copies of themselves (each unrotated shape
clears itself, and a same-sized copy printed after it in the row, the column or on either
diagonal). In a grid of several arxel sizes the pitches are the edge over powers of two, so
slab boundaries fall on arxel faces at every level; in a grid of one size any whole part of
the edge will do (an 8 mm arxel under a head that lets 2.7 mm stand beside the tip prints in
three pieces of 8/3 mm, not four of 2 mm: a quarter fewer travels and joints).

A grid is printed at one pitch, the shortest chosen for any of its edges (arxels no taller
than it are one piece): a tall piece beside short ones would have its tip below everything
they printed in the slabs it spans, and the solver would have to keep them apart (measured
on the paper's case study on the needle profile: 8 mm pieces beside 1 mm ones end in a dead
end, one 1 mm pitch plans at 99 % fidelity with no backtrack; on the design matrix, each
edge at up to twice the shortest pitch ends 3 of 90 cases in a dead end).
"""

from __future__ import annotations

import math

from ..cache import remembered
from ..geometry.nozzle import PLAN_MARGIN_MM, Nozzle
from .wire import Templates

ALONE_PARTS = 8  # whole-part pitches tried beyond the fewest pieces, for an edge alone in its grid


def candidates(edge_mm: float, profile, alone: bool = False) -> list[float]:
    """Pitches to try for an arxel edge, tallest first: edge/2^k under the head, down to the
    shortest slab (or the first under the head, where the shortest slab skips them all).
    When the edge is ``alone`` in its grid, also edge/n for the fewest whole pieces n the
    head allows up to twice as many (at most ``ALONE_PARTS`` more): each candidate costs a
    measurement of seconds, and a profile's shortest slab may be tiny."""
    tallest, shortest = profile.tallest_beside_tip_mm, profile.min_slab_height_mm
    parts = {2 ** k for k in range(40)}
    if alone:
        fewest = max(1, math.ceil(edge_mm / tallest - 1e-9))
        parts |= set(range(fewest, fewest + min(fewest, ALONE_PARTS) + 1))
    under = [edge_mm / n for n in sorted(parts) if edge_mm / n <= tallest + 1e-9]
    return [h for h in under if h >= shortest - 1e-9 or h == edge_mm] or under[:1]


def tiling(grammar, profile, edge_mm: float, pitch_mm: float) -> int:
    """How many configurations print at ``edge_mm`` in slabs of ``pitch_mm`` beside copies of
    themselves, as the solver's relation tables see it."""
    from .solver import PairTables  # the solver imports this module's users, not the reverse

    w = max(1, int(round(edge_mm / pitch_mm)))
    unit = edge_mm / w
    templates = Templates(grammar, profile.wire, {edge_mm: pitch_mm})
    tables = PairTables(templates, Nozzle.from_profile(profile, margin=PLAN_MARGIN_MM), unit, [w], {w: 1}, 1)
    count = 0
    for c in range(len(grammar.configurations)):
        sr = 4 * c
        ok = tables.self_ok[w] >> sr & 1
        for offset in ((0, -w, 0), (-w, 0, 0), (-w, w, 0), (-w, -w, 0)):  # the copy before it
            ok = ok and not tables.table(w, w, offset)[0][sr] >> sr & 1
        count += bool(ok)
    return count


def for_grid(grammar, profile, edges: list[float]) -> dict[float, float]:
    """The pitch of each arxel edge in a grid: one pitch for all, the shortest that
    ``choose`` gives any of them; an edge shorter than that is one piece."""
    alone = len(edges) == 1
    pitch = min((choose(grammar, profile, e, alone) for e in edges), default=0.0)
    return {float(e): min(pitch, float(e)) for e in edges}


_measured: dict[tuple, tuple] = {}


def measure(grammar, profile, edge_mm: float, alone: bool = False) -> tuple[float, int]:
    """(pitch, configurations printing) for arxels of ``edge_mm``: the tallest pitch at which
    as many configurations print beside copies of themselves as at any pitch (see the
    module's docstring; ``alone``: the only edge in its grid), measured once per grammar,
    profile and edge."""
    key = (grammar.fingerprint, profile, float(edge_mm), alone)
    if key not in _measured:
        def compute() -> list:
            tried = [(tiling(grammar, profile, edge_mm, h), h) for h in candidates(edge_mm, profile, alone)]
            best = max(n for n, _ in tried)
            return [next(h for n, h in tried if n == best), best]

        inputs = f"{grammar.fingerprint}\0{profile.model_dump_json()}\0{float(edge_mm)!r}" + ("\0alone" if alone else "")
        def valid(v) -> bool:
            return (isinstance(v, list) and len(v) == 2 and isinstance(v[0], float) and isinstance(v[1], int)
                    and not isinstance(v[1], bool))

        pitch, count = remembered("slab-pitch", inputs, compute, valid)  # seconds saved in every new process
        _measured[key] = (float(pitch), int(count))
    return _measured[key]


def choose(grammar, profile, edge_mm: float, alone: bool = False) -> float:
    """The slab pitch for arxels of ``edge_mm`` (``measure``'s pitch)."""
    return measure(grammar, profile, edge_mm, alone)[0]


def shapes_level(grammar, profile, resolution_mm: float, up_to: int) -> int:
    """The finest level (at most ``up_to``) whose arxels print as many of the grammar's
    configurations as the base resolution does: below it a region's arxels would be posts."""
    base = measure(grammar, profile, resolution_mm)[1]
    level = 0
    while level < up_to and measure(grammar, profile, resolution_mm / 2 ** (level + 1))[1] >= base:
        level += 1
    return level


def implications(profile, grammar) -> dict:
    """What a profile's hot end implies for planning, with the reason for each figure: what
    may stand beside the tip, how far the cone and the head reach, the smallest arxel, and
    the slab pitch and printable configurations of ``grammar`` at each edge R/2^k (in a grid
    of several sizes, and ``alone`` in a grid of that size only)."""
    n, w = profile.nozzle, profile.wire.line_width_mm
    nozzle = Nozzle.from_profile(profile, margin=PLAN_MARGIN_MM)
    tallest, smallest = profile.tallest_beside_tip_mm, profile.min_arxel_edge_mm
    edges, e = [], profile.resolution_mm
    while e >= smallest - 1e-9 and len(edges) < 6:
        edges.append(e)
        e /= 2
    per_edge = {}
    for e in edges:
        pitch, printing = measure(grammar, profile, e)
        alone = choose(grammar, profile, e, alone=True)
        per_edge[f"{e:g}"] = {"slab_mm": round(pitch, 6), "pieces": int(round(e / pitch)),
                              "alone_slab_mm": round(alone, 6), "alone_pieces": int(round(e / alone)),
                              "configurations_printing": printing, "of": len(grammar.configurations)}
    return {
        "tallest_beside_tip_mm": round(tallest, 6),
        "tallest_why": f"the nozzle length {n.cone_length_mm:g} mm less half a {w:g} mm strand and the planner's "
                       f"{PLAN_MARGIN_MM:g} mm: anything taller beside the tip, anywhere under the head, is struck, so "
                       "floors print in slabs no taller",
        "cone_reach_mm": round(nozzle.reach, 6),
        "head_reach_mm": round(nozzle.head_reach, 6),
        "smallest_arxel_mm": smallest,
        "smallest_why": f"posts printed in the shortest slab ({profile.min_slab_height_mm:g} mm) clear each other "
                        f"only farther apart than the tip radius, half a strand and the slab times tan "
                        f"{n.cone_half_angle_deg:g}°, and never closer than the tip plus the travel clearance",
        "grammar": grammar.name,
        "per_edge_mm": per_edge,
    }
