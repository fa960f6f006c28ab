"""Finding stages and backends: the ``datagen.stages`` and ``datagen.backends`` entry points.

The project declares its own stages and backends as entry points in pyproject.toml, exactly as a
third-party package declares its own, so adding a stage or a generator needs no edit here. Stage
modules register their class and config section when imported; importing them is all this does.
``workspace.plugins`` may list further modules to import (stages defined in a notebook or a test).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from functools import cache
from importlib.metadata import EntryPoint, entry_points

STAGES_GROUP = "datagen.stages"
BACKENDS_GROUP = "datagen.backends"
APPS_GROUP = "datagen.apps"


def _entry_points(group: str) -> list[EntryPoint]:
    # One entry per name: an editable install seen twice on sys.path must not load twice.
    by_name: dict[str, EntryPoint] = {}
    for ep in entry_points(group=group):
        by_name.setdefault(ep.name, ep)
    return [by_name[k] for k in sorted(by_name)]


class PluginError(RuntimeError):
    """An installed stage entry point that does not load: the pipeline would silently lack a stage."""


@cache
def installed_stage_modules() -> tuple[str, ...]:
    """Import every stage entry point once per process; the modules they live in."""
    mods = []
    for ep in _entry_points(STAGES_GROUP):
        try:
            ep.load()
        except Exception as e:  # noqa: BLE001 - named, with the fix, instead of a traceback
            dist = ep.dist.name if ep.dist is not None else "?"
            raise PluginError(f"stage {ep.name!r} ({ep.value}, from the installed package {dist!r}) does not load: "
                              f"{type(e).__name__}: {e}; reinstall that package (for this project: make setup) "
                              "or uninstall it") from None
        mods.append(ep.module)
    return tuple(mods)


def backend_entry_points() -> list[EntryPoint]:
    """The ``datagen.backends`` entry points, named ``<kind>.<name>`` (e.g. ``generator.ransac_pca``)."""
    return _entry_points(BACKENDS_GROUP)


def load_plugins(modules: Iterable[str] = ()) -> None:
    """Import the installed stages, then the extra modules a workspace lists."""
    installed_stage_modules()
    for m in modules:
        importlib.import_module(m)


def load_app(name: str):
    """The callable of the ``datagen.apps`` entry point ``name`` (e.g. ``annotation``: the web app's
    ``serve``); the CLI reaches applications this way, so ``datagen`` never imports them."""
    for ep in _entry_points(APPS_GROUP):
        if ep.name == name:
            return ep.load()
    raise PluginError(f"no application {name!r} is installed (entry point group {APPS_GROUP}); reinstall this "
                      "package (make setup)")
