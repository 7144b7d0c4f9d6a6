"""What slicers read of an OctoPrint host: ``GET /api/printer``, ``/api/job``, ``/api/settings``
and ``/api/printerprofiles``.

Cura's OctoPrint plugin takes a printer as online, and offers to print at once, only while
``/api/printer`` answers with state flags and temperatures and ``/api/job`` with a state
("Operational" when idle); PrusaSlicer polls neither. Both answers are the daemon's own
status (``GET /status``) in OctoPrint's field names, so there is one source of the facts.
OctoPrint answers 409 to ``/api/printer`` when no printer is connected, and so does arxeld.
On connecting, Cura also reads ``/api/settings`` (SD card upload, webcam) and shows any
error answer to it as an "OctoPrint error" message; other OctoPrint clients read the
printer's volume and extruders from ``/api/printerprofiles``. Both come from the profile.
"""

from __future__ import annotations

from typing import Callable

# arxeld's printer states as OctoPrint's state texts (its "Offline" when there is no link).
TEXT = {"disconnected": "Offline", "connecting": "Connecting", "ready": "Operational", "printing": "Printing",
        "paused": "Paused", "error": "Error"}


def printer(status: dict) -> tuple[int, dict]:
    """``GET /api/printer``: temperatures and state flags, or 409 while there is no link."""
    state = status["link"]["state"]
    if state in ("disconnected", "connecting"):
        return 409, {"error": f"Printer is not operational ({state})"}
    temps = status["link"].get("temperatures") or {}
    heater = {name: {"actual": t["actual"], "target": t["target"], "offset": 0}
              for name, t in (("tool0", temps.get("hotend")), ("bed", temps.get("bed"))) if t}
    flags = {"operational": state in ("ready", "printing", "paused"), "printing": state == "printing",
             "paused": state == "paused", "pausing": False, "cancelling": False, "resuming": False,
             "finishing": False, "ready": state == "ready", "error": state == "error",
             "closedOrError": state == "error", "sdReady": False}
    return 200, {"temperature": heater, "sd": {"ready": False}, "state": {"text": TEXT[state], "flags": flags}}


def job(status: dict, name_of: Callable[[int], str]) -> tuple[int, dict]:
    """``GET /api/job``: the state, and the running print's name and progress."""
    progress = status.get("progress") or {}
    running = progress.get("job")
    total, acked = progress.get("lines_total"), progress.get("lines_acknowledged")
    return 200, {
        "state": TEXT[status["link"]["state"]],
        "job": {"file": {"name": name_of(running) if running is not None else None,
                         "origin": "local" if running is not None else None}},
        "progress": {"completion": 100.0 * acked / total if total and acked is not None else None,
                     "printTime": progress.get("elapsed_s"), "printTimeLeft": progress.get("eta_s")},
    }


def settings() -> tuple[int, dict]:
    """``GET /api/settings``: what Cura reads of it. arxeld prints from the host, never from
    an SD card, and has no webcam."""
    return 200, {"feature": {"sdSupport": False}, "webcam": {"webcamEnabled": False, "streamUrl": ""}, "plugins": {}}


def printer_profiles(profile) -> tuple[int, dict]:
    """``GET /api/printerprofiles``: the one profile the daemon prints with, in OctoPrint's
    fields (a delta's round bed, with its origin at the centre)."""
    m, diameter = profile.machine, 2 * profile.machine.build_radius_mm
    heated = any(p.bed_c > 0 for p in profile.heat_presets.values())
    return 200, {"profiles": {"_default": {
        "id": "_default", "name": profile.name, "model": profile.name, "color": "default", "current": True,
        "default": True, "heatedBed": heated, "heatedChamber": False,
        "volume": {"formFactor": "circular", "origin": "center", "width": diameter, "depth": diameter,
                   "height": m.build_height_mm, "custom_box": False},
        "extruder": {"count": 1, "offsets": [[0.0, 0.0]], "nozzleDiameter": profile.nozzle.diameter_mm,
                     "sharedNozzle": False}}}}
