"""Sensor plugin discovery from the entry-point group ``hivbdm.sensors``.

Discovery reads entry-point metadata only (cached, with :func:`refresh_plugins`); a plugin's
module is imported the first time it is asked for. Built-in plugins register through the same
entry points as third-party ones (see pyproject.toml).
"""

from __future__ import annotations

import functools
import importlib.metadata
import warnings
from dataclasses import dataclass

from pipeline.core import UserError

GROUP = "hivbdm.sensors"


class PluginError(UserError, ValueError):
    """An unknown plugin name, or a plugin that cannot be loaded."""


@dataclass(frozen=True)
class PluginInfo:
    name: str
    target: str        # "module:attribute"
    package: str       # the distribution that provides it


@functools.lru_cache(maxsize=1)
def available_plugins() -> dict[str, PluginInfo]:
    """Installed plugins by name, from entry-point metadata (nothing imported)."""
    found: dict[str, PluginInfo] = {}
    for ep in importlib.metadata.entry_points(group=GROUP):
        dist = getattr(ep, "dist", None)
        package = dist.metadata["Name"] if dist is not None else "?"
        if ep.name in found and found[ep.name].target != ep.value:
            warnings.warn(f"plugin {ep.name!r} is provided twice ({found[ep.name].package}, {package}); "
                          f"using {found[ep.name].package}", RuntimeWarning, stacklevel=2)
            continue
        found[ep.name] = PluginInfo(ep.name, ep.value, package)
    return dict(sorted(found.items()))


@functools.cache
def get_plugin(name: str):
    """The plugin class registered as ``name``; imported now, on first use."""
    infos = available_plugins()
    if name not in infos:
        installed = ", ".join(infos) or "none"
        raise PluginError(f"unknown plugin {name!r}; installed plugins: {installed}")
    info = infos[name]
    module_name, _, attr = info.target.partition(":")
    try:
        module = importlib.import_module(module_name)
        cls = getattr(module, attr) if attr else module
    except Exception as exc:  # a broken third-party plugin must not take the tool down
        raise PluginError(f"plugin {name!r} ({info.package}, {info.target}) failed to load: "
                          f"{type(exc).__name__}: {exc}") from exc
    from plugins.base import SensorPlugin

    if not (isinstance(cls, type) and issubclass(cls, SensorPlugin)):
        raise PluginError(f"plugin {name!r} ({info.target}) is not a SensorPlugin subclass")
    return cls


def describe_plugins() -> list[dict[str, str]]:
    """Name, kind, description and package of every plugin that loads; others warn and are skipped."""
    rows = []
    for name, info in available_plugins().items():
        try:
            cls = get_plugin(name)
        except PluginError as exc:
            warnings.warn(f"skipping {exc}", RuntimeWarning, stacklevel=2)
            continue
        rows.append({"name": name, "kind": cls.kind, "description": cls.description,
                     "package": info.package})
    return rows


def refresh_plugins() -> None:
    """Forget discovered and loaded plugins (after installing one, and in tests)."""
    available_plugins.cache_clear()
    get_plugin.cache_clear()
