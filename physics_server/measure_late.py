"""What the physics server relaxes with, imported ahead in a thread (``warm_up``) while its
session opens and its token goes up, or when first needed (``measure``).

``physics_server.measure`` itself is numpy only; the sparse path's modules (scipy: about 0.4
s of CPU) are warmed up only for a scene that ``auto`` relaxes sparsely (``sparse_modules``):
a small scene's dense path (solvers/dense.py) never imports scipy.
"""
from __future__ import annotations

import importlib
import threading
from types import ModuleType
from typing import Sequence

MEASURE = "physics_server.measure"
# what the first sparse relax and the alignment's adjoint import (scipy among them)
SPARSE = ("physics_server.solvers.newton", "physics_server.solvers.linear", "physics_server.adjoint",
          "scipy.sparse.linalg", "scipy.sparse.csgraph")


def measure() -> ModuleType:
    """The module (imported now if no one has yet; a warm-up under way is waited for by
    Python's import lock)."""
    return importlib.import_module(MEASURE)


def sparse_modules(net) -> tuple[str, ...]:
    """SPARSE if ``auto`` relaxes ``net`` sparsely, else nothing."""
    from physics_server.solvers import default_method
    return () if default_method(net)[0] == "dense" else SPARSE


def warm_up(modules: Sequence[str] = (MEASURE,)) -> threading.Thread:
    """Import ``modules`` in a daemon thread now; the caller goes on (the first relax finds
    them loaded)."""
    def load() -> None:
        for name in modules:
            importlib.import_module(name)
    thread = threading.Thread(target=load, name="import-measure", daemon=True)
    thread.start()
    return thread
