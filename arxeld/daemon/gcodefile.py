"""A G-code file on the daemon's disk: checked once when it arrives, then streamed line by line.

A print can have millions of lines; the daemon never holds them in a list. The rules are
those of ``arxeld.gcode.lines.commands``: comments after ``;`` and blank lines are dropped,
and lines split where ``str.splitlines`` splits them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

from ..errors import ArxelError
from ..gcode.lines import clean

# What the link adds around a command: "N<line> " before it and "*<checksum>" after it. Eight
# digits of line number cover 99,999,999 lines; longer files are refused.
MAX_LINES = 99_999_999
_FRAMING = len("N99999999 *255")


def file_commands(path: Path) -> Iterator[str]:
    """The commands of the G-code file at ``path``, read lazily."""
    with path.open("r", encoding="ascii", errors="replace", newline=None) as f:
        for raw in f:
            for line in raw.splitlines():
                command = clean(line)
                if command:
                    yield command


def check(path: Path, max_cmd_size: int, name: str) -> int:
    """Refuse a file the firmware could not take; return its number of commands.

    Marlin keeps at most ``max_cmd_size - 1`` characters of a line: a longer one is cut, fails
    its checksum and is resent until the link gives up, far into the print. So a line that
    would not fit with its line number and checksum is refused now, with its line number.
    """
    room = max_cmd_size - 1 - _FRAMING
    count = 0
    with path.open("rb") as f:
        for lineno, raw in enumerate(f, start=1):
            try:
                text = raw.decode("ascii")
            except UnicodeDecodeError:
                raise ArxelError(name, f"line {lineno}", "is not ASCII", "export the G-code as plain ASCII") from None
            for line in text.splitlines():
                command = clean(line)
                if not command:
                    continue
                if len(command) > room:
                    raise ArxelError(name, f"line {lineno}", f"the command is {len(command)} characters; with its "
                                     f"line number and checksum it does not fit the firmware's {max_cmd_size}-byte "
                                     "command buffer (profile firmware.max_cmd_size)",
                                     f"keep commands to {room} characters, or raise max_cmd_size in the profile "
                                     "if the firmware was built with a larger MAX_CMD_SIZE")
                count += 1
    if count > MAX_LINES:
        raise ArxelError(name, None, f"{count} commands is more than the {MAX_LINES} the daemon numbers",
                         "split the print into several jobs")
    return count
