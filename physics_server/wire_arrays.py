"""Float64 arrays on the wire, the numpy side: the one packer and unpacker that the physics
server and the supervisor use (the numpy-free agent packs with ``edge_agent.protocol``).

``pack_f64(values)`` gives the bytes of ``edge_agent.protocol.pack_f64(list(values))``
(little-endian float64, flattened) without building a Python list; ``unpack_f64(data)`` the
native float64 array of bytes the protocol has already checked (a multiple of 8).
"""
from __future__ import annotations

from typing import Any

import numpy as np


def pack_f64(values: Any) -> bytes:
    """Floats (any array-like, any shape) -> little-endian float64 bytes, flattened."""
    return np.ascontiguousarray(np.asarray(values, dtype=float).reshape(-1), dtype="<f8").tobytes()


def unpack_f64(data: bytes) -> np.ndarray:
    """Little-endian float64 bytes -> a writable native float64 array (a copy)."""
    return np.frombuffer(data, dtype="<f8").astype(np.float64)
