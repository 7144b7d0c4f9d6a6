"""Built-in toolpath stage: G-code into ``print.gcode``, audited, with estimates, OBJ exports
and a preview."""

from __future__ import annotations

from arxeld import facts
from arxeld.atomic import replacing
from arxeld.design.budget import mass_g
from arxeld.design.exports import write_arxels_obj, write_preview, write_toolpath_obj
from arxeld.design.toolpath import Pieces, gcode_chunks
from arxeld.errors import ArxelError
from arxeld.gcode.audit import Auditor
from arxeld.gcode.lines import too_long_in
from arxeld.hookspecs import hookimpl


@hookimpl
def arxel_toolpath(job, grid, out_dir, cancel):
    if not job.job.output.gcode:
        return grid
    if len(grid.leaves) == 0:
        grid.warnings.append("no arxel lies inside the mesh: nothing to print, no G-code written")
        return grid
    profile = job.profile
    path = Pieces.of(grid, profile)  # the path a row per piece: its moves are filled a chunk at a time
    grid.leaves.fields["order"][:] = path.print_order()  # as printed: turned slabs changed it
    # The build volume was checked by the discretise stage, before the solve; the audit below
    # still replays every position against it. The text is written and audited chunk by
    # chunk, in print order; a plan that fails leaves no G-code behind (``replacing``).
    auditor = Auditor(profile, cancel=cancel)
    lines = 0
    with replacing(out_dir / facts.PRINT_GCODE) as tmp, open(tmp, "w", encoding="ascii") as f:
        for text in gcode_chunks(path, grid, profile):
            for number, length in too_long_in(text, profile.firmware.max_cmd_size):
                raise ArxelError(job.path, "profile", f"G-code line {lines + number} takes {length} bytes numbered, "
                                 f"more than the firmware's {profile.firmware.max_cmd_size}",
                                 "raise firmware.max_cmd_size in the profile if the firmware allows it")
            lines += text.count("\n")
            f.write(text)
            auditor.feed(text)
        totals, findings = auditor.finish()
        counts = {"collisions": auditor.counts["collision"], "floating": auditor.counts["floating"],
                  "outside": auditor.counts["outside"], "below_floor": auditor.counts["floor"]}
        grid.info["audit"] = counts | {"first": [f"line {f.line}: {f.kind}: {f.detail}" for f in findings[:5]]}
        if findings:
            first = findings[0]
            raise ArxelError(job.path, f"print.gcode line {first.line}", f"the audit of the planned G-code found "
                             f"{len(findings)} problem(s), first: {first.kind}: {first.detail}",
                             "this is a planner bug: please report it with the job; nothing was written")
    out = job.job.output
    if out.obj or out.preview:  # these draw the whole path: its moves, filled at once, only for them
        tp = path.moves()
    if out.obj:
        write_toolpath_obj(tp, grid, out_dir / facts.TOOLPATH_OBJ)
        write_arxels_obj(tp, grid, out_dir / facts.ARXELS_OBJ)
    if out.preview and (missing := write_preview(tp, grid, out_dir / facts.PREVIEW_PNG)):
        grid.warnings.append(missing)
    grid.info["estimate"] = {"print_s": round(totals.print_s, 1), "filament_mm": round(totals.extruded_mm, 3),
                             "mass_g": round(mass_g(profile, totals.extruded_mm), 3)}
    grid.info["path"] = {"printed_mm": round(totals.printed_mm, 3), "travel_mm": round(totals.travel_mm, 3),
                         "retracts": totals.retracts, "gcode_lines": lines, "columns": path.columns,
                         "travels": path.travel_count, "turned_slabs": path.turned,
                         "joins": path.joins}
    return grid
