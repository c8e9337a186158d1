"""The physical ranges a scene file's numbers must lie in (docs/SCENES.md, "Ranges").

Wide enough for any bench or simulation in consistent units, narrow enough that the
energies and forces of a relaxation stay finite in float64: a length of 1e6 squared times
a stiffness of 1e9 is 1e21, far from overflow, where a coordinate of 1e308 overflows at once.
"""
from __future__ import annotations

import math
from typing import Any

MAX_LENGTH = 1e6  # |coordinate|, l, L, range bounds, input values, output targets, initial L, quantum, noise
MAX_STIFFNESS = 1e9  # k, k_range, k3, torsion k, k_quantum
MAX_FORCE = 1e15  # |load|, force targets, ftol (a stiffness times a length)
MAX_ANGLE = 2 * math.pi  # |theta0|: one turn either way
MAX_RATE = 1e6  # alpha, alpha_k, eta
MAX_STEPS = 10 ** 9
MAX_DEPTH = 32  # nesting of lists and objects; the built-in scenes need 6


def depth(value: Any, limit: int = MAX_DEPTH) -> int:
    """How deeply ``value`` nests lists and objects, counted without recursion and only up
    to ``limit + 1`` (a file of 100,000 brackets is answered at once)."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, (list, dict)):
            level += 1
            deepest = max(deepest, level)
            if deepest > limit:
                return deepest
            stack.extend((child, level) for child in (item.values() if isinstance(item, dict) else item))
    return deepest
