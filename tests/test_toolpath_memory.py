"""The toolpath stage in bounded memory: the path is held a row per piece and its moves are
filled a chunk at a time, so the G-code text does not depend on the chunk and the stage's
peak follows the chunk, not the part (issue 16)."""

import tracemalloc

import numpy as np
import pytest
import trimesh

from arxeld.design.toolpath import MOVES_PER_FLOOR, Pieces, build, gcode, gcode_chunks
from arxeld.errors import CancelToken
from arxeld.job import load_job
from arxeld.pipeline import collect_grammars
from arxeld.pluginmanager import make_plugin_manager


def _solved(tmp_path, extents, job_text="resolution: 8\n"):
    """A box of ``extents`` mm (at R = 8 unless ``job_text`` says), planned up to the budget
    (no G-code)."""
    trimesh.creation.box(extents=extents).export(tmp_path / "box.stl")
    (tmp_path / "job.yaml").write_text("mesh: box.stl\n" + job_text)
    job = load_job(tmp_path / "job.yaml")
    pm = make_plugin_manager(entry_points=False)
    grammars = collect_grammars(pm, job.profile.nozzle.cone_half_angle_deg)
    grid = pm.hook.arxel_discretise(job=job, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_subdivide(job=job, grid=grid, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_grammar(job=job, grid=grid, grammars=grammars, progress=None, cancel=CancelToken())
    grid = pm.hook.arxel_solve(job=job, grid=grid, progress=None, cancel=CancelToken())
    return pm.hook.arxel_budget(job=job, grid=grid, progress=None, cancel=CancelToken()), job.profile


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """Two boxes, the second with four times the arxels of the first."""
    small = _solved(tmp_path_factory.mktemp("small"), (48.0, 48.0, 32.0))
    large = _solved(tmp_path_factory.mktemp("large"), (96.0, 96.0, 32.0))
    return small, large


@pytest.fixture(scope="module")
def columns(tmp_path_factory):
    """A box at R = 4 on the needle profile: its 4 mm arxels print in pieces, most of them as
    columns (pieces with no travel between)."""
    return _solved(tmp_path_factory.mktemp("needle"), (24.0, 24.0, 12.0), "resolution: 4\nprofile: needle\n")


@pytest.fixture(params=["slab order", "columns"])
def plan(request, parts, columns):
    return parts[0] if request.param == "slab order" else columns


def test_runs_of_moves_are_the_whole_paths_moves_cut(plan):
    """``Pieces.moves(a, b)`` is the whole path's moves a to b - 1, cut anywhere, even inside a
    travel or a piece, each starting where the move before it ends; with columns also where
    a piece goes on from the one before with no travel: a column's, or one that starts where
    the piece before ended (both plans have those)."""
    grid, profile = plan
    path = Pieces.of(grid, profile)
    whole = build(grid, profile)
    assert len(whole.points) == len(path) > 1000
    joins = path.out[:-1][path.joined].tolist()
    assert len(joins) >= 3
    assert (path.columns > 0) == (profile.name == "needle")
    cuts = [(0, 1), (0, 7), (1, 2), (5, 777), (777, 778), (len(path) - 3, len(path)), (0, len(path))]
    for a, b in cuts + [(j + d, j + d + 50) for j in joins[:3] for d in (-1, 0, 1)]:
        run = path.moves(a, b)
        for name in ("points", "kind", "flow", "speed", "retract_after", "leaf_at", "piece_at", "retract_before",
                     "prime_after"):
            assert np.array_equal(getattr(run, name), getattr(whole, name)[a:b]), (name, a, b)
        assert np.array_equal(run.start, whole.start if a == 0 else whole.points[a - 1])


def test_gcode_does_not_depend_on_the_chunk(plan):
    """Chunks of any size, a multiple of the floors' spacing or not, one move or the whole
    path, make the same bytes; so does every cut of lowest_after, at a column's joins too."""
    grid, profile = plan
    path = Pieces.of(grid, profile)
    text = gcode(path, grid, profile)
    assert text.count("; floor ") == -(-len(path) // MOVES_PER_FLOOR) > 1
    joins = path.out[:-1][path.joined].tolist()[:3]
    for moves in (1, 333, MOVES_PER_FLOOR, 4 * MOVES_PER_FLOOR + 1, len(path), *joins):
        assert "".join(gcode_chunks(path, grid, profile, moves)) == text, moves
    z = build(grid, profile).points[:, 2]
    cuts = (0, 1, 2, 3, 100, MOVES_PER_FLOOR, len(path) // 2, len(path) - 1, len(path))
    for b in cuts + tuple(j + d for j in joins for d in (-1, 0, 1)):
        assert path.lowest_after(b) == (z[b:].min() if b < len(z) else np.inf), b


def test_the_compiled_writer_writes_the_plans_gcode_byte_for_byte(parts, monkeypatch):
    """A machine without the C writer writes the same file, arxel comments, floors, dwells and
    retracts included."""
    from arxeld.gcode import text

    grid, profile = parts[1]
    path = Pieces.of(grid, profile)
    assert text.available()
    compiled = gcode(path, grid, profile)
    monkeypatch.setattr(text, "_lib", None)
    python = gcode(path, grid, profile)
    assert compiled == python
    assert all(word in python for word in ("; floor ", "; arxel ", "G4 P", "G0 X", " E"))


def _gcode_peak(grid, profile, moves):
    """Bytes traced at the peak of making the G-code, above what was held before it."""
    path = Pieces.of(grid, profile)
    tracemalloc.start()
    try:
        held = tracemalloc.get_traced_memory()[0]
        for _ in gcode_chunks(path, grid, profile, moves):
            pass
        return tracemalloc.get_traced_memory()[1] - held, len(path)
    finally:
        tracemalloc.stop()


def test_the_gcodes_memory_follows_the_chunk_not_the_part(parts):
    """With chunks of 500 moves, the part with four times the arxels makes its G-code in
    about the memory of the small one, and in less than its moves' arrays alone (about 50
    bytes a move) would take."""
    (small, s_profile), (large, l_profile) = parts
    small_peak, small_moves = _gcode_peak(small, s_profile, 500)
    large_peak, large_moves = _gcode_peak(large, l_profile, 500)
    assert large_moves > 3 * small_moves and large_moves > 20 * 500
    assert large_peak < 1.3 * small_peak
    assert large_peak < 50 * large_moves


def test_the_pieces_hold_nothing_per_move(parts):
    """Planning the path keeps the leaves' placed strokes (on the grid, for grid.npz) and a row
    per piece, nothing per move: what it holds afterwards is those arrays and a few kB."""
    grid, profile = parts[1]
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        path = Pieces.of(grid, profile)
        held = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    st = path.strokes
    strokes = sum(a.nbytes for a in (st.rows, st.pptr, st.points, st.kind, st.key, st._first, *st._joined.values()))
    rows = sum(getattr(path, n).nbytes for n in ("first_pt", "seg_n", "pos", "local", "rise", "arrive", "long",
                                                 "out", "lowest"))
    assert strokes + rows < held < strokes + rows + 50_000
    assert held - strokes < 50 * len(path) / 4  # the moves' arrays would take about 50 bytes a move
