"""``GET /openapi.json``: the daemon's API, described for scripts and other tools.

The description is written here by hand, next to nothing else, so that it says what the API
promises rather than what one version of the code happens to do; a test checks that it
covers exactly the routes the daemon serves and that its examples and the live answers
validate against its schemas.
"""

from __future__ import annotations

from typing import Any

from ..facts import JOB_STATES, PRINTER_STATES

_ERROR = {"type": "object", "required": ["error"], "properties": {"error": {"type": "string"}}}
_PROGRESS = {
    "type": ["object", "null"],
    "properties": {
        "job": {"type": "integer"}, "lines_acknowledged": {"type": "integer"}, "lines_sent": {"type": "integer"},
        "lines_total": {"type": ["integer", "null"]}, "paused": {"type": "boolean"},
        "elapsed_s": {"type": "number"}, "eta_s": {"type": ["number", "null"]},
    },
}
_JOB = {
    "type": "object",
    "required": ["id", "name", "kind", "state", "reason", "autostart", "created", "updated"],
    "properties": {
        "id": {"type": "integer"}, "name": {"type": "string"}, "kind": {"enum": ["plan", "gcode"]},
        "state": {"enum": list(JOB_STATES)}, "reason": {"type": ["string", "null"]},
        "autostart": {"enum": [0, 1]}, "created": {"type": "number"}, "updated": {"type": "number"},
        "progress": _PROGRESS,
        "artifacts": {"type": "array", "items": {"type": "string"}},
        "report": {"type": "object"},
        "plan_progress": {"type": "object", "properties": {"stage": {"type": "string"}, "done": {"type": "number"},
                                                           "steps": {"type": "integer"}}},
    },
}
_TEMPERATURE = {"type": "object", "required": ["actual", "target"],
                "properties": {"actual": {"type": "number"}, "target": {"type": "number"}}}
_STATUS = {
    "type": "object",
    "required": ["printer", "profile", "link", "printing", "planning", "progress"],
    "properties": {
        "printer": {"type": ["string", "null"]}, "profile": {"type": "string"},
        "link": {"type": "object", "required": ["state", "reason"], "properties": {
            "state": {"enum": list(PRINTER_STATES)}, "reason": {"type": "string"},
            "firmware": {"type": "object"},
            "temperatures": {"type": "object", "additionalProperties": _TEMPERATURE},
            "job": {"type": "object"}, "paused": {"type": "boolean"}}},
        "printing": {"type": ["integer", "null"]}, "planning": {"type": ["integer", "null"]}, "progress": _PROGRESS,
        "bed_clear": {"type": "boolean"}, "auto_next": {"type": "boolean"}, "event_clients": {"type": "integer"}, "next_job": {"type": ["integer", "null"]},
        "presets": {"type": "object", "additionalProperties": {"type": "object"}},
    },
}
_CONSOLE = {
    "type": "object", "required": ["commands"],
    "properties": {"commands": {"type": "array", "items": {
        "type": "object", "required": ["command", "done", "replies"],
        "properties": {"command": {"type": "string"}, "done": {"type": "boolean"}, "error": {"type": "string"},
                       "replies": {"type": "array", "items": {"type": "string"}}}}},
        "note": {"type": "string"}},
}
_SAMPLE = {"type": "object", "required": ["time"], "properties": {"time": {"type": "number"},
                                                                  "hotend": _TEMPERATURE, "bed": _TEMPERATURE}}
_HISTORY_ITEM = {
    "type": "object",
    "required": ["id", "name", "state", "started", "finished", "duration_s", "filament_mm", "mass_g"],
    "properties": {"id": {"type": "integer"}, "name": {"type": "string"}, "state": {"enum": list(JOB_STATES)},
                   "reason": {"type": ["string", "null"]}, "started": {"type": "number"},
                   "finished": {"type": ["number", "null"]}, "duration_s": {"type": ["number", "null"]},
                   "lines_acknowledged": {"type": ["integer", "null"]}, "lines_total": {"type": ["integer", "null"]},
                   "filament_mm": {"type": ["number", "null"]}, "mass_g": {"type": ["number", "null"]}},
}
SCHEMAS: dict[str, dict] = {
    "Error": _ERROR, "Job": _JOB, "Status": _STATUS,
    "JobList": {"type": "array", "items": _JOB},
    "Deleted": {"type": "object", "required": ["deleted"], "properties": {"deleted": {"type": "integer"}}},
    "Log": {"type": "object", "required": ["id", "log"], "properties": {"id": {"type": "integer"},
                                                                        "log": {"type": "string"}}},
    "Artifacts": {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0},
                  "description": "file name -> size in bytes"},
    "Empty": {"type": "object", "maxProperties": 0},
    "Console": _CONSOLE,
    "GcodeRequest": {"type": "object", "required": ["commands"], "additionalProperties": False, "properties": {
        "commands": {"type": "array", "minItems": 1, "maxItems": 32, "items": {"type": "string"}},
        "timeout_s": {"type": "number", "exclusiveMinimum": 0, "maximum": 300}}},
    "JogRequest": {"type": "object", "additionalProperties": False, "minProperties": 1, "properties": {
        **{axis: {"type": "number"} for axis in "XYZE"}, "feed_mm_s": {"type": "number", "exclusiveMinimum": 0}}},
    "BedClear": {"type": "object", "required": ["bed_clear", "next"],
                 "properties": {"bed_clear": {"const": True}, "next": {"type": ["integer", "null"]}}},
    "TemperatureHistory": {"type": "object", "required": ["period_s", "samples"],
                           "properties": {"period_s": {"type": "number"}, "samples": {"type": "array",
                                                                                      "items": _SAMPLE}}},
    "History": {"type": "array", "items": _HISTORY_ITEM},
    "Login": {"type": "object", "required": ["token"], "additionalProperties": False,
              "properties": {"token": {"type": "string"}}},
    "Session": {"type": "object", "required": ["session"], "properties": {"session": {"type": "boolean"}}},
    "OctoPrintVersion": {"type": "object", "required": ["api", "server", "text"],
                         "properties": {"api": {"type": "string"}, "server": {"type": "string"},
                                        "text": {"type": "string", "pattern": "^OctoPrint"}}},
    "OctoPrintPrinter": {"type": "object", "required": ["temperature", "state"], "properties": {
        "temperature": {"type": "object"}, "sd": {"type": "object"},
        "state": {"type": "object", "required": ["text", "flags"], "properties": {
            "text": {"type": "string"}, "flags": {"type": "object", "additionalProperties": {"type": "boolean"}}}}}},
    "OctoPrintJob": {"type": "object", "required": ["state", "job", "progress"], "properties": {
        "state": {"type": "string"}, "job": {"type": "object"}, "progress": {"type": "object"}}},
    "OctoPrintSettings": {"type": "object", "required": ["feature", "webcam"], "properties": {
        "feature": {"type": "object", "properties": {"sdSupport": {"type": "boolean"}}},
        "webcam": {"type": "object", "properties": {"webcamEnabled": {"type": "boolean"},
                                                    "streamUrl": {"type": "string"}}}}},
    "OctoPrintProfiles": {"type": "object", "required": ["profiles"], "properties": {"profiles": {
        "type": "object", "additionalProperties": {
            "type": "object", "required": ["id", "name", "current", "volume", "extruder"], "properties": {
                "id": {"type": "string"}, "name": {"type": "string"}, "current": {"type": "boolean"},
                "heatedBed": {"type": "boolean"},
                "volume": {"type": "object", "required": ["formFactor", "origin", "width", "depth", "height"],
                           "properties": {"formFactor": {"enum": ["circular", "rectangular"]},
                                          "origin": {"enum": ["center", "lowerleft"]},
                                          "width": {"type": "number"}, "depth": {"type": "number"},
                                          "height": {"type": "number"}}},
                "extruder": {"type": "object", "required": ["count"], "properties": {
                    "count": {"type": "integer"}, "nozzleDiameter": {"type": "number"}}}}}}}},
    "OctoPrintUpload": {"type": "object", "required": ["done", "files", "job"], "properties": {
        "done": {"const": True}, "effectiveSelect": {"type": "boolean"}, "effectivePrint": {"type": "boolean"},
        "files": {"type": "object", "required": ["local"], "properties": {"local": {
            "type": "object", "required": ["name", "path", "origin", "refs"],
            "properties": {"name": {"type": "string"}, "path": {"type": "string"}, "origin": {"const": "local"},
                           "refs": {"type": "object", "properties": {"resource": {"type": "string"},
                                                                     "download": {"type": "string"}}}}}}},
        "job": _JOB}},
}

_JOB_EXAMPLE = {"id": 7, "name": "ulna/job.yaml", "kind": "plan", "state": "printing", "reason": None,
                "autostart": 1, "created": 1765700000.0, "updated": 1765700042.5,
                "progress": {"job": 7, "lines_acknowledged": 1200, "lines_sent": 1204, "lines_total": 5000,
                             "paused": False, "elapsed_s": 61.2, "eta_s": 190.0}}
_STATUS_EXAMPLE = {"printer": "/dev/ttyACM0", "profile": "anycubic-kossel", "printing": 7, "planning": None,
                   "bed_clear": False, "auto_next": False, "next_job": None,
                   "link": {"state": "printing", "reason": "job 7", "paused": False,
                            "firmware": {"name": "Marlin 2.1.2", "capabilities": {"EMERGENCY_PARSER": True}},
                            "temperatures": {"hotend": {"actual": 204.8, "target": 205.0},
                                             "bed": {"actual": 59.9, "target": 60.0}},
                            "job": {"acknowledged": 1200, "sent": 1204, "total": 5000}},
                   "progress": _JOB_EXAMPLE["progress"]}

# (method, path) -> summary, request body (None, "json", "tar" or "multipart"), reply schema, reply example
OPERATIONS: dict[tuple[str, str], dict[str, Any]] = {
    ("GET", "/jobs"): {"summary": "List jobs, with the progress of a running print",
                       "reply": "JobList", "example": [_JOB_EXAMPLE]},
    ("POST", "/jobs"): {"summary": "Submit a job: an uncompressed tar of submit.json ({name, print}) with job.yaml "
                                   "and the files it names, or print.gcode (and its report.json)",
                        "request": "tar", "status": 201, "reply": "Job", "example": dict(_JOB_EXAMPLE, state="queued",
                                                                                       progress=None)},
    ("GET", "/jobs/{id}"): {"summary": "One job, with its report and artifact names", "reply": "Job",
                            "example": _JOB_EXAMPLE},
    ("DELETE", "/jobs/{id}"): {"summary": "Remove a finished job and its files", "reply": "Deleted",
                               "example": {"deleted": 7}},
    ("POST", "/jobs/{id}/start"): {"summary": "Print a ready job when the printer is free", "request": "json",
                                   "reply": "Job", "example": dict(_JOB_EXAMPLE, state="ready", progress=None)},
    ("POST", "/jobs/{id}/cancel"): {"summary": "Cancel a job; a print stops with heaters off", "request": "json",
                                    "reply": "Job", "example": dict(_JOB_EXAMPLE, state="cancelled", progress=None,
                                                                    reason="cancelled through the API")},
    ("POST", "/jobs/{id}/pause"): {"summary": "Pause a print at a line boundary and park (profile gcode.pause)",
                                   "request": "json", "reply": "Job", "example": _JOB_EXAMPLE},
    ("POST", "/jobs/{id}/resume"): {"summary": "Return (profile gcode.resume) and resume a paused print",
                                    "request": "json", "reply": "Job", "example": _JOB_EXAMPLE},
    ("POST", "/printer/estop"): {"summary": "Emergency stop: M112 out of band, heaters off; the job fails",
                                 "request": "json", "reply": "Status", "example": _STATUS_EXAMPLE},
    ("POST", "/printer/gcode"): {"summary": "Send G-code lines; each comes back with the firmware's replies up to "
                                            "its ok. While a job prints only queries (M105, M114, M115, ...) go",
                                 "request": "GcodeRequest", "reply": "Console", "example": {"commands": [
                                     {"command": "M105", "done": True,
                                      "replies": ["ok T:204.80 /205.00 B:59.90 /60.00 @:0 B@:0"]}]}},
    ("POST", "/printer/home"): {"summary": "Home (G28); refused while a job prints", "request": "json",
                                "reply": "Console", "example": {"commands": [
                                    {"command": "G28", "done": True, "replies": ["ok"]}]}},
    ("POST", "/printer/jog"): {"summary": "Relative moves in mm (G91, G1, G90); refused while a job prints",
                               "request": "JogRequest", "reply": "Console", "example": {"commands": [
                                   {"command": "G91", "done": True, "replies": ["ok"]},
                                   {"command": "G1 Z10.000 F6000", "done": True, "replies": ["ok"]},
                                   {"command": "G90", "done": True, "replies": ["ok"]}]}},
    ("POST", "/printer/preheat/{name}"): {"summary": "Heat to a preset of the profile (M104, M140)",
                                          "request": "json", "reply": "Console", "example": {"commands": [
                                              {"command": "M104 S180", "done": True, "replies": ["ok"]},
                                              {"command": "M140 S70", "done": True, "replies": ["ok"]}]}},
    ("POST", "/printer/cooldown"): {"summary": "Heaters off (M104 S0, M140 S0)", "request": "json",
                                    "reply": "Console", "example": {"commands": [
                                        {"command": "M104 S0", "done": True, "replies": ["ok"]},
                                        {"command": "M140 S0", "done": True, "replies": ["ok"]}]}},
    ("POST", "/printer/bed-clear"): {"summary": "The bed is clear: the next ready job may print", "request": "json",
                                     "reply": "BedClear", "example": {"bed_clear": True, "next": 8}},
    ("GET", "/printer/temperatures"): {"summary": "The last 20 minutes of temperatures, one sample a second at most",
                                       "reply": "TemperatureHistory", "example": {"period_s": 1200, "samples": [
                                           {"time": 1765700000.0, "hotend": {"actual": 204.8, "target": 205.0},
                                            "bed": {"actual": 59.9, "target": 60.0}}]}},
    ("GET", "/history"): {"summary": "Prints, newest first, with their times and filament (?limit=N, 1 to 1000)",
                          "reply": "History", "example": [
                              {"id": 7, "name": "ulna/job.yaml", "state": "done", "reason": None,
                               "started": 1765700000.0, "finished": 1765700662.6, "duration_s": 662.6,
                               "lines_acknowledged": 2529, "lines_total": 2529, "filament_mm": 154.0,
                               "mass_g": 0.459}]},
    ("GET", "/events"): {"summary": "Server-Sent Events: printer (state, reason), status (first), job (id, state, "
                                    "reason), progress, plan, temperatures, bed and console; each data object "
                                    "carries at, the second it was sent. A bounded number of clients; a client "
                                    "that reads too slowly is dropped", "reply": "stream"},
    ("GET", "/jobs/{id}/log"): {"summary": "A job's log", "reply": "Log",
                                "example": {"id": 7, "log": "2026-12-14 20:00:00 submitted: a.gcode (gcode), ready\n"}},
    ("GET", "/jobs/{id}/artifacts"): {"summary": "A job's files and their sizes", "reply": "Artifacts",
                                      "example": {"job.yaml": 412, "grid.json": 90211, "report.json": 1830}},
    ("GET", "/jobs/{id}/artifacts/{name}"): {"summary": "Download one file of a job", "reply": "file"},
    ("GET", "/status"): {"summary": "The daemon, its printer link, firmware, temperatures and the running job",
                         "reply": "Status", "example": _STATUS_EXAMPLE},
    ("GET", "/openapi.json"): {"summary": "This description", "reply": "OpenAPI"},
    ("GET", "/"): {"summary": "The web page (no token needed: it asks for it)", "reply": "page"},
    ("GET", "/ui/{name}"): {"summary": "A file of the web page", "reply": "page"},
    ("POST", "/session"): {"summary": "Trade the token for the page's session cookie (HttpOnly, SameSite=Strict); "
                                      "changes made with it need X-Requested-With: arxeld. 429 after 10 wrong tokens "
                                      "from one address in a minute, here or in headers", "request": "Login", "reply": "Session",
                           "example": {"session": True}},
    ("DELETE", "/session"): {"summary": "End the page's session (the cookie is cleared)", "reply": "Session",
                             "example": {"session": False}},
    ("GET", "/api/version"): {"summary": "OctoPrint's version answer: slicers that send to an OctoPrint host "
                                         "(PrusaSlicer, Cura) recognise the daemon by its text",
                              "reply": "OctoPrintVersion", "example": {"api": "0.1", "server": "1.10.0",
                                                                       "text": "OctoPrint 1.10.0 (arxeld 0.1.0)"}},
    ("GET", "/api/printer"): {"summary": "The printer's state flags and temperatures in OctoPrint's fields (Cura polls "
                                         "it); 409 while no printer is connected", "reply": "OctoPrintPrinter",
                              "example": {"temperature": {"tool0": {"actual": 204.8, "target": 205.0, "offset": 0}},
                                          "sd": {"ready": False}, "state": {"text": "Operational", "flags": {
                                              "operational": True, "printing": False, "ready": True}}}},
    ("GET", "/api/job"): {"summary": "The running print in OctoPrint's fields (state, file name, completion)",
                          "reply": "OctoPrintJob", "example": {"state": "Printing", "job": {"file": {
                              "name": "cube.gcode", "origin": "local"}}, "progress": {
                              "completion": 24.0, "printTime": 61.2, "printTimeLeft": 190.0}}},
    ("GET", "/api/settings"): {"summary": "What Cura reads of OctoPrint's settings on connecting (it shows an error "
                                          "answer as an error): no SD card, no webcam", "reply": "OctoPrintSettings",
                               "example": {"feature": {"sdSupport": False},
                                           "webcam": {"webcamEnabled": False, "streamUrl": ""}, "plugins": {}}},
    ("GET", "/api/printerprofiles"): {"summary": "The daemon's printer profile in OctoPrint's fields: a round "
                                                 "volume centred on the bed, one extruder",
                                      "reply": "OctoPrintProfiles", "example": {"profiles": {"_default": {
                                          "id": "_default", "name": "anycubic-kossel", "current": True,
                                          "heatedBed": True, "volume": {"formFactor": "circular", "origin": "center",
                                                                        "width": 180.0, "depth": 180.0,
                                                                        "height": 300.0},
                                          "extruder": {"count": 1, "nozzleDiameter": 0.4}}}}},
    ("POST", "/api/files/local"): {"summary": "A slicer's upload, as OctoPrint takes it: multipart/form-data with a "
                                              "file part (a .gcode, .gco or .g) and the fields print (true: print as "
                                              "soon as the queue allows), select and path. It becomes a G-code job",
                                   "request": "multipart", "status": 201, "reply": "OctoPrintUpload", "example": {
                                       "done": True, "effectiveSelect": True, "effectivePrint": True,
                                       "files": {"local": {"name": "cube.gcode", "path": "cube.gcode",
                                                           "origin": "local", "refs": {
                                                               "resource": "/jobs/8",
                                                               "download": "/jobs/8/artifacts/print.gcode"}}},
                                       "job": dict(_JOB_EXAMPLE, id=8, name="cube.gcode", kind="gcode",
                                                   state="ready", progress=None)}},
}


def document() -> dict:
    """The OpenAPI 3.1 document of OPERATIONS."""
    paths: dict[str, dict] = {}
    for (method, path), op in OPERATIONS.items():
        params = [{"name": name, "in": "path", "required": True,
                   "schema": {"type": "integer", "minimum": 1} if name == "id" else
                   {"type": "string", "pattern": "^[A-Za-z0-9][A-Za-z0-9._-]{0,120}$"}}
                  for name in ("id", "name") if "{" + name + "}" in path]
        if op["reply"] == "page":
            content = {"text/html": {"schema": {"type": "string"}}}
        elif op["reply"] == "file":
            content = {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}
        elif op["reply"] == "stream":
            content = {"text/event-stream": {"schema": {"type": "string"}}}
        elif op["reply"] == "OpenAPI":
            content = {"application/json": {"schema": {"type": "object"}}}
        else:
            content = {"application/json": {"schema": {"$ref": f"#/components/schemas/{op['reply']}"},
                                            "example": op["example"]}}
        operation: dict[str, Any] = {
            "summary": op["summary"],
            "parameters": params,
            "responses": {str(op.get("status", 200)): {"description": "success", "content": content},
                          "4XX": {"description": "refused: the reason is in error",
                                  "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}},
        }
        if op.get("request") == "tar":
            operation["requestBody"] = {"required": True, "content": {"application/x-tar": {
                "schema": {"type": "string", "format": "binary"}}}}
        elif op.get("request") == "multipart":
            operation["requestBody"] = {"required": True, "content": {"multipart/form-data": {"schema": {
                "type": "object", "required": ["file"], "properties": {
                    "file": {"type": "string", "format": "binary"}, "print": {"enum": ["true", "false"]},
                    "select": {"enum": ["true", "false"]}, "path": {"type": "string"}}}}}}
        elif op.get("request") == "json":
            operation["requestBody"] = {"required": False, "content": {"application/json": {
                "schema": {"$ref": "#/components/schemas/Empty"}}}}
        elif op.get("request"):
            operation["requestBody"] = {"required": True, "content": {"application/json": {
                "schema": {"$ref": f"#/components/schemas/{op['request']}"}}}}
        paths.setdefault(path, {})[method.lower()] = operation
    return {
        "openapi": "3.1.0",
        "info": {"title": "arxeld", "version": "1",
                 "description": "The arxeld host daemon's JSON API. On the Unix socket access is by group; on the "
                                "optional TCP listener every request needs the token (X-Api-Key or Authorization: "
                                "Bearer) or the web page's session cookie, except the page's files and POST /session."},
        "paths": paths,
        "components": {"schemas": SCHEMAS,
                       "securitySchemes": {"apiKey": {"type": "apiKey", "in": "header", "name": "X-Api-Key"},
                                           "bearer": {"type": "http", "scheme": "bearer"}}},
    }
