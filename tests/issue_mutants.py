#!/usr/bin/env python3
"""Issue 13's list of changes that no test used to notice (and issue 16's G-code that holds the
whole path, and columns printed unchecked): apply each, run the test meant to catch it, and
restore. Prints killed/survived per mutant. A mutant of the numpy search runs its test with
the compiled one switched off (NUMPY); a mutant of the C file is compiled in place for its
test, and the original after."""
import importlib.util, os, subprocess, sys, sysconfig
from pathlib import Path
ROOT = Path(__file__).resolve().parents[1]
NUMPY = {"ARXELD_KERNEL": "0"}


def compile_c(path: str) -> None:
    """Build the C file at ``path`` over its installed extension, as pip builds it."""
    so = importlib.util.find_spec(path.removesuffix(".c").replace("/", ".")).origin
    subprocess.run(["cc", "-O2", "-ffp-contract=off", "-shared", "-fPIC", "-I" + sysconfig.get_paths()["include"],
                    str(ROOT / path), "-o", so], check=True)

M = [
 ("budget's re-check of a swap", "arxeld/design/solver.py",
  '        R = self.R\n        if not R.self_ok[leaf] >> s & 1:', '        R = self.R\n        return True\n        if not R.self_ok[leaf] >> s & 1:',
  "tests/test_physics.py::test_budget_swaps_keep_the_finer_floor_carried"),
 ("solver ignores support", "arxeld/design/solver.py",
  "allowed = self_ok[leaf] & ~forbidden & (-1 if on_bed[leaf] else supp)", "allowed = self_ok[leaf] & ~forbidden",
  "tests/test_physics.py::test_without_supports_an_overhang_is_refused_by_the_solver_in_one_line"),
 ("solver gives up at its first dead end", "arxeld/design/solver.py",
  "        if target < 0 or backtracks > limit:", "        if True:",
  "tests/test_physics.py::test_a_crowded_notch_needs_backjumps_and_plans"),
 ("audit forgets its active set between chunks", "arxeld/gcode/audit.py",
  "            self.active.add(made.points, new_tags)\n",
  "            self.active = ActiveSet(2 * nozzle.head_reach, tags=3)\n",
  "tests/test_physics.py::test_audit_keeps_what_later_strokes_can_hit_across_chunks"),
 ("fixed fidelity of 1.0", "arxeld/design/fidelity.py",
  'return {"fidelity": mean(kept.astype(np.float64)) if designed.any() else 1.0,', 'return {"fidelity": 1.0,',
  "tests/test_physics.py::test_fidelity_is_the_share_of_designed_arxels_printing_their_best_fit"),
 ("travel clearance 0", "arxeld/design/toolpath.py",
  "    wire, clearance = profile.wire, profile.nozzle.clearance_mm", "    wire, clearance = profile.wire, 0.0",
  "tests/test_physics.py::test_every_travel_lifts_the_clearance_off_the_exit_and_onto_the_entry"),
 ("previous strand exempt everywhere", "arxeld/geometry/nozzle.py",
  "        keep = ~(near_start & (printed.move[qi] == attached[ti]))", "        keep = ~(printed.move[qi] == attached[ti])",
  "tests/test_physics.py::test_a_strand_still_attached_is_exempt_only_near_the_joint", NUMPY),
 ("previous strand exempt everywhere, compiled", "arxeld/geometry/_hits.c",
  "        if (d0 * d0 + d1 * d1 + d2 * d2 < m->rho2)\n            return 0;", "        if (1)\n            return 0;",
  "tests/test_physics.py::test_a_strand_still_attached_is_exempt_only_near_the_joint"),
 ("no strand width", "arxeld/geometry/nozzle.py",
  "                   strand=profile.wire.line_width_mm / 2,", "                   strand=0.0,",
  "tests/test_toolpath.py::test_audit_catches_a_seeded_fault_with_its_line"),
 ("no print head above the cone", "arxeld/geometry/nozzle.py",
  "                hit[hit] = nozzle._under_head(dxy[hit])", "                hit[hit] = np.hypot(dxy[hit, 0], dxy[hit, 1]) < nozzle.reach",
  "tests/test_toolpath.py::test_audit_catches_a_seeded_fault_with_its_line", NUMPY),
 ("no print head above the cone, compiled", "arxeld/geometry/_hits.c",
  "        cross ^= spans & (x < at);", "        cross ^= 0;",
  "tests/test_toolpath.py::test_audit_catches_a_seeded_fault_with_its_line"),
 ("G-code fills the whole path for every chunk", "arxeld/design/toolpath.py",
  '        p1 = int(np.searchsorted(self.out, b, "left"))\n', '        p1 = len(self.pos)\n        p0 = 0\n',
  "tests/test_toolpath_memory.py::test_the_gcodes_memory_follows_the_chunk_not_the_part"),
 ("reader: the fast path past 15 digits", "arxeld/gcode/_text.c",
  "if (significant <= 15 && fraction <= 22)", "if (fraction <= 22)",
  "tests/test_gcode_text.py::test_the_reader_takes_numbers_as_python_does_and_g_codes_over_999_are_not_m_codes"),
 ("reader: G over 999 taken", "arxeld/gcode/_text.c", "v >= 0 && v < 1000 ?", "v >= 0 ?",
  "tests/test_gcode_text.py::test_the_reader_takes_numbers_as_python_does_and_g_codes_over_999_are_not_m_codes"),
 ("reader: no tab after a letter", "arxeld/gcode/_text.c", "(s[j] == ' ' || s[j] == '\\t')", "s[j] == ' '",
  "tests/test_gcode_text.py::test_the_compiled_reader_reads_every_text_as_numpy_does"),
 ("writer: ties rounded by the product", "arxeld/gcode/_text.c", "if (fabs(frac - 0.5) > a * 4.5e-16 + 1e-300)", "if (1)",
  "tests/test_gcode_text.py::test_the_compiled_writer_writes_what_python_writes_byte_for_byte"),
 ("writer: no minus on negative zero", "arxeld/gcode/_text.c", "if (signbit(v)) *o++ = '-';", "if (v < 0) *o++ = '-';",
  "tests/test_gcode_text.py::test_the_compiled_writer_writes_what_python_writes_byte_for_byte"),
 ("pair tables ignore the later leaf striking the earlier", "arxeld/design/solver.py",
  "                                                                   (e_tips, e_tip_time, c, c_time, False)):",
  "                                                                   )[:1]:",
  "tests/test_design.py::test_pair_tables_agree_with_brute_force"),
 ("every leaf a column, unchecked", "arxeld/design/columns.py",
  "    column = multi & ~_struck(leaf, local, floor, segments, nozzle, first, multi)",
  "    column = multi",
  "tests/test_columns.py::test_columns_cut_the_travel_and_print_clean"),
 ("the C search meets a move's own group", "arxeld/geometry/_hits.c",
  "                    if (g->group && g->group[j] == t->group)\n                        continue;\n", "",
  "tests/test_design.py::test_the_compiled_search_gives_the_numpy_pairs_with_exemptions_and_time"),
 ("columns: a joined strand not read as the audit reads it", "arxeld/design/columns.py",
  "        _joins(a, b, piece, leaf, local, first, nozzle, multi, struck)", "        pass",
  "tests/test_columns.py::test_a_joined_strand_is_checked_as_the_audit_reads_it"),
 ("columns: a column's own pieces count against it", "arxeld/design/columns.py",
  "                          groups=(leaf[y_all], leaf[u]))", ")",
  "tests/test_columns.py::test_columns_cut_the_travel_and_print_clean"),
 ("turns: every chosen order taken unchecked", "arxeld/design/turns.py",
  "                struck[o, s] = not _prints(a, b, when, slab, segments, nozzle, below)",
  "                struck[o, s] = False",
  "tests/test_turns.py::test_a_slab_that_would_strike_backwards_keeps_the_solvers_order"),
 ("turns: the walk takes a struck order again", "arxeld/design/turns.py",
  "    own = np.where(struck, np.inf, inner)", "    own = inner.copy()",
  "tests/test_turns.py::test_a_slab_that_would_strike_backwards_keeps_the_solvers_order"),
 ("turns: the walk keeps every slab but the last as the solver had it", "arxeld/design/turns.py",
  "        chosen[s - 1] = came[chosen[s], s]", "        chosen[s - 1] = 0",
  "tests/test_turns.py::test_the_path_chooses_each_slabs_end_for_the_slab_above"),
 ("turns: no descent searched", "arxeld/geometry/nozzle.py",
  "    stays = (entry, exit_)  # the descents onto the entries, the rises off the exits",
  "    stays = (entry[:0], exit_)",
  "tests/test_turns.py::test_a_descent_onto_an_entry_beside_a_post_counts"),
 ("columns: no descent searched", "arxeld/geometry/nozzle.py",
  "    stays = (entry, exit_)  # the descents onto the entries, the rises off the exits",
  "    stays = (entry[:0], exit_)",
  "tests/test_columns.py::test_a_descent_onto_a_piece_between_counts"),
 ("turns: no rise searched", "arxeld/geometry/nozzle.py",
  "    stays = (entry, exit_)  # the descents onto the entries, the rises off the exits",
  "    stays = (entry, exit_[:0])",
  "tests/test_turns.py::test_the_rise_off_an_exit_counts"),
 ("columns: no rise searched", "arxeld/geometry/nozzle.py",
  "    stays = (entry, exit_)  # the descents onto the entries, the rises off the exits",
  "    stays = (entry, exit_[:0])",
  "tests/test_columns.py::test_the_rise_off_a_piece_between_counts"),
 ("turns: strokes cut at every segment", "arxeld/geometry/nozzle.py",
  "    first_seg, last_seg = strand_strokes(starts, ends, strand)",
  "    first_seg = last_seg = np.arange(len(starts))",
  "tests/test_turns.py::test_strokes_are_cut_as_the_audit_cuts_them"),
 ("columns: strokes between cut at every segment", "arxeld/geometry/nozzle.py",
  "    first_seg, last_seg = strand_strokes(starts, ends, strand)",
  "    first_seg = last_seg = np.arange(len(starts))",
  "tests/test_columns.py::test_a_piece_between_is_cut_as_the_audit_cuts_it"),
 ("no piece goes on from the exit before it", "arxeld/design/turns.py",
  "        return np.linalg.norm(self.entry[j] - self.exit_[i], axis=1) < JOIN_MM",
  "        return np.zeros(len(j), bool)",
  "tests/test_turns.py::test_no_travel_lifts_off_a_point_only_to_come_down_onto_it"),
 ("turns: the walk counts no lift", "arxeld/design/turns.py",
  "        return np.where(self.meet(i, j), 0.0, d + 2 * self.clearance_mm)", "        return d",
  "tests/test_turns.py::test_a_slab_that_goes_on_from_the_one_below_saves_its_lift"),
 ("turns: the walk lifts where the strand goes on", "arxeld/design/turns.py",
  "        return np.where(self.meet(i, j), 0.0, d + 2 * self.clearance_mm)", "        return d + 2 * self.clearance_mm",
  "tests/test_turns.py::test_a_slab_that_goes_on_from_the_one_below_saves_its_lift"),
 ("turns: a relocated order taken unchecked", "arxeld/design/turns.py",
  "            if _prints(a, b, when, slab, segments, nozzle, below):", "            if True:",
  "tests/test_turns.py::test_a_piece_out_of_place_moves_to_where_it_travels_least"),
 ("turns: no piece relocated", "arxeld/design/turns.py",
  "        better = _relocate(by[a:b], by[a - 1] if s else None, ends)", "        better = None",
  "tests/test_turns.py::test_a_piece_out_of_place_moves_to_where_it_travels_least"),
 ("turns: a relocation counts the way out of the piece taken for its way in", "arxeld/design/turns.py",
  "gain = into[:-1] + cost[o[:-1], o[1:]] - step[before[:-1], o[1:]]",
  "gain = into[:-1] + cost[o[:-1], o[1:]] - step[before[1:], o[1:]]",
  "tests/test_turns.py::test_relocating_never_lengthens_and_ends_where_no_single_move_saves"),
 ("joins: strokes over a joint unchecked", "arxeld/design/joins.py",
  "    if len(across) == 0:\n        return on", "    if True:\n        return on",
  "tests/test_turns.py::test_a_post_goes_on_over_a_knot_within_the_joint_radius_only"),
 ("joins: no material near the joints", "arxeld/design/joins.py",
  "        hit = near(smp.points)\n", "        hit = near(smp.points) & False\n",
  "tests/test_turns.py::test_a_knot_as_deep_as_the_joint_radius_keeps_its_travel"),
 ("joins: the stroke before never attached", "arxeld/design/joins.py",
  "Samples(material, m_id, material, material), m_g.astype(np.float64), attached=attached)",
  "Samples(material, m_id, material, material), m_g.astype(np.float64))",
  "tests/test_turns.py::test_a_stroke_over_a_joint_keeps_the_stroke_before_it_attached"),
 ("joins: the ball of rho as planned, not as written", "arxeld/geometry/nozzle.py",
  "        return replace(self, joint_radius=max(self.joint_radius - TEXT_MM, 0.0))", "        return self",
  "tests/test_turns.py::test_a_post_goes_on_over_a_knot_within_the_joint_radius_only"),
 ("columns: the ball of rho as planned, not as written", "arxeld/geometry/nozzle.py",
  "        return replace(self, joint_radius=max(self.joint_radius - TEXT_MM, 0.0))", "        return self",
  "tests/test_columns.py::test_a_knot_as_deep_as_the_joint_radius_once_written_is_no_column"),
 ("turns: no support checked", "arxeld/design/turns.py",
  "    if len(entries) == 0:\n        return True", "    if True:\n        return True",
  "tests/test_turns.py::test_a_first_piece_carried_by_its_slab_needs_its_carrier_first"),
]
only = sys.argv[1:]
for name, path, old, new, test, *env in M:
    if only and not any(o in name for o in only):
        continue
    f = ROOT / path
    src = f.read_text()
    assert src.count(old) == 1, (name, src.count(old))
    f.write_text(src.replace(old, new))
    try:
        if path.endswith(".c"):
            compile_c(path)
        r = subprocess.run([str(ROOT / ".venv/bin/python"), "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", test],
                           cwd=ROOT, capture_output=True, text=True, timeout=900, env={**os.environ, **(env[0] if env else {})})
    finally:
        f.write_text(src)
        if path.endswith(".c"):
            compile_c(path)
    # pytest's 4 and 5: the test named is not there, or collects nothing (not a kill)
    status = "SURVIVED" if r.returncode == 0 else f"ERROR (pytest {r.returncode})" if r.returncode in (4, 5) else "killed"
    print(f"{status}: {name} ({test.split('::')[1]})", flush=True)
