"""``physics_server.measure`` (scipy, about 0.5 s of CPU) imported when first needed, or
ahead in a thread (``warm_up``): the physics server's session and token go up meanwhile."""
from __future__ import annotations

import importlib
import threading
from types import ModuleType


def measure() -> ModuleType:
    """The module (imported now if no one has yet; a warm-up under way is waited for by
    Python's import lock)."""
    return importlib.import_module("physics_server.measure")


def warm_up() -> threading.Thread:
    """Import it in a daemon thread now; the caller goes on (the first relax finds it loaded)."""
    thread = threading.Thread(target=measure, name="import-measure", daemon=True)
    thread.start()
    return thread
