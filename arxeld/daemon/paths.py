"""Where the daemon keeps state and its socket: systemd's directories first, then XDG's."""

from __future__ import annotations

import os
from pathlib import Path


def state_dir() -> Path:
    """``StateDirectory=`` under systemd, else ``$XDG_STATE_HOME/arxeld``."""
    if os.environ.get("STATE_DIRECTORY"):
        return Path(os.environ["STATE_DIRECTORY"].split(":")[0])
    base = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(base) / "arxeld"


def runtime_dir() -> Path:
    """``RuntimeDirectory=`` under systemd, else ``$XDG_RUNTIME_DIR/arxeld``."""
    if os.environ.get("RUNTIME_DIRECTORY"):
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "arxeld"
    return Path(f"/tmp/arxeld-{os.getuid()}")


def socket_path() -> Path:
    return Path(os.environ.get("ARXELD_SOCKET") or runtime_dir() / "arxeld.sock")
