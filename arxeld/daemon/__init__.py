"""The host daemon: job store, API, planner worker and printer link (``arxeld``)."""

from .core import main

__all__ = ["main"]
