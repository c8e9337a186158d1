"""Camera plug-ins: where a lab phase's photo comes from, found by entry point (group
``clnet.cameras``), chosen by name (`clnet lab --camera NAME --camera-option KEY=VALUE`).

A plug-in is a callable ``plugin(*, ask, tell, **options) -> capture`` where ``ask(prompt)
-> answer`` and ``tell(line)`` are the person's terminal, ``options`` the ``--camera-option``
pairs as strings, and ``capture(setting)`` returns the photo of the set bench: a
``physics_server.lab.photos.Photo``, a file path (read once it is complete) or an array; it
raises ``TrackingError`` when the person stops. A bad option raises ``ValueError`` naming
it. The bench checks every photo (new, complete, the held nodes and turnbuckles where they
should be) whatever its camera. Built in: ``folder`` (the person takes the photo; a path, or
Enter for the newest image in ``photos=DIR``) and ``opencv`` (a frame grabbed from a device
or video through OpenCV, the ``camera`` extra: ``device=0``).
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping

GROUP = "clnet.cameras"
DEFAULT_NAME = "folder"
# found here when clnet's own metadata is missing (a source tree run without installing it)
_BUILTIN = {"folder": "physics_server.lab.cameras.folder:folder",
            "opencv": "physics_server.lab.cameras.opencv:opencv"}


def _entry_points() -> dict[str, Any]:
    from importlib.metadata import entry_points
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def installed() -> list[str]:
    """The names of the installed camera plug-ins, sorted."""
    return sorted(set(_entry_points()) | set(_BUILTIN))


def load_camera(name: str, options: Mapping[str, str], ask: Callable[[str], str],
                tell: Callable[[str], None]) -> Callable:
    """The capture callable of camera plug-in ``name``; ValueError for an unknown or broken one."""
    ep = _entry_points().get(name)
    if ep is None and name not in _BUILTIN:
        raise ValueError(f"unknown camera {name!r}; installed: {', '.join(installed())}")
    try:
        if ep is not None:
            plugin = ep.load()
        else:
            module, attr = _BUILTIN[name].split(":")
            plugin = getattr(importlib.import_module(module), attr)
    except Exception as exc:  # a broken third-party plug-in: one clear line
        raise ValueError(f"camera plug-in {name!r} cannot be loaded: {type(exc).__name__}: {exc}") from None
    return plugin(ask=ask, tell=tell, **dict(options))


def parse_options(pairs) -> dict[str, str]:
    """``["KEY=VALUE", ...]`` -> dict (a later KEY wins); ValueError for a pair without ``=``."""
    from edge_agent.actuators.plugins import parse_options as parse_plugin_options
    return parse_plugin_options(pairs, "camera", ValueError)
