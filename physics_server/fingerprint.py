"""A scene's geometry as a short hash: the supervisor and the server check they run the same scene."""
from __future__ import annotations

import hashlib
from typing import Any

import numpy as np


def fingerprint(scene: Any) -> str:
    """Identifies a scene's geometry (positions, edges, tunable set), not its L."""
    net = scene.network
    h = hashlib.sha256()
    for arr in (np.ascontiguousarray(net.positions, dtype=float), np.ascontiguousarray(net.edges, dtype=np.int64),
                np.asarray(scene.tunable, dtype=np.int64)):
        h.update(arr.tobytes())
    learns = tuple(getattr(scene, "learns", ()))
    if any(dof != "L" for dof in learns):  # what the edges learn is part of the run (L-only: as before)
        h.update(",".join(learns).encode())
    return h.hexdigest()[:16]
