"""Results that cost seconds, kept on disk between processes.

Measuring a grammar's slab pitch under a hot end, and building the solver's relation tables,
take seconds and depend only on the grammar, the profile, the sizes and arxeld's own code;
every ``arxelctl plan`` and every plan of the daemon's planner (a fresh process each) would
otherwise compute them again. An entry
is a JSON file named by a hash of its inputs and of the source of the whole package, so an
upgrade or an edit never reads an answer the old code gave. Where no folder can be written
(a read-only home), nothing is kept and nothing fails.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

PACKAGE = Path(__file__).resolve().parent
# The built-in plugins: ``plugins/`` beside the package in a checkout, inside it once installed.
PLUGINS = Path(importlib.util.find_spec("arxeld.plugins").submodule_search_locations[0]).resolve()


def folder() -> Path | None:
    """``$ARXELD_CACHE_DIR`` (set and empty: no cache), systemd's ``$CACHE_DIRECTORY``, or
    ``$XDG_CACHE_HOME/arxeld``. Mutation testing wants none: its mutants share one source."""
    if "ARXELD_CACHE_DIR" in os.environ:
        return Path(os.environ["ARXELD_CACHE_DIR"]) if os.environ["ARXELD_CACHE_DIR"] else None
    if os.environ.get("CACHE_DIRECTORY"):
        return Path(os.environ["CACHE_DIRECTORY"])
    try:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    except RuntimeError:  # a user with no home: keep nothing
        return None
    return Path(base) / "arxeld"


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """A hash of arxeld's Python source (the package and the built-in plugins)."""
    h = hashlib.sha256()
    for root in [PACKAGE] + ([PLUGINS] if not PLUGINS.is_relative_to(PACKAGE) else []):
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def _file(kind: str, inputs: str) -> Path | None:
    """Where the value for ``inputs`` is kept, or None where nothing is kept."""
    where = folder()
    if where is None:
        return None
    return where / (hashlib.sha256(f"{kind}\0{code_version()}\0{inputs}".encode()).hexdigest()[:32] + ".json")


def recall(kind: str, inputs: str, valid: Callable[[Any], bool]) -> Any:
    """The value kept for ``inputs`` by this code, if there is one and it is ``valid``; else None."""
    path = _file(kind, inputs)
    if path is not None:
        try:
            value = json.loads(path.read_text(encoding="utf-8"))
            if valid(value):
                return value
        except (OSError, ValueError):
            pass  # not there yet, or a torn or foreign file
    return None


def keep(kind: str, inputs: str, value: Any) -> None:
    """Keep the JSON-able ``value`` for ``inputs``, whole or not at all: a reader never sees
    half a file, and a folder that cannot be written keeps nothing."""
    path = _file(kind, inputs)
    if path is None:
        return
    tmp = None
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(value, f)
        os.replace(tmp, path)
    except OSError:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def remembered(kind: str, inputs: str, compute: Callable[[], Any], valid: Callable[[Any], bool]) -> Any:
    """``compute()``'s JSON-able result for ``inputs``, from the cache when this code has
    computed it before and the stored value is ``valid``."""
    value = recall(kind, inputs, valid)
    if value is None:
        value = compute()
        keep(kind, inputs, value)
    return value
