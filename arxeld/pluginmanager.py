"""Building the plugin manager: built-in stages, entry points, and per-job replacements."""

from __future__ import annotations

import importlib
from pathlib import Path

import pluggy

from . import hookspecs
from .errors import ArxelError

BUILTIN_PLUGINS = (
    "arxeld.plugins.discretise",
    "arxeld.plugins.subdivide",
)
ENTRY_POINT_GROUP = "arxeld"


def make_plugin_manager(entry_points: bool = True, plugins: tuple = ()) -> pluggy.PluginManager:
    """Register the built-ins like any plugin, then ``plugins``, then entry points of group ``arxeld``."""
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    for name in BUILTIN_PLUGINS:
        pm.register(importlib.import_module(name), name=name)
    for plugin in plugins:
        pm.register(plugin)
    if entry_points:
        pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP)
    return pm


def stage_caller(pm: pluggy.PluginManager, stage: str, replacement: str | None, job_file: Path | None = None):
    """The hook caller for ``stage``: all its implementations, or only ``replacement``'s.

    Returns None when no plugin implements the stage.
    """
    hook = getattr(pm.hook, f"arxel_{stage}")
    impls = hook.get_hookimpls()
    if replacement is None:
        return hook if impls else None
    plugin = pm.get_plugin(replacement)
    if plugin is None:
        try:
            plugin = importlib.import_module(replacement)
        except ImportError as exc:
            known = ", ".join(sorted(n for n, _ in pm.list_name_plugin())) or "none"
            raise ArxelError(job_file, f"stages.{stage}", f"no plugin named '{replacement}' ({exc})",
                             f"install it, or name a loaded plugin: {known}") from None
        pm.register(plugin, name=replacement)
    impls = hook.get_hookimpls()  # again: registering the replacement may have added one
    others = [impl.plugin for impl in impls if impl.plugin is not plugin]
    if len(others) == len(impls):
        raise ArxelError(job_file, f"stages.{stage}", f"plugin '{replacement}' does not implement arxel_{stage}",
                         f"name a plugin with an arxel_{stage} hookimpl (see `arxelctl plugins`)")
    return pm.subset_hook_caller(f"arxel_{stage}", remove_plugins=others)


def describe(pm: pluggy.PluginManager) -> list[dict]:
    """Each loaded plugin, where it came from and the hooks it implements."""
    dists = {id(plugin): f"{dist.project_name} {dist.version}" for plugin, dist in pm.list_plugin_distinfo()}
    rows = []
    for name, plugin in pm.list_name_plugin():
        if plugin is None:
            continue
        hooks = sorted(h.name for h in pm.get_hookcallers(plugin) or [])
        source = dists.get(id(plugin), "built-in" if name in BUILTIN_PLUGINS else "registered")
        rows.append({"name": name, "source": source, "hooks": hooks})
    return rows
