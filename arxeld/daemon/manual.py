"""Manual control: the console (``POST /printer/gcode``), home, jog, preheat and cooldown.

Every command a client sends is one line of plain G-code, checked here before it reaches
the link: printable ASCII, within the firmware's MAX_CMD_SIZE once numbered, no line
number or checksum of its own and no M110 (the link numbers the lines; a client's number
would desynchronise it). While a job prints only queries go: anything that moves the
printer or sets a heater would fight the job. M112 is the emergency stop, in any state.
"""

from __future__ import annotations

import re
import threading
import time

from ..gcode.lines import clean, command_word, too_long_lines
from ..profile import Profile
from .api import HttpError
from .printer import Printer

# Commands that only ask: they may go while a job prints.
QUERIES = frozenset({"M105", "M114", "M115", "M119", "M27", "M31", "M503", "M851"})
MAX_COMMANDS = 32
MAX_TIMEOUT_S = 300.0
CONCURRENT = 2  # console requests waiting for replies at once: the API keeps workers for the rest
_PRINTABLE = re.compile(r"^[\x20-\x7e]*$")
_NUMBERED = re.compile(r"^N\s*-?\d", re.IGNORECASE)
_AXES = {"X", "Y", "Z", "E"}


class Manual:
    def __init__(self, printer: Printer, profile: Profile):
        self.printer = printer
        self.profile = profile
        self._slots = threading.BoundedSemaphore(CONCURRENT)

    def check(self, commands: list) -> list[str]:
        """The commands as they will be sent, or an HttpError naming the first bad one."""
        if not isinstance(commands, list) or not commands or len(commands) > MAX_COMMANDS:
            raise HttpError(400, f'"commands" must be a list of 1 to {MAX_COMMANDS} G-code lines')
        out = []
        for i, raw in enumerate(commands):
            if not isinstance(raw, str) or not _PRINTABLE.match(raw):
                raise HttpError(400, f"command {i + 1} is not one line of printable ASCII")
            command = clean(raw)
            if not command:
                raise HttpError(400, f"command {i + 1} is empty (or only a comment)")
            if _NUMBERED.match(command) or "*" in command:
                raise HttpError(400, f"command {i + 1} ({command!r}) carries a line number or checksum; "
                                "send the bare command: the link numbers every line")
            if command_word(command) == "M110":
                raise HttpError(400, "M110 sets the line number, which the link owns; it is not accepted")
            out.append(command)
        for number, size in too_long_lines(out, self.profile.firmware.max_cmd_size):
            raise HttpError(400, f"command {number} is {size} bytes once numbered; the firmware takes at most "
                            f"{self.profile.firmware.max_cmd_size} (firmware.max_cmd_size)")
        return out

    def gcode(self, body: dict) -> dict:
        """Send ``commands`` in order and return each with what the firmware replied."""
        unknown = set(body) - {"commands", "timeout_s"}
        if unknown:
            raise HttpError(400, f"unknown field(s) {', '.join(sorted(unknown))}; give commands and timeout_s")
        timeout = body.get("timeout_s", 10.0)
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout <= MAX_TIMEOUT_S:
            raise HttpError(400, f'"timeout_s" must be a number of seconds, above 0 and at most {MAX_TIMEOUT_S:g}')
        return self.send(self.check(body.get("commands")), float(timeout))

    def send(self, commands: list[str], timeout: float) -> dict:
        words = [command_word(c) for c in commands]
        if "M112" in words:
            self.printer.estop()
            return {"commands": [{"command": "M112", "replies": [], "done": True}],
                    "note": "M112 is the emergency stop: sent out of band with heaters off (as arxelctl estop)"}
        moving = [c for c, w in zip(commands, words) if w not in QUERIES]
        if moving and (job := self.printer.job_still_on()) is not None:
            raise HttpError(409, f"job {job} is printing: {moving[0]!r} may move the printer or set a heater, "
                            f"so it is refused until the job ends; queries go: {', '.join(sorted(QUERIES))}")
        if not self._slots.acquire(blocking=False):
            raise HttpError(503, f"{CONCURRENT} console requests are already waiting for the firmware; try again")
        try:
            replies = [self.printer.command(c) for c in commands]
            deadline = time.monotonic() + timeout
            for reply in replies:
                reply.done.wait(max(0.0, deadline - time.monotonic()))
        finally:
            self._slots.release()
        return {"commands": [{"command": r.command, "done": r.done.is_set() and r.error is None,
                              "replies": [line for line in r.lines if _shown(line, r.command)],
                              **({"error": r.error} if r.error else {})} for r in replies]}

    def home(self) -> dict:
        return self.send(["G28"], 120.0)

    def jog(self, body: dict) -> dict:
        """Relative moves: ``{"X": 10, "Z": -1, "feed_mm_s": 50}``, within the build volume."""
        unknown = set(body) - _AXES - {"feed_mm_s"}
        if unknown or not set(body) & _AXES:
            raise HttpError(400, "give one or more of X, Y, Z, E (mm, relative) and optionally feed_mm_s")
        m = self.profile.machine
        reach = {"X": 2 * m.build_radius_mm, "Y": 2 * m.build_radius_mm, "Z": m.build_height_mm, "E": 100.0}
        parts = []
        for axis in sorted(set(body) & _AXES, key="XYZE".index):
            value = body[axis]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not abs(value) <= reach[axis]:
                raise HttpError(400, f"{axis} must be a distance in mm within ±{reach[axis]:g}")
            parts.append(f"{axis}{value:.3f}")
        feed = body.get("feed_mm_s", self.profile.speeds_mm_s.travel)
        if isinstance(feed, bool) or not isinstance(feed, (int, float)) or not 0 < feed <= 1000:
            raise HttpError(400, "feed_mm_s must be a speed above 0 and at most 1000 mm/s")
        return self.send(["G91", f"G1 {' '.join(parts)} F{feed * 60:.0f}", "G90"], 60.0)

    def preheat(self, name: str) -> dict:
        presets = self.profile.heat_presets
        preset = presets.get(name) or {k.lower(): v for k, v in presets.items()}.get(name.lower())
        if preset is None:
            raise HttpError(404, f"no preset {name!r} in profile {self.profile.name}; it has: {', '.join(presets)}")
        return self.send([f"M104 S{preset.hotend_c:g}", f"M140 S{preset.bed_c:g}"], 10.0)

    def cooldown(self) -> dict:
        return self.send(["M104 S0", "M140 S0"], 10.0)


def _shown(line: str, command: str) -> bool:
    """A reply line worth showing: temperature reports only when they were asked for (M105)."""
    if line.startswith(("T:", "ok T:")) or " T:" in line[:8]:
        return command_word(command) == "M105"
    return not line.startswith("echo:busy")
